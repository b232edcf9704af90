"""selfcal: self-calibration of cameras from uncalibrated views, handed to COLMAP."""

__version__ = "0.1.0"
