# The 3D objects known at one time (topic /matlens/objects, /groundtruth/objects).
std_msgs/Header header
string[] classes           # material names, in Object3D.probabilities order
Object3D[] objects
