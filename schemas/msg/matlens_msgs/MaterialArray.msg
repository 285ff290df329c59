# Materials of every detection of one frame (topic /matlens/materials).
std_msgs/Header header
string[] classes           # names of the network's classes, in logit order
Material[] materials
