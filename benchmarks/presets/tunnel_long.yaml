# Long straight tunnels with a Doppler column (fgslam run LOG --frontend csm --config this-file):
# Doppler ego-velocity factors pin the encoder scale independently of the matches, and the ray-offset filter
# leaves out the returns that slide along their ray (pillars' near surface), the two mechanisms that made the
# scan-to-submap matches under-state the motion. Chosen on tuned-on simulated families only (default seeds < 500);
# measured on held-out ones in benchmarks/results/tunnel_drift.md, section 7 (simulated).
use_doppler: true
matching:
  ray_offset:
    enabled: true
