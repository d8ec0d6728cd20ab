"""The solvers' argument checks, one place: :func:`uwb_companion.solver.solve` and the
independent reference (:mod:`uwb_companion.solver.reference`, also callable on its own) raise
the same ``ValueError`` for the same bad call.

Stage: pure helper of the solver (bad *arguments* raise; bad rows never do)."""

from __future__ import annotations

import math

import numpy as np

from uwb_companion.model import Float64Array

__all__ = ["checked_arguments"]


def checked_arguments(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    *,
    sigma_s: float,
    max_range_m: float,
    range_valid_max_rel_std: float,
    finite_range_for: str | None = None,
) -> tuple[Float64Array, Float64Array, float, float]:
    """``(arrivals (N, s), receivers (s, 3), sigma_s, max_range_m)`` as float64, a 1-D
    ``arrivals_s`` taken as one packet; ``ValueError`` on bad shapes, non-finite receivers,
    ``sigma_s``, ``max_range_m`` (also when infinite, naming ``finite_range_for``, where that
    method needs a finite one) or ``range_valid_max_rel_std``."""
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
    if not r_max > 0.0:  # NaN too
        raise ValueError(f"max_range_m must be > 0, got {max_range_m!r}")
    if finite_range_for is not None and not math.isfinite(r_max):
        raise ValueError(f"max_range_m must be finite for the {finite_range_for} method")
    if not range_valid_max_rel_std > 0.0:
        raise ValueError(f"range_valid_max_rel_std must be > 0, got {range_valid_max_rel_std!r}")
    return arr, rec, sigma, r_max
