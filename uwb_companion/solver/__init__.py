"""TDoA solver: arrival times of one packet at our receivers -> where the emitter is.

Stage 3 of the pipeline (pure). ``solve(arrivals_s, receivers_m, sigma_s=..., method=...)``
returns :class:`uwb_companion.model.Solutions`, one row per input row.

- ``arrivals_s`` (N, s): seconds from any origin per row (each row may have its own); NaN (or
  any non-finite value) = that receiver did not hear the packet. Per-receiver delay offsets
  are the caller's business: subtract them *before* calling, converted to seconds
  (``offsets_ticks * TICK_S``; reported = true + offset, see ``[receivers].offsets_ticks``).
- ``receivers_m`` (s, 3): receiver positions, body FRD, metres.
- ``sigma_s``: std of one timestamp's error, seconds (> 0); it scales every covariance.
- Methods: ``"default"`` (:mod:`.default`, compiled per row, robust), ``"nelder-mead"``
  (:mod:`.nelder_mead`, the paper's baseline, one packet at a time), ``"toa"`` (:mod:`.toa`,
  arrivals are absolute times of flight; simulation only).

Bad rows never raise: fewer than 4 usable receivers gives ``ok = False`` and NaN fields.
Bad *arguments* (shapes, sigma, method) raise ``ValueError``.

The default method is a numba kernel: :func:`warm_up` compiles it (or loads it from the
on-disk cache) on a tiny input, so the first packet does not wait for the compiler; the
daemon should call it before READY. Without it the first ``solve`` does the same.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from uwb_companion.model import Float64Array, Solutions
from uwb_companion.solver import bounds, capacity
from uwb_companion.solver._compiled import warm_up
from uwb_companion.solver.default import solve_default
from uwb_companion.solver.nelder_mead import solve_nelder_mead
from uwb_companion.solver.toa import solve_toa

__all__ = ["METHODS", "Method", "bounds", "capacity", "solve", "warm_up"]

Method = Literal["default", "nelder-mead", "toa"]
METHODS: tuple[Method, ...] = ("default", "nelder-mead", "toa")


def solve(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    *,
    sigma_s: float,
    method: Method = "default",
    max_range_m: float = 50.0,
    range_valid_max_rel_std: float = 0.3,
    reject_outliers: bool = True,
) -> Solutions:
    """Estimate the emitter position of each packet (row) relative to our receiver array.

    Parameters
    ----------
    arrivals_s : array (N, s) or (s,)
        Receive times, seconds, any origin per row; NaN = missed. A 1-D array is one packet.
    receivers_m : array (s, 3)
        Receiver positions in body FRD, metres.
    sigma_s : float
        Standard deviation of one timestamp's error, seconds (> 0).
    method : {"default", "nelder-mead", "toa"}
        Solver; see the module docstring.
    max_range_m : float
        Ranges are clamped to this (> 0). ``inf`` is allowed for the baselines only, to show
        their raw ranges.
    range_valid_max_rel_std : float
        ``range_valid`` needs ``range_std_m < this × range_m`` (default 0.3).
    reject_outliers : bool
        Default method only: NLOS receiver rejection with ≥ 5 receivers.

    Returns
    -------
    Solutions
        One row per packet.
    """
    arr = np.asarray(arrivals_s, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    rec = np.asarray(receivers_m, dtype=np.float64)
    if rec.ndim != 2 or rec.shape[1] != 3 or rec.shape[0] < 4:
        raise ValueError(f"receivers_m must have shape (s, 3) with s >= 4, got {rec.shape}")
    if not np.isfinite(rec).all():
        raise ValueError("receivers_m must be finite")
    if arr.ndim != 2 or arr.shape[1] != rec.shape[0]:
        raise ValueError(
            f"arrivals_s must have shape (N, {rec.shape[0]}) to match receivers_m, got {arr.shape}"
        )
    sigma = float(sigma_s)
    if not (math.isfinite(sigma) and sigma > 0.0):
        raise ValueError(f"sigma_s must be a finite number > 0 seconds, got {sigma_s!r}")
    r_max = float(max_range_m)
    if not r_max > 0.0 or math.isnan(r_max):
        raise ValueError(f"max_range_m must be > 0, got {max_range_m!r}")
    if not range_valid_max_rel_std > 0.0:
        raise ValueError(f"range_valid_max_rel_std must be > 0, got {range_valid_max_rel_std!r}")
    if method == "default":
        if not math.isfinite(r_max):
            raise ValueError("max_range_m must be finite for the default method")
        return solve_default(
            arr,
            rec,
            sigma_s=sigma,
            max_range_m=r_max,
            range_valid_max_rel_std=range_valid_max_rel_std,
            reject_outliers=reject_outliers,
        )
    if method == "nelder-mead":
        return solve_nelder_mead(
            arr,
            rec,
            sigma_s=sigma,
            max_range_m=r_max,
            range_valid_max_rel_std=range_valid_max_rel_std,
        )
    if method == "toa":
        return solve_toa(
            arr,
            rec,
            sigma_s=sigma,
            max_range_m=r_max,
            range_valid_max_rel_std=range_valid_max_rel_std,
        )
    raise ValueError(f"unknown solver method {method!r}, expected one of {METHODS}")
