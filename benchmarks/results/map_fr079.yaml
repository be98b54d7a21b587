image: map_fr079.pgm
mode: trinary
resolution: 0.05
origin:
- -25.653975987207126
- -9.114566068266026
- 0.0
negate: 0
occupied_thresh: 0.65
free_thresh: 0.196
