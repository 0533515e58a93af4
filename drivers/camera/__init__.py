"""Cameras: where the endoscope's frames come from, each with its capture time.

One small abstract base (`CameraSource`), one backend per module: `opencv` (a capture
device, an image folder or a video file, through OpenCV) and `stream` (frames sent over TCP
on loopback, as ``endoservo drives-sim --camera-port`` sends the simulated endoscope's).
"""

from .base import CameraError, CameraSource, Frame, open_camera

__all__ = ["CameraError", "CameraSource", "Frame", "open_camera"]
