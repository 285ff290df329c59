# RGBA, each 0 to 1.
float64 r
float64 g
float64 b
float64 a
