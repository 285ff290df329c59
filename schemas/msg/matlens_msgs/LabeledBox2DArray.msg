# Ground-truth boxes of one frame (topic /groundtruth/boxes).
std_msgs/Header header
LabeledBox2D[] boxes
