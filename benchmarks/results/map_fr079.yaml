image: map_fr079.pgm
mode: trinary
resolution: 0.05
origin:
- -25.703866969174022
- -9.202490541257156
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
