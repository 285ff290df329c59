# A ground-truth 2D box of one object instance in one frame.
string id                  # object instance id, the same as in /groundtruth/objects
string class_id
string material            # one of the ten materials, or "other"
vision_msgs/BoundingBox2D bbox
float32 visible_fraction   # visible pixels / pixels of the unoccluded object in the frame
