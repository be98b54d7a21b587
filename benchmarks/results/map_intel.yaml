image: map_intel.pgm
mode: trinary
resolution: 0.05
origin:
- -20.857362297124787
- -24.173502842597074
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
