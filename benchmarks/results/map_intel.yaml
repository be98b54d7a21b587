image: map_intel.pgm
mode: trinary
resolution: 0.05
origin:
- -20.859251934429235
- -24.251631606149765
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
