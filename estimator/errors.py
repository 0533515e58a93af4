"""Exceptions of the estimator package.

::

    EstimatorError            anything the estimator refuses to compute
     +-- GeometryError        an instrument geometry or joint range that makes no sense
     +-- CameraModelError     camera intrinsics that cannot describe a camera

Expected outcomes are values, not exceptions: an unreachable IK target is an
``IKResult`` with ``converged=False``, a frame with no usable point is a ``PoseEstimate``
with ``valid=False`` and its reason.
"""


class EstimatorError(Exception):
    """Base of the estimator's exceptions."""


class GeometryError(EstimatorError, ValueError):
    """An instrument geometry or joint range that makes no sense."""


class CameraModelError(EstimatorError, ValueError):
    """Camera intrinsics that cannot describe a camera."""
