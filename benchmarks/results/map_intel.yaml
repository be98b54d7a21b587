image: map_intel.pgm
mode: trinary
resolution: 0.05
origin:
- -20.841107316676187
- -24.19436471488769
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
