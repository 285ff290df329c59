builtin_interfaces/Time timestamp
Point2 position              # bottom-left of the text
string text
float64 font_size            # pixels
Color text_color
Color background_color
