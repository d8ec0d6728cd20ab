"""The default TDoA solver: any geometry, bounded, robust, with a usable covariance.

Stage: pure core. ``arrivals_s`` (N, s) -> :class:`~uwb_companion.model.Solutions`, through
the compiled per-row kernel :mod:`uwb_companion.solver._compiled`, which holds the method's
maths and its description (starts with a range scan, bounded Levenberg-Marquardt over
direction and inverse range, the four-receiver two-root rule, one-NLOS-receiver rejection,
near-field aliases, the covariance). This module only converts the arguments to the one
array type the kernel is compiled for and wraps its outputs.
"""

from __future__ import annotations

import numpy as np

from uwb_companion.model import BoolArray, Float64Array, IntArray, Solutions
from uwb_companion.solver._compiled import MIN_RANGE_M, solve_rows
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

__all__ = ["MIN_RANGE_M", "c_array", "solutions_from", "solve_default"]


def solve_default(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    *,
    sigma_s: float,
    max_range_m: float,
    range_valid_max_rel_std: float = 0.3,
    reject_outliers: bool = True,
) -> Solutions:
    """Solve N packets (validated by :func:`uwb_companion.solver.solve`; see it)."""
    return solutions_from(
        solve_rows(
            c_array(arrivals_s),
            c_array(receivers_m),
            # Python floats and bool whatever the caller passed: one compiled signature
            float(SPEED_OF_LIGHT_M_S * sigma_s),
            float(max_range_m),
            float(range_valid_max_rel_std),
            bool(reject_outliers),
        )
    )


def solutions_from(
    out: tuple[
        Float64Array,
        Float64Array,
        Float64Array,
        Float64Array,
        Float64Array,
        Float64Array,
        BoolArray,
        BoolArray,
        Float64Array,
        IntArray,
        Float64Array,
        Float64Array,
    ],
) -> Solutions:
    """The kernel's outputs (in the order of the Solutions fields) as Solutions."""
    pos, cov, dirn, rng, rstd, astd, valid, ok, res, used, w_est, w_std = out
    return Solutions(
        position_m=pos,
        covariance_m2=cov,
        direction=dirn,
        range_m=rng,
        range_std_m=rstd,
        angle_std_rad=astd,
        range_valid=valid,
        ok=ok,
        residual_s=res,
        receivers_used=used,
        inverse_range_per_m=w_est,
        inverse_range_std_per_m=w_std,
    )


def c_array(a: Float64Array) -> Float64Array:
    """``a`` as a C-contiguous, aligned, writeable float64 array: the one array type the
    kernel is compiled for (a read-only or unaligned array would be another numba type, and a
    compilation of several seconds in the middle of a flight)."""
    out = np.ascontiguousarray(a, dtype=np.float64)
    if not (out.flags.writeable and out.flags.aligned):
        out = out.copy()
    return out
