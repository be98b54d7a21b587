"""Replays of whole logs through the online SLAM objects (:mod:`fgslam.slam`), and the output writers."""
