"""Receiver delay calibration (``uwb-companion calibrate``).

Stage: pure core. See :mod:`uwb_companion.calibration.estimate` for the model and the maths.
"""

from __future__ import annotations

from uwb_companion.calibration.estimate import (
    CalibrationError,
    CalibrationOptions,
    CalibrationResult,
    Mode,
    RangeModel,
    RobustLoss,
    calibrate_self,
    calibrate_surveyed,
)

__all__ = [
    "CalibrationError",
    "CalibrationOptions",
    "CalibrationResult",
    "Mode",
    "RangeModel",
    "RobustLoss",
    "calibrate_self",
    "calibrate_surveyed",
]
