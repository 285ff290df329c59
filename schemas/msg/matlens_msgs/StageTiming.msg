# Wall time a stage spent on one frame (topic /matlens/<stage>/timing).
std_msgs/Header header
string stage
float64 seconds
