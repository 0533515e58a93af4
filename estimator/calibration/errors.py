"""The calibration's one exception: input that cannot give a trustworthy result.

::

    EstimatorError                  (estimator.errors)
     +-- CalibrationError           too few usable views, degenerate poses, mismatched input

An image rejected for a reason (board not found, blurred, outlier) is a value in the result,
not an exception: calibration goes on with the others as long as enough remain.
"""

from ..errors import EstimatorError


class CalibrationError(EstimatorError, ValueError):
    """The input cannot give a trustworthy calibration; the message names why."""
