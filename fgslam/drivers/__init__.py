"""Drivers: thin replays of a whole recorded log through an online SLAM object (:mod:`fgslam.slam`) and the
writers of a run's outputs. ``fgslam.cli`` parses arguments into a configuration and calls a driver.

- :mod:`fgslam.drivers.tunnel`: ``fgslam-radar-log/1`` logs (tunnel radar, the multipath revision);
- :mod:`fgslam.drivers.laser`: CARMEN laser logs;
- :mod:`fgslam.drivers.polar`: ``fgslam-polar-log/1`` logs (R-SLAM) and the demo's lake section.
"""
