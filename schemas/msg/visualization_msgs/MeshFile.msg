# A mesh carried inside a MESH_RESOURCE marker.
string filename
uint8[] data
