"""Calibration of a new platform: the camera, each channel exit, the marker colours.

Arrays in, results out, like the rest of the estimator: the images, the board detections and
the joint readings are handed in; nothing here reads a file.

- `board`: calibration boards (chessboard, ChArUco) and their detection with sub-pixel
  corners and a sharpness measure;
- `intrinsics`: OpenCV's calibration for the pinhole and the fisheye model, per-image
  reprojection RMS, images rejected with their reason;
- `exit`: the pose of each channel exit (and optionally the bending length, the marker
  offsets and the bending encoder's zero) from marker detections at known joints;
- `colours`: each marker's HSV range learnt from sample images, with its rates on the band
  and on tissue.
"""

from .errors import CalibrationError

__all__ = ["CalibrationError"]
