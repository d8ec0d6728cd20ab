"""Synthetic solver outputs for the tracker tests (no solver, no simulator needed).

A packet from a neighbour at ``p_body`` gives a direction perturbed by a Gaussian angle of
``angle_std_rad`` per axis, and (when the range is "valid") a position with a range error of
``range_std_m`` along the line of sight; the covariance is the exact one of that generation.
"""

from __future__ import annotations

import numpy as np

from uwb_companion.model import Float64Array, Solutions
from uwb_companion.tracker.mixture import tangent_basis


def solutions(
    p_body_m: Float64Array,  # (N, 3)
    rng: np.random.Generator,
    *,
    angle_std_rad: float = 0.05,
    range_std_m: float = 5.0,
    range_valid: bool = False,
    receivers: int = 5,
) -> Solutions:
    """One solver row per position, with the noise described in the module docstring."""
    p = np.atleast_2d(np.asarray(p_body_m, dtype=np.float64))
    n = p.shape[0]
    direction = np.zeros((n, 3))
    position = np.zeros((n, 3))
    cov = np.zeros((n, 3, 3))
    rng_m = np.zeros(n)
    for i in range(n):
        r = float(np.linalg.norm(p[i]))
        u = p[i] / r
        e = tangent_basis(u)
        d = u + e @ rng.normal(0.0, angle_std_rad, size=2)
        d /= np.linalg.norm(d)
        meas_r = max(r + (rng.normal(0.0, range_std_m) if range_valid else 0.0), 0.1)
        if not range_valid:
            meas_r = r
        direction[i] = d
        position[i] = d * meas_r
        cov[i] = (meas_r * angle_std_rad) ** 2 * (e @ e.T) + range_std_m**2 * np.outer(d, d)
        rng_m[i] = meas_r
    return Solutions(
        position_m=position,
        covariance_m2=cov,
        direction=direction,
        range_m=rng_m,
        range_std_m=np.full(n, range_std_m),
        angle_std_rad=np.full(n, angle_std_rad),
        range_valid=np.full(n, range_valid),
        ok=np.ones(n, dtype=bool),
        residual_s=np.zeros(n),
        receivers_used=np.full(n, receivers, dtype=np.int64),
    )


def concat(parts: list[Solutions]) -> Solutions:
    """Rows of several ``Solutions`` in order."""
    return Solutions(
        **{
            name: np.concatenate([getattr(s, name) for s in parts])
            for name in (
                "position_m",
                "covariance_m2",
                "direction",
                "range_m",
                "range_std_m",
                "angle_std_rad",
                "range_valid",
                "ok",
                "residual_s",
                "receivers_used",
            )
        }
    )
