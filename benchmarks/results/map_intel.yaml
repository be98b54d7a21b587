image: map_intel.pgm
mode: trinary
resolution: 0.05
origin:
- -20.836565465102794
- -24.338651972003472
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
