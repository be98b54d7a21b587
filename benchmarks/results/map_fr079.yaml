image: map_fr079.pgm
mode: trinary
resolution: 0.05
origin:
- -25.710573977658367
- -9.209165824965657
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
