"""The default TDoA solver: batched, bounded, robust, with an honest covariance.

Stage: pure core. ``arrivals_s`` (N, s) -> :class:`~uwb_companion.model.Solutions`.

Per row (one packet heard by ``n`` of the ``s`` receivers; ``n < 4`` -> ``ok = False``):

1. **Starts.** A far-field plane-wave least-squares direction with a linear inverse-range guess
   (always exists), and the two closed-form (Chan-style) roots. With ``n ≥ 5`` the start with
   the lowest TDoA cost is refined.
2. **Refinement.** Bounded Levenberg-Marquardt on (direction in the tangent plane, inverse range
   ``w = 1/r`` in ``[0, 1/R]``, ``R`` the farthest receiver: the emitter is outside our array);
   ``w = 0`` is the plane wave, so an unobservable range never breaks the direction (see
   :mod:`uwb_companion.solver._kernel` for the model, eq. 1-2).
3. **Four receivers** (exactly determined: the two-root ambiguity). Candidates: the refined
   plane-wave start; each real closed-form root that fits exactly (a real root that does not
   is a spurious root of the squared equations and is dropped); without real roots, the
   refined better vertex candidate. Candidates whose χ² is within 4 of the best are
   *consistent*; the rule keeps the **farthest** consistent one (smallest ``w``): the spurious
   solution for an emitter outside the array usually sits close to it (median 0.5 m in
   simulation) while neighbours are usually farther. The consistent candidate most unlike the
   pick widens the covariance as an equal-weight mixture component: ``Σ += ½ Δx Δxᵀ`` with
   ``Δx = r (u_alt - (u·u_alt) u) + Δr u`` (the alternative's angular offset at the reported
   range plus the range offset), ``angle_std² += ¼ |Δu|²``, ``range_std² += ½ Δr²``.
4. **Outliers** (``n ≥ 5``). If the cost fails the χ² test (p = 0.001, ``n - 4`` degrees of
   freedom), every single-receiver removal is solved again (all starts plus the current
   solution). With ``n ≥ 6`` removals are ranked by χ², a solution pinned on our receiver
   sphere is an alias and loses, and among consistent removals the farthest wins, the most
   unlike consistent one widening the covariance as in (3). With ``n = 5`` the four remaining
   always fit exactly, so the tie is broken by the NLOS prior: the removed receiver whose
   arrival is the most *delayed* relative to the others' solution. The removal is kept if its
   χ² passes the test or improves on the old one by more than the test's threshold.
5. **Near-field aliases.** Where the range looks observable, a bounded LM looks for a solution
   at least twice as far; if it fits as well (Δχ² ≤ 4) it widens the covariance, so an
   ambiguous range is not reported as valid.
6. **Covariance.** ``C_θ = (c σ_s)² (Jᵀ P J)⁻¹`` at the solution (P removes the unknown emission
   time), mapped to position with ``x = r u``: ``∂x/∂δ_k = r e_k``, ``∂x/∂w = -r² u``. The range
   is clamped to ``max_range_m`` (also inside the Jacobian), ``range_std_m = r² σ_w``,
   ``angle_std_rad`` = per-axis angular std ``sqrt(tr C_δ / 2)`` (the RMS of the total angle
   error is ``√2`` times it), and ``range_valid`` = the range was not clamped and
   ``range_std_m < range_valid_max_rel_std · range_m``.

:func:`solve_default` runs the compiled per-row kernel (:mod:`._compiled`) for every N: one
function per row, so rows are bit-identical whatever batch they are solved in. This module
also holds the Python implementation it transcribes, :func:`solve_reference` (the readable
form and the tests' oracle; equal results to the bit): up to ``SCALAR_ROWS`` rows one by one
with Python floats, more as numpy columns, both running the same code (see ``_kernel``).
:func:`describe`, :class:`Row` and :func:`build_solutions` also serve the baselines.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from uwb_companion.model import BoolArray, Float64Array, IntArray, Solutions
from uwb_companion.solver import _kernel as k
from uwb_companion.solver._compiled import (
    CHI2_999,
    CONSISTENT_SIGMA2,
    LM_TOLERANCE,
    MAX_ITER,
    MAX_ITER_RESOLVE,
    MIN_RANGE_M,
    solve_rows,
)
from uwb_companion.solver._kernel import (
    VL,
    ArrayOps,
    Geometry,
    Ops,
    ScalarOps,
    Subset,
    V,
    geometry_for,
)
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

__all__ = [
    "CHUNK_ROWS",
    "MIN_RANGE_M",
    "SCALAR_ROWS",
    "Row",
    "build_solutions",
    "describe",
    "solve_default",
    "solve_reference",
]

SCALAR_ROWS: Final = 8
"""The reference solves batches up to this many rows with Python floats (same results, less
overhead)."""
CHUNK_ROWS: Final = 32768
"""The reference solves batches in chunks of at most this many rows, which bounds the working memory
(~20 MB per temporary array with 8 receivers); rows are independent. Smaller chunks cost
more: measured, 4096-row chunks made N = 20,000 ~10-25 % slower."""


def _chi2_threshold(xp: Ops, dof: V, g_max_dof: int) -> V:
    t = 0.0 * dof + 1e300
    for d in range(1, min(len(CHI2_999), g_max_dof + 1)):
        t = xp.where(dof == float(d), CHI2_999[d], t)
    return t


class Row:
    """The final estimate of rows (float or (N,) arrays): direction, inverse range, cost,
    the receiver mask and count actually used."""

    __slots__ = ("cost", "m", "n", "ux", "uy", "uz", "w")

    def __init__(self, ux: V, uy: V, uz: V, w: V, cost: V, m: VL, n: V) -> None:
        self.ux, self.uy, self.uz, self.w = ux, uy, uz, w
        self.cost, self.m, self.n = cost, m, n


def _covariance(
    xp: Ops, g: Geometry, y: VL, st: Row, sigma_m: float
) -> tuple[V, V, V, V, V, V, tuple[V, V, V, V, V, V], V]:
    """(Cθ: 6 entries over δ1, δ2, w), the tangent basis at the final solution, and the
    inverse-range part of one unbounded Gauss-Newton step from it (``(JᵀJ)⁻¹ Jᵀ r``: 0 at an
    interior minimum; at the bound ``w = 0`` it gives the negative inverse range the data
    point to, so ``w + δw`` is an uncensored measurement of the inverse range)."""
    inv_n = 1.0 / st.n
    r, _, ss, aa = k.residuals(xp, g, y, st.m, inv_n, st.ux, st.uy, st.uz, st.w)
    basis = k.tangent_basis(xp, st.ux, st.uy, st.uz)
    j1, j2, j3 = k.jacobian(g, st.m, inv_n, basis, st.w, ss, aa)
    h11, h12, h13, h22, h23, h33, g1, g2, g3 = k.normal_matrix(j1, j2, j3, r)
    i11, i12, i13, i22, i23, i33, _ = k.sym3_inverse(xp, h11, h12, h13, h22, h23, h33)
    v = sigma_m * sigma_m
    dw = i13 * g1 + i23 * g2 + i33 * g3
    return i11 * v, i12 * v, i13 * v, i22 * v, i23 * v, i33 * v, basis, dw


def _starts(
    xp: Ops, g: Geometry, y: VL, m: VL, inv_n: V, w_max: float
) -> tuple[tuple[tuple[V, V, V, V], ...], V]:
    """The plane-wave start and the two closed-form roots; whether the roots are real."""
    pw = k.plane_wave(xp, g, y, m, inv_n, w_max)
    c1, c2, real = k.chan_roots(xp, g, y, m, inv_n, w_max)
    return (pw, c1, c2), real


def _best_start(
    xp: Ops,
    g: Geometry,
    y: VL,
    m: VL,
    inv_n: V,
    starts: tuple[tuple[V, V, V, V], ...],
) -> tuple[tuple[V, V, V, V], V]:
    """The start with the lowest cost, and that cost."""
    best = starts[0]
    best_cost = k.residuals(xp, g, y, m, inv_n, *best)[1]
    for st in starts[1:]:
        c = k.residuals(xp, g, y, m, inv_n, *st)[1]
        better = c < best_cost
        best = tuple(xp.where(better, st[j], best[j]) for j in range(4))
        best_cost = xp.where(better, c, best_cost)
    return best, best_cost


def _solve_from_best_start(
    xp: Ops,
    g: Geometry,
    y: VL,
    m: VL,
    inv_n: V,
    extra: tuple[tuple[V, V, V, V], ...],
    w_max: float,
    tol: float,
) -> tuple[V, V, V, V, V]:
    """LM from the best of the standard starts and ``extra`` ones."""
    best, _ = _best_start(xp, g, y, m, inv_n, _starts(xp, g, y, m, inv_n, w_max)[0] + extra)
    return k.levenberg_marquardt(xp, g, y, m, inv_n, best, w_max, MAX_ITER_RESOLVE, tol)


def _lm_jobs(
    xp: Ops,
    g: Geometry,
    jobs: list[tuple[VL, VL, V, tuple[V, V, V, V]]],
    w_max: float,
    max_iter: int,
    tol: float,
) -> list[tuple[V, V, V, V, V]]:
    """Run independent LM problems ``(y, m, inv_n, start)``; the batched back-end runs them
    as one batch (rows are independent, so each job gets the results it would alone)."""
    if xp is ScalarOps or len(jobs) <= 1:
        return [
            k.levenberg_marquardt(xp, g, y, m, inv_n, st, w_max, max_iter, tol)
            for y, m, inv_n, st in jobs
        ]
    sizes = [int(np.shape(j[2])[0]) for j in jobs]
    res = k.levenberg_marquardt(
        xp,
        g,
        np.concatenate([j[0] for j in jobs], axis=1),
        np.concatenate([j[1] for j in jobs], axis=1),
        np.concatenate([j[2] for j in jobs]),
        (
            np.concatenate([j[3][0] for j in jobs]),
            np.concatenate([j[3][1] for j in jobs]),
            np.concatenate([j[3][2] for j in jobs]),
            np.concatenate([j[3][3] for j in jobs]),
        ),
        w_max,
        max_iter,
        tol,
    )
    out = []
    c0 = 0
    for n_j in sizes:
        out.append(
            (
                res[0][c0 : c0 + n_j],
                res[1][c0 : c0 + n_j],
                res[2][c0 : c0 + n_j],
                res[3][c0 : c0 + n_j],
                res[4][c0 : c0 + n_j],
            )
        )
        c0 += n_j
    return out


def _solve_removals(
    xp: Ops,
    g: Geometry,
    y: VL,
    m: VL,
    inv_n: V,
    st0: tuple[V, V, V, V],
    w_max: float,
    tol: float,
) -> list[tuple[V, V, V, V, V]]:
    """The outlier test's re-solves, one per removed receiver ``j``: LM from the best of the
    standard starts and ``st0`` with receiver ``j`` masked out (``inv_n``: 1 / receivers left).

    The batched back-end solves all ``s`` removals of all rows as one batch of ``s × N`` rows
    (block ``j`` = removal ``j``) instead of ``s`` batches: rows are independent, so the
    results are the same, for a ``s``-th of the numpy calls.
    """
    if xp is ScalarOps:
        return [
            _solve_from_best_start(xp, g, y, xp.drop_receiver(m, j), inv_n, (st0,), w_max, tol)
            for j in range(g.s)
        ]
    n = int(np.shape(inv_n)[0])
    m_all = np.concatenate([xp.drop_receiver(m, j) for j in range(g.s)], axis=1)
    ux, uy, uz, w = (np.tile(v, g.s) for v in st0)
    res = _solve_from_best_start(
        xp,
        g,
        np.tile(y, (1, g.s)),
        m_all,
        np.tile(inv_n, g.s),
        ((ux, uy, uz, w),),
        w_max,
        tol,
    )
    return [tuple(v[j * n : (j + 1) * n] for v in res) for j in range(g.s)]


def _choose(
    xp: Ops,
    cands: list[tuple[V, V, V, V, V]],
    keys: VL,
    farthest: V,
) -> tuple[tuple[V, V, V, V, V], V, tuple[V, V, V, V]]:
    """Pick among candidate solutions (ux, uy, uz, w, cost) by their ``keys`` (lower = better).

    Candidates whose key is within ``CONSISTENT_SIGMA2`` of the best are *consistent*. Where
    ``farthest`` holds, the consistent candidate with the smallest ``w`` (the farthest) wins,
    else the best key. Returns the pick, its index, and the consistent candidate most unlike
    the pick as ``(ux, uy, uz, w + 1)`` (``w + 1 = 0``: none) to widen the covariance with.
    """
    best = keys[0]
    for kk in keys[1:]:
        best = xp.where(kk < best, kk, best)
    thr = best + CONSISTENT_SIGMA2
    pick = cands[0]
    idx = 0.0 * best
    pick_key = keys[0]
    for j in range(1, len(cands)):
        c, kk = cands[j], keys[j]
        farther = (c[3] < pick[3]) | ((c[3] == pick[3]) & (kk < pick_key))
        by_w = (kk <= thr) & (farther | (pick_key > thr))
        better = xp.where(farthest, by_w, kk < pick_key)
        pick = tuple(xp.where(better, c[q], pick[q]) for q in range(5))
        pick_key = xp.where(better, kk, pick_key)
        idx = xp.where(better, float(j), idx)
    alt: tuple[V, V, V, V] = (pick[0], pick[1], pick[2], 0.0 * best)
    alt_d = 0.0 * best
    for c, kk in zip(cands, keys, strict=True):
        ddx, ddy, ddz, ddw = c[0] - pick[0], c[1] - pick[1], c[2] - pick[2], c[3] - pick[3]
        d2 = ddx * ddx + ddy * ddy + ddz * ddz + ddw * ddw
        better = (kk <= thr) & (d2 > alt_d) & (d2 > 1e-18)
        alt = (
            xp.where(better, c[0], alt[0]),
            xp.where(better, c[1], alt[1]),
            xp.where(better, c[2], alt[2]),
            xp.where(better, c[3] + 1.0, alt[3]),
        )
        alt_d = xp.where(better, d2, alt_d)
    return pick, idx, alt


def _pipeline(
    xp: Ops,
    g: Geometry,
    y: VL,
    m: VL,
    n: V,
    sigma_m: float,
    w_max: float,
    outliers: bool,
) -> tuple[Row, V, V, V, V]:
    """Solve rows; returns the final row state and the s=4 widening terms (Δx, Δy, Δz, Δang²)."""
    inv_n = 1.0 / n
    tol = LM_TOLERANCE * sigma_m * sigma_m
    starts, real = _starts(xp, g, y, m, inv_n, w_max)
    ux, uy, uz, w = starts[0]
    cost = 0.0 * n
    sigma2 = sigma_m * sigma_m
    zero = 0.0 * n
    wx = wy = wz = wa = zero
    # The refinements below are independent LM problems on disjoint or repeated rows; they are
    # collected as jobs and run as one batch (the same results, fewer numpy calls).
    jobs: list[tuple[VL, VL, V, tuple[V, V, V, V]]] = []
    sub5 = Subset(xp, n >= 5.0)
    if not sub5.empty:
        ys = sub5.take_r(y)
        ms = sub5.take_r(m)
        ins = sub5.take(inv_n)
        best, _ = _best_start(
            xp, g, ys, ms, ins, tuple(tuple(sub5.take(v) for v in st) for st in starts)
        )
        jobs.append((ys, ms, ins, best))

    # -- four receivers: the two roots ---------------------------------------------------------
    sub = Subset(xp, n == 4.0)
    sub2 = sub
    real4: V = zero
    exact: list[V] = []
    cands4: list[tuple[V, V, V, V, V]] = []
    if not sub.empty:
        ys4 = sub.take_r(y)
        ms4 = sub.take_r(m)
        ins4 = sub.take(inv_n)
        # With real roots of the quadratic, a root that fits exactly (cost ≈ 0) is one of the
        # two TDoA solutions and needs no refinement; a real root that does not fit is a
        # spurious root of the squared equations (a negative range) and is no candidate.
        # Without real roots (noise), LM refines the better vertex candidate. The plane-wave
        # start is always refined: often the far-field candidate the rule below prefers.
        sub_starts = [tuple(sub.take(v) for v in st) for st in starts]
        real4 = sub.take(real)
        jobs.append((ys4, ms4, ins4, sub_starts[0]))
        exact.append(real4 & xp.logical_not(real4))
        for st in sub_starts[1:]:
            c0 = k.residuals(xp, g, ys4, ms4, ins4, *st)[1]
            cands4.append((st[0], st[1], st[2], st[3], c0))
            exact.append(c0 < 1e-6 * sigma2)
        vertex_first = cands4[0][4] <= cands4[1][4]
        vertex = tuple(xp.where(vertex_first, sub_starts[1][q], sub_starts[2][q]) for q in range(4))
        sub2 = Subset(xp, xp.logical_not(real4))
        if not sub2.empty:
            jobs.append(
                (
                    sub2.take_r(ys4),
                    sub2.take_r(ms4),
                    sub2.take(ins4),
                    tuple(sub2.take(v) for v in vertex),
                )
            )
    results = _lm_jobs(xp, g, jobs, w_max, MAX_ITER, tol)
    if not sub5.empty:
        res5 = results.pop(0)
        ux, uy, uz, w, cost = (
            sub5.put(a, b) for a, b in zip((ux, uy, uz, w, cost), res5, strict=True)
        )
    if not sub.empty:
        cands = [results.pop(0), *cands4]
        if not sub2.empty:
            res = results.pop(0)
            cands[1] = tuple(sub2.put(a, b) for a, b in zip(cands[1], res, strict=True))
        keys = [c[4] / sigma2 for c in cands]
        keys[1] = xp.where(exact[1] | xp.logical_not(real4), keys[1], 1e300)
        keys[2] = xp.where(exact[2], keys[2], 1e300)
        pick, _, alt = _choose(xp, cands, keys, True)
        ux = sub.put(ux, pick[0])
        uy = sub.put(uy, pick[1])
        uz = sub.put(uz, pick[2])
        w = sub.put(w, pick[3])
        cost = sub.put(cost, pick[4])
        wx = sub.put(wx, alt[0])
        wy = sub.put(wy, alt[1])
        wz = sub.put(wz, alt[2])
        wa = sub.put(wa, alt[3])

    # -- outliers: one NLOS receiver ------------------------------------------------------------
    mm = m
    nn = n
    if outliers:
        dof = n - 4.0
        chi2 = cost / sigma2
        thr_old = _chi2_threshold(xp, dof, g.s - 4)
        sub = Subset(xp, (n >= 5.0) & (chi2 > thr_old))
        if not sub.empty:
            ys = sub.take_r(y)
            ms = sub.take_r(m)
            ns = sub.take(n) - 1.0
            ins = 1.0 / ns
            st0 = (sub.take(ux), sub.take(uy), sub.take(uz), sub.take(w))
            c_old = sub.take(cost)
            thr_o = sub.take(thr_old)
            thr_n = _chi2_threshold(xp, ns - 4.0, g.s - 4)
            five = ns == 4.0
            cands = []
            keys = []
            removals = _solve_removals(xp, g, ys, ms, ins, st0, w_max, tol)
            for j in range(g.s):
                cj = removals[j]
                # delay of the removed receiver relative to the others' solution (NLOS > 0)
                r_all, _, _, _ = k.residuals(xp, g, ys, ms, 1.0 / (ns + 1.0), *cj[:4])
                key = xp.where(five, -r_all[j] / sigma_m, cj[4] / sigma2)
                # an emitter pinned on our own receiver sphere is an alias, not a fix
                key = xp.where(cj[3] >= w_max, key + 1e6, key)
                key = xp.where(ms[j] > 0.0, key, 1e300)
                cands.append(cj)
                keys.append(key)
            pick, best_j, alt = _choose(xp, cands, keys, xp.logical_not(five))
            chi2_new = pick[4] / sigma2
            accept = (five | (chi2_new <= thr_n) | (c_old / sigma2 - chi2_new > thr_o)) & (
                ms[0] * 0.0 + 1.0 > 0.0
            )
            ux = sub.put(ux, xp.where(accept, pick[0], st0[0]))
            uy = sub.put(uy, xp.where(accept, pick[1], st0[1]))
            uz = sub.put(uz, xp.where(accept, pick[2], st0[2]))
            w = sub.put(w, xp.where(accept, pick[3], st0[3]))
            cost = sub.put(cost, xp.where(accept, pick[4], c_old))
            nn = sub.put(n, xp.where(accept, ns, ns + 1.0))
            use_alt = accept & xp.logical_not(five)
            wx = sub.put(wx, xp.where(use_alt, alt[0], sub.take(wx)))
            wy = sub.put(wy, xp.where(use_alt, alt[1], sub.take(wy)))
            wz = sub.put(wz, xp.where(use_alt, alt[2], sub.take(wz)))
            wa = sub.put(wa, xp.where(use_alt, alt[3], sub.take(wa)))
            mm_l = list(m)
            for i in range(g.s):
                drop = accept & (best_j == float(i))
                mm_l[i] = sub.put(m[i], xp.where(drop, 0.0 * ms[i], ms[i]))
            mm = xp.stack_receivers(mm_l)
    return Row(ux, uy, uz, w, cost, mm, nn), wx, wy, wz, wa


def solve_default(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    *,
    sigma_s: float,
    max_range_m: float,
    range_valid_max_rel_std: float = 0.3,
    reject_outliers: bool = True,
) -> Solutions:
    """Solve N packets (validated inputs: see :func:`uwb_companion.solver.solve`).

    Every row runs the compiled per-row pipeline (:mod:`._compiled`), whatever N: bit-identical
    to :func:`solve_reference`, ~3 µs per row plus ~10 µs per call.
    """
    pos, cov, dirn, rng, rstd, astd, valid, ok, res, used, w_est, w_std = solve_rows(
        _c_array(arrivals_s),
        _c_array(receivers_m),
        # Python floats and bool whatever the caller passed: one compiled signature
        float(SPEED_OF_LIGHT_M_S * sigma_s),
        float(max_range_m),
        float(range_valid_max_rel_std),
        bool(reject_outliers),
    )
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


def _c_array(a: Float64Array) -> Float64Array:
    """``a`` as a C-contiguous, aligned, writeable float64 array: the one array type the
    kernel is compiled for (a read-only or unaligned array would be another numba type, and a
    compilation of several seconds in the middle of a flight)."""
    out = np.ascontiguousarray(a, dtype=np.float64)
    if not (out.flags.writeable and out.flags.aligned):
        out = out.copy()
    return out


def solve_reference(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    *,
    sigma_s: float,
    max_range_m: float,
    range_valid_max_rel_std: float = 0.3,
    reject_outliers: bool = True,
) -> Solutions:
    """The Python implementation of :func:`solve_default` (the same results to the bit).

    The readable form of the algorithm, which the compiled kernel transcribes and the tests
    check it against: one row at a time in Python floats up to ``SCALAR_ROWS`` rows, as
    ``(s, N)`` numpy columns beyond. Not used in the pipeline (~100 µs per row alone,
    ~5 µs per row in large batches).
    """
    c = SPEED_OF_LIGHT_M_S
    n_rows = arrivals_s.shape[0]
    g = geometry_for(receivers_m)
    # the emitter is outside our receiver sphere: no interior aliases
    w_max = 1.0 / max(MIN_RANGE_M, math.sqrt(max(g.b)))
    w_min = 1.0 / max_range_m
    sigma_m = c * sigma_s
    if n_rows <= SCALAR_ROWS:
        # the one-packet path: Python floats from the start (the same operations as the
        # batched preparation below, element by element)
        rows_l: list[int] = []
        used_l: list[int] = []
        results: list[tuple[V, ...]] = []
        for r, vals in enumerate(arrivals_s.tolist()):
            fin = [math.isfinite(v) for v in vals]
            k_used = sum(fin)
            used_l.append(k_used)
            if k_used < 4:
                continue
            t_ref = min(v for v, f in zip(vals, fin, strict=True) if f)
            yr = [(v - t_ref) * c if f else 0.0 for v, f in zip(vals, fin, strict=True)]
            mr = [1.0 if f else 0.0 for f in fin]
            results.append(
                _finish(
                    ScalarOps,
                    g,
                    yr,
                    mr,
                    float(k_used),
                    sigma_m,
                    w_max,
                    w_min,
                    reject_outliers,
                    range_valid_max_rel_std,
                )
            )
            rows_l.append(r)
        return _build_small(n_rows, rows_l, results, used_l, max_range_m, range_valid_max_rel_std)
    finite = np.isfinite(arrivals_s)
    used = finite.sum(axis=1)
    good = used >= 4
    rows = np.flatnonzero(good)

    table: Float64Array | None = None
    if rows.size:
        sub_t = arrivals_s[rows]
        sub_f = finite[rows]
        t_ref = np.min(np.where(sub_f, sub_t, np.inf), axis=1)
        ymat = np.where(sub_f, (sub_t - t_ref[:, None]) * c, 0.0)
        mmat = sub_f.astype(np.float64)
        nvec = mmat.sum(axis=1)
        if rows.size <= SCALAR_ROWS:  # few good rows in a bigger batch: one by one
            table = np.array(
                [
                    _finish(
                        ScalarOps,
                        g,
                        ymat[r].tolist(),
                        mmat[r].tolist(),
                        float(nvec[r]),
                        sigma_m,
                        w_max,
                        w_min,
                        reject_outliers,
                        range_valid_max_rel_std,
                    )
                    for r in range(rows.size)
                ],
                dtype=np.float64,
            )
            return build_solutions(
                n_rows, rows, table, used, max_range_m=max_range_m, rel_std=range_valid_max_rel_std
            )
        # receivers as rows: (s, N) arrays, one numpy call per step for all receivers;
        # very large batches go in chunks (bounded memory; rows are independent)
        parts = []
        for c0 in range(0, rows.size, CHUNK_ROWS):
            sl = slice(c0, min(rows.size, c0 + CHUNK_ROWS))
            res_arr = _finish(
                ArrayOps,
                g,
                np.ascontiguousarray(ymat[sl].T),
                np.ascontiguousarray(mmat[sl].T),
                nvec[sl],
                sigma_m,
                w_max,
                w_min,
                reject_outliers,
                range_valid_max_rel_std,
            )
            n_sl = sl.stop - sl.start
            parts.append(np.stack([np.broadcast_to(v, (n_sl,)) for v in res_arr], axis=1))
        table = parts[0] if len(parts) == 1 else np.concatenate(parts)
    return build_solutions(
        n_rows, rows, table, used, max_range_m=max_range_m, rel_std=range_valid_max_rel_std
    )


_COV_INDEX: Final = np.array([[8, 9, 10], [9, 11, 12], [10, 12, 13]])


def _build_small(
    n_rows: int,
    rows: list[int],
    results: list[tuple[V, ...]],
    used: list[int],
    max_range_m: float,
    rel_std: float,
) -> Solutions:
    """:func:`build_solutions` for a few rows of Python floats, without numpy's per-call cost
    (the same values: the same float operations, element by element)."""
    c = SPEED_OF_LIGHT_M_S
    nan16 = (math.nan,) * 16
    full: list[tuple[V, ...]] = []
    ok_l: list[bool] = []
    used_out = list(used)
    by_row = dict(zip(rows, results, strict=True))
    for i in range(n_rows):
        t = by_row.get(i)
        ok = False
        if t is not None:
            used_out[i] = int(t[7])
            ok = (
                math.isfinite(t[0])
                and math.isfinite(t[1])
                and math.isfinite(t[2])
                and math.isfinite(t[3])
                and t[3] > 0.0
            )
        full.append(t if ok and t is not None else nan16)
        ok_l.append(ok)
    rng_l = [v[3] for v in full]
    rstd_l = [v[4] for v in full]
    return Solutions(
        position_m=np.array(
            [(v[0] * v[3], v[1] * v[3], v[2] * v[3]) for v in full], dtype=np.float64
        ).reshape(n_rows, 3),
        covariance_m2=np.array(
            [((v[8], v[9], v[10]), (v[9], v[11], v[12]), (v[10], v[12], v[13])) for v in full],
            dtype=np.float64,
        ).reshape(n_rows, 3, 3),
        direction=np.array([v[0:3] for v in full], dtype=np.float64).reshape(n_rows, 3),
        range_m=np.array(rng_l, dtype=np.float64),
        range_std_m=np.array(rstd_l, dtype=np.float64),
        angle_std_rad=np.array([v[5] for v in full], dtype=np.float64),
        range_valid=np.array(
            [
                ok and r < max_range_m and sd < rel_std * r
                for ok, r, sd in zip(ok_l, rng_l, rstd_l, strict=True)
            ],
            dtype=bool,
        ),
        ok=np.array(ok_l, dtype=bool),
        residual_s=np.array([math.sqrt(v[6] / v[7]) / c for v in full], dtype=np.float64),
        receivers_used=np.array(used_out, dtype=np.int64),
        inverse_range_per_m=np.array([v[14] for v in full], dtype=np.float64),
        inverse_range_std_per_m=np.array([v[15] for v in full], dtype=np.float64),
    )


def build_solutions(
    n_rows: int,
    rows: IntArray,
    table: Float64Array | None,
    used: IntArray,
    *,
    max_range_m: float,
    rel_std: float,
    ok_rows: BoolArray | None = None,
) -> Solutions:
    """Scatter a per-row table (R, 16) = (ux, uy, uz, r, r_std, a_std, cost_m2, n, C×6,
    inverse range, its std) for the input rows ``rows`` into Solutions (a table of 14
    columns: no inverse range, NaN).

    Rows not in ``rows`` (or with ``ok_rows`` false) get ``ok = False`` and NaN fields.
    """
    full = np.full((n_rows, 16), np.nan)
    out_used: IntArray = np.asarray(used, dtype=np.int64).copy()
    out_ok: BoolArray = np.zeros(n_rows, dtype=bool)
    if table is not None and rows.size:
        ok = np.isfinite(table[:, :4]).all(axis=1) & (table[:, 3] > 0.0)
        if ok_rows is not None:
            ok &= ok_rows
        keep = rows[ok]
        full[keep, : table.shape[1]] = table[ok]
        out_used[rows] = table[:, 7].astype(np.int64)
        out_ok[keep] = True
    out_dir = full[:, 0:3].copy()
    out_rng = full[:, 3].copy()
    out_rstd = full[:, 4].copy()
    out_astd = full[:, 5].copy()
    out_res = np.sqrt(full[:, 6] / full[:, 7]) / SPEED_OF_LIGHT_M_S
    out_pos = out_dir * out_rng[:, None]
    out_cov = full[:, _COV_INDEX]
    with np.errstate(invalid="ignore"):
        valid: BoolArray = out_ok & (out_rng < max_range_m) & (out_rstd < rel_std * out_rng)
    return Solutions(
        position_m=out_pos,
        covariance_m2=out_cov,
        direction=out_dir,
        range_m=out_rng,
        range_std_m=out_rstd,
        angle_std_rad=out_astd,
        range_valid=valid,
        ok=out_ok,
        residual_s=out_res,
        receivers_used=out_used,
        inverse_range_per_m=full[:, 14].copy(),
        inverse_range_std_per_m=full[:, 15].copy(),
    )


def _finish(
    xp: Ops,
    g: Geometry,
    y: VL,
    m: VL,
    n: V,
    sigma_m: float,
    w_max: float,
    w_min: float,
    outliers: bool,
    rel_std: float,
) -> tuple[V, ...]:
    """Pipeline + covariance mapped to position: (ux, uy, uz, r, r_std, a_std, cost, n, C×6)."""
    st, ax, ay, az, aw = _pipeline(xp, g, y, m, n, sigma_m, w_max, outliers)
    base = _describe_base(xp, g, y, st, sigma_m, w_min)
    out = describe(xp, g, y, st, sigma_m, w_min, (ax, ay, az, aw), base)
    # near-field aliases: where the range looks observable, is a far solution just as good?
    # (bounded LM with the range at least twice ours, from the plane wave; no alt yet)
    r, r_std = out[3], out[4]
    sub = Subset(xp, (r_std < rel_std * r) & (aw == 0.0))
    if sub.empty:
        return out
    ys = sub.take_r(y)
    ms = sub.take_r(st.m)
    ins = 1.0 / sub.take(st.n)
    w_cap = 0.5 * sub.take(st.w)
    pw = k.plane_wave(xp, g, ys, ms, ins, w_max)
    far = k.levenberg_marquardt(
        xp,
        g,
        ys,
        ms,
        ins,
        (pw[0], pw[1], pw[2], 0.0 * w_cap),
        w_cap,
        MAX_ITER,
        LM_TOLERANCE * sigma_m * sigma_m,
    )
    alias = far[4] <= sub.take(st.cost) + CONSISTENT_SIGMA2 * sigma_m * sigma_m
    ax = sub.put(ax, xp.where(alias, far[0], sub.take(ax)))
    ay = sub.put(ay, xp.where(alias, far[1], sub.take(ay)))
    az = sub.put(az, xp.where(alias, far[2], sub.take(az)))
    aw = sub.put(aw, xp.where(alias, far[3] + 1.0, sub.take(aw)))
    return describe(xp, g, y, st, sigma_m, w_min, (ax, ay, az, aw), base)


def _describe_base(
    xp: Ops, g: Geometry, y: VL, st: Row, sigma_m: float, w_min: float
) -> tuple[V, ...]:
    """The covariance part of :func:`describe`, before any widening:
    (r, c11, c12, c13, c22, c23, c33, r_var, a_var, w_est, w_var)."""
    t11, t12, t13, t22, t23, t33, basis, dw = _covariance(xp, g, y, st, sigma_m)
    e1x, e1y, e1z, e2x, e2y, e2z = basis
    we = xp.where(st.w > w_min, st.w, w_min)
    r = 1.0 / we
    # columns of ∂x/∂θ: r e1, r e2, -r² u
    ja = (r * e1x, r * e1y, r * e1z)
    jb = (r * e2x, r * e2y, r * e2z)
    r2 = r * r
    jc = (-r2 * st.ux, -r2 * st.uy, -r2 * st.uz)

    def cov(p: int, q: int) -> V:
        return (
            ja[p] * (t11 * ja[q] + t12 * jb[q] + t13 * jc[q])
            + jb[p] * (t12 * ja[q] + t22 * jb[q] + t23 * jc[q])
            + jc[p] * (t13 * ja[q] + t23 * jb[q] + t33 * jc[q])
        )

    c11, c12, c13, c22, c23, c33 = cov(0, 0), cov(0, 1), cov(0, 2), cov(1, 1), cov(1, 2), cov(2, 2)
    r_var = r2 * r2 * t33
    a_var = 0.5 * (t11 + t22)
    return r, c11, c12, c13, c22, c23, c33, r_var, a_var, st.w + dw, t33


def describe(
    xp: Ops,
    g: Geometry,
    y: VL,
    st: Row,
    sigma_m: float,
    w_min: float,
    alt: tuple[V, V, V, V] | None = None,
    base: tuple[V, ...] | None = None,
) -> tuple[V, ...]:
    """Covariance at a solution, mapped to position, widened by ``alt`` = (u, w + 1) if any.

    ``base``: :func:`_describe_base` of the same solution, if already computed.
    """
    if base is None:
        base = _describe_base(xp, g, y, st, sigma_m, w_min)
    r, c11, c12, c13, c22, c23, c33, r_var, a_var, w_est, w_var = base
    if alt is not None:
        c11, c12, c13, c22, c23, c33, r_var, a_var, w_var = _widen(
            xp, st, r, (c11, c12, c13, c22, c23, c33, r_var, a_var, w_var), alt, w_min
        )
    return (
        st.ux,
        st.uy,
        st.uz,
        r,
        xp.sqrt(r_var),
        xp.sqrt(a_var),
        st.cost,
        st.n,
        c11,
        c12,
        c13,
        c22,
        c23,
        c33,
        w_est,
        xp.sqrt(w_var),
    )


def _widen(
    xp: Ops,
    st: Row,
    r: V,
    cov: tuple[V, V, V, V, V, V, V, V, V],
    alt: tuple[V, V, V, V],
    w_min: float,
) -> tuple[V, V, V, V, V, V, V, V, V]:
    """Four receivers: widen (c11..c33, r_var, a_var, w_var) by the alternative consistent
    root ``alt`` = (u, w + 1) (an equal-weight mixture)."""
    c11, c12, c13, c22, c23, c33, r_var, a_var, w_var = cov
    ax, ay, az, aw = alt
    has_alt = aw > 0.0
    alt_w = aw - 1.0
    alt_we = xp.where(alt_w > w_min, alt_w, w_min)
    alt_r = 1.0 / alt_we
    # the alternative seen from the pick, in the pick's (direction, range) terms: the angular
    # offset at the reported range plus the range offset, so the widened covariance around the
    # reported position covers the alternative's direction (direction NEES stays honest)
    cos_a = ax * st.ux + ay * st.uy + az * st.uz
    dr = xp.where(has_alt, alt_r - r, 0.0 * r)
    dx = xp.where(has_alt, r * (ax - cos_a * st.ux) + dr * st.ux, 0.0 * r)
    dy = xp.where(has_alt, r * (ay - cos_a * st.uy) + dr * st.uy, 0.0 * r)
    dz = xp.where(has_alt, r * (az - cos_a * st.uz) + dr * st.uz, 0.0 * r)
    ddx, ddy, ddz = ax - st.ux, ay - st.uy, az - st.uz
    dang2 = xp.where(has_alt, ddx * ddx + ddy * ddy + ddz * ddz, 0.0 * r)
    c11 = c11 + 0.5 * dx * dx
    c12 = c12 + 0.5 * dx * dy
    c13 = c13 + 0.5 * dx * dz
    c22 = c22 + 0.5 * dy * dy
    c23 = c23 + 0.5 * dy * dz
    c33 = c33 + 0.5 * dz * dz
    r_var = r_var + 0.5 * dr * dr
    a_var = a_var + 0.25 * dang2
    dw = xp.where(has_alt, alt_w - st.w, 0.0 * r)
    w_var = w_var + 0.5 * dw * dw
    return c11, c12, c13, c22, c23, c33, r_var, a_var, w_var
