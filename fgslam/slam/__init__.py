"""Online SLAM objects: fed one scan (or rotation) at a time, state kept between calls, an answer per call; GTSAM
types never cross their API.

- :mod:`fgslam.slam.local_map`: keyframing, submap chains, scan-to-submap match wiring, loop-search wiring and the
  prediction filter, shared by the sensor families;
- :mod:`fgslam.slam.tunnel`: :class:`~fgslam.slam.tunnel.TunnelRadarSlam` (side-looking radar on a track);
- :mod:`fgslam.slam.laser`: :class:`~fgslam.slam.laser.LaserSlam` (2D laser scans, CSM against submaps, loop
  closure);
- :mod:`fgslam.slam.polar`: :class:`~fgslam.slam.polar.PolarRadarSlam` (R-SLAM, 360° scanning radar images);
- :mod:`fgslam.slam.multipath`: the HTMR/STMR multipath revision (offline revision loop and online mode).
"""
