# How the SLAM stage tracked one frame; a pose is published as tracked only when verified.
uint8 INITIALIZING=0
uint8 TRACKING=1
uint8 LOST=2
uint8 RELOCALIZED=3
std_msgs/Header header
uint8 state
bool keyframe              # this frame became a keyframe
uint32 keyframe_id         # the keyframe it was tracked against (or became)
uint32 inliers             # verified correspondences
float32 residual           # RMS residual of the accepted pose, metres
