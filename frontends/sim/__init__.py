"""Simulators that write the same files a real log has, plus labels with the true class of every detection."""
