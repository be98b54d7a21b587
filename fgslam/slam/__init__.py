"""Online SLAM objects: fed one scan or rotation at a time, state kept between calls, an answer per call."""
