# Shapes and text Foxglove draws over the image whose timestamp they carry.
CircleAnnotation[] circles
PointsAnnotation[] points
TextAnnotation[] texts
