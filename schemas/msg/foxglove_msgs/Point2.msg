# A point in image coordinates, pixels from the top-left corner of the top-left pixel.
float64 x
float64 y
