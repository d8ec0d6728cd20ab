"""The default TDoA solver (numba, one compiled function per row): the method's only source.

Stage: pure core, behind :func:`uwb_companion.solver.solve` (``method="default"``, through
:mod:`uwb_companion.solver.default`). :func:`solve_rows` takes arrivals ``(N, s)`` and returns
every field of :class:`~uwb_companion.model.Solutions`; :func:`describe_rows` gives the same
fields for solutions found elsewhere (the Nelder-Mead baseline). Each row runs the same code
on its own (no batch-level state), so a row's result cannot depend on the batch it is in or
its position there (the replay golden test relies on it). The tests run this same code
interpreted (``NUMBA_DISABLE_JIT=1``) and hold it against the independent textbook solver
:mod:`uwb_companion.solver.reference` to a tolerance.

Model (lengths in metres, ``y_i = c·t_i``). The emitter is at ``x = u / w`` (unit direction
``u``, inverse range ``w``) in body FRD; receiver ``i`` at ``p_i`` hears it at

    y_i = k + |x - p_i| = k' + f_i(u, w),     f_i = (S_i - 1) / w = (w b_i - 2 a_i) / (S_i + 1)
    a_i = u·p_i,  b_i = |p_i|²,  S_i = sqrt(1 - 2 w a_i + w² b_i) = |u - w p_i|       (1)

with the unknown emission time in ``k'``. ``f_i`` is smooth through ``w = 0`` (the plane wave,
``f_i = -a_i``), so a range the data do not determine never breaks the direction. ``k'`` is
removed by centring over the receivers used (the projection ``P``): the residual of a row is
``r = P(y - f)``, its information over (two tangent-plane direction steps δ1, δ2, w) is
``Jᵀ P J / (c σ_s)²`` with

    ∂f_i/∂a_i = -1 / S_i,   ∂f_i/∂w = (b_i + a_i f_i) / (S_i (S_i + 1))                    (2)

Per packet (``n`` receivers heard; ``n < 4``: ``ok = False``):

1. **Starts.** A plane-wave least-squares direction with a linear inverse-range guess from the
   wavefront curvature (receivers heard in one plane: the in-plane part from their spread's
   pseudo-inverse, the normal part from ``|u| = 1``), and the two closed-form (Chan-style)
   roots. ``n ≥ 5``: LM from the
   cheapest (where that, from a root, is pinned on the receivers' sphere: LM from the plane
   wave too, taken if it fits as well); if its χ² is above half the outlier test's threshold
   (a wrong basin: inside the hull, the near field), LM again from the best point of a
   **range scan** along the plane-wave direction (and its opposite, within the array), the
   better one kept.
2. **Bounded Levenberg-Marquardt** on (δ1, δ2, w), Nielsen's damping; ``w ∈ [0, 1/MIN_RANGE_M]``
   (any geometry: outside, near and inside the receivers' hull, room-size fixed arrays); at a
   bound the direction steps alone.
3. **Four receivers** (exactly determined: two roots). Candidates: the refined plane-wave
   start, each real closed-form root that fits exactly, without real roots the refined better
   vertex candidate (and, where that fits poorly, the refined range-scan start). Candidates
   within χ² 4 of the best are *consistent*; the farthest consistent one wins, and the
   consistent one most unlike it widens the covariance (6): the row says it is ambiguous.
4. **NLOS outlier** (``n ≥ 5``). If χ² fails the test at p = 0.001, every single-receiver
   removal is solved again; ``n ≥ 6``: ranked by χ², the farthest consistent one wins (the
   most unlike consistent one widens); ``n = 5``: the removed receiver most *delayed*
   relative to the others' solution. Kept if its χ² passes or improves by more than the
   threshold.
5. **Near-field aliases.** Where the range looks observable, a bounded LM looks for a
   solution at least twice as far; if it fits as well (Δχ² ≤ 4) it widens the covariance, so
   an ambiguous range is not reported as valid; with at most five receivers also up to Δχ²
   25, weighed by its likelihood (far emitters reported near: the NEES tail).
6. **Covariance** (:func:`_describe_base`, :func:`_describe`): the exact inverse of the
   information as a sum of PSD terms over (δ1, δ2, w) (four receivers: the inverse range's
   spread in the coupling under the range prior, :func:`_prior_spread`), mapped to
   (δ1, δ2, r), widened by an alternative as an equal-weight mixture, the range variance
   bounded by the prior ``[0, max_range_m]`` (std ≤ max_range_m / 2) without touching the
   angular block; position ``Σ = J C Jᵀ``; ``angle_std_rad`` = the angular block's largest
   axis.

Only IEEE-754 ``+ - * /`` and ``sqrt`` (with ``exp``, ``log``, ``erfc`` in the spreads; no
fast-math), sums over receivers in receiver order. Per-receiver values live in rows of small
scratch arrays allocated once per call; the
receiver positions are the rows of ``geo`` (4, s): x, y, z and ``b = |p|²``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Final, TypeVar

import numpy as np

from uwb_companion._jit import jit_numpy_errors
from uwb_companion.model import BoolArray, Float64Array, IntArray
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

__all__ = ["describe_rows", "solve_rows", "warm_up"]

# -- constants of the default method ---------------------------------------------------------
# Defined here, not imported: numba bakes globals into the cached machine code and invalidates
# its cache only when this file changes.
TINY: Final = 1e-300
_S2_MIN: Final = 1e-12  # S² floor: the emitter sitting on a receiver

MIN_RANGE_M: Final = 0.02
"""The nearest an emitter may be to the frame's origin (the inverse range's upper bound)."""
MAX_ITER: Final = 40
"""LM iteration cap (most packets stop after 1-3 steps)."""
MAX_ITER_RESOLVE: Final = 20
"""LM cap of the re-solves of the outlier test (``n`` of them for a failing packet): bounds
the cost of a garbage arrival set (15-30 µs compiled)."""
LM_TOLERANCE: Final = 1e-2
"""LM stops when a step gains less than this fraction of σ² of cost."""
# χ²(p = 0.001) by degrees of freedom (n - 4); beyond the table the outlier test is off
CHI2_999: Final = (
    0.0,
    10.828,
    13.816,
    16.266,
    18.467,
    20.515,
    22.458,
    24.322,
    26.124,
    27.877,
    29.588,
    31.264,
    32.909,
    34.528,
    36.123,
    37.697,
    39.252,
)  # scipy.stats.chi2.ppf(0.999, dof), dof = 0..16 (up to 20 receivers)
SCAN_FRACTIONS: Final = (0.1, 0.2, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0, 3.0, 5.0, 10.0)
"""The range scan's points, in units of the array's extent (the farthest receiver from the
body origin); the opposite direction is scanned up to ``SCAN_BACK_MAX`` of it."""
SCAN_BACK_MAX: Final = 1.0
SCAN_CHI2_FOUR: Final = 4.0
"""Four receivers without real roots: the scan runs where the best candidate's χ² is above
this (the exact solutions fit to rounding; a χ² of a few is the noise near a fold, where the
scan finds nothing better: measured, 1 and 16 give the same accuracy inside and out)."""
SCAN_CHI2_FRACTION: Final = 0.5
"""The range scan runs where the first fit's χ² is above this fraction of the outlier test's
threshold (p = 0.001): a fit that good is in the right basin."""
EXTERIOR_PRIOR_MAX_M: Final = 1.5
"""Arrays whose farthest receiver is at most this far from the origin are on a drone: the
emitter is outside them unless the data clearly say otherwise (the exterior prior: the
exterior fit first, the farthest consistent solution wins). Larger arrays are fixed around
the emitter (a room): the best fit wins."""
FIXED_REJECT_MIN_RECEIVERS: Final = 7.0
"""A fixed array (no exterior prior) rejects an NLOS receiver only with this many heard."""
COPLANAR_REL: Final = 1e-6
"""Four receivers are in one plane where the smallest axis of their spread (variance) is
below this fraction of the largest: the mirror image is then an alternative."""
CONSISTENT_SIGMA2: Final = 4.0
"""Candidates whose χ² is within this of the best are *consistent* (the two-root and
outlier rules)."""
ALTERNATIVE_SIGMA2_FOUR: Final = 25.0
"""Four receivers: a candidate within this χ² of the best widens the covariance, weighted by
its posterior weight under the range prior (:func:`_alternative_weight`)."""
ALIAS_SIGMA2: Final = 25.0
"""Step 5, rows fitted with at most five receivers: a far near-field alias within this χ² of
the reported solution widens the covariance, weighed by its likelihood beyond
CONSISTENT_SIGMA2 (:func:`_alias_weight`); six or more: within CONSISTENT_SIGMA2 only."""
PRIOR_INTERVALS: Final = 6
"""Simpson's rule of the four-receiver posterior spread of the inverse range under the range
prior (:func:`_prior_spread`): ``2 ×`` this many steps over ``±PRIOR_SIGMAS σ_w``."""
PRIOR_SIGMAS: Final = 7.0

_C: Final = SPEED_OF_LIGHT_M_S
_CHI2_999: Final = np.array(CHI2_999)
_SCAN: Final = np.array(SCAN_FRACTIONS)
_SQRT_HALF: Final = math.sqrt(0.5)
_SQRT_HALF_PI: Final = math.sqrt(0.5 * math.pi)
# table slot of position covariance entry (a, b), a <= b (row-major 3×3 index)
_COV_SLOT: Final = np.array([8, 9, 10, 0, 11, 12, 0, 0, 13])
F = TypeVar("F", bound=Callable[..., object])


def jit(fn: F) -> F:
    """``uwb_companion._jit.jit_numpy_errors`` (njit, on-disk cache, no GIL, numpy's errors).

    numba's default error model raises ``ZeroDivisionError`` for ``x / 0.0`` (as Python
    floats do); garbage rows (arrival times so large that their squares overflow) reach such
    divisions, and a bad row must never raise. ``error_model="numpy"`` gives IEEE-754 results
    (``±inf``, NaN), and such a row comes out
    ``ok = False``. Same flags otherwise (no fast-math: the arithmetic stays exact IEEE).
    """
    return jit_numpy_errors(fn)


# scratch rows of the (_NW, s) work array
_R, _SS, _AA, _TR, _TSS, _TAA, _J1, _J2, _J3, _Z, _MJ, _MF, _FF, _TFF = range(14)
_NW: Final = 14


@jit
def _cofactors(
    a11: float, a12: float, a13: float, a22: float, a23: float, a33: float
) -> tuple[float, float, float, float, float, float]:
    """The cofactors of a symmetric 3×3 (its adjugate: 11, 12, 13, 22, 23, 33); the
    determinant is ``a11 c11 + a12 c12 + a13 c13``."""
    return (
        a22 * a33 - a23 * a23,
        a13 * a23 - a12 * a33,
        a12 * a23 - a13 * a22,
        a11 * a33 - a13 * a13,
        a12 * a13 - a11 * a23,
        a11 * a22 - a12 * a12,
    )


@jit
def _adjugate_normal(
    c11: float, c12: float, c13: float, c22: float, c23: float, c33: float, nn_floor: float
) -> tuple[float, float, float]:
    """The unit normal of a rank-two spread from its cofactors: ``adj(A) = λ1 λ2 n nᵀ``, so
    its largest column (by the diagonal) is ∝ n; normalised by its length plus ``nn_floor``."""
    if c11 >= c22 and c11 >= c33:
        nx, ny, nz = c11, c12, c13
    elif c22 >= c33:
        nx, ny, nz = c12, c22, c23
    else:
        nx, ny, nz = c13, c23, c33
    nn = math.sqrt(nx * nx + ny * ny + nz * nz) + nn_floor
    return nx / nn, ny / nn, nz / nn


@jit
def _sym3_inverse(
    a11: float, a12: float, a13: float, a22: float, a23: float, a33: float
) -> tuple[float, float, float, float, float, float]:
    c11, c12, c13, c22, c23, c33 = _cofactors(a11, a12, a13, a22, a23, a33)
    det = a11 * c11 + a12 * c12 + a13 * c13
    scale = a11 + a22 + a33
    floor = scale * scale * scale * 1e-24 + TINY
    det = det if det > floor else floor
    return c11 / det, c12 / det, c13 / det, c22 / det, c23 / det, c33 / det


@jit
def _tangent_basis(
    ux: float, uy: float, uz: float
) -> tuple[float, float, float, float, float, float]:
    near_pole = abs(uz) > 0.9
    ax = 0.0 * ux if near_pole else uy
    ay = uz if near_pole else -ux
    az = -uy if near_pole else 0.0 * ux
    n = math.sqrt(ax * ax + ay * ay + az * az)
    e1x, e1y, e1z = ax / n, ay / n, az / n
    e2x = uy * e1z - uz * e1y
    e2y = uz * e1x - ux * e1z
    e2z = ux * e1y - uy * e1x
    return e1x, e1y, e1z, e2x, e2y, e2z


@jit
def _plane_wave(
    geo: Float64Array, y: Float64Array, m: Float64Array, inv_n: float, w_max: float
) -> tuple[float, float, float, float]:
    ux, uy, uz, w, _, _, _, _, _, _ = _plane_wave_spread(geo, y, m, inv_n, w_max)
    return ux, uy, uz, w


@jit
def _plane_wave_spread(
    geo: Float64Array, y: Float64Array, m: Float64Array, inv_n: float, w_max: float
) -> tuple[float, float, float, float, float, float, float, float, float, float]:
    """The plane-wave start (ux, uy, uz, w) and the inverse of the receivers' centred spread
    (i11, i12, i13, i22, i23, i33), which :func:`_chan_roots` needs too."""
    s = geo.shape[1]
    px, py, pz, pb = geo[0], geo[1], geo[2], geo[3]
    mx = my = mz = my_ = 0.0 * inv_n
    for i in range(s):
        mx = mx + m[i] * px[i]
        my = my + m[i] * py[i]
        mz = mz + m[i] * pz[i]
        my_ = my_ + m[i] * y[i]
    mx, my, mz, my_ = mx * inv_n, my * inv_n, mz * inv_n, my_ * inv_n
    a11 = a12 = a13 = a22 = a23 = a33 = g1 = g2 = g3 = 0.0 * inv_n
    for i in range(s):
        cx = m[i] * (px[i] - mx)
        cy = m[i] * (py[i] - my)
        cz = m[i] * (pz[i] - mz)
        yc = m[i] * (y[i] - my_)
        a11 = a11 + cx * cx
        a12 = a12 + cx * cy
        a13 = a13 + cx * cz
        a22 = a22 + cy * cy
        a23 = a23 + cy * cz
        a33 = a33 + cz * cz
        g1 = g1 - cx * yc
        g2 = g2 - cy * yc
        g3 = g3 - cz * yc
    i11, i12, i13, i22, i23, i33 = _sym3_inverse(a11, a12, a13, a22, a23, a33)
    vx = i11 * g1 + i12 * g2 + i13 * g3
    vy = i12 * g1 + i22 * g2 + i23 * g3
    vz = i13 * g1 + i23 * g2 + i33 * g3
    # receivers in one plane (e.g. the octahedron's square, its poles missed): the spread is
    # singular and v above is garbage (it was (0, 0, 0): every start fell back to (1, 0, 0)).
    # g = A u there gives only the in-plane part of u, A⁺g = (tr A · g - A g) / (λ1 λ2)
    # (Cayley-Hamilton on the plane); the normal part follows from |u| = 1, its sign being
    # the mirror ambiguity that the covariance carries (_mirror). The normal n: a column of
    # adj(A) = λ1 λ2 n nᵀ.
    c11, c12, c13, c22, c23, c33 = _cofactors(a11, a12, a13, a22, a23, a33)
    pm = c11 + c22 + c33
    tr = a11 + a22 + a33
    det = a11 * c11 + a12 * c12 + a13 * c13
    if (pm > TINY) and (det <= COPLANAR_REL * tr * pm):
        nx, ny, nz = _adjugate_normal(c11, c12, c13, c22, c23, c33, TINY)
        vx = (tr * g1 - (a11 * g1 + a12 * g2 + a13 * g3)) / pm
        vy = (tr * g2 - (a12 * g1 + a22 * g2 + a23 * g3)) / pm
        vz = (tr * g3 - (a13 * g1 + a23 * g2 + a33 * g3)) / pm
        vd = vx * nx + vy * ny + vz * nz
        vx, vy, vz = vx - vd * nx, vy - vd * ny, vz - vd * nz
        vp2 = vx * vx + vy * vy + vz * vz
        h = math.sqrt(1.0 - vp2) if vp2 < 1.0 else 0.0 * vp2
        vx, vy, vz = vx + h * nx, vy + h * ny, vz + h * nz
    vn = math.sqrt(vx * vx + vy * vy + vz * vz)
    bad = vn < 1e-12
    vn = 1.0 if bad else vn
    ux = 1.0 if bad else vx / vn
    uy = 0.0 if bad else vy / vn
    uz = 0.0 if bad else vz / vn
    # curvature: e_i = y_c + a_c ≈ w q_c / 2 with q = b - a²
    ma = mq = 0.0 * inv_n
    for i in range(s):
        a = ux * px[i] + uy * py[i] + uz * pz[i]
        q = pb[i] - a * a
        ma = ma + m[i] * a
        mq = mq + m[i] * q
    ma, mq = ma * inv_n, mq * inv_n
    num = den = 0.0 * inv_n
    for i in range(s):
        a = ux * px[i] + uy * py[i] + uz * pz[i]
        q = pb[i] - a * a
        e = m[i] * ((y[i] - my_) + (a - ma))
        h = m[i] * (0.5 * (q - mq))
        num = num + e * h
        den = den + h * h
    w = num / (den + TINY)
    w = w if w > 0.0 else 0.0
    w = w if w < w_max else w_max
    return ux, uy, uz, w, i11, i12, i13, i22, i23, i33


@jit
def _residuals(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    inv_n: float,
    ux: float,
    uy: float,
    uz: float,
    w: float,
    r: Float64Array,
    ss: Float64Array,
    aa: Float64Array,
    ff: Float64Array,
    z: Float64Array,
) -> float:
    """Fills ``r``, ``ss``, ``aa`` and ``ff`` (``f_i``, eq. 1; ``z`` is scratch); returns
    the cost."""
    s = geo.shape[1]
    px, py, pz, pb = geo[0], geo[1], geo[2], geo[3]
    zbar = 0.0 * inv_n
    ww = w * w
    w2 = 2.0 * w
    for i in range(s):
        a = ux * px[i] + uy * py[i] + uz * pz[i]
        s2 = 1.0 - w2 * a + ww * pb[i]
        s2 = s2 if s2 > _S2_MIN else _S2_MIN
        si = math.sqrt(s2)
        f = (w * pb[i] - 2.0 * a) / (si + 1.0)
        zi = y[i] - f
        z[i] = zi
        ss[i] = si
        aa[i] = a
        ff[i] = f
        zbar = zbar + m[i] * zi
    zbar = zbar * inv_n
    cost = 0.0 * inv_n
    for i in range(s):
        ri = m[i] * (z[i] - zbar)
        r[i] = ri
        cost = cost + ri * ri
    return cost


@jit
def _cost(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    inv_n: float,
    ux: float,
    uy: float,
    uz: float,
    w: float,
    wk: Float64Array,
) -> float:
    return _residuals(
        geo, y, m, inv_n, ux, uy, uz, w, wk[_TR], wk[_TSS], wk[_TAA], wk[_TFF], wk[_Z]
    )


@jit
def _jacobian(
    geo: Float64Array,
    m: Float64Array,
    inv_n: float,
    e1x: float,
    e1y: float,
    e1z: float,
    e2x: float,
    e2y: float,
    e2z: float,
    ss: Float64Array,
    aa: Float64Array,
    ff: Float64Array,
    j1: Float64Array,
    j2: Float64Array,
    j3: Float64Array,
) -> None:
    s = geo.shape[1]
    px, py, pz, pb = geo[0], geo[1], geo[2], geo[3]
    b1 = b2 = b3 = 0.0 * inv_n
    for i in range(s):
        si = ss[i]
        a = aa[i]
        f = ff[i]  # as _residuals computed it at this point
        d1 = -(px[i] * e1x + py[i] * e1y + pz[i] * e1z) / si
        d2 = -(px[i] * e2x + py[i] * e2y + pz[i] * e2z) / si
        d3 = (pb[i] + a * f) / (si * (si + 1.0))
        j1[i] = d1
        j2[i] = d2
        j3[i] = d3
        b1 = b1 + m[i] * d1
        b2 = b2 + m[i] * d2
        b3 = b3 + m[i] * d3
    b1, b2, b3 = b1 * inv_n, b2 * inv_n, b3 * inv_n
    for i in range(s):
        j1[i] = m[i] * (j1[i] - b1)
        j2[i] = m[i] * (j2[i] - b2)
        j3[i] = m[i] * (j3[i] - b3)


@jit
def _normal_equations(
    j1: Float64Array, j2: Float64Array, j3: Float64Array, r: Float64Array, s: int
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """``JᵀJ`` (its upper triangle: 11, 12, 13, 22, 23, 33) and ``Jᵀr`` of the first ``s``
    rows of the Jacobian's columns ``j1, j2, j3`` (the two tangent-plane axes and the inverse
    range, :func:`_jacobian`) and the residuals ``r``: what the Levenberg-Marquardt steps and
    the covariance (:func:`_describe_base`) both solve with, summed in one order so that the
    two agree to the bit. A NaN in ``j1[0]`` makes every sum NaN (the row then fails)."""
    h11 = h12 = h13 = h22 = h23 = h33 = g1 = g2 = g3 = 0.0 * j1[0]
    for i in range(s):
        h11 = h11 + j1[i] * j1[i]
        h12 = h12 + j1[i] * j2[i]
        h13 = h13 + j1[i] * j3[i]
        h22 = h22 + j2[i] * j2[i]
        h23 = h23 + j2[i] * j3[i]
        h33 = h33 + j3[i] * j3[i]
        g1 = g1 + j1[i] * r[i]
        g2 = g2 + j2[i] * r[i]
        g3 = g3 + j3[i] * r[i]
    return h11, h12, h13, h22, h23, h33, g1, g2, g3


@jit
def _levenberg_marquardt(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    inv_n: float,
    ux: float,
    uy: float,
    uz: float,
    w: float,
    w_max: float,
    max_iter: int | np.int64,
    tol_m2: float,
    wk: Float64Array,
) -> tuple[float, float, float, float, float]:
    """Bounded LM (step 2) from (ux, uy, uz, w): (ux, uy, uz, w, cost). Stops once a step
    gains less than ``tol_m2`` (or after ``max_iter`` steps, or when λ runs away)."""
    s = geo.shape[1]
    r, ss, aa = wk[_R], wk[_SS], wk[_AA]
    tr, tss, taa = wk[_TR], wk[_TSS], wk[_TAA]
    j1, j2, j3, zs = wk[_J1], wk[_J2], wk[_J3], wk[_Z]
    ff, tff = wk[_FF], wk[_TFF]
    cost = _residuals(geo, y, m, inv_n, ux, uy, uz, w, r, ss, aa, ff, zs)
    lam = 1e-3
    nu = 2.0
    # after a rejected step the point, and so its basis, Jacobian and normal equations, are
    # unchanged: only λ moves (the same values as recomputing them, without the work)
    fresh = True
    e1x = e1y = e1z = e2x = e2y = e2z = 0.0 * cost
    h11 = h12 = h13 = h22 = h23 = h33 = g1 = g2 = g3 = 0.0 * cost
    for _ in range(max_iter):
        if fresh:
            e1x, e1y, e1z, e2x, e2y, e2z = _tangent_basis(ux, uy, uz)
            _jacobian(geo, m, inv_n, e1x, e1y, e1z, e2x, e2y, e2z, ss, aa, ff, j1, j2, j3)
            h11, h12, h13, h22, h23, h33, g1, g2, g3 = _normal_equations(j1, j2, j3, r, s)
        d11 = h11 + lam * (h11 + 1e-18)
        d22 = h22 + lam * (h22 + 1e-18)
        d33 = h33 + lam * (h33 + 1e-18)
        i11, i12, i13, i22, i23, i33 = _sym3_inverse(d11, h12, h13, d22, h23, d33)
        s1 = i11 * g1 + i12 * g2 + i13 * g3
        s2 = i12 * g1 + i22 * g2 + i23 * g3
        s3 = i13 * g1 + i23 * g2 + i33 * g3
        # active set: at a bound of w with the step pushing out, step the direction alone
        pinned = ((w <= 0.0) and (s3 < 0.0)) or ((w >= w_max) and (s3 > 0.0))
        det2 = d11 * d22 - h12 * h12
        det2 = det2 if det2 > TINY else TINY
        if pinned:
            s1 = (d22 * g1 - h12 * g2) / det2
            s2 = (d11 * g2 - h12 * g1) / det2
            s3 = 0.0 * s3
        tx = ux + s1 * e1x + s2 * e2x
        ty = uy + s1 * e1y + s2 * e2y
        tz = uz + s1 * e1z + s2 * e2z
        tn = math.sqrt(tx * tx + ty * ty + tz * tz)
        tx, ty, tz = tx / tn, ty / tn, tz / tn
        tw = w + s3
        tw = tw if tw > 0.0 else 0.0
        tw = tw if tw < w_max else w_max
        tcost = _residuals(geo, y, m, inv_n, tx, ty, tz, tw, tr, tss, taa, tff, zs)
        keep = tcost < cost
        gain = cost - tcost
        predicted = s1 * g1 + s2 * g2 + s3 * g3
        fresh = keep
        if keep:
            ux, uy, uz, w, cost = tx, ty, tz, tw, tcost
            for i in range(s):
                r[i] = tr[i]
                ss[i] = tss[i]
                aa[i] = taa[i]
                ff[i] = tff[i]
        # Nielsen's damping update from the gain ratio ρ = actual / predicted decrease
        pred2 = 2.0 * predicted - (
            s1 * (h11 * s1 + h12 * s2 + h13 * s3)
            + s2 * (h12 * s1 + h22 * s2 + h23 * s3)
            + s3 * (h13 * s1 + h23 * s2 + h33 * s3)
        )
        rho = gain / (pred2 if pred2 > TINY else TINY)
        rho = rho if rho < 1.0 else 1.0
        rho = rho if rho > 0.0 else 0.0
        t = 2.0 * rho - 1.0
        shrink = 1.0 - t * t * t
        shrink = shrink if shrink > 1.0 / 3.0 else 1.0 / 3.0
        if keep:
            lam = lam * shrink
            nu = 2.0 + 0.0 * nu
        else:
            lam = lam * nu
            nu = nu * 2.0
        lam = lam if lam > 1e-9 else 1e-9
        lam = lam if lam < 1e12 else 1e12
        nu = nu if nu < 1e6 else 1e6
        done = (
            (keep and (gain < tol_m2))
            or ((not keep) and (predicted < tol_m2))
            or (lam > 1e10)
            or (cost <= 0.0)
        )
        if done:
            break
    return ux, uy, uz, w, cost


@jit
def _chan_roots(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    inv_n: float,
    w_max: float,
    spread_inv: tuple[float, float, float, float, float, float],
) -> tuple[float, float, float, float, float, float, float, float, bool]:
    """The two closed-form candidates (ux, uy, uz, w) ×2 and ``real``
    (squared ranges are linear in ``(x, k, |x|² - k²)``: centring, then a quadratic in ``k``;
    ``real``: the quadratic has real roots). ``spread_inv``: the inverse of the receivers'
    centred spread, from :func:`_plane_wave_spread` (the same sums)."""
    s = geo.shape[1]
    px, py, pz, pb = geo[0], geo[1], geo[2], geo[3]
    mx = my = mz = ybar = c0 = 0.0 * inv_n
    for i in range(s):
        mx = mx + m[i] * px[i]
        my = my + m[i] * py[i]
        mz = mz + m[i] * pz[i]
        ybar = ybar + m[i] * y[i]
        c0 = c0 + m[i] * (pb[i] - y[i] * y[i])
    mx, my, mz, ybar, c0 = mx * inv_n, my * inv_n, mz * inv_n, ybar * inv_n, c0 * inv_n
    hx = hy = hz = gx = gy = gz = 0.0 * inv_n
    for i in range(s):
        cx = m[i] * (px[i] - mx)
        cy = m[i] * (py[i] - my)
        cz = m[i] * (pz[i] - mz)
        yc = m[i] * (y[i] - ybar)
        hc = m[i] * ((pb[i] - y[i] * y[i]) - c0)
        hx = hx + cx * hc
        hy = hy + cy * hc
        hz = hz + cz * hc
        gx = gx + cx * yc
        gy = gy + cy * yc
        gz = gz + cz * yc
    i11, i12, i13, i22, i23, i33 = spread_inv
    hx, hy, hz = 0.5 * hx, 0.5 * hy, 0.5 * hz
    alx = i11 * hx + i12 * hy + i13 * hz
    aly = i12 * hx + i22 * hy + i23 * hz
    alz = i13 * hx + i23 * hy + i33 * hz
    bex = i11 * gx + i12 * gy + i13 * gz
    bey = i12 * gx + i22 * gy + i23 * gz
    bez = i13 * gx + i23 * gy + i33 * gz
    qa = bex * bex + bey * bey + bez * bez - 1.0
    qb = (
        2.0 * (alx * bex + aly * bey + alz * bez)
        - 2.0 * (bex * mx + bey * my + bez * mz)
        + 2.0 * ybar
    )
    qc = alx * alx + aly * aly + alz * alz - 2.0 * (alx * mx + aly * my + alz * mz) + c0
    disc = qb * qb - 4.0 * qa * qc
    real = disc >= 0.0
    sq = math.sqrt(disc if real else 0.0)
    sgn = 1.0 if qb >= 0.0 else -1.0
    qq = -0.5 * (qb + sgn * sq)
    qq = qq if abs(qq) > 1e-300 else 1e-300
    qa_safe = qa if abs(qa) > 1e-12 else (1e-12 if qa >= 0.0 else -1e-12)
    k1 = qq / qa_safe
    k2 = qc / qq
    ux1, uy1, uz1, w1 = _chan_start(alx, aly, alz, bex, bey, bez, k1, w_max)
    ux2, uy2, uz2, w2 = _chan_start(alx, aly, alz, bex, bey, bez, k2, w_max)
    return ux1, uy1, uz1, w1, ux2, uy2, uz2, w2, real


@jit
def _chan_start(
    alx: float,
    aly: float,
    alz: float,
    bex: float,
    bey: float,
    bez: float,
    k: float,
    w_max: float,
) -> tuple[float, float, float, float]:
    x = alx + k * bex
    yy = aly + k * bey
    z = alz + k * bez
    nrm = math.sqrt(x * x + yy * yy + z * z)
    bad = nrm < 1e-9
    nrm = 1.0 if bad else nrm
    w = w_max if bad else 1.0 / nrm
    w = w if w < w_max else w_max
    return (1.0 if bad else x / nrm), (0.0 if bad else yy / nrm), (0.0 if bad else z / nrm), w


@jit
def _scan_start(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    inv_n: float,
    ux: float,
    uy: float,
    uz: float,
    scale_m: float,
    wk: Float64Array,
) -> tuple[float, float, float, float, float]:
    """A coarse range scan along the plane-wave direction ``u`` and its opposite: the cheapest
    of the points ``±u · f · scale_m`` (``f`` in ``SCAN_FRACTIONS``), as (ux, uy, uz, w, cost).
    Inside the receivers' hull and in the near field the wavefront is far from plane and the
    plane-wave start sits in the wrong basin; one of these points does not."""
    bx, by, bz, bw = ux, uy, uz, 1.0 / (SCAN_FRACTIONS[0] * scale_m)
    best = _cost(geo, y, m, inv_n, bx, by, bz, bw, wk)
    for k in range(_SCAN.shape[0]):
        wk_ = 1.0 / (_SCAN[k] * scale_m)
        c = _cost(geo, y, m, inv_n, ux, uy, uz, wk_, wk)
        if c < best:
            bx, by, bz, bw, best = ux, uy, uz, wk_, c
        if _SCAN[k] <= SCAN_BACK_MAX:
            c = _cost(geo, y, m, inv_n, -ux, -uy, -uz, wk_, wk)
            if c < best:
                bx, by, bz, bw, best = -ux, -uy, -uz, wk_, c
    return bx, by, bz, bw, best


@jit
def _refine_best_start(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    inv_n: float,
    w_out: float,
    w_full: float,
    scale_m: float,
    extra: tuple[float, float, float, float],
    use_extra: bool,
    max_iter: int | np.int64,
    tol: float,
    scan_above_m2: float,
    sigma2: float,
    farthest_first: bool,
    wk: Float64Array,
) -> tuple[float, float, float, float, float, float, float, float, float]:
    """Step 1-2 for ``n ≥ 5``: (ux, uy, uz, w, cost) and an alternative (ax, ay, az, aw + 1;
    ``aw = 0``: none).

    First outside the array: LM with ``w ≤ w_out`` from the lowest-cost start among the plane
    wave, the two roots (and ``extra``); if that solution is pinned on the bound (the
    receivers' sphere) from a root, LM from the plane wave too, taken where it is not pinned
    and fits within CONSISTENT_SIGMA2. If the solution is still pinned on the bound
    or its cost is above ``scan_above_m2`` (a wrong basin), the whole
    domain ``w ≤ w_full``: LM from the best point of the range scan and from the first
    solution; the better of the two is taken only if it fits clearly better (Δχ² >
    CONSISTENT_SIGMA2), else it is the alternative (the farthest consistent solution wins, as
    with four receivers: our neighbours are outside our array more often than in it)."""
    bx, by, bz, bw, i11, i12, i13, i22, i23, i33 = _plane_wave_spread(geo, y, m, inv_n, w_out)
    px, py, pz, pw = bx, by, bz, bw
    x1, y1, z1, w1, x2, y2, z2, w2, _ = _chan_roots(
        geo, y, m, inv_n, w_out, (i11, i12, i13, i22, i23, i33)
    )
    best_cost = _cost(geo, y, m, inv_n, bx, by, bz, bw, wk)
    c = _cost(geo, y, m, inv_n, x1, y1, z1, w1, wk)
    if c < best_cost:
        bx, by, bz, bw, best_cost = x1, y1, z1, w1, c
    c = _cost(geo, y, m, inv_n, x2, y2, z2, w2, wk)
    if c < best_cost:
        bx, by, bz, bw, best_cost = x2, y2, z2, w2, c
    if use_extra:
        c = _cost(geo, y, m, inv_n, extra[0], extra[1], extra[2], extra[3], wk)
        if c < best_cost:
            bx, by, bz, bw, best_cost = extra[0], extra[1], extra[2], extra[3], c
    # a root may lead onto the receivers' sphere (an alias): then the far field from the plane
    # wave, taken if it fits as well (the farthest consistent solution wins); six receivers
    # with one missed (the octahedron's square pyramid) were left on the sphere on 0.4 % of
    # 2-10 m rows, their direction 6-10° off. One LM call site for both: a second one made
    # every row 2-5 % slower (code size; same-process A/B, noisy)
    from_root = not (bx == px and by == py and bz == pz and bw == pw)
    res = (bx, by, bz, bw, 0.0 * bw)
    pinned = False
    attempts = 1
    k = 0
    while k < attempts:
        fit = _levenberg_marquardt(geo, y, m, inv_n, bx, by, bz, bw, w_out, max_iter, tol, wk)
        fit_pinned = (fit[3] >= w_out) and (w_out < w_full)
        if k == 0:
            res = fit
            pinned = fit_pinned
            if pinned and from_root:
                attempts = 2
                bx, by, bz, bw = px, py, pz, pw
        elif (not fit_pinned) and (fit[4] <= res[4] + CONSISTENT_SIGMA2 * sigma2):
            res = fit
            pinned = False
        k += 1
    zero = 0.0 * res[4]
    if (not pinned) and (res[4] <= scan_above_m2):
        return res[0], res[1], res[2], res[3], res[4], zero, zero, zero, zero
    # the whole domain: inside the hull, the near field
    inner = _levenberg_marquardt(
        geo, y, m, inv_n, res[0], res[1], res[2], res[3], w_full, max_iter, tol, wk
    )
    sx, sy, sz, sw, c = _scan_start(geo, y, m, inv_n, px, py, pz, scale_m, wk)
    if c < inner[4]:
        scan = _levenberg_marquardt(geo, y, m, inv_n, sx, sy, sz, sw, w_full, max_iter, tol, wk)
        if scan[4] < inner[4]:
            inner = scan
    if (not farthest_first) and (inner[4] < res[4]):
        # no exterior prior (a fixed array around the emitter): the better fit wins
        if inner[4] >= res[4] - CONSISTENT_SIGMA2 * sigma2:
            return (
                inner[0],
                inner[1],
                inner[2],
                inner[3],
                inner[4],
                res[0],
                res[1],
                res[2],
                res[3] + 1.0,
            )
        return inner[0], inner[1], inner[2], inner[3], inner[4], zero, zero, zero, zero
    if inner[4] < res[4] - CONSISTENT_SIGMA2 * sigma2:
        return inner[0], inner[1], inner[2], inner[3], inner[4], zero, zero, zero, zero
    if inner[4] <= res[4] + CONSISTENT_SIGMA2 * sigma2:
        return res[0], res[1], res[2], res[3], res[4], inner[0], inner[1], inner[2], inner[3] + 1.0
    return res[0], res[1], res[2], res[3], res[4], zero, zero, zero, zero


@jit
def _chi2_threshold(dof: float, g_max_dof: int) -> float:
    t = 0.0 * dof + 1e300
    for d in range(1, min(_CHI2_999.shape[0], g_max_dof + 1)):
        t = _CHI2_999[d] if dof == float(d) else t
    return t


@jit
def _choose(
    cands: Float64Array, keys: Float64Array, farthest: bool, alt_sigma2: float
) -> tuple[int, float, float, float, float, float, float]:
    """Pick among candidate rows (ux, uy, uz, w, cost) by ``keys`` (lower = better; where
    ``farthest``, the consistent candidate with the smallest ``w``): the pick's row, its
    index (``0 × best`` when the first stays), and the
    alternative (ux, uy, uz, w + 1): the candidate most unlike the pick within ``alt_sigma2``
    of the best, and its key."""
    nc = cands.shape[0]
    best = keys[0]
    for j in range(1, nc):
        best = keys[j] if keys[j] < best else best
    thr = best + CONSISTENT_SIGMA2
    p = 0
    idx = 0.0 * best
    pick_key = keys[0]
    for j in range(1, nc):
        kk = keys[j]
        farther = (cands[j, 3] < cands[p, 3]) or ((cands[j, 3] == cands[p, 3]) and (kk < pick_key))
        by_w = (kk <= thr) and (farther or (pick_key > thr))
        better = by_w if farthest else kk < pick_key
        if better:
            p = j
            pick_key = kk
            idx = float(j)
    ax, ay, az, aw = cands[p, 0], cands[p, 1], cands[p, 2], 0.0 * best
    ak = keys[p]
    alt_d = 0.0 * best
    for j in range(nc):
        ddx = cands[j, 0] - cands[p, 0]
        ddy = cands[j, 1] - cands[p, 1]
        ddz = cands[j, 2] - cands[p, 2]
        ddw = cands[j, 3] - cands[p, 3]
        d2 = ddx * ddx + ddy * ddy + ddz * ddz + ddw * ddw
        if (keys[j] <= best + alt_sigma2) and (d2 > alt_d) and (d2 > 1e-18):
            ax, ay, az, aw = cands[j, 0], cands[j, 1], cands[j, 2], cands[j, 3] + 1.0
            ak = keys[j]
            alt_d = d2
    return p, idx, ax, ay, az, aw, ak


@jit
def _pipeline(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    n: float,
    sigma_m: float,
    w_out: float,
    w_max: float,
    scale_m: float,
    outliers: bool,
    farthest_first: bool,
    wk: Float64Array,
    cands: Float64Array,
    keys: Float64Array,
) -> tuple[float, float, float, float, float, float, float, float, float, float, float]:
    """Steps 1-4 for one row: (ux, uy, uz, w, cost, n, ax, ay, az, aw, the alternative's χ²
    where the four-receiver rule gave it, else -1); the final receiver mask is left in
    ``wk[_MF]``."""
    s = geo.shape[1]
    mf = wk[_MF]
    for i in range(s):
        mf[i] = m[i]
    inv_n = 1.0 / n
    tol = LM_TOLERANCE * sigma_m * sigma_m
    sigma2 = sigma_m * sigma_m
    # Constants passed to the jitted callees as runtime values (np.int64, comparisons), not
    # literals: numba compiles a callee once per literal argument value, which would double
    # the compile time of the LM and its callers for nothing. (n < 0.0 is false, n >= 5.0 and
    # n == 4.0 are true where they are passed.)
    max_iter = np.int64(MAX_ITER)
    max_resolve = np.int64(MAX_ITER_RESOLVE)
    zero = 0.0 * n
    wx = wy = wz = wa = zero
    achi2 = zero - 1.0
    # n >= 4 here: one of the two branches sets the solution
    ux = uy = uz = w = cost = zero
    if n >= 5.0:
        ux, uy, uz, w, cost, wx, wy, wz, wa = _refine_best_start(
            geo,
            y,
            m,
            inv_n,
            w_out,
            w_max,
            scale_m,
            (0.0, 0.0, 0.0, 0.0),
            n < 0.0,
            max_iter,
            tol,
            _chi2_threshold(n - 4.0, s - 4) * sigma2 * SCAN_CHI2_FRACTION,
            sigma2,
            farthest_first,
            wk,
        )
    if n == 4.0:
        pwx, pwy, pwz, pww, i11, i12, i13, i22, i23, i33 = _plane_wave_spread(
            geo, y, m, inv_n, w_out
        )
        # the two roots (step 3): a real root that fits exactly is one of the two solutions;
        # a real one that does not is a spurious root of the squared equations
        i1, j1_, k1_, l1, i2, j2_, k2_, l2, real4 = _chan_roots(
            geo, y, m, inv_n, w_max, (i11, i12, i13, i22, i23, i33)
        )
        # the roots outside the array: the same, w clipped at w_out (as _chan_start clips)
        x1, y1, z1, w1 = i1, j1_, k1_, (l1 if l1 < w_out else w_out)
        x2, y2, z2, w2 = i2, j2_, k2_, (l2 if l2 < w_out else w_out)
        c1 = _cost(geo, y, m, inv_n, x1, y1, z1, w1, wk)
        c2 = _cost(geo, y, m, inv_n, x2, y2, z2, w2, wk)
        exact1 = c1 < 1e-6 * sigma2
        exact2 = c2 < 1e-6 * sigma2
        r0 = _levenberg_marquardt(geo, y, m, inv_n, pwx, pwy, pwz, pww, w_out, max_iter, tol, wk)
        for q in range(5):
            cands[0, q] = r0[q]
        cands[1, 0], cands[1, 1], cands[1, 2], cands[1, 3], cands[1, 4] = x1, y1, z1, w1, c1
        cands[2, 0], cands[2, 1], cands[2, 2], cands[2, 3], cands[2, 4] = x2, y2, z2, w2, c2
        if not real4:
            if c1 <= c2:
                rv = _levenberg_marquardt(
                    geo, y, m, inv_n, x1, y1, z1, w1, w_out, max_iter, tol, wk
                )
            else:
                rv = _levenberg_marquardt(
                    geo, y, m, inv_n, x2, y2, z2, w2, w_out, max_iter, tol, wk
                )
            for q in range(5):
                cands[1, q] = rv[q]
        for j in range(3):
            keys[j] = cands[j, 4] / sigma2
        keys[1] = keys[1] if (exact1 or (not real4)) else 1e300
        keys[2] = keys[2] if exact2 else 1e300
        # inside the receivers' sphere: the roots unclipped (exact ones are candidates), and
        # without real roots, where the fit is poor, the refined range-scan start
        for j in range(3, 6):
            for q in range(5):
                cands[j, q] = cands[0, q]
            keys[j] = 1e300
        if w_out < w_max:
            if real4 and (l1 > w_out):
                c = _cost(geo, y, m, inv_n, i1, j1_, k1_, l1, wk)
                cands[3, 0], cands[3, 1], cands[3, 2], cands[3, 3], cands[3, 4] = (
                    i1,
                    j1_,
                    k1_,
                    l1,
                    c,
                )
                keys[3] = c / sigma2 if c < 1e-6 * sigma2 else 1e300
            if real4 and (l2 > w_out):
                c = _cost(geo, y, m, inv_n, i2, j2_, k2_, l2, wk)
                cands[4, 0], cands[4, 1], cands[4, 2], cands[4, 3], cands[4, 4] = (
                    i2,
                    j2_,
                    k2_,
                    l2,
                    c,
                )
                keys[4] = c / sigma2 if c < 1e-6 * sigma2 else 1e300
        c_min = cands[0, 4] if cands[0, 4] < cands[1, 4] else cands[1, 4]
        if (not real4) and (c_min > SCAN_CHI2_FOUR * sigma2):
            sx, sy, sz, sw, _ = _scan_start(geo, y, m, inv_n, pwx, pwy, pwz, scale_m, wk)
            r5 = _levenberg_marquardt(geo, y, m, inv_n, sx, sy, sz, sw, w_max, max_iter, tol, wk)
            for q in range(5):
                cands[5, q] = r5[q]
            keys[5] = r5[4] / sigma2
        p, _, wx, wy, wz, wa, achi2 = _choose(
            cands[:6], keys[:6], farthest_first, ALTERNATIVE_SIGMA2_FOUR + 0.0 * n
        )
        ux, uy, uz, w, cost = cands[p, 0], cands[p, 1], cands[p, 2], cands[p, 3], cands[p, 4]

    # -- outliers: one NLOS receiver ----------------------------------------------------------
    nn = n
    if outliers:
        dof = n - 4.0
        chi2 = cost / sigma2
        thr_old = _chi2_threshold(dof, s - 4)
        # a fixed array around the emitter: a four- or five-receiver fit after a removal is
        # too often another root (UTIL rooms: p90 10-27 m with 5 anchors); at least 7
        n_reject = 5.0 if farthest_first else FIXED_REJECT_MIN_RECEIVERS
        if (n >= n_reject) and (chi2 > thr_old):
            ns = n - 1.0
            ins = 1.0 / ns
            c_old = cost
            thr_n = _chi2_threshold(ns - 4.0, s - 4)
            five = ns == 4.0
            # re-solves outside the array, unless the solution is inside it
            w_in = w_max if w > w_out else w_out
            mj = wk[_MJ]
            for j in range(s):
                for i in range(s):
                    mj[i] = 0.0 * m[i] if i == j else m[i]
                cj = _refine_best_start(
                    geo,
                    y,
                    mj,
                    ins,
                    w_in,
                    w_max,
                    scale_m,
                    (ux, uy, uz, w),
                    n >= 5.0,
                    max_resolve,
                    tol,
                    thr_n * sigma2 * SCAN_CHI2_FRACTION,
                    sigma2,
                    farthest_first,
                    wk,
                )
                for q in range(5):
                    cands[j, q] = cj[q]
                # delay of the removed receiver relative to the others' solution (NLOS > 0)
                _residuals(
                    geo,
                    y,
                    m,
                    1.0 / (ns + 1.0),
                    cj[0],
                    cj[1],
                    cj[2],
                    cj[3],
                    wk[_TR],
                    wk[_TSS],
                    wk[_TAA],
                    wk[_TFF],
                    wk[_Z],
                )
                key = -wk[_TR, j] / sigma_m if five else cj[4] / sigma2
                # an emitter pinned on our own receiver sphere is an alias, not a fix
                key = key + 1e6 if cj[3] >= w_in else key
                key = key if m[j] > 0.0 else 1e300
                keys[j] = key
            p, best_j, ax, ay, az, aw, _ = _choose(
                cands[:s], keys[:s], farthest_first and not five, CONSISTENT_SIGMA2 + 0.0 * n
            )
            chi2_new = cands[p, 4] / sigma2
            accept = five or (chi2_new <= thr_n) or (c_old / sigma2 - chi2_new > thr_old)
            if accept:
                # five receivers: the removal rests on the delay prior alone (the four left fit
                # exactly), so the solution before it stays the alternative
                wx, wy, wz, wa = (ax, ay, az, aw) if not five else (ux, uy, uz, w + 1.0)
                achi2 = -1.0 + 0.0 * n
                ux, uy, uz, w, cost = (
                    cands[p, 0],
                    cands[p, 1],
                    cands[p, 2],
                    cands[p, 3],
                    cands[p, 4],
                )
                nn = ns
                for i in range(s):
                    if best_j == float(i):
                        mf[i] = 0.0 * m[i]
            else:
                nn = ns + 1.0
    return ux, uy, uz, w, cost, nn, wx, wy, wz, wa, achi2


@jit
def _bounded_spread(mu: float, var: float, w: float) -> float:
    """``E[(W - w)²]`` for ``W`` the inverse range given the data, ``N(mu, var)`` (``mu`` the
    unbounded estimate), restricted to ``W ≥ 0`` (a flat prior on the physical inverse
    range), about the reported (bounded) ``w``: the spread the bound leaves. ``var`` far from
    the bound; much less where the data point beyond the plane wave (``mu < 0``): the
    direction, fitted at ``w = 0``, is then off by ``g (W - 0)`` only (eq. 3 with ``C_ww``
    replaced by this). Truncated normal: with ``a = -mu/σ`` and the inverse Mills ratio
    ``λ = φ(a) / (1 - Φ(a))``, ``E[W] = mu + σλ``, ``Var W = σ² (1 + aλ - λ²)``."""
    if not (var > 0.0 and math.isfinite(var) and math.isfinite(mu)):
        return var
    sd = math.sqrt(var)
    a = -mu / sd
    if a < -8.0:
        return var  # far from the bound: λ ≈ 0
    if a > 8.0:
        ia = 1.0 / a
        lam = a + ia - 2.0 * ia * ia * ia
    else:
        lam = math.exp(-0.5 * a * a) / (_SQRT_HALF_PI * math.erfc(a * _SQRT_HALF))
    mean = mu + sd * lam
    spread = var * (1.0 + a * lam - lam * lam)
    spread = spread if spread > 0.0 else 0.0
    d = mean - w
    out = spread + d * d
    return out if out < var else var


@jit
def _prior_spread(mu: float, var: float, w: float, lo: float, hi: float) -> float:
    """Four receivers: ``E[(W - w)²]`` for ``W`` the inverse range given the data,
    ``N(mu, var)``, and the range prior, uniform in range on ``[0, max_range_m]`` (density in
    ``W`` ∝ ``1/W²``: the prior the four-receiver alternative is weighed by), restricted to
    the domain of the reported solution ``[lo, hi]`` (``lo = 1/max_range_m``; ``hi``: the
    exterior bound ``1/R`` for a solution outside the array, else ``1/MIN_RANGE_M``), about
    the reported ``w``; at most ``var``. Four receivers fit exactly and ``W`` is the data's
    noisiest coordinate (``σ_w`` 0.5-25 /m against true ``1/r`` of 0.1-1 /m); the flat prior
    of :func:`_bounded_spread`, even bounded by ``hi``, spreads as much mass over 0.25-0.5 m
    as beyond, and ``g gᵀ C_ww`` made the direction's covariance too large (NEES mean 1.5).

    With ``L(W) = exp(-(W - mu)² / 2σ²)`` on ``[a, b] = [lo, hi] ∩ [mu ± 7σ]``:
    ``E[(W - w)²] = (I₀ - 2w J + w² Z) / Z``, ``I₀ = ∫L``, ``J = ∫L/W``, ``Z = ∫L/W²``. The
    prior's steep part is integrated exactly (product integration): ``L = L(a) + L'(a)(W - a)
    + R``, the two first terms against ``1/W`` and ``1/W²`` in closed form, ``R`` (and
    ``I₀``) by Simpson's rule on ``PRIOR_INTERVALS`` equal steps, ``L`` at the nodes by the
    recurrence ``L(W + h) = L(W) ρ``, ``ρ ← ρ exp(-h²/σ²)`` (three ``exp`` a row, none a
    node). ``lo ≤ 0`` (no finite range limit: the prior is improper): :func:`_bounded_spread`.
    """
    if not (lo > 0.0 and var > 0.0 and math.isfinite(var) and math.isfinite(mu)):
        return _bounded_spread(mu, var, w)
    sd = math.sqrt(var)
    a = mu - PRIOR_SIGMAS * sd
    b = mu + PRIOR_SIGMAS * sd
    a = a if a > lo else lo
    b = b if b < hi else hi
    if not (a < b):
        # the likelihood lies beyond a bound by > PRIOR_SIGMAS σ: the posterior is about
        # exponential from it, W = bound ∓ X, X ~ Exp(λ), λ = |d ln posterior / dW| there:
        # E[(W - w)²] = e² ± 2e/λ + 2/λ², e = bound - w
        below = mu < lo
        bound = lo if below else hi
        lam = (bound - mu) / var + 2.0 / bound if below else (mu - bound) / var - 2.0 / bound
        e = bound - w
        out = e * e + (2.0 * e / lam if below else -2.0 * e / lam) + 2.0 / (lam * lam)
        out = out if out > 0.0 else 0.0
        return out if out < var else var
    inv_v = 1.0 / var
    h = (b - a) / (2.0 * PRIOR_INTERVALS)
    da = a - mu
    la = math.exp(-0.5 * da * da * inv_v)
    slope = -da * inv_v * la  # L'(a)
    rho = math.exp(-(2.0 * da * h + h * h) * (0.5 * inv_v))
    beta = math.exp(-h * h * inv_v)
    # closed forms: ∫1/W², ∫(W - a)/W², ∫1/W, ∫(W - a)/W over [a, b]
    log_ba = math.log(b / a)
    z0 = 1.0 / a - 1.0 / b
    z1 = log_ba - a * z0
    j1 = (b - a) - a * log_ba
    i0 = rz = rj = 0.0 * mu
    lk = la
    for k in range(2 * PRIOR_INTERVALS + 1):
        wk_ = a + k * h
        wgt = 1.0 if (k == 0 or k == 2 * PRIOR_INTERVALS) else (4.0 if k % 2 == 1 else 2.0)
        rk = lk - la - slope * (k * h)
        iw = 1.0 / wk_
        i0 = i0 + wgt * lk
        rj = rj + wgt * rk * iw
        rz = rz + wgt * rk * iw * iw
        lk = lk * rho
        rho = rho * beta
    third = h / 3.0
    i0 = i0 * third
    z = la * z0 + slope * z1 + rz * third
    j = la * log_ba + slope * j1 + rj * third
    out = (i0 - 2.0 * w * j + w * w * z) / z
    out = out if out > 0.0 else 0.0
    return out if out < var else var


@jit
def _describe_base(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    n: float,
    ux: float,
    uy: float,
    uz: float,
    w: float,
    sigma_m: float,
    w_min: float,
    w_max: float,
    w_hi: float,
    wk: Float64Array,
) -> tuple[
    float,
    float,
    float,
    float,
    float,
    float,
    float,
    float,
    float,
    float,
    float,
    float,
    float,
    float,
    float,
    float,
]:
    """The covariance at a solution, before any widening, over θ' = (δ1, δ2, r): (r, e1, e2,
    C_aa (3 entries), C_ar (2), C_rr, C_ww, w + δw, w).

    With the information ``H = JᵀPJ / σ²`` over (δ1, δ2, w) split into the angular block
    ``A``, the cross column ``b`` and ``h_ww``: ``g = A⁻¹ b``, the Schur complement
    ``s_w = h_ww - bᵀg``, and (eq. 3)

        C_ww = σ² / s_w,   C_aa = σ² A⁻¹ + g gᵀ C_ww,   C_aw = -g C_ww,

    the exact inverse written as a sum of two PSD terms, so it stays PSD and its angular
    block exact however weakly the data fix the range (``s_w → 0``). ``C_ww`` is bounded by
    the inverse range's own support ``[0, w_max]`` (std ≤ w_max / 2), and where the data
    point beyond the plane wave (the estimate censored at ``w = 0``) it is the spread the
    bound leaves (:func:`_bounded_spread`); with four receivers (no redundancy) it is the
    posterior spread under the range prior on the reported solution's domain
    ``[w_min, w_hi]`` (:func:`_prior_spread`). With ``r = 1 / max(w, w_min)`` (the clamped range)
    and ``∂r/∂w = -r²``: ``C_ar = r² g C_ww``, ``C_rr = r⁴ C_ww``.
    ``δw``: the inverse-range part of one unbounded Gauss-Newton step from the solution
    (``H⁻¹ Jᵀ r``; 0 at an interior minimum), so ``w + δw`` is uncensored at the bound w = 0.
    """
    inv_n = 1.0 / n
    tss, taa, tff = wk[_TSS], wk[_TAA], wk[_TFF]
    _residuals(geo, y, m, inv_n, ux, uy, uz, w, wk[_TR], tss, taa, tff, wk[_Z])
    e1x, e1y, e1z, e2x, e2y, e2z = _tangent_basis(ux, uy, uz)
    j1, j2, j3 = wk[_J1], wk[_J2], wk[_J3]
    _jacobian(geo, m, inv_n, e1x, e1y, e1z, e2x, e2y, e2z, tss, taa, tff, j1, j2, j3)
    res = wk[_TR]
    h11, h12, h13, h22, h23, h33, g1, g2, g3 = _normal_equations(j1, j2, j3, res, geo.shape[1])
    v = sigma_m * sigma_m
    tr_a = h11 + h22
    det_a = h11 * h22 - h12 * h12
    floor_a = tr_a * tr_a * 1e-24 + TINY
    det_a = det_a if det_a > floor_a else floor_a
    a11, a12, a22 = h22 / det_a, -h12 / det_a, h11 / det_a  # A⁻¹
    k1 = a11 * h13 + a12 * h23  # g = A⁻¹ b
    k2 = a12 * h13 + a22 * h23
    s_w = h33 - (h13 * k1 + h23 * k2)
    floor_w = h33 * 1e-12 + TINY
    s_w = s_w if s_w > floor_w else floor_w
    c_ww = v / s_w
    cap_ww = 0.25 * w_max * w_max
    c_ww = c_ww if c_ww < cap_ww else cap_ww
    # δw = [H⁻¹ Jᵀr]_w = (g3 - gᵀ(g1, g2)) C_ww / σ²
    dw = (g3 - (k1 * g1 + k2 * g2)) * (c_ww / v)
    if n == 4.0:
        c_eff = _prior_spread(w + dw, c_ww, w, w_min, w_hi)
    else:
        c_eff = _bounded_spread(w + dw, c_ww, w)
    we = w if w > w_min else w_min
    r = 1.0 / we
    r2 = r * r
    caa11 = v * a11 + k1 * k1 * c_eff
    caa12 = v * a12 + k1 * k2 * c_eff
    caa22 = v * a22 + k2 * k2 * c_eff
    car1 = r2 * k1 * c_eff
    car2 = r2 * k2 * c_eff
    crr = r2 * r2 * c_eff
    return (
        r,
        e1x,
        e1y,
        e1z,
        e2x,
        e2y,
        e2z,
        caa11,
        caa12,
        caa22,
        car1,
        car2,
        crr,
        c_ww,
        w + dw,
        w,
    )


@jit
def _describe(
    out: Float64Array,
    ux: float,
    uy: float,
    uz: float,
    cost: float,
    n: float,
    base: tuple[
        float,
        float,
        float,
        float,
        float,
        float,
        float,
        float,
        float,
        float,
        float,
        float,
        float,
        float,
        float,
        float,
    ],
    ax: float,
    ay: float,
    az: float,
    aw: float,
    alt_weight: float,
    w_min: float,
    max_range_m: float,
) -> None:
    """The table row (ux, uy, uz, r, r_std, a_std, cost, n, C×6, w_est, w_std) into ``out``,
    widened by an alternative solution (ax, ay, az, aw + 1; ``aw = 0``: none).

    The alternative, seen from the reported solution in θ' = (δ1, δ2, r) — its tangential
    offset ``Δδ_k = e_k · u_alt`` and range offset ``Δr`` — widens the covariance as a
    mixture's second moment about the reported solution, the alternative's weight
    ``alt_weight`` (½: equal weights): ``C' += alt_weight Δθ' Δθ'ᵀ`` (and
    ``C_ww += alt_weight Δw²``). Then the range variance is bounded by what the prior
    ``[0, max_range_m]`` allows (no distribution on it has a std beyond ``max_range_m / 2``):
    the range row and column are scaled, the angular block untouched, so it stays PSD.
    Position: ``Σ = J C' Jᵀ`` with ``J = [r e1, r e2, u]``; ``angle_std_rad`` is the angular
    block's largest axis, ``range_std_m = √C'_rr``.
    """
    r, e1x, e1y, e1z, e2x, e2y, e2z, c11, c12, c22, c1r, c2r, crr, cww, w_est, w = base
    if aw > 0.0:
        alt_w = aw - 1.0
        alt_we = alt_w if alt_w > w_min else w_min
        d1 = e1x * ax + e1y * ay + e1z * az
        d2 = e2x * ax + e2y * ay + e2z * az
        dr = 1.0 / alt_we - r
        c11 = c11 + alt_weight * d1 * d1
        c12 = c12 + alt_weight * d1 * d2
        c22 = c22 + alt_weight * d2 * d2
        c1r = c1r + alt_weight * d1 * dr
        c2r = c2r + alt_weight * d2 * dr
        crr = crr + alt_weight * dr * dr
        dw = alt_w - w
        cww = cww + alt_weight * dw * dw
    cap = 0.25 * max_range_m * max_range_m
    if crr > cap:
        k = math.sqrt(cap / crr)
        c1r = c1r * k
        c2r = c2r * k
        crr = cap
    # Σ = J C' Jᵀ, J = [r e1, r e2, u]
    q11, q12, q22 = r * r * c11, r * r * c12, r * r * c22
    q1r, q2r = r * c1r, r * c2r
    es = ((e1x, e2x, ux), (e1y, e2y, uy), (e1z, e2z, uz))
    for a_ in range(3):
        for b_ in range(a_, 3):
            pa1, pa2, pau = es[a_]
            pb1, pb2, pbu = es[b_]
            val = (
                pa1 * (q11 * pb1 + q12 * pb2 + q1r * pbu)
                + pa2 * (q12 * pb1 + q22 * pb2 + q2r * pbu)
                + pau * (q1r * pb1 + q2r * pb2 + crr * pbu)
            )
            out[_COV_SLOT[a_ * 3 + b_]] = val
    half_tr = 0.5 * (c11 + c22)
    half_df = 0.5 * (c11 - c22)
    lam = half_tr + math.sqrt(half_df * half_df + c12 * c12)
    out[0] = ux
    out[1] = uy
    out[2] = uz
    out[3] = r
    out[4] = math.sqrt(crr)
    out[5] = math.sqrt(lam)
    out[6] = cost
    out[7] = n
    out[14] = w_est
    out[15] = math.sqrt(cww)


@jit
def _mirror(
    geo: Float64Array, m: Float64Array, ux: float, uy: float, uz: float, w: float
) -> tuple[float, float, float, float]:
    """Where the receivers used lie in one plane (the smallest axis of their spread below
    ``COPLANAR_REL`` of the largest), the solution's mirror image in it as an alternative
    (ux, uy, uz, w + 1); else ``w + 1 = 0``. The plane's normal is a column of the spread's
    adjugate (rank one for a rank-two spread); the image of ``x = u / w`` is
    ``x - 2 ((x - p̄)·n) n``, computed scaled by ``w`` so the plane wave (``w = 0``) works."""
    s = geo.shape[1]
    px, py, pz = geo[0], geo[1], geo[2]
    n = cx = cy = cz = 0.0 * w
    for i in range(s):
        n = n + m[i]
        cx = cx + m[i] * px[i]
        cy = cy + m[i] * py[i]
        cz = cz + m[i] * pz[i]
    cx, cy, cz = cx / n, cy / n, cz / n
    a11 = a12 = a13 = a22 = a23 = a33 = 0.0 * w
    for i in range(s):
        dx = m[i] * (px[i] - cx)
        dy = m[i] * (py[i] - cy)
        dz = m[i] * (pz[i] - cz)
        a11 = a11 + dx * dx
        a12 = a12 + dx * dy
        a13 = a13 + dx * dz
        a22 = a22 + dy * dy
        a23 = a23 + dy * dz
        a33 = a33 + dz * dz
    c11, c12, c13, c22, c23, c33 = _cofactors(a11, a12, a13, a22, a23, a33)
    det = a11 * c11 + a12 * c12 + a13 * c13
    tr = a11 + a22 + a33
    # det = λ1 λ2 λ3 and c11 + c22 + c33 = λ1λ2 + λ1λ3 + λ2λ3 ≈ λ1 λ2: λ3 ≈ det / that
    pairs = c11 + c22 + c33
    zero = 0.0 * w
    if not (pairs > 0.0 and det < COPLANAR_REL * tr * pairs):
        return zero, zero, zero, zero
    nx, ny, nz = _adjugate_normal(c11, c12, c13, c22, c23, c33, 0.0)
    # w x' = u - 2 ((u - w p̄)·n) n
    h = (ux - w * cx) * nx + (uy - w * cy) * ny + (uz - w * cz) * nz
    vx, vy, vz = ux - 2.0 * h * nx, uy - 2.0 * h * ny, uz - 2.0 * h * nz
    vn = math.sqrt(vx * vx + vy * vy + vz * vz)
    if not vn > 0.0:
        return zero, zero, zero, zero
    return vx / vn, vy / vn, vz / vn, w / vn + 1.0


@jit
def _alternative_weight(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    chi2: float,
    chi2_alt: float,
    ax: float,
    ay: float,
    az: float,
    a_w: float,
    w: float,
    w_min: float,
    sigma_m: float,
    wk: Float64Array,
) -> float:
    """Four receivers: the posterior weight of the alternative root (ax, ay, az, a_w) against
    the reported one (χ² ``chi2``, inverse range ``w``), with the likelihood ``exp(-χ²/2)`` and
    the range prior uniform on ``[0, max_range_m]`` (density in ``w`` ∝ ``1/w²``, i.e. ∝ r²,
    both ranges clamped at ``1/w_min``): ``1 / (1 + exp(Δχ²/2) (r / r_alt)²)``, for an
    alternative farther than the reported root (a far emitter whose data favour the near root
    by Δχ² 6-14 is then covered by the far one); a nearer one keeps ½ (weighed by the prior
    too, truly near emitters whose far root was reported were left uncovered). ``chi2_alt``
    < 0: not known, computed here (the five-receiver removal's solution before it)."""
    we = w if w > w_min else w_min
    ae = a_w if a_w > w_min else w_min
    if not (ae < we):
        return 0.5 + 0.0 * w
    if chi2_alt < 0.0:
        n = 0.0 * w
        for i in range(geo.shape[1]):
            n = n + m[i]
        chi2_alt = _cost(geo, y, m, 1.0 / n, ax, ay, az, a_w, wk) / (sigma_m * sigma_m)
    e = 0.5 * (chi2_alt - chi2)
    e = e if e < 700.0 else 700.0
    q = ae / we
    return 1.0 / (1.0 + math.exp(e) * q * q)


@jit
def _alias_weight(d_chi2: float) -> float:
    """The near-field alias's weight in the widening: ½ where it fits as well (Δχ² ≤
    CONSISTENT_SIGMA2), beyond that its likelihood against the reported solution,
    ``1 / (1 + exp(Δχ²/2))`` (no prior: under the range prior the far alias would outweigh
    most near rows)."""
    if d_chi2 <= CONSISTENT_SIGMA2:
        return 0.5
    return 1.0 / (1.0 + math.exp(0.5 * d_chi2))


@jit
def _finish(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    n: float,
    sigma_m: float,
    w_out: float,
    w_max: float,
    w_min: float,
    scale_m: float,
    max_range_m: float,
    outliers: bool,
    rel_std: float,
    wk: Float64Array,
    cands: Float64Array,
    keys: Float64Array,
    out: Float64Array,
) -> None:
    """Steps 1-6: pipeline, covariance, near-field aliases; the table row into
    ``out``."""
    ux, uy, uz, w, cost, nn, ax, ay, az, aw, achi2 = _pipeline(
        geo, y, m, n, sigma_m, w_out, w_max, scale_m, outliers, w_out < w_max, wk, cands, keys
    )
    mf = wk[_MF]
    mirrored = False
    if nn == 4.0:
        # four receivers in one plane: the emitter and its mirror image fit alike
        mx, my, mz, mw = _mirror(geo, mf, ux, uy, uz, w)
        if mw > 0.0:
            ax, ay, az, aw = mx, my, mz, mw
            mirrored = True
    w_hi = w_out if w <= w_out else w_max  # the domain of the reported solution
    base = _describe_base(geo, y, mf, nn, ux, uy, uz, w, sigma_m, w_min, w_max, w_hi, wk)
    alt_weight = 0.5 + 0.0 * w
    if (nn == 4.0) and (aw > 0.0) and not mirrored:
        alt_weight = _alternative_weight(
            geo,
            y,
            mf,
            cost / (sigma_m * sigma_m),
            achi2,
            ax,
            ay,
            az,
            aw - 1.0,
            w,
            w_min,
            sigma_m,
            wk,
        )
    _describe(out, ux, uy, uz, cost, nn, base, ax, ay, az, aw, alt_weight, w_min, max_range_m)
    # near-field aliases: where the range looks observable, is a far solution just as good?
    if (out[4] < rel_std * out[3]) and (aw == 0.0):
        ins = 1.0 / nn
        w_cap = 0.5 * w
        px, py, pz, _ = _plane_wave(geo, y, mf, ins, w_max)
        far = _levenberg_marquardt(
            geo,
            y,
            mf,
            ins,
            px,
            py,
            pz,
            0.0 * w_cap,
            w_cap,
            np.int64(MAX_ITER),  # not a literal: see _pipeline
            LM_TOLERANCE * sigma_m * sigma_m,
            wk,
        )
        d_chi2 = (far[4] - cost) / (sigma_m * sigma_m)
        # five receivers or fewer: beyond Δχ² 4 too, by its likelihood (their far emitters
        # reported near, the tail); six or more meet the tail without it and would lose a
        # quarter of their valid near-field ranges (docs/solver.md)
        if (d_chi2 <= CONSISTENT_SIGMA2) or ((nn <= 5.0) and (d_chi2 <= ALIAS_SIGMA2)):
            _describe(
                out,
                ux,
                uy,
                uz,
                cost,
                nn,
                base,
                far[0],
                far[1],
                far[2],
                far[3] + 1.0,
                _alias_weight(d_chi2),
                w_min,
                max_range_m,
            )


@jit
def _row_ok(row: Float64Array) -> bool:
    """A finite direction and range > 0, and, for rows whose arrival
    times overflow the arithmetic (their squares reach inf; a Python-float solver would raise
    ``ZeroDivisionError`` there): a unit direction and finite spreads and covariance. Always
    true together for real data (the covariance is floored finite)."""
    for q in range(14):
        if not math.isfinite(row[q]):
            return False
    unit: float = row[0] * row[0] + row[1] * row[1] + row[2] * row[2]
    r: float = row[3]
    return r > 0.0 and abs(unit - 1.0) < 1e-6


_Outputs = tuple[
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
]


@jit
def _geometry(receivers_m: Float64Array) -> tuple[Float64Array, float]:
    """``geo`` (4, s): x, y, z, b = |p|²; and the array's extent (the farthest receiver from
    the origin, at least MIN_RANGE_M): the range scan's unit."""
    s = receivers_m.shape[0]
    geo = np.empty((4, s))
    for i in range(s):
        geo[0, i] = receivers_m[i, 0]
        geo[1, i] = receivers_m[i, 1]
        geo[2, i] = receivers_m[i, 2]
        geo[3, i] = (
            receivers_m[i, 0] * receivers_m[i, 0]
            + receivers_m[i, 1] * receivers_m[i, 1]
            + receivers_m[i, 2] * receivers_m[i, 2]
        )
    b_max = geo[3, 0]
    for i in range(1, s):
        if geo[3, i] > b_max:
            b_max = geo[3, i]
    return geo, max(MIN_RANGE_M, math.sqrt(b_max))


@jit
def _outputs(n_rows: int) -> _Outputs:
    return (
        np.full((n_rows, 3), np.nan),
        np.full((n_rows, 3, 3), np.nan),
        np.full((n_rows, 3), np.nan),
        np.full(n_rows, np.nan),
        np.full(n_rows, np.nan),
        np.full(n_rows, np.nan),
        np.zeros(n_rows, dtype=np.bool_),
        np.zeros(n_rows, dtype=np.bool_),
        np.full(n_rows, np.nan),
        np.zeros(n_rows, dtype=np.int64),
        np.full(n_rows, np.nan),
        np.full(n_rows, np.nan),
    )


@jit
def _prepare(t: Float64Array, y: Float64Array, m: Float64Array) -> int:
    """Arrivals of one row -> ``y`` (metres from the earliest finite arrival, 0 where
    missed) and the 0/1 mask ``m``; returns the count of finite arrivals."""
    s = t.shape[0]
    k_used = 0
    t_ref = np.inf
    for i in range(s):
        if math.isfinite(t[i]):
            k_used += 1
            if t[i] < t_ref:
                t_ref = t[i]
    for i in range(s):
        if math.isfinite(t[i]):
            y[i] = (t[i] - t_ref) * _C
            m[i] = 1.0
        else:
            y[i] = 0.0
            m[i] = 0.0
    return k_used


@jit
def _write(out: _Outputs, k: int, row: Float64Array, max_range_m: float, rel_std: float) -> None:
    """Table row ``row`` into row ``k`` of the outputs, if it is ok (else it stays NaN)."""
    (
        position,
        covariance,
        direction,
        range_m,
        range_std,
        angle_std,
        valid,
        ok,
        residual,
        used,
        inv_range,
        inv_range_std,
    ) = out
    used[k] = int(row[7])
    if not _row_ok(row):
        return
    ok[k] = True
    r = row[3]
    for q in range(3):
        direction[k, q] = row[q]
        position[k, q] = row[q] * r
    range_m[k] = r
    range_std[k] = row[4]
    angle_std[k] = row[5]
    residual[k] = math.sqrt(row[6] / row[7]) / _C
    covariance[k, 0, 0] = row[8]
    covariance[k, 0, 1] = row[9]
    covariance[k, 0, 2] = row[10]
    covariance[k, 1, 0] = row[9]
    covariance[k, 1, 1] = row[11]
    covariance[k, 1, 2] = row[12]
    covariance[k, 2, 0] = row[10]
    covariance[k, 2, 1] = row[12]
    covariance[k, 2, 2] = row[13]
    valid[k] = r < max_range_m and row[4] < rel_std * r
    inv_range[k] = row[14]
    inv_range_std[k] = row[15]


@jit
def solve_rows(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    sigma_m: float,
    max_range_m: float,
    rel_std: float,
    outliers: bool,
) -> _Outputs:
    """Solve every row of ``arrivals_s`` (N, s) (C-contiguous float64; validated by the
    caller): the fields of Solutions, in its order (position, covariance, direction, range,
    range std, angle std, range_valid, ok, residual, receivers used, inverse range, its std)."""
    n_rows, s = arrivals_s.shape
    geo, scale_m = _geometry(receivers_m)
    w_max = 1.0 / MIN_RANGE_M
    w_min = 1.0 / max_range_m
    # an on-body array: our neighbours are outside it (the exterior prior); a fixed array
    # larger than any drone (a room) surrounds its emitter: no such prior
    w_out = 1.0 / scale_m if scale_m <= EXTERIOR_PRIOR_MAX_M else w_max
    wk = np.empty((_NW, s))
    cands = np.empty((max(s, 6), 5))
    keys = np.empty(max(s, 6))
    y = np.empty(s)
    m = np.empty(s)
    row = np.empty(16)
    out = _outputs(n_rows)
    used = out[9]
    for k in range(n_rows):
        k_used = _prepare(arrivals_s[k], y, m)
        used[k] = k_used
        if k_used < 4:
            continue
        _finish(
            geo,
            y,
            m,
            float(k_used),
            sigma_m,
            w_out,
            w_max,
            w_min,
            scale_m,
            max_range_m,
            outliers,
            rel_std,
            wk,
            cands,
            keys,
            row,
        )
        _write(out, k, row, max_range_m, rel_std)
    return out


@jit
def describe_rows(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    positions_m: Float64Array,
    sigma_m: float,
    max_range_m: float,
    rel_std: float,
) -> _Outputs:
    """The Solutions fields of given solutions ``positions_m`` (N, 3) of ``arrivals_s``
    (N, s): the covariance of step 6 at each (no widening), the range clamped to
    ``max_range_m`` (``inf``: none). Rows with < 4 arrivals or a non-finite or zero position
    are not ok."""
    n_rows, s = arrivals_s.shape
    geo, _ = _geometry(receivers_m)
    w_max = 1.0 / MIN_RANGE_M
    w_min = 1.0 / max_range_m
    wk = np.empty((_NW, s))
    y = np.empty(s)
    m = np.empty(s)
    row = np.empty(16)
    out = _outputs(n_rows)
    used = out[9]
    for k in range(n_rows):
        k_used = _prepare(arrivals_s[k], y, m)
        used[k] = k_used
        px, py, pz = positions_m[k, 0], positions_m[k, 1], positions_m[k, 2]
        r = math.sqrt(px * px + py * py + pz * pz)
        if k_used < 4 or not (math.isfinite(r) and r > 0.0):
            continue
        n = float(k_used)
        ux, uy, uz, w = px / r, py / r, pz / r, 1.0 / r
        cost = _residuals(
            geo, y, m, 1.0 / n, ux, uy, uz, w, wk[_R], wk[_SS], wk[_AA], wk[_FF], wk[_Z]
        )
        base = _describe_base(geo, y, m, n, ux, uy, uz, w, sigma_m, w_min, w_max, w_max, wk)
        _describe(row, ux, uy, uz, cost, n, base, ux, uy, uz, 0.0, 0.5, w_min, max_range_m)
        _write(out, k, row, max_range_m, rel_std)
    return out


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the kernel on a tiny input."""
    rec = np.array(
        [[0.2, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.2], [-0.1, -0.1, -0.1], [0.1, -0.2, 0.05]]
    )
    arr = np.linalg.norm(rec - np.array([2.0, 1.0, 0.5]), axis=1)[None, :] / _C
    solve_rows(np.ascontiguousarray(arr), rec, 0.05, 50.0, 0.3, True)
