"""Cramér-Rao bounds and error statistics for the TDoA array (pure helpers).

Used by the solver's tests, ``benchmarks/bench_solver.py`` and the campaign.

Timestamps have independent errors of std ``sigma_s``; the emission time is unknown (TDoA), so
the Fisher information of the position parameters is ``Jᵀ P J / (c σ_s)²`` with ``P`` the
centring projection over the receivers that heard the packet and ``J_i = ∂|x - p_i|/∂θ``.

- :func:`direction_crlb_known_range_rad2`: the bound on the total squared angle error of a
  "genie" that knows the range (2 parameters: the direction). The issue's accuracy target.
- :func:`direction_genie_nees`: a direction estimate's squared error against that bound's
  2×2 information (χ²₂ for an efficient estimator: median 2 ln 2), a per-row statistic that
  stays meaningful where the band's mean bound is dominated by a few near-singular rows.
- :func:`position_crlb_m2`: the 3×3 position bound (range unknown too).
- :func:`uniform_sigma_ticks`: σ of the paper's timestamp error, a uniform integer in [-a, a].
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
import numpy.typing as npt

from uwb_companion.model import Float64Array, Solutions
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

__all__ = [
    "QUANTISATION_SIGMA_TICKS",
    "angle_error_rad",
    "direction_crlb_known_range_rad2",
    "direction_fim_known_range",
    "direction_genie_nees",
    "direction_nees",
    "position_crlb_m2",
    "uniform_sigma_ticks",
]

QUANTISATION_SIGMA_TICKS: Final = 1.0 / math.sqrt(12.0)
"""σ of rounding to whole ticks."""


def uniform_sigma_ticks(a_ticks: int) -> float:
    """σ of a uniform integer error in [-a, a] ticks: sqrt(a (a + 1) / 3) (0 for a = 0)."""
    if a_ticks < 0:
        raise ValueError(f"a_ticks must be >= 0, got {a_ticks}")
    return math.sqrt(a_ticks * (a_ticks + 1) / 3.0)


def _units(
    emitters_m: Float64Array, receivers_m: Float64Array
) -> tuple[Float64Array, Float64Array]:
    x = np.asarray(emitters_m, dtype=np.float64).reshape(-1, 3)
    d = x[:, None, :] - np.asarray(receivers_m, dtype=np.float64)[None, :, :]
    g: Float64Array = d / np.linalg.norm(d, axis=2, keepdims=True)  # (N, s, 3)
    return x, g


def _centre(j: Float64Array, mask: npt.NDArray[np.bool_] | None) -> Float64Array:
    """Centre Jacobian rows (N, s, k) over the receivers used (the unknown emission time)."""
    if mask is None:
        mask = np.ones(j.shape[:2], dtype=bool)
    mf = mask.astype(np.float64)[:, :, None]
    mean = (j * mf).sum(axis=1, keepdims=True) / mf.sum(axis=1, keepdims=True)
    out: Float64Array = (j - mean) * mf
    return out


def position_crlb_m2(
    emitters_m: Float64Array,
    receivers_m: Float64Array,
    sigma_s: float,
    mask: npt.NDArray[np.bool_] | None = None,
) -> Float64Array:  # (N, 3, 3)
    """TDoA position bound, m², for emitters (N, 3); ``mask`` (N, s) = receivers used."""
    _, g = _units(emitters_m, receivers_m)
    jc = _centre(g, mask)
    fim = np.einsum("nsi,nsj->nij", jc, jc) / (SPEED_OF_LIGHT_M_S * sigma_s) ** 2
    out: Float64Array = np.linalg.inv(fim)
    return out


def _direction_fim(
    emitters_m: Float64Array,
    receivers_m: Float64Array,
    sigma_s: float,
    mask: npt.NDArray[np.bool_] | None,
) -> tuple[Float64Array, Float64Array, Float64Array]:
    """The genie's 2×2 direction information (N, 2, 2), rad⁻², and the tangent basis e1, e2
    (N, 3) at the true direction it is expressed in."""
    x, g = _units(emitters_m, receivers_m)
    r = np.linalg.norm(x, axis=1)
    u = x / r[:, None]
    helper = np.where(np.abs(u[:, 2:3]) < 0.9, [[0.0, 0.0, 1.0]], [[1.0, 0.0, 0.0]])
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2 = np.cross(u, e1)
    j = np.stack([(g * e1[:, None, :]).sum(2), (g * e2[:, None, :]).sum(2)], axis=2)
    j *= r[:, None, None]
    jc = _centre(j, mask)
    fim: Float64Array = np.einsum("nsi,nsj->nij", jc, jc) / (SPEED_OF_LIGHT_M_S * sigma_s) ** 2
    return fim, e1, e2


def direction_crlb_known_range_rad2(
    emitters_m: Float64Array,
    receivers_m: Float64Array,
    sigma_s: float,
    mask: npt.NDArray[np.bool_] | None = None,
) -> Float64Array:  # (N,)
    """Bound on E[angle²] (total angle between true and estimated direction), rad², for a
    genie that knows the range: the trace of the inverse 2×2 direction Fisher information.

    ``∂|x - p_i|/∂δ_k = r ĝ_i·e_k`` for the two tangent directions ``e_k`` at ``u = x/r``.
    """
    fim, _, _ = _direction_fim(emitters_m, receivers_m, sigma_s, mask)
    out: Float64Array = np.trace(np.linalg.inv(fim), axis1=1, axis2=2)
    return out


def direction_fim_known_range(
    emitters_m: Float64Array,
    receivers_m: Float64Array,
    sigma_s: float,
    mask: npt.NDArray[np.bool_] | None = None,
) -> Float64Array:  # (N, 2, 2)
    """The genie's 2×2 direction information, rad⁻², in a tangent basis at the true direction
    (its eigenvalue ratio is the bound's conditioning)."""
    fim, _, _ = _direction_fim(emitters_m, receivers_m, sigma_s, mask)
    return fim


def direction_genie_nees(
    est_direction: Float64Array,
    emitters_m: Float64Array,
    receivers_m: Float64Array,
    sigma_s: float,
    mask: npt.NDArray[np.bool_] | None = None,
) -> Float64Array:  # (N,)
    """``eᵀ F e``: the estimate's error ``e`` in the true direction's tangent plane against
    the genie's 2×2 direction information ``F`` (:func:`direction_crlb_known_range_rad2`'s).

    An efficient unbiased estimator gives χ²₂ (mean 2, median 2 ln 2), whatever the bound's
    conditioning; its median over a band is not dominated by the rows whose bound is
    near-singular (four receivers heard in one plane), as the band's mean bound is.
    """
    fim, e1, e2 = _direction_fim(emitters_m, receivers_m, sigma_s, mask)
    u = np.asarray(est_direction, dtype=np.float64)
    x = np.asarray(emitters_m, dtype=np.float64).reshape(-1, 3)
    d = u - x / np.linalg.norm(x, axis=1, keepdims=True)
    e = np.stack([(d * e1).sum(1), (d * e2).sum(1)], axis=1)
    out: Float64Array = np.einsum("ni,nij,nj->n", e, fim, e)
    return out


def angle_error_rad(est_direction: Float64Array, true_direction: Float64Array) -> Float64Array:
    """Angle between direction vectors (N, 3), radians (robust near 0 and π)."""
    a = np.asarray(est_direction, dtype=np.float64)
    b = np.asarray(true_direction, dtype=np.float64)
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    cross = np.linalg.norm(np.cross(a, b), axis=-1)
    dot = (a * b).sum(-1)
    out: Float64Array = np.arctan2(cross, dot)
    return out


def direction_nees(sol: Solutions, true_direction: Float64Array) -> Float64Array:  # (N,)
    """Normalised squared direction error per row (≈ χ² with 2 d.o.f. if honest; mean ≈ 2).

    The error of the unit direction, in the tangent plane of the estimate, against the
    covariance of the direction ``P⊥ Σ P⊥ / r²`` (pseudo-inverse on the tangent plane).
    Rows that are not ``ok`` give NaN.
    """
    u = sol.direction
    t = np.asarray(true_direction, dtype=np.float64)
    t = t / np.linalg.norm(t, axis=1, keepdims=True)
    proj = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
    e = np.einsum("nij,nj->ni", proj, t - u)
    r = sol.range_m
    cdir = np.einsum("nij,njk,nkl->nil", proj, sol.covariance_m2, proj) / (r * r)[:, None, None]
    out = np.full(len(sol), np.nan)
    ok = sol.ok
    if np.any(ok):
        pinv = np.linalg.pinv(cdir[ok], rcond=1e-12, hermitian=True)
        out[ok] = np.einsum("ni,nij,nj->n", e[ok], pinv, e[ok])
    res: Float64Array = out
    return res
