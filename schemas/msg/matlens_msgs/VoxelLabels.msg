# Voxel labels of the map at one time: a snapshot of the evolving map, or the final map.
uint8 UNLABELLED=255
std_msgs/Header header
float32 voxel_size         # metres; voxel centre = (ijk + 0.5) * voxel_size in the map frame
string[] classes           # label index -> material name
int32[] ijk                # N x 3 integer voxel coordinates, row-major
uint8[] labels             # N label indices into classes, UNLABELLED where no object covers the voxel
uint32[] segments          # N segment ids from the connected components (0 = none)
uint32[] objects           # N object ids whose material the voxel took (0 = none)
uint8[] rgb                # N x 3 mean colour
bool final                 # true for the map at the end of the log
