"""Receiver delay calibration: the estimator (its model, and the entry points).

Stage: pure core (numpy only; no I/O, clocks or randomness).

Model (ticks). Receiver ``j`` reports packet ``i`` at

    m_ij = tau_i + D_ij / TICK_M + o_j + e_ij

where ``tau_i`` is the packet's unknown origin (emission time on our clock plus the row's
reference), ``D_ij`` the geometric path (metres), ``o_j`` receiver ``j``'s delay offset
(``reported = true + offset``, the sign of ``[receivers] offsets_ticks``) and ``e_ij`` the
timestamp error. Because every ``tau_i`` is free, adding a constant to every offset changes
nothing: **only differences are observable; the gauge is fixed by ``o_0 = 0``** (receiver 0).

- *Surveyed* mode: the emitter position ``p_i`` (body FRD) is known, ``D_ij = |p_i - s_j|``. The
  offsets follow by weighted least squares (linear; with ``refine_positions`` the receiver
  positions ``s_j`` join and it becomes a small Gauss-Newton problem).
- *Self-calibration*: no survey. Each packet has an unknown direction ``u_i`` (unit vector) and
  ``D_ij = f(kappa_i, a = u_i . s_j, q = |s_j|^2)``, ``f = (sqrt(1 - 2 kappa a + kappa^2 q) - 1)
  / kappa``, the exact spherical wave ``|u/kappa - s| - 1/kappa`` in the curvature ``kappa = 1/r``;
  ``kappa = 0`` is the plane wave ``-u . s``. The range model is ``"far"`` (kappa = 0),
  ``"known"`` (per-packet ranges given) or ``"per-emitter"`` (one unknown range per emitter,
  for a neighbour hovering while we turn). Offsets and directions are estimated jointly.
  Offset patterns of the form ``c + b . s_j`` are absorbed by the directions except through the
  unit-norm constraint ``|u_i| = 1``: they are observable only from a wide spread of directions,
  which is what the conditioning guard checks.

Solution: Gauss-Newton over all packets at once, with the per-packet parameters (``tau_i``,
two tangent-plane angles of ``u_i``) eliminated by the Schur complement (bundle-adjustment
structure): a (g, g) system in the global parameters (offsets, optional receiver positions with
a Gaussian prior of ``position_prior_m``, optional per-emitter curvatures). Robustness: IRLS on
leverage-standardised residuals, Huber first (convex, from the start), then Tukey's biweight
(rejects NLOS receptions outright); the scale is 1.4826 × MAD.

Uncertainties are ``sigma^2 S^-1`` (S: the reduced normal matrix at the solution). The
condition number reported is that of S after Jacobi (diagonal) scaling, i.e. of the correlation
structure: it does not depend on units.

This module: the input checks, the starting point (plane-wave directions, the mirror
ambiguity), the conditioning guard, the result and the two entry points. The problem
(residuals, Jacobians) is in :mod:`.problem`, the solver in :mod:`.gauss_newton`, the values
in :mod:`.types`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from uwb_companion.calibration.gauss_newton import (
    MAD_TO_SIGMA,
    Fit,
    batched_inverse,
    fit,
    normal_equations,
)
from uwb_companion.calibration.problem import Problem, State
from uwb_companion.calibration.types import (
    BoolArray,
    CalibrationError,
    CalibrationOptions,
    CalibrationResult,
    Float64Array,
    IntArray,
    Mode,
    RangeModel,
    RobustLoss,
)
from uwb_companion.timebase import TICK_M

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

_AMBIGUOUS: Final = 0.01  # mirrored solutions whose scales differ less than this: refuse


def _jacobi_condition(s: Float64Array) -> float:
    """Condition number of ``s`` after scaling it to unit diagonal."""
    d = np.sqrt(np.clip(np.diag(s), 1e-300, None))
    c = s / np.outer(d, d)
    ev = np.linalg.eigvalsh((c + c.T) / 2)
    if ev[0] <= ev[-1] * 1e-15:
        return math.inf
    return float(ev[-1] / ev[0])


def _weighted_rms(r: Float64Array, mask: BoolArray) -> float:
    if not np.any(mask):
        return math.nan
    return float(np.sqrt(np.mean(r[mask] ** 2)))


def _per_receiver_rms(r: Float64Array, mask: BoolArray) -> Float64Array:
    s = r.shape[1]
    out: Float64Array = np.full(s, np.nan)
    for j in range(s):
        m = mask[:, j]
        if np.any(m):
            out[j] = float(np.sqrt(np.mean(r[m, j] ** 2)))
    return out


# ---------------------------------------------------------------------------------------------
# entry points


def _check_inputs(
    arrivals_ticks: Float64Array, receivers_m: Float64Array, min_receivers: int
) -> tuple[Float64Array, Float64Array]:
    arr = np.asarray(arrivals_ticks, dtype=np.float64)
    rec = np.asarray(receivers_m, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"arrivals_ticks must be (N, s), got shape {arr.shape}")
    if rec.shape != (arr.shape[1], 3):
        raise ValueError(
            f"receivers_m must be ({arr.shape[1]}, 3) to match arrivals_ticks, got {rec.shape}"
        )
    if not np.all(np.isfinite(rec)):
        raise ValueError("receivers_m must be finite")
    if arr.shape[1] < min_receivers:
        raise ValueError(f"need at least {min_receivers} receivers, got {arr.shape[1]}")
    return arr, rec


def _initial_offsets(initial: Float64Array | None, s: int) -> Float64Array:
    if initial is None:
        return np.zeros(s)
    o = np.asarray(initial, dtype=np.float64).reshape(-1)
    if o.shape != (s,) or not np.all(np.isfinite(o)):
        raise ValueError(f"initial_offsets_ticks must be {s} finite values, got {initial!r}")
    out: Float64Array = o - o[0]  # the gauge
    return out


def _usable_rows(
    arr: Float64Array, k: int, opts: CalibrationOptions, mode: Mode
) -> tuple[BoolArray, BoolArray]:
    """(valid receptions (N, s), used rows (N,)); refuses with a clear message when too few."""
    valid = np.isfinite(arr)
    used = valid.sum(axis=1) >= k + 1
    valid &= used[:, None]
    n_used = int(used.sum())
    need = "2 receivers" if mode == "surveyed" else "4 receivers"
    if n_used < opts.min_packets:
        raise CalibrationError(
            f"too few packets to calibrate: {n_used} usable (heard by at least {need}) of "
            f"{arr.shape[0]}, need at least {opts.min_packets}"
        )
    per_rx = valid.sum(axis=0)
    short = [j for j in range(arr.shape[1]) if per_rx[j] < opts.min_receptions]
    if short:
        detail = ", ".join(f"receiver {j}: {int(per_rx[j])}" for j in short)
        raise CalibrationError(
            f"too few receptions to calibrate ({detail}); each receiver needs at least "
            f"{opts.min_receptions} in usable packets"
            + (" (receiver 0 fixes the gauge, so it must be heard too)" if 0 in short else "")
        )
    return valid, used


def _plane_wave_directions(
    meas: Float64Array, valid: BoolArray, offsets: Float64Array, rec: Float64Array
) -> Float64Array:
    """Per-packet unconstrained plane-wave fit ``m - o = tau - v . s / TICK_M``, normalised."""
    s = meas.shape[1]
    x = np.concatenate([np.ones((s, 1)), -rec / TICK_M], axis=1)  # (s, 4)
    wv = valid.astype(np.float64)
    a = np.einsum("sk,ns,sl->nkl", x, wv, x)
    y = np.where(valid, meas - offsets[None, :], 0.0)
    b = np.einsum("sk,ns,ns->nk", x, wv, y)
    sol = np.einsum("nkl,nl->nk", batched_inverse(a), b)
    v = sol[:, 1:]
    nv = np.linalg.norm(v, axis=1, keepdims=True)
    u: Float64Array = np.where(nv > 1e-9, v / np.where(nv > 1e-9, nv, 1.0), [[1.0, 0.0, 0.0]])
    return u


def _fit_scale(prob: Problem, fit: Fit) -> float:
    """Robust scale of a fit's standardised residuals (1.4826 MAD): the yardstick between
    candidate solutions."""
    v = np.abs(fit.standardized[prob.valid])
    return float(MAD_TO_SIGMA * np.median(v)) if v.size else math.inf


def _mirror_shifts(u: Float64Array, emitter: IntArray) -> list[Float64Array]:
    """Shifts ``b`` mapping directions on a cone about ``n`` to the mirrored cone.

    Directions that all make one angle with an axis ``n`` (a neighbour at one elevation
    while we yaw) also fit ``u - b`` with ``b = 2 (u . n) n`` and offsets ``o - b . s``: the
    mirror solution. Only the direction spread off the cone (pitch, several elevations)
    tells the two apart, so both are fitted and the better kept.
    """
    out: list[Float64Array] = []
    groups = [np.ones(u.shape[0], dtype=bool)] + [emitter == e for e in np.unique(emitter)]
    for g in groups:
        ug = u[g]
        if ug.shape[0] < 10:
            continue
        cov = np.cov(ug.T)
        _, vecs = np.linalg.eigh(cov)
        n = vecs[:, 0]
        c = float(np.mean(ug @ n))
        if abs(c) < 0.05:
            continue
        b: Float64Array = 2.0 * c * n
        if all(float(np.linalg.norm(b - x)) > 0.1 for x in out):
            out.append(b)
    return out


def _best_of_mirrors(
    prob: Problem, first: Fit, used: BoolArray, opts: CalibrationOptions, notes: list[str]
) -> Fit:
    """Fit from each mirrored start too; keep the best; refuse when they tie."""
    u, _ = prob.directions(first.state)
    best, best_scale = first, _fit_scale(prob, first)
    s_first = best_scale
    same_basin = 3.0 * opts.max_offset_std_ticks
    short = dataclasses.replace(opts, max_iterations=min(12, opts.max_iterations))
    for b in _mirror_shifts(u[used], prob.emitter_index[used]):
        st = first.state.copy()
        ub = st.ub - b[None, :]
        st.ub = ub / np.clip(np.linalg.norm(ub, axis=1, keepdims=True), 1e-9, None)
        st.wb = st.wb - np.sum(st.wb * st.ub, axis=1, keepdims=True) * st.ub
        o = st.offsets - (st.receivers @ b) / TICK_M
        st.offsets = o - o[0]
        # a short fit first: a start that falls back into the first basin is dropped cheaply
        cand = fit(prob, st, short)
        if float(np.max(np.abs(cand.state.offsets - first.state.offsets))) < same_basin:
            continue
        cand = fit(prob, cand.state, opts)
        if float(np.max(np.abs(cand.state.offsets - first.state.offsets))) < same_basin:
            continue
        sc = _fit_scale(prob, cand)
        if abs(sc - s_first) < _AMBIGUOUS * min(sc, s_first):
            cond = _jacobi_condition(first.reduced)
            raise CalibrationError(
                "the data cannot determine the offsets: two mirrored solutions (emitter "
                f"elevations flipped) fit equally well (residual scale {s_first:.2f} vs "
                f"{sc:.2f} ticks; condition number {cond:.3g}); the directions are too "
                "narrow: pitch more during the yaw sweep, or use neighbours at several heights",
                condition_number=cond,
            )
        if sc < best_scale:
            best, best_scale = cand, sc
    if best is not first:
        notes.append(
            f"a mirrored start fitted better (residual scale {best_scale:.2f} vs "
            f"{s_first:.2f} ticks) and was kept"
        )
    return best


def _direction_blocks(
    used: BoolArray, ids: IntArray, times_s: Float64Array | None, window_s: float
) -> tuple[IntArray, Float64Array, int]:
    """Direction blocks: per packet, or per emitter and time window of ``window_s``.

    Returns (block of each row, time from the block's reference time, number of blocks).
    Unused rows get blocks of their own (they carry no weight).
    """
    n = used.shape[0]
    if times_s is None or window_s <= 0:
        return np.arange(n, dtype=np.int64), np.zeros(n), n
    block = np.full(n, -1, dtype=np.int64)
    nb = 0
    for e in np.unique(ids):
        rows = np.flatnonzero((ids == e) & used)
        rows = rows[np.argsort(times_s[rows], kind="stable")]
        start = -math.inf
        for i in rows:
            if times_s[i] - start > window_s:
                start = float(times_s[i])
                nb += 1
            block[i] = nb - 1
    rest = np.flatnonzero(block < 0)
    block[rest] = nb + np.arange(rest.size)
    nb += rest.size
    tref = np.zeros(nb)
    cnt = np.zeros(nb)
    np.add.at(tref, block, times_s)
    np.add.at(cnt, block, 1.0)
    tref /= np.maximum(cnt, 1.0)
    dt: Float64Array = times_s - tref[block]
    return block, dt, nb


def _init_blocks(
    u_pkt: Float64Array, valid_rows: BoolArray, block: IntArray, dt: Float64Array, nb: int
) -> tuple[Float64Array, Float64Array]:
    """Block directions and rates from per-packet directions (mean, and a slope in time)."""
    wr = valid_rows.astype(np.float64)
    sm = np.zeros((nb, 3))
    np.add.at(sm, block, u_pkt * wr[:, None])
    nrm = np.linalg.norm(sm, axis=1, keepdims=True)
    ub: Float64Array = np.where(nrm > 1e-9, sm / np.where(nrm > 1e-9, nrm, 1.0), [[1.0, 0, 0]])
    num = np.zeros((nb, 3))
    den = np.zeros(nb)
    np.add.at(num, block, (u_pkt - ub[block]) * (dt * wr)[:, None])
    np.add.at(den, block, dt * dt * wr)
    wb = num / np.where(den > 0, den, 1.0)[:, None]
    wb = np.where(den[:, None] > 0, wb, 0.0)
    wb = wb - np.sum(wb * ub, axis=1, keepdims=True) * ub
    return ub, wb


def _offsets_covariance(
    prob: Problem, after: Fit, opts: CalibrationOptions
) -> tuple[Float64Array, Float64Array, Float64Array, float]:
    """The globals' covariance (g, g), the offsets' (s, s) and std (s,) in the gauge, and the
    condition number; raises ``CalibrationError`` when the guard refuses them."""
    s = prob.s
    g, _, _, n_off = prob.global_layout()
    cond = _jacobi_condition(after.reduced)
    cov_g: Float64Array
    try:
        cov_g = np.asarray(after.scale**2 * np.linalg.inv(after.reduced), dtype=np.float64)
    except np.linalg.LinAlgError:
        cov_g = np.full((g, g), np.inf)
    cov: Float64Array = np.zeros((s, s))
    cov[1:, 1:] = cov_g[:n_off, :n_off]
    std: Float64Array = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not np.all(np.isfinite(std)) or not math.isfinite(cond) or cond > opts.max_condition:
        raise CalibrationError(
            f"the data cannot determine the offsets: condition number {cond:.3g} "
            f"(limit {opts.max_condition:.3g}); "
            + (
                "the directions are too narrow: turn through 360° of yaw and pitch a little"
                if prob.mode == "self"
                else "add packets from more positions"
            ),
            condition_number=cond,
        )
    worst = int(np.argmax(std))
    if std[worst] > opts.max_offset_std_ticks:
        raise CalibrationError(
            f"the data cannot determine the offsets well enough: receiver {worst}'s offset "
            f"std is {std[worst]:.2f} ticks (limit {opts.max_offset_std_ticks:g}; condition "
            f"number {cond:.3g}); "
            + (
                "the directions are too narrow or too few: record longer, turn through 360° "
                "of yaw and pitch a little"
                if prob.mode == "self"
                else "record more packets"
            ),
            condition_number=cond,
        )
    return cov_g, cov, std, cond


def _directions(prob: Problem, after: Fit) -> Float64Array:
    """Each packet's direction (N, 3): estimated (self) or from the survey (surveyed)."""
    if prob.mode == "self":
        out: Float64Array = prob.directions(after.state)[0]
        return out
    if prob.emitters_m is None:
        raise RuntimeError("surveyed problem without emitter positions")
    survey: Float64Array = prob.emitters_m / np.clip(
        np.linalg.norm(prob.emitters_m, axis=1, keepdims=True), 1e-12, None
    )
    return survey


def _result(
    prob: Problem,
    before: Fit,
    after: Fit,
    used: BoolArray,
    initial_offsets: Float64Array,
    initial_receivers: Float64Array,
    emitter_keys: list[int],
    opts: CalibrationOptions,
    notes: list[str],
) -> CalibrationResult:
    n, s = prob.meas.shape
    pos0 = prob.global_layout()[1]
    cov_g, cov, std, cond = _offsets_covariance(prob, after, opts)
    rec_std: Float64Array | None = None
    if pos0 >= 0:
        rec_std = np.sqrt(np.clip(np.diag(cov_g)[pos0 : pos0 + 3 * s], 0.0, None)).reshape(s, 3)
    ranges: dict[int, float] = {}
    if prob.mode == "self" and prob.range_model == "per-emitter":
        for e, key in enumerate(emitter_keys):
            kap = float(after.state.kappa_emitter[e])
            ranges[key] = 1.0 / kap if kap > 0 else math.inf
    dirs = _directions(prob, after)
    du = dirs[used]
    spread: Float64Array = np.asarray(
        np.linalg.eigvalsh(du.T @ du / max(len(du), 1)), dtype=np.float64
    )
    valid = prob.valid
    inl_b = valid & (before.weights > 0.01)
    inl_a = valid & (after.weights > 0.01)

    def full(x: Float64Array) -> Float64Array:
        out: Float64Array = np.where(valid, x, np.nan)
        out[~used] = np.nan
        return out

    dir_full: Float64Array = np.full((n, 3), np.nan)
    dir_full[used] = dirs[used]
    if not after.converged:
        notes.append(
            f"the estimator stopped after {after.iterations} iterations without meeting its "
            "convergence test; the result may be off"
        )
    return CalibrationResult(
        mode=prob.mode,
        range_model=prob.range_model,
        offsets_ticks=after.state.offsets.copy(),
        offsets_std_ticks=std,
        covariance_ticks2=cov,
        initial_offsets_ticks=initial_offsets,
        receivers_m=after.state.receivers.copy(),
        initial_receivers_m=initial_receivers,
        receivers_std_m=rec_std,
        emitter_ranges_m=ranges,
        sigma_ticks=after.scale,
        residual_before_rms_ticks=_weighted_rms(before.standardized, valid),
        residual_after_rms_ticks=_weighted_rms(after.standardized, valid),
        residual_before_inlier_rms_ticks=_weighted_rms(before.standardized, inl_b),
        residual_after_inlier_rms_ticks=_weighted_rms(after.standardized, inl_a),
        residual_before_per_receiver_ticks=_per_receiver_rms(before.standardized, inl_b),
        residual_after_per_receiver_ticks=_per_receiver_rms(after.standardized, inl_a),
        condition_number=cond,
        direction_spread=spread,
        packets_total=n,
        packets_used=int(used.sum()),
        receptions_used=int(valid.sum()),
        receptions_rejected=int((valid & (after.weights <= 0.01)).sum()),
        iterations=after.iterations,
        converged=after.converged,
        used=used,
        directions_body=dir_full,
        residuals_before_ticks=full(before.standardized),
        residuals_after_ticks=full(after.standardized),
        weights=np.where(valid, after.weights, 0.0),
        notes=tuple(notes),
    )


def _guard_start(prob: Problem, st: State, opts: CalibrationOptions) -> None:
    """Refuse before iterating when the problem is singular at the starting point."""
    ne = normal_equations(prob, st, prob.valid.astype(np.float64))
    cond = _jacobi_condition(ne.s_red)
    if not math.isfinite(cond) or cond > opts.max_condition:
        raise CalibrationError(
            f"the data cannot determine the offsets: condition number {cond:.3g} at the start "
            f"(limit {opts.max_condition:.3g}); "
            + (
                "the directions are too narrow: turn through 360° of yaw and pitch a little"
                if prob.mode == "self"
                else "the emitter positions do not separate the receivers"
            ),
            condition_number=cond,
        )


def _relative(arr: Float64Array, valid: BoolArray) -> Float64Array:
    """Rows shifted to start near 0 (the per-packet origin is free); 0 where missing."""
    ref = np.nanmin(np.where(valid, arr, np.nan), axis=1, initial=np.inf)
    ref = np.where(np.isfinite(ref), ref, 0.0)
    out: Float64Array = np.where(valid, arr - ref[:, None], 0.0)
    return out


def calibrate_surveyed(
    arrivals_ticks: Float64Array,
    receivers_m: Float64Array,
    emitters_body_m: Float64Array,
    *,
    initial_offsets_ticks: Float64Array | None = None,
    options: CalibrationOptions | None = None,
) -> CalibrationResult:
    """Offsets (and optionally receiver positions) from packets whose emitter position is known.

    Parameters
    ----------
    arrivals_ticks : ndarray (N, s)
        Raw arrival times, ticks, any origin per row (offsets not removed), NaN = missing.
    receivers_m : ndarray (s, 3)
        Receiver positions, body FRD, metres (the starting point with ``refine_positions``).
    emitters_body_m : ndarray (N, 3)
        The emitter's position at each packet, body FRD, metres (the survey). Rows with a
        non-finite position are not used.
    initial_offsets_ticks : ndarray (s,), optional
        The offsets in use (the config's): the "before" residual is computed with them.
    options : CalibrationOptions, optional

    Returns
    -------
    CalibrationResult
        Offsets in the gauge ``offsets_ticks[0] == 0``.

    Raises
    ------
    CalibrationError
        Too few packets or receptions, or the offsets are not determined.
    """
    opts = options or CalibrationOptions()
    arr, rec = _check_inputs(arrivals_ticks, receivers_m, 2)
    emit = np.asarray(emitters_body_m, dtype=np.float64)
    if emit.shape != (arr.shape[0], 3):
        raise ValueError(f"emitters_body_m must be ({arr.shape[0]}, 3), got {emit.shape}")
    arr = np.where(np.all(np.isfinite(emit), axis=1)[:, None], arr, np.nan)
    emit = np.where(np.isfinite(emit), emit, 1.0)
    n, s = arr.shape
    valid, used = _usable_rows(arr, 1, opts, "surveyed")
    o0 = _initial_offsets(initial_offsets_ticks, s)
    prob = Problem(
        mode="surveyed",
        range_model="known",
        meas=_relative(arr, valid),
        valid=valid,
        emitters_m=emit,
        kappa_known=np.zeros(n),
        emitter_index=np.zeros(n, dtype=np.int64),
        n_emitters=1,
        block=np.zeros(n, dtype=np.int64),
        dt_s=np.zeros(n),
        n_blocks=1,
        kd=0,
        refine_positions=opts.refine_positions,
        prior_receivers=rec.copy(),
        position_prior_m=opts.position_prior_m,
    )
    st = State(np.zeros(n), np.zeros((1, 3)), np.zeros((1, 3)), o0.copy(), rec.copy(), np.zeros(1))
    prob.fit_globals = False
    before = fit(prob, st.copy(), opts)
    prob.fit_globals = True
    _guard_start(prob, st, opts)
    after = fit(prob, st.copy(), opts)
    return _result(prob, before, after, used, o0, rec.copy(), [0], opts, [])


def _known_curvatures(
    arr: Float64Array, rec: Float64Array, range_model: RangeModel, ranges_m: npt.ArrayLike | None
) -> tuple[Float64Array, Float64Array]:
    """The arrivals (rows without a finite range dropped, ``"known"``) and each packet's
    known curvature 1/r (0 = far; at most 1/(1.5 x the receivers' radius))."""
    n = arr.shape[0]
    kappa_known: Float64Array = np.zeros(n)
    if range_model == "known":
        if ranges_m is None:
            raise ValueError('range_model="known" needs ranges_m')
        rr = np.broadcast_to(np.asarray(ranges_m, dtype=np.float64), (n,))
        arr = np.where(np.isfinite(rr)[:, None], arr, np.nan)
        kappa_known = np.where(np.isfinite(rr) & (rr > 0), 1.0 / np.where(rr > 0, rr, 1.0), 0.0)
        rmax = float(np.max(np.linalg.norm(rec, axis=1)))
        kappa_known = np.clip(kappa_known, 0.0, 1.0 / (1.5 * rmax))
    elif range_model not in ("far", "per-emitter"):
        raise ValueError(
            f"range_model must be 'far', 'known' or 'per-emitter', got {range_model!r}"
        )
    return arr, kappa_known


def _packet_ids_and_times(
    n: int, emitter_ids: npt.ArrayLike | None, times_s: npt.ArrayLike | None
) -> tuple[npt.NDArray[Any], Float64Array | None]:
    """Each packet's emitter (all 0 when not given) and time (``None`` when not given)."""
    ids = np.zeros(n, dtype=np.int64) if emitter_ids is None else np.asarray(emitter_ids)
    if ids.shape != (n,):
        raise ValueError(f"emitter_ids must be ({n},), got {ids.shape}")
    tt: Float64Array | None = None
    if times_s is not None:
        tt = np.asarray(times_s, dtype=np.float64)
        if tt.shape != (n,) or not np.all(np.isfinite(tt)):
            raise ValueError(f"times_s must be ({n},) finite values")
    return ids, tt


def calibrate_self(
    arrivals_ticks: Float64Array,
    receivers_m: Float64Array,
    *,
    emitter_ids: npt.ArrayLike | None = None,
    times_s: npt.ArrayLike | None = None,
    window_s: float = 0.5,
    range_model: RangeModel = "far",
    ranges_m: npt.ArrayLike | None = None,
    initial_offsets_ticks: Float64Array | None = None,
    options: CalibrationOptions | None = None,
) -> CalibrationResult:
    """Offsets jointly with the emitter directions (no survey).

    Needs packets from a wide spread of directions (a neighbour hovering while we yaw through
    360° and pitch a little) and at least 4 receivers per packet.

    With ``times_s``, the direction of each emitter is modelled per time window of
    ``window_s`` as a direction and a constant angular rate (4 parameters per window instead of
    2 per packet). Use it: with one free direction per packet the estimate is biased (the
    incidental-parameter problem: a few ticks at 10 ticks of noise when the directions are
    mostly horizontal), with windows the bias falls with the number of packets per window.
    Without ``times_s`` (or ``window_s <= 0``) each packet has its own direction.

    Parameters
    ----------
    arrivals_ticks : ndarray (N, s)
        Raw arrival times, ticks, any origin per row (offsets not removed), NaN = missing.
    receivers_m : ndarray (s, 3)
        Receiver positions, body FRD, metres.
    emitter_ids : array (N,), optional
        Emitter of each packet (windows and ranges are per emitter).
    times_s : array (N,), optional
        Packet times, seconds (host clock), for the per-window direction model.
    window_s : float
        Window length, seconds; the direction must turn smoothly within it.
    range_model : {"far", "known", "per-emitter"}
        ``"far"``: plane wave. ``"known"``: ``ranges_m`` (N,) or a scalar gives each packet's
        range. ``"per-emitter"``: one unknown range per emitter (a hovering neighbour),
        estimated jointly.
    initial_offsets_ticks : ndarray (s,), optional
        The offsets in use (the config's), for the "before" residual and as the start.
    options : CalibrationOptions, optional

    Returns
    -------
    CalibrationResult
        Offsets in the gauge ``offsets_ticks[0] == 0``.

    Raises
    ------
    CalibrationError
        Too few packets or receptions, or directions too narrow to determine the offsets.
    """
    opts = options or CalibrationOptions()
    arr, rec = _check_inputs(arrivals_ticks, receivers_m, 4)
    n, s = arr.shape
    arr, kappa_known = _known_curvatures(arr, rec, range_model, ranges_m)
    ids, tt = _packet_ids_and_times(n, emitter_ids, times_s)
    keys = sorted({int(x) for x in ids})
    index = np.searchsorted(np.asarray(keys), ids).astype(np.int64)
    valid, used = _usable_rows(arr, 3, opts, "self")
    o0 = _initial_offsets(initial_offsets_ticks, s)
    meas = _relative(arr, valid)
    block, dt, nb = _direction_blocks(used, ids, tt, window_s)
    kd = 4 if nb < n else 2
    prob = Problem(
        mode="self",
        range_model=range_model,
        meas=meas,
        valid=valid,
        emitters_m=None,
        kappa_known=kappa_known,
        emitter_index=index,
        n_emitters=len(keys),
        block=block,
        dt_s=dt,
        n_blocks=nb,
        kd=kd,
        refine_positions=opts.refine_positions,
        prior_receivers=rec.copy(),
        position_prior_m=opts.position_prior_m,
    )
    u_pkt = _plane_wave_directions(meas, valid, o0, rec)
    ub, wb = _init_blocks(u_pkt, used, block, dt, nb)
    if kd == 2:
        ub, wb = u_pkt, np.zeros_like(u_pkt)
    st = State(np.zeros(n), ub, wb, o0.copy(), rec.copy(), np.zeros(len(keys)))
    prob.fit_globals = False
    before = fit(prob, st.copy(), opts)
    prob.fit_globals = True
    _guard_start(prob, before.state, opts)
    after = fit(prob, before.state.copy(), opts)
    notes: list[str] = []
    after = _best_of_mirrors(prob, after, used, opts, notes)
    if kd == 2:
        notes.append(
            "one direction per packet (no packet times): expect a bias of a few ticks at "
            "10 ticks of noise; give times for the per-window model"
        )
    return _result(prob, before, after, used, o0, rec.copy(), keys, opts, notes)
