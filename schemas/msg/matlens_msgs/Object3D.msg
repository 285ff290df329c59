# A persistent 3D object of the map (or of the ground truth), in the map frame.
uint32 id
string class_id            # detector class, e.g. "chair" or "object"
vision_msgs/BoundingBox3D bbox
geometry_msgs/Point centroid
float32[] probabilities    # fused material distribution, ObjectArray.classes order
string material            # label of the fused distribution ("other" when unsure)
uint32 observations        # frames in which the object was seen
