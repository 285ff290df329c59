# A texture coordinate of a TRIANGLE_LIST marker's vertex.
float32 u
float32 v
