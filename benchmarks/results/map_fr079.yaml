image: map_fr079.pgm
mode: trinary
resolution: 0.05
origin:
- -25.84957590004756
- -9.100779888216202
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
