image: map_intel.pgm
mode: trinary
resolution: 0.05
origin:
- -20.760738256218854
- -24.30518137127438
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
