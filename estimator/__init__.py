"""Pure computation: camera models, the instrument model, detectors and the tracker.

Arrays in, arrays out: nothing in this package reads a file, a clock or a bus, and it
imports neither ``servo`` nor ``drivers``. Data flow: camera model -> (detect) -> track.
"""

from .camera import CameraIntrinsics, CameraModel, FisheyeCamera, PinholeCamera, make_camera
from .errors import CameraModelError, EstimatorError, GeometryError
from .ik import IKResult, solve_tip, track_tip
from .model import POINT_NAMES, InstrumentGeometry, InstrumentModel, JointLimits
from .track import EstimateReason, PointStatus, PoseEstimate, Tracker, TrackerSettings

__all__ = [
    "POINT_NAMES",
    "CameraIntrinsics",
    "CameraModel",
    "CameraModelError",
    "EstimateReason",
    "EstimatorError",
    "FisheyeCamera",
    "GeometryError",
    "IKResult",
    "InstrumentGeometry",
    "InstrumentModel",
    "JointLimits",
    "PinholeCamera",
    "PointStatus",
    "PoseEstimate",
    "Tracker",
    "TrackerSettings",
    "make_camera",
    "solve_tip",
    "track_tip",
]
