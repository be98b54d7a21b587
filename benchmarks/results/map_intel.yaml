image: map_intel.pgm
mode: trinary
resolution: 0.05
origin:
- -20.761149425410323
- -24.353962678320034
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
