"""Receiver delay calibration (``uwb-companion calibrate``).

Stage: pure core. :mod:`.estimate` holds the model and the estimator's entry points (surveyed
weighted least squares; self-calibration jointly with the emitter directions; the conditioning
guard), :mod:`.problem` the residuals and Jacobians, :mod:`.gauss_newton` the Schur-complement
Gauss-Newton with IRLS Huber/Tukey, :mod:`.types` the options, result and error,
:mod:`.inputs` the arrival arrays and the survey (CSV or ``/sim/truth``), :mod:`.report` the
report, the ``[receivers]`` lines and the config editor, :mod:`.plot` the residual plot.
Offsets are in the gauge receiver 0 = 0 (only differences are observable).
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
from uwb_companion.calibration.inputs import (
    ArrivalArrays,
    Survey,
    SurveyError,
    arrival_arrays,
    match_sim_truth,
    parse_survey_csv,
    survey_positions,
)
from uwb_companion.calibration.report import (
    GAUGE_NOTE,
    apply_to_config_text,
    format_report,
    offsets_toml,
    receivers_lines,
)

__all__ = [
    "GAUGE_NOTE",
    "ArrivalArrays",
    "CalibrationError",
    "CalibrationOptions",
    "CalibrationResult",
    "Mode",
    "RangeModel",
    "RobustLoss",
    "Survey",
    "SurveyError",
    "apply_to_config_text",
    "arrival_arrays",
    "calibrate_self",
    "calibrate_surveyed",
    "format_report",
    "match_sim_truth",
    "offsets_toml",
    "parse_survey_csv",
    "receivers_lines",
    "survey_positions",
]
