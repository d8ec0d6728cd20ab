"""The paper's ToA baseline: the emission time is known (arrivals are times of flight).

Stage: pure core, simulation only (our drones do not share a clock with the emitter).

Per row, with ranges ``d_i = c t_i`` from the ``n ≥ 4`` receivers that heard the packet:

1. Closed form: ``d_i² = |x|² - 2 x·p_i + |p_i|²``; centring over receivers removes ``|x|²``
   and leaves the linear least squares ``-2 P p x = P (d² - |p|²)``.
2. Gauss-Newton on ``x`` (fixed 8 iterations, vectorised over rows) on ``d_i - |x - p_i|``.
3. Covariance ``(c σ_s)² (Jᵀ J)⁻¹`` with ``J_i = (x - p_i)ᵀ / |x - p_i|`` (no nuisance time);
   ``angle_std_rad`` is its angular block's largest axis.
"""

from __future__ import annotations

from typing import Final

import numpy as np

from uwb_companion.model import BoolArray, Float64Array, IntArray, Solutions
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

__all__ = ["solve_toa"]

_GN_ITERATIONS = 8


def _solve3(a: Float64Array, b: Float64Array) -> Float64Array:
    """Batched symmetric 3×3 solve that tolerates singular rows (least-norm via pinv)."""
    out: Float64Array = np.einsum("nij,nj->ni", np.linalg.pinv(a, hermitian=True), b)
    return out


def solve_toa(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    *,
    sigma_s: float,
    max_range_m: float,
    range_valid_max_rel_std: float = 0.3,
) -> Solutions:
    """Solve N packets whose arrivals are absolute times of flight (see :func:`solve`)."""
    c = SPEED_OF_LIGHT_M_S
    n_rows, _ = arrivals_s.shape
    finite = np.isfinite(arrivals_s)
    used = finite.sum(axis=1)
    rows = np.flatnonzero(used >= 4)
    cols = None
    if rows.size:
        m = finite[rows].astype(np.float64)  # (R, s)
        d = np.where(finite[rows], arrivals_s[rows] * c, 0.0)
        n = m.sum(axis=1)
        p = receivers_m
        b = (p * p).sum(axis=1)
        pbar = (m @ p) / n[:, None]
        pc = (p[None, :, :] - pbar[:, None, :]) * m[:, :, None]
        h = d * d - b[None, :]
        hc = (h - (m * h).sum(1, keepdims=True) / n[:, None]) * m
        a = np.einsum("nsi,nsj->nij", pc, pc)
        x = _solve3(a, -0.5 * np.einsum("nsi,ns->ni", pc, hc))
        for _ in range(_GN_ITERATIONS):
            diff = x[:, None, :] - p[None, :, :]
            dist = np.maximum(np.linalg.norm(diff, axis=2), 1e-9)
            jac = diff / dist[:, :, None] * m[:, :, None]
            res = (d - dist) * m
            x = x + _solve3(np.einsum("nsi,nsj->nij", jac, jac), np.einsum("nsi,ns->ni", jac, res))
        diff = x[:, None, :] - p[None, :, :]
        dist = np.maximum(np.linalg.norm(diff, axis=2), 1e-9)
        jac = diff / dist[:, :, None] * m[:, :, None]
        cost = (((d - dist) * m) ** 2).sum(axis=1)
        cov = (
            np.linalg.pinv(np.einsum("nsi,nsj->nij", jac, jac), hermitian=True) * (c * sigma_s) ** 2
        )
        r_true = np.linalg.norm(x, axis=1)
        safe = np.maximum(r_true, 1e-12)
        u = x / safe[:, None]
        r = np.minimum(r_true, max_range_m)
        r_std = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", u, cov, u), 0.0))
        proj = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
        tang = np.einsum("nij,njk,nkl->nil", proj, cov, proj)
        # the angular block's largest axis (as every method reports it)
        a_std = np.sqrt(np.maximum(np.linalg.eigvalsh(tang)[:, -1], 0.0)) / safe
        cols = np.stack(
            [
                u[:, 0],
                u[:, 1],
                u[:, 2],
                r,
                r_std,
                a_std,
                cost,
                n,
                cov[:, 0, 0],
                cov[:, 0, 1],
                cov[:, 0, 2],
                cov[:, 1, 1],
                cov[:, 1, 2],
                cov[:, 2, 2],
                1.0 / safe,
                r_std / safe**2,
            ],
            axis=1,
        )
    return _scatter(n_rows, rows, cols, used, max_range_m, range_valid_max_rel_std)


_COV_INDEX: Final = np.array([[8, 9, 10], [9, 11, 12], [10, 12, 13]])


def _scatter(
    n_rows: int,
    rows: IntArray,
    table: Float64Array | None,
    used: IntArray,
    max_range_m: float,
    rel_std: float,
) -> Solutions:
    """A per-row table (R, 16) = (ux, uy, uz, r, r_std, a_std, cost_m2, n, C×6, inverse
    range, its std) of the input rows ``rows`` as Solutions; other rows ``ok = False``, NaN."""
    full = np.full((n_rows, 16), np.nan)
    out_ok: BoolArray = np.zeros(n_rows, dtype=bool)
    if table is not None and rows.size:
        ok = np.isfinite(table[:, :4]).all(axis=1) & (table[:, 3] > 0.0)
        full[rows[ok]] = table[ok]
        out_ok[rows[ok]] = True
    rng = full[:, 3].copy()
    rstd = full[:, 4].copy()
    with np.errstate(invalid="ignore"):
        valid: BoolArray = out_ok & (rng < max_range_m) & (rstd < rel_std * rng)
    return Solutions(
        position_m=full[:, 0:3] * rng[:, None],
        covariance_m2=full[:, _COV_INDEX],
        direction=full[:, 0:3].copy(),
        range_m=rng,
        range_std_m=rstd,
        angle_std_rad=full[:, 5].copy(),
        range_valid=valid,
        ok=out_ok,
        residual_s=np.sqrt(full[:, 6] / full[:, 7]) / SPEED_OF_LIGHT_M_S,
        receivers_used=np.asarray(used, dtype=np.int64).copy(),
        inverse_range_per_m=full[:, 14].copy(),
        inverse_range_std_per_m=full[:, 15].copy(),
    )
