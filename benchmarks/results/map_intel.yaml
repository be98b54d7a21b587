image: map_intel.pgm
mode: trinary
resolution: 0.05
origin:
- -20.815703670213303
- -24.28790593125016
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
