# The material of one detection, as the material stage classified it.
string detection_id        # Detection2D.id of the box this belongs to
float32[] logits           # one per class, in MaterialArray.classes order
float32[] probabilities    # softmax of the logits
string label               # top class, or "other" when its probability is below the threshold
float32 confidence         # the top probability
