"""Receiver delay calibration: the estimator's options, result and error (values only).

Stage: pure core. The model and the estimator are described in
:mod:`uwb_companion.calibration.estimate`; offsets are in the gauge ``offsets_ticks[0] == 0``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import numpy.typing as npt

from uwb_companion.errors import UwbCompanionError

__all__ = [
    "BoolArray",
    "CalibrationError",
    "CalibrationOptions",
    "CalibrationResult",
    "Float64Array",
    "IntArray",
    "Mode",
    "RangeModel",
    "RobustLoss",
]

Float64Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

Mode = Literal["surveyed", "self"]
RangeModel = Literal["far", "known", "per-emitter"]
RobustLoss = Literal["none", "huber", "tukey"]


class CalibrationError(UwbCompanionError):
    """The data cannot determine the offsets (too few packets, directions too narrow, ...).

    ``condition_number`` is the Jacobi-scaled condition number of the reduced normal matrix
    when it could be computed (``inf`` when singular, ``nan`` when not reached).
    """

    def __init__(self, message: str, *, condition_number: float = math.nan) -> None:
        super().__init__(message)
        self.condition_number = condition_number


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationOptions:
    """Estimator settings and the guard's thresholds.

    ``min_packets``: usable packets needed (surveyed: ≥ 2 receivers; self: ≥ 4 receivers).
    ``min_receptions``: receptions each receiver needs. ``max_condition``: Jacobi-scaled
    condition number above which the data are refused. ``max_offset_std_ticks``: refuse when any
    offset's standard deviation exceeds it (the directions were too narrow to pin it down).
    ``position_prior_m``: std of the prior on the given receiver positions with
    ``refine_positions`` (it also fixes the positions' own gauge: a common translation and, in
    self-calibration, a common rotation are not observable).
    """

    robust: RobustLoss = "tukey"
    huber_k: float = 1.345
    tukey_c: float = 4.685
    refine_positions: bool = False
    position_prior_m: float = 0.02
    max_iterations: int = 100
    min_packets: int = 50
    min_receptions: int = 20
    max_condition: float = 1e6
    max_offset_std_ticks: float = 2.0

    def __post_init__(self) -> None:
        for name in ("huber_k", "tukey_c", "position_prior_m", "max_condition"):
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"CalibrationOptions.{name} must be > 0, got {v}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if self.min_packets < 1 or self.min_receptions < 1:
            raise ValueError("min_packets and min_receptions must be >= 1")
        if not self.max_offset_std_ticks > 0:
            raise ValueError(f"max_offset_std_ticks must be > 0, got {self.max_offset_std_ticks}")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class CalibrationResult:
    """What the calibration found. Offsets are in the gauge ``offsets_ticks[0] == 0``.

    Residuals are in ticks, leverage-standardised per packet fit; "before" uses the initial
    offsets (the config's) and positions with per-packet parameters re-fitted, "after" the
    estimate. The RMS figures are over the receptions kept (weight > 0 after the fit) for
    ``*_inlier_*`` and over every usable reception otherwise. Per-packet arrays have one row per
    input row (NaN where a row was not used).
    """

    mode: Mode
    range_model: RangeModel
    offsets_ticks: Float64Array  # (s,)
    offsets_std_ticks: Float64Array  # (s,), 0 for receiver 0 (the gauge)
    covariance_ticks2: Float64Array  # (s, s)
    initial_offsets_ticks: Float64Array  # (s,)
    receivers_m: Float64Array  # (s, 3) refined (or as given)
    initial_receivers_m: Float64Array  # (s, 3)
    receivers_std_m: Float64Array | None  # (s, 3) with refine_positions
    emitter_ranges_m: dict[int, float]  # per-emitter range model: estimated range per emitter
    sigma_ticks: float  # robust scale of one timestamp's error after calibration
    residual_before_rms_ticks: float
    residual_after_rms_ticks: float
    residual_before_inlier_rms_ticks: float
    residual_after_inlier_rms_ticks: float
    residual_before_per_receiver_ticks: Float64Array  # (s,) RMS over inliers
    residual_after_per_receiver_ticks: Float64Array  # (s,)
    condition_number: float
    direction_spread: Float64Array  # (3,) eigenvalues of the mean of u u^T, ascending
    packets_total: int
    packets_used: int
    receptions_used: int
    receptions_rejected: int  # weight 0 (Tukey) or below 0.01
    iterations: int
    converged: bool
    used: BoolArray  # (N,)
    directions_body: Float64Array  # (N, 3) estimated (self) or from the survey (surveyed)
    residuals_before_ticks: Float64Array  # (N, s)
    residuals_after_ticks: Float64Array  # (N, s)
    weights: Float64Array  # (N, s) robust weights after the fit (0 = rejected)
    notes: tuple[str, ...] = field(default=())
