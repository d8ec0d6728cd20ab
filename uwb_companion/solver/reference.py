"""A small, independent, textbook TDoA solver: a range scan, then Levenberg-Marquardt.

Stage: pure core (numpy only). An *oracle* for the fast methods and the benchmarks, written to
be read, not to be fast (~1-3 ms per packet); it shares no code with them.

Model. Receiver ``i`` at ``p_i`` (metres, the receivers' frame) timestamps the packet at
``t_i``; with ``y_i = c (t_i - t_ref)`` (metres; ``t_ref`` the earliest usable arrival, so the
numbers stay small) and the unknown emission time as an offset ``b`` (metres),

    y_i = b + |x - p_i| + e_i,        e_i ~ N(0, (c σ_s)²) i.i.d.                  (1)

so the parameters are θ = (x, b) and the residuals ``ρ_i(θ) = y_i - b - |x - p_i|``. This is
the TDoA likelihood without choosing a reference receiver (differences against one receiver
give the same estimate with correlated noise).

1. **Scan.** The cost with ``b`` at its optimum (the mean of ``y_i - |x - p_i|``),

       F(x) = Σ_i (y_i - |x - p_i| - mean_j(y_j - |x - p_j|))²,                        (2)

   is evaluated on fixed candidates: a 7×7×7 grid over the receivers' bounding box padded by a
   quarter of its size (the inside of the hull and around it), and a far-field shell (256
   Fibonacci directions × 12 geometric radii from the array's radius to ``max_range_m``, about
   the receivers' centroid). Candidates beyond ``max_range_m`` from the origin are dropped.
2. **Levenberg-Marquardt** on (1) from up to two starts per family: its best candidate and its
   best one in another basin (farther from the first than the array's size, or 30 % of the
   first's distance to the array), so both roots of an ambiguous row are tried. Marquardt's
   diagonal damping (λ × 3 on a rejected step, ÷ 3 on an accepted one); the position is kept
   within ``max_range_m`` of the origin (a step that leaves that ball is pulled back onto it).
   The lowest final cost wins.
3. **Ambiguity.** If another start converged to a distinct solution (more than 3 σ of the
   winner's covariance away, or 5 cm) whose χ² = cost / (c σ_s)² is within 4 of the winner's,
   the row is ambiguous between roots (typical with 4 receivers): the covariance is widened
   as an equal-weight mixture seen from the reported point, ``C += ½ Δx Δxᵀ``, so
   ``range_valid`` and ``angle_std_rad`` say so.
4. **Covariance.** Gauss-Newton at the solution, with ``b`` eliminated (Schur complement,
   i.e. the centring projection ``P = I - 1 1ᵀ / n``):

       I_x = J_xᵀ P J_x / (c σ_s)²,    J_x[i] = (x - p_i)ᵀ / |x - p_i|,                 (3)

   bounded by the range prior ``[0, max_range_m]``: a Gaussian of the same variance
   ``max_range_m² / 12`` on every axis, ``C = (I_x + 12 / max_range_m² · I₃)⁻¹``. So a range the
   data do not determine has ``range_std_m ≤ max_range_m / √12`` and the angular block stays
   exact (after step 3's widening, at most ``max_range_m / 2``: no distribution on the prior's
   support spreads more; the radial axis alone is shrunk to it). ``range_std_m = √(uᵀ C u)``;
   ``angle_std_rad`` is the largest axis of the angular block ``(I - u uᵀ) C (I - u uᵀ) / r²``
   (√ of its largest eigenvalue), capped at π.
   ``inverse_range_per_m = 1 / r`` and its std ``range_std_m / r²`` (delta method) at the
   bounded solution. ``range_valid``: not at the bound, and ``range_std_m < rel × r`` from the
   data alone as well (``I_x`` without the prior, widened alike): the prior bounds the std,
   it never makes a range valid.

Range, direction and angles are about the frame's origin (the body centre for an on-body
array; for receivers fixed around a room, the world origin: ``position_m`` is then the world
position). Rows with fewer than 4 usable (finite) arrivals, or whose numbers are not finite,
give ``ok = False`` and NaN fields; bad rows never raise.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np
import numpy.typing as npt

from uwb_companion.model import Float64Array, Solutions
from uwb_companion.solver._arguments import checked_arguments
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

__all__ = ["candidates_m", "solve_scan_lm"]

_GRID_PER_AXIS: Final = 7
_SHELL_DIRECTIONS: Final = 256
_SHELL_RADII: Final = 12
_MAX_ITERATIONS: Final = 100
_AMBIGUITY_CHI2: Final = 4.0
_DISTINCT_SIGMAS: Final = 3.0
_DISTINCT_MIN_M: Final = 0.05
_TINY_M: Final = 1e-9


def candidates_m(
    receivers_m: Float64Array, max_range_m: float
) -> tuple[Float64Array, Float64Array]:
    """The scan's fixed candidates: (inside grid (K1, 3), far-field shell (K2, 3)), metres.

    See step 1 of the module docstring. Candidates farther than ``max_range_m`` from the
    origin are dropped (the shell may be empty when ``max_range_m`` is within the array).
    """
    rec = np.asarray(receivers_m, dtype=np.float64)
    lo = rec.min(axis=0)
    hi = rec.max(axis=0)
    size = float(np.max(hi - lo))
    pad = 0.25 * np.maximum(hi - lo, size)  # a flat array still gets a box
    axes = [np.linspace(lo[k] - pad[k], hi[k] + pad[k], _GRID_PER_AXIS) for k in range(3)]
    gx, gy, gz = np.meshgrid(*axes, indexing="ij")
    grid = np.stack([gx.ravel(), gy.ravel(), gz.ravel()], axis=1)
    centre = rec.mean(axis=0)
    radius = max(float(np.max(np.linalg.norm(rec - centre, axis=1))), _TINY_M)
    # Fibonacci sphere: near-uniform directions
    k = np.arange(_SHELL_DIRECTIONS) + 0.5
    polar = np.arccos(1.0 - 2.0 * k / _SHELL_DIRECTIONS)
    azimuth = math.pi * (1.0 + math.sqrt(5.0)) * k
    u = np.stack(
        [np.sin(polar) * np.cos(azimuth), np.sin(polar) * np.sin(azimuth), np.cos(polar)], axis=1
    )
    r_far = min(max_range_m, 1e3 * radius) if math.isfinite(max_range_m) else 1e3 * radius
    radii = np.geomspace(radius, max(r_far, 1.01 * radius), _SHELL_RADII)
    shell = (centre[None, None, :] + radii[:, None, None] * u[None, :, :]).reshape(-1, 3)
    grid_in: Float64Array = grid[np.linalg.norm(grid, axis=1) <= max_range_m]
    shell_in: Float64Array = shell[np.linalg.norm(shell, axis=1) <= max_range_m]
    return grid_in, shell_in


def _scan_cost(y: Float64Array, dist: Float64Array) -> Float64Array:
    """Eq. (2) for every candidate: ``dist`` (K, n) candidate-receiver distances."""
    res = y[None, :] - dist
    res = res - res.mean(axis=1, keepdims=True)
    out: Float64Array = (res * res).sum(axis=1)
    return out


def _residuals(theta: Float64Array, y: Float64Array, p: Float64Array) -> Float64Array:
    out: Float64Array = y - theta[3] - np.linalg.norm(theta[None, :3] - p, axis=1)
    return out


def _jacobian(theta: Float64Array, p: Float64Array) -> Float64Array:
    """∂ρ/∂θ of eq. (1), (n, 4)."""
    diff = theta[None, :3] - p
    d = np.maximum(np.linalg.norm(diff, axis=1), _TINY_M)
    jac: Float64Array = np.empty((p.shape[0], 4))
    jac[:, :3] = -diff / d[:, None]
    jac[:, 3] = -1.0
    return jac


def _project(theta: Float64Array, max_range_m: float) -> Float64Array:
    """Keep the position within ``max_range_m`` of the origin (the range prior's support)."""
    r = float(np.linalg.norm(theta[:3]))
    if r > max_range_m:
        theta = theta.copy()
        theta[:3] *= max_range_m / r
    return theta


def _levenberg_marquardt(
    x0: Float64Array, y: Float64Array, p: Float64Array, max_range_m: float, tol_m2: float
) -> tuple[Float64Array, float]:
    """Minimise Σ ρ_i² over θ = (x, b) from position ``x0``; returns (θ, cost m²)."""
    theta = np.empty(4)
    theta[:3] = x0
    theta[3] = float(np.mean(y - np.linalg.norm(x0[None, :] - p, axis=1)))
    res = _residuals(theta, y, p)
    cost = float(res @ res)
    lam = 1e-3
    gain = moved = math.inf
    for _ in range(_MAX_ITERATIONS):
        jac = _jacobian(theta, p)
        jtj = jac.T @ jac
        grad = jac.T @ res
        improved = False
        while lam < 1e12:
            a = jtj + lam * np.diag(np.maximum(np.diag(jtj), 1e-12))
            try:
                step = np.linalg.solve(a, -grad)
            except np.linalg.LinAlgError:
                lam *= 3.0
                continue
            trial = _project(theta + step, max_range_m)
            res_t = _residuals(trial, y, p)
            cost_t = float(res_t @ res_t)
            if np.isfinite(cost_t) and cost_t < cost:
                gain = cost - cost_t
                moved = float(np.linalg.norm(trial[:3] - theta[:3]))
                theta, res, cost = trial, res_t, cost_t
                lam = max(lam / 3.0, 1e-12)
                improved = True
                break
            lam *= 3.0
        # stop when no step helps, or the last one neither gained nor moved (a flat valley
        # along the range is followed to its end)
        if not improved or (gain < tol_m2 and moved < 1e-9 * (1.0 + float(np.linalg.norm(x0)))):
            break
    return theta, cost


def _information(x: Float64Array, p: Float64Array, sigma_m: float) -> Float64Array:
    """The data's position information of eq. (3), b eliminated: (3, 3) 1/m²."""
    diff = x[None, :] - p
    d = np.maximum(np.linalg.norm(diff, axis=1), _TINY_M)
    jx = diff / d[:, None]
    jc = jx - jx.mean(axis=0, keepdims=True)  # P J_x
    info: Float64Array = jc.T @ jc / (sigma_m * sigma_m)
    return 0.5 * (info + info.T)


def _inverse(info: Float64Array) -> Float64Array:
    """Inverse of a symmetric information matrix; NaN unless positive definite."""
    w, v = np.linalg.eigh(info)
    if not (np.isfinite(w).all() and w[0] > 1e-12 * max(w[-1], 0.0)):
        return np.full((3, 3), np.nan)
    cov = (v / w[None, :]) @ v.T
    out: Float64Array = 0.5 * (cov + cov.T)
    return out


def _starts(cands: Float64Array, cost_m2: Float64Array, separation_m: float) -> list[Float64Array]:
    """The best candidate, and the best one at least ``separation_m`` from it (a second
    basin: the other root), if any."""
    order = np.argsort(cost_m2, kind="stable")
    first = cands[order[0]]
    out = [first]
    far = np.linalg.norm(cands[order] - first[None, :], axis=1) > separation_m
    if far.any():
        out.append(cands[order[int(np.argmax(far))]])
    return out


def _solve_row(
    y: Float64Array,
    p: Float64Array,
    families: list[tuple[Float64Array, Float64Array]],
    sigma_m: float,
    max_range_m: float,
) -> tuple[Float64Array, float, Float64Array, float] | None:
    """One packet: (position (3,), cost m², bounded covariance (3, 3), the data's own range
    variance m² (inf where the data do not fix it)), both widened by step 3; None if not
    finite.

    ``families``: (candidates (K, 3), their distances to the used receivers (K, n)).
    """
    size_m = float(np.max(p.max(axis=0) - p.min(axis=0)))
    centre = p.mean(axis=0)
    starts: list[Float64Array] = []
    for cands, dist in families:
        if cands.shape[0]:
            f = _scan_cost(y, dist)
            k = int(np.argmin(f))
            sep = max(size_m, 0.3 * float(np.linalg.norm(cands[k] - centre)))
            starts += _starts(cands, f, sep)
    if not starts:
        return None
    tol_m2 = 1e-6 * sigma_m * sigma_m
    fits = sorted(
        (_levenberg_marquardt(s0, y, p, max_range_m, tol_m2) for s0 in starts),
        key=lambda fit: fit[1],
    )
    theta, cost = fits[0]
    x = theta[:3].copy()
    if not (np.isfinite(x).all() and math.isfinite(cost)):
        return None
    info = _information(x, p, sigma_m)
    prior = 12.0 / (max_range_m * max_range_m) if math.isfinite(max_range_m) else 0.0
    cov = _inverse(info + prior * np.eye(3))
    if not np.isfinite(cov).all():
        return None
    r = float(np.linalg.norm(x))
    u = x / r if r > 0.0 else np.array([1.0, 0.0, 0.0])
    cov_data = _inverse(info)
    range_var_data = float(u @ cov_data @ u) if np.isfinite(cov_data).all() else math.inf
    # step 3: the farthest distinct root that fits as well widens the covariance
    inv_cov = np.linalg.inv(cov)
    widest = np.zeros(3)
    for theta_alt, cost_alt in fits[1:]:
        dx = theta_alt[:3] - x
        if not (np.isfinite(dx).all() and math.isfinite(cost_alt)):
            continue
        consistent = (cost_alt - cost) / (sigma_m * sigma_m) <= _AMBIGUITY_CHI2
        distinct = (
            float(dx @ inv_cov @ dx) > _DISTINCT_SIGMAS**2
            and float(np.linalg.norm(dx)) > _DISTINCT_MIN_M
        )
        if consistent and distinct and float(dx @ dx) > float(widest @ widest):
            widest = dx
    widened: Float64Array = cov + 0.5 * np.outer(widest, widest)
    # no distribution on [0, R] has a std beyond R / 2 (Popoviciu): shrink the radial axis to
    # it, the angular block untouched (S = I - u uᵀ + α u uᵀ, C ← S C S)
    radial_var = float(u @ widened @ u)
    if math.isfinite(max_range_m) and radial_var > 0.25 * max_range_m * max_range_m:
        alpha = 0.5 * max_range_m / math.sqrt(radial_var)
        shrink = np.eye(3) + (alpha - 1.0) * np.outer(u, u)
        widened = shrink @ widened @ shrink
        widened = 0.5 * (widened + widened.T)
    return x, cost, widened, range_var_data + 0.5 * float(u @ widest) ** 2


def solve_scan_lm(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    *,
    sigma_s: float,
    max_range_m: float = 50.0,
    range_valid_max_rel_std: float = 0.3,
) -> Solutions:
    """Solve N packets with a range scan and Levenberg-Marquardt (see the module docstring).

    Parameters
    ----------
    arrivals_s : array (N, s) or (s,)
        Receive times, seconds, any origin per row; NaN (any non-finite value) = missed.
    receivers_m : array (s, 3)
        Receiver positions, metres (body FRD for an on-body array; any fixed frame else).
    sigma_s : float
        Standard deviation of one timestamp's error, seconds (> 0).
    max_range_m : float
        The range prior's bound (> 0; ``inf`` allowed: no prior): positions stay within it of
        the origin, and it bounds the covariance.
    range_valid_max_rel_std : float
        ``range_valid`` needs ``range_std_m < this × range_m`` (> 0).

    Returns
    -------
    Solutions
        One row per packet; ``ok = False`` and NaN fields where < 4 arrivals are usable.

    Raises
    ------
    ValueError
        On bad arguments (shapes, non-finite receivers, ``sigma_s``, ``max_range_m``).
    """
    arr, rec, sigma, r_max = checked_arguments(
        arrivals_s,
        receivers_m,
        sigma_s=sigma_s,
        max_range_m=max_range_m,
        range_valid_max_rel_std=range_valid_max_rel_std,
    )

    c = SPEED_OF_LIGHT_M_S
    sigma_m = c * sigma
    n_rows = arr.shape[0]
    grid, shell = candidates_m(rec, r_max)
    grid_dist = np.linalg.norm(grid[:, None, :] - rec[None, :, :], axis=2)  # (K1, s)
    shell_dist = np.linalg.norm(shell[:, None, :] - rec[None, :, :], axis=2)  # (K2, s)

    position = np.full((n_rows, 3), np.nan)
    covariance = np.full((n_rows, 3, 3), np.nan)
    cost_m2 = np.full(n_rows, np.nan)
    range_var_data = np.full(n_rows, np.nan)
    finite = np.isfinite(arr)
    used: npt.NDArray[np.int64] = finite.sum(axis=1).astype(np.int64)
    with np.errstate(all="ignore"):
        for row in np.flatnonzero(used >= 4):
            idx = np.flatnonzero(finite[row])
            t = arr[row, idx]
            y = (t - np.min(t)) * c
            if not np.isfinite(y).all():
                continue
            families = [(grid, grid_dist[:, idx]), (shell, shell_dist[:, idx])]
            out = _solve_row(y, rec[idx], families, sigma_m, r_max)
            if out is not None:
                position[row], cost_m2[row], covariance[row], range_var_data[row] = out
        return _describe(
            position, covariance, cost_m2, range_var_data, used, r_max, range_valid_max_rel_std
        )


def _describe(
    position: Float64Array,
    covariance: Float64Array,
    cost_m2: Float64Array,
    range_var_data_m2: Float64Array,
    used: npt.NDArray[np.int64],
    max_range_m: float,
    rel_std: float,
) -> Solutions:
    """Every Solutions field from the positions and covariances (NaN rows: ok False)."""
    n_rows = position.shape[0]
    rng = np.linalg.norm(position, axis=1)
    direction = np.full((n_rows, 3), np.nan)
    range_std = np.full(n_rows, np.nan)
    angle_std = np.full(n_rows, np.nan)
    ok = np.isfinite(position).all(axis=1) & np.isfinite(covariance).all(axis=(1, 2))
    for row in np.flatnonzero(ok):
        r = float(rng[row])
        u = position[row] / r if r > 0.0 else np.array([1.0, 0.0, 0.0])
        cov = covariance[row]
        direction[row] = u
        range_std[row] = math.sqrt(max(float(u @ cov @ u), 0.0))
        tangent = np.eye(3) - np.outer(u, u)
        block = tangent @ cov @ tangent
        largest = float(np.linalg.eigvalsh(0.5 * (block + block.T))[-1])
        a = math.sqrt(max(largest, 0.0)) / r if r > 0.0 else math.pi
        angle_std[row] = min(a, math.pi)
    ok &= np.isfinite(direction).all(axis=1) & np.isfinite(angle_std) & np.isfinite(range_std)
    bad = ~ok
    for field in (position, covariance, direction, range_std, angle_std, cost_m2):
        field[bad] = np.nan
    rng = np.where(ok, rng, np.nan)
    # the prior bounds the reported std but never makes a range valid: the data must fix it
    range_valid = (
        ok
        & (rng < max_range_m * (1.0 - 1e-9))
        & (range_std < rel_std * rng)
        & (np.sqrt(range_var_data_m2) < rel_std * rng)
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_r = np.where(ok, 1.0 / rng, np.nan)
        inv_r_std = np.where(ok, range_std / (rng * rng), np.nan)
    return Solutions(
        position_m=position,
        covariance_m2=covariance,
        direction=direction,
        range_m=rng,
        range_std_m=range_std,
        angle_std_rad=angle_std,
        range_valid=range_valid,
        ok=ok,
        residual_s=np.sqrt(cost_m2 / np.maximum(used, 1)) / SPEED_OF_LIGHT_M_S,
        receivers_used=used,
        inverse_range_per_m=inv_r,
        inverse_range_std_per_m=inv_r_std,
    )
