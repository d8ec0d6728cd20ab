"""The default TDoA solver compiled per row (numba): the whole pipeline of one packet.

Stage: pure core, private to :mod:`uwb_companion.solver.default`.

:func:`solve_rows` takes arrivals ``(N, s)`` and returns every field of
:class:`~uwb_companion.model.Solutions`. Each row runs the same compiled function on its own
(no batch-level state), so a row's result cannot depend on the batch it is in or its position
there. The arithmetic is that of the Python reference (:mod:`uwb_companion.solver._kernel`
with ``ScalarOps``, orchestrated by :mod:`uwb_companion.solver.default`), transcribed
operation by operation in the same order: only IEEE-754 ``+ - * /`` and ``sqrt`` (correctly
rounded, no fast-math, so no contraction into FMA and no reassociation), and every
``where(c, a, b)`` of the reference is ``a if c else b`` here, with the same comparison. The
results therefore equal the reference's to the bit (``tests/solver/test_compiled.py`` checks
it on messy and garbage rows). Two differences, both on garbage rows only: a division by zero
gives IEEE-754 ``±inf``/NaN (the numpy reference's behaviour; the Python-float one raised),
and ``ok`` also asks for a unit direction and finite spreads (see :func:`_row_ok`).
The model and the pipeline are documented in :mod:`uwb_companion.solver._kernel` and
:mod:`uwb_companion.solver.default`.

Per-receiver values live in rows of small scratch arrays allocated once per call; the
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

__all__ = ["solve_rows", "warm_up"]

# -- constants of the default method (shared with the reference in ``_kernel``) -------------
# Defined here, not imported: numba bakes globals into the cached machine code and invalidates
# its cache only when this file changes.
TINY: Final = 1e-300
_S2_MIN: Final = 1e-12  # S² floor: the emitter sitting on a receiver

# -- constants of the default method (shared by the reference and the compiled kernel) ---
MIN_RANGE_M: Final = 0.02
"""Floor of the range bound during refinement; the bound is the farthest receiver's distance
from the body origin (the emitter is outside our array), at least this."""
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
CONSISTENT_SIGMA2: Final = 4.0
"""Candidates whose χ² is within this of the best are *consistent* (the two-root and
outlier rules)."""

_C: Final = SPEED_OF_LIGHT_M_S
_CHI2_999: Final = np.array(CHI2_999)
F = TypeVar("F", bound=Callable[..., object])


def jit(fn: F) -> F:
    """``uwb_companion._jit.jit_numpy_errors`` (njit, on-disk cache, no GIL, numpy's errors).

    numba's default error model raises ``ZeroDivisionError`` for ``x / 0.0`` (as Python
    floats do); garbage rows (arrival times so large that their squares overflow) reach such
    divisions, and a bad row must never raise. ``error_model="numpy"`` gives IEEE-754 results
    (``±inf``, NaN), as the batched numpy reference does, and such a row comes out
    ``ok = False``. Same flags otherwise (no fast-math: the arithmetic stays exact IEEE).
    """
    return jit_numpy_errors(fn)


# scratch rows of the (_NW, s) work array
_R, _SS, _AA, _TR, _TSS, _TAA, _J1, _J2, _J3, _Z, _MJ, _MF = range(12)
_NW: Final = 12


@jit
def _sym3_inverse(
    a11: float, a12: float, a13: float, a22: float, a23: float, a33: float
) -> tuple[float, float, float, float, float, float]:
    c11 = a22 * a33 - a23 * a23
    c12 = a13 * a23 - a12 * a33
    c13 = a12 * a23 - a13 * a22
    c22 = a11 * a33 - a13 * a13
    c23 = a12 * a13 - a11 * a23
    c33 = a11 * a22 - a12 * a12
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
    return ux, uy, uz, w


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
    z: Float64Array,
) -> float:
    """Fills ``r``, ``ss``, ``aa`` (``z`` is scratch); returns the cost."""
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
    return _residuals(geo, y, m, inv_n, ux, uy, uz, w, wk[_TR], wk[_TSS], wk[_TAA], wk[_Z])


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
    w: float,
    ss: Float64Array,
    aa: Float64Array,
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
        f = (w * pb[i] - 2.0 * a) / (si + 1.0)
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
    """Bounded LM from (ux, uy, uz, w): (ux, uy, uz, w, cost); ``_kernel.levenberg_marquardt``
    and ``_kernel._lm_step`` with ``ScalarOps``."""
    s = geo.shape[1]
    r, ss, aa = wk[_R], wk[_SS], wk[_AA]
    tr, tss, taa = wk[_TR], wk[_TSS], wk[_TAA]
    j1, j2, j3, zs = wk[_J1], wk[_J2], wk[_J3], wk[_Z]
    cost = _residuals(geo, y, m, inv_n, ux, uy, uz, w, r, ss, aa, zs)
    lam = 1e-3
    nu = 2.0
    for _ in range(max_iter):
        e1x, e1y, e1z, e2x, e2y, e2z = _tangent_basis(ux, uy, uz)
        _jacobian(geo, m, inv_n, e1x, e1y, e1z, e2x, e2y, e2z, w, ss, aa, j1, j2, j3)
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
        tcost = _residuals(geo, y, m, inv_n, tx, ty, tz, tw, tr, tss, taa, zs)
        keep = tcost < cost
        gain = cost - tcost
        predicted = s1 * g1 + s2 * g2 + s3 * g3
        if keep:
            ux, uy, uz, w, cost = tx, ty, tz, tw, tcost
            for i in range(s):
                r[i] = tr[i]
                ss[i] = tss[i]
                aa[i] = taa[i]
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
    geo: Float64Array, y: Float64Array, m: Float64Array, inv_n: float, w_max: float
) -> tuple[float, float, float, float, float, float, float, float, bool]:
    """The two closed-form candidates (ux, uy, uz, w) ×2 and ``real``
    (``_kernel.chan_roots``)."""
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
    a11 = a12 = a13 = a22 = a23 = a33 = 0.0 * inv_n
    hx = hy = hz = gx = gy = gz = 0.0 * inv_n
    for i in range(s):
        cx = m[i] * (px[i] - mx)
        cy = m[i] * (py[i] - my)
        cz = m[i] * (pz[i] - mz)
        yc = m[i] * (y[i] - ybar)
        hc = m[i] * ((pb[i] - y[i] * y[i]) - c0)
        a11 = a11 + cx * cx
        a12 = a12 + cx * cy
        a13 = a13 + cx * cz
        a22 = a22 + cy * cy
        a23 = a23 + cy * cz
        a33 = a33 + cz * cz
        hx = hx + cx * hc
        hy = hy + cy * hc
        hz = hz + cz * hc
        gx = gx + cx * yc
        gy = gy + cy * yc
        gz = gz + cz * yc
    i11, i12, i13, i22, i23, i33 = _sym3_inverse(a11, a12, a13, a22, a23, a33)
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
def _refine_best_start(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    inv_n: float,
    w_max: float,
    extra: tuple[float, float, float, float],
    use_extra: bool,
    max_iter: int | np.int64,
    tol: float,
    wk: Float64Array,
) -> tuple[float, float, float, float, float]:
    """LM from the lowest-cost start among the plane wave, the two roots (and ``extra``):
    ``default._best_start`` then ``levenberg_marquardt``."""
    bx, by, bz, bw = _plane_wave(geo, y, m, inv_n, w_max)
    x1, y1, z1, w1, x2, y2, z2, w2, _ = _chan_roots(geo, y, m, inv_n, w_max)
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
    return _levenberg_marquardt(geo, y, m, inv_n, bx, by, bz, bw, w_max, max_iter, tol, wk)


@jit
def _chi2_threshold(dof: float, g_max_dof: int) -> float:
    t = 0.0 * dof + 1e300
    for d in range(1, min(_CHI2_999.shape[0], g_max_dof + 1)):
        t = _CHI2_999[d] if dof == float(d) else t
    return t


@jit
def _choose(
    cands: Float64Array, keys: Float64Array, farthest: bool
) -> tuple[int, float, float, float, float, float]:
    """``default._choose`` over candidate rows (ux, uy, uz, w, cost): the pick's row, its
    index as the reference computes it (``0 × best`` when the first stays), and the
    alternative (ux, uy, uz, w + 1)."""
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
    alt_d = 0.0 * best
    for j in range(nc):
        ddx = cands[j, 0] - cands[p, 0]
        ddy = cands[j, 1] - cands[p, 1]
        ddz = cands[j, 2] - cands[p, 2]
        ddw = cands[j, 3] - cands[p, 3]
        d2 = ddx * ddx + ddy * ddy + ddz * ddz + ddw * ddw
        if (keys[j] <= thr) and (d2 > alt_d) and (d2 > 1e-18):
            ax, ay, az, aw = cands[j, 0], cands[j, 1], cands[j, 2], cands[j, 3] + 1.0
            alt_d = d2
    return p, idx, ax, ay, az, aw


@jit
def _pipeline(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    n: float,
    sigma_m: float,
    w_max: float,
    outliers: bool,
    wk: Float64Array,
    cands: Float64Array,
    keys: Float64Array,
) -> tuple[float, float, float, float, float, float, float, float, float, float]:
    """``default._pipeline`` for one row: (ux, uy, uz, w, cost, n, ax, ay, az, aw); the final
    receiver mask is left in ``wk[_MF]``."""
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
    # n >= 4 here: one of the two branches sets the solution
    ux = uy = uz = w = cost = zero
    if n >= 5.0:
        ux, uy, uz, w, cost = _refine_best_start(
            geo, y, m, inv_n, w_max, (0.0, 0.0, 0.0, 0.0), n < 0.0, max_iter, tol, wk
        )
    if n == 4.0:
        pwx, pwy, pwz, pww = _plane_wave(geo, y, m, inv_n, w_max)
        # the two roots: see default._pipeline
        x1, y1, z1, w1, x2, y2, z2, w2, real4 = _chan_roots(geo, y, m, inv_n, w_max)
        c1 = _cost(geo, y, m, inv_n, x1, y1, z1, w1, wk)
        c2 = _cost(geo, y, m, inv_n, x2, y2, z2, w2, wk)
        exact1 = c1 < 1e-6 * sigma2
        exact2 = c2 < 1e-6 * sigma2
        r0 = _levenberg_marquardt(geo, y, m, inv_n, pwx, pwy, pwz, pww, w_max, max_iter, tol, wk)
        for q in range(5):
            cands[0, q] = r0[q]
        cands[1, 0], cands[1, 1], cands[1, 2], cands[1, 3], cands[1, 4] = x1, y1, z1, w1, c1
        cands[2, 0], cands[2, 1], cands[2, 2], cands[2, 3], cands[2, 4] = x2, y2, z2, w2, c2
        if not real4:
            if c1 <= c2:
                rv = _levenberg_marquardt(
                    geo, y, m, inv_n, x1, y1, z1, w1, w_max, max_iter, tol, wk
                )
            else:
                rv = _levenberg_marquardt(
                    geo, y, m, inv_n, x2, y2, z2, w2, w_max, max_iter, tol, wk
                )
            for q in range(5):
                cands[1, q] = rv[q]
        for j in range(3):
            keys[j] = cands[j, 4] / sigma2
        keys[1] = keys[1] if (exact1 or (not real4)) else 1e300
        keys[2] = keys[2] if exact2 else 1e300
        p, _, wx, wy, wz, wa = _choose(cands[:3], keys[:3], n == 4.0)  # true here
        ux, uy, uz, w, cost = cands[p, 0], cands[p, 1], cands[p, 2], cands[p, 3], cands[p, 4]

    # -- outliers: one NLOS receiver ----------------------------------------------------------
    nn = n
    if outliers:
        dof = n - 4.0
        chi2 = cost / sigma2
        thr_old = _chi2_threshold(dof, s - 4)
        if (n >= 5.0) and (chi2 > thr_old):
            ns = n - 1.0
            ins = 1.0 / ns
            c_old = cost
            thr_n = _chi2_threshold(ns - 4.0, s - 4)
            five = ns == 4.0
            mj = wk[_MJ]
            for j in range(s):
                for i in range(s):
                    mj[i] = 0.0 * m[i] if i == j else m[i]
                cj = _refine_best_start(
                    geo, y, mj, ins, w_max, (ux, uy, uz, w), n >= 5.0, max_resolve, tol, wk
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
                    wk[_Z],
                )
                key = -wk[_TR, j] / sigma_m if five else cj[4] / sigma2
                # an emitter pinned on our own receiver sphere is an alias, not a fix
                key = key + 1e6 if cj[3] >= w_max else key
                key = key if m[j] > 0.0 else 1e300
                keys[j] = key
            p, best_j, ax, ay, az, aw = _choose(cands[:s], keys[:s], not five)
            chi2_new = cands[p, 4] / sigma2
            accept = five or (chi2_new <= thr_n) or (c_old / sigma2 - chi2_new > thr_old)
            if accept:
                ux, uy, uz, w, cost = (
                    cands[p, 0],
                    cands[p, 1],
                    cands[p, 2],
                    cands[p, 3],
                    cands[p, 4],
                )
                nn = ns
                if not five:
                    wx, wy, wz, wa = ax, ay, az, aw
                for i in range(s):
                    if best_j == float(i):
                        mf[i] = 0.0 * m[i]
            else:
                nn = ns + 1.0
    return ux, uy, uz, w, cost, nn, wx, wy, wz, wa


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
    wk: Float64Array,
) -> tuple[float, float, float, float, float, float, float, float, float, float, float, float]:
    """``default._describe_base``: (r, c11, c12, c13, c22, c23, c33, r_var, a_var, w_est,
    w_var), then ``w``."""
    inv_n = 1.0 / n
    _residuals(geo, y, m, inv_n, ux, uy, uz, w, wk[_TR], wk[_TSS], wk[_TAA], wk[_Z])
    e1x, e1y, e1z, e2x, e2y, e2z = _tangent_basis(ux, uy, uz)
    j1, j2, j3 = wk[_J1], wk[_J2], wk[_J3]
    _jacobian(geo, m, inv_n, e1x, e1y, e1z, e2x, e2y, e2z, w, wk[_TSS], wk[_TAA], j1, j2, j3)
    res = wk[_TR]
    h11 = h12 = h13 = h22 = h23 = h33 = g1 = g2 = g3 = 0.0 * j1[0]
    for i in range(geo.shape[1]):
        h11 = h11 + j1[i] * j1[i]
        h12 = h12 + j1[i] * j2[i]
        h13 = h13 + j1[i] * j3[i]
        h22 = h22 + j2[i] * j2[i]
        h23 = h23 + j2[i] * j3[i]
        h33 = h33 + j3[i] * j3[i]
        g1 = g1 + j1[i] * res[i]
        g2 = g2 + j2[i] * res[i]
        g3 = g3 + j3[i] * res[i]
    i11, i12, i13, i22, i23, i33 = _sym3_inverse(h11, h12, h13, h22, h23, h33)
    v = sigma_m * sigma_m
    dw = i13 * g1 + i23 * g2 + i33 * g3
    t11, t12, t13, t22, t23, t33 = i11 * v, i12 * v, i13 * v, i22 * v, i23 * v, i33 * v
    we = w if w > w_min else w_min
    r = 1.0 / we
    # columns of ∂x/∂θ: r e1, r e2, -r² u
    ja0, ja1, ja2 = r * e1x, r * e1y, r * e1z
    jb0, jb1, jb2 = r * e2x, r * e2y, r * e2z
    r2 = r * r
    jc0, jc1, jc2 = -r2 * ux, -r2 * uy, -r2 * uz
    c11 = _cov(ja0, jb0, jc0, ja0, jb0, jc0, t11, t12, t13, t22, t23, t33)
    c12 = _cov(ja0, jb0, jc0, ja1, jb1, jc1, t11, t12, t13, t22, t23, t33)
    c13 = _cov(ja0, jb0, jc0, ja2, jb2, jc2, t11, t12, t13, t22, t23, t33)
    c22 = _cov(ja1, jb1, jc1, ja1, jb1, jc1, t11, t12, t13, t22, t23, t33)
    c23 = _cov(ja1, jb1, jc1, ja2, jb2, jc2, t11, t12, t13, t22, t23, t33)
    c33 = _cov(ja2, jb2, jc2, ja2, jb2, jc2, t11, t12, t13, t22, t23, t33)
    r_var = r2 * r2 * t33
    a_var = 0.5 * (t11 + t22)
    return r, c11, c12, c13, c22, c23, c33, r_var, a_var, w + dw, t33, w


@jit
def _cov(
    jap: float,
    jbp: float,
    jcp: float,
    jaq: float,
    jbq: float,
    jcq: float,
    t11: float,
    t12: float,
    t13: float,
    t22: float,
    t23: float,
    t33: float,
) -> float:
    return (
        jap * (t11 * jaq + t12 * jbq + t13 * jcq)
        + jbp * (t12 * jaq + t22 * jbq + t23 * jcq)
        + jcp * (t13 * jaq + t23 * jbq + t33 * jcq)
    )


@jit
def _describe(
    out: Float64Array,
    ux: float,
    uy: float,
    uz: float,
    cost: float,
    n: float,
    base: tuple[float, float, float, float, float, float, float, float, float, float, float, float],
    ax: float,
    ay: float,
    az: float,
    aw: float,
    w_min: float,
) -> None:
    """``default.describe`` with an alternative: the 16 table entries
    (ux, uy, uz, r, r_std, a_std, cost, n, C×6, w_est, w_std) into ``out``."""
    r, c11, c12, c13, c22, c23, c33, r_var, a_var, w_est, w_var, w = base
    has_alt = aw > 0.0
    alt_w = aw - 1.0
    alt_we = alt_w if alt_w > w_min else w_min
    alt_r = 1.0 / alt_we
    cos_a = ax * ux + ay * uy + az * uz
    dr = alt_r - r if has_alt else 0.0 * r
    dx = r * (ax - cos_a * ux) + dr * ux if has_alt else 0.0 * r
    dy = r * (ay - cos_a * uy) + dr * uy if has_alt else 0.0 * r
    dz = r * (az - cos_a * uz) + dr * uz if has_alt else 0.0 * r
    ddx, ddy, ddz = ax - ux, ay - uy, az - uz
    dang2 = ddx * ddx + ddy * ddy + ddz * ddz if has_alt else 0.0 * r
    out[0] = ux
    out[1] = uy
    out[2] = uz
    out[3] = r
    out[4] = math.sqrt(r_var + 0.5 * dr * dr)
    out[5] = math.sqrt(a_var + 0.25 * dang2)
    out[6] = cost
    out[7] = n
    out[8] = c11 + 0.5 * dx * dx
    out[9] = c12 + 0.5 * dx * dy
    out[10] = c13 + 0.5 * dx * dz
    out[11] = c22 + 0.5 * dy * dy
    out[12] = c23 + 0.5 * dy * dz
    out[13] = c33 + 0.5 * dz * dz
    dw = alt_w - w if has_alt else 0.0 * r
    out[14] = w_est
    out[15] = math.sqrt(w_var + 0.5 * dw * dw)


@jit
def _finish(
    geo: Float64Array,
    y: Float64Array,
    m: Float64Array,
    n: float,
    sigma_m: float,
    w_max: float,
    w_min: float,
    outliers: bool,
    rel_std: float,
    wk: Float64Array,
    cands: Float64Array,
    keys: Float64Array,
    out: Float64Array,
) -> None:
    """``default._finish``: pipeline, covariance, near-field aliases; the table row into
    ``out``."""
    ux, uy, uz, w, cost, nn, ax, ay, az, aw = _pipeline(
        geo, y, m, n, sigma_m, w_max, outliers, wk, cands, keys
    )
    mf = wk[_MF]
    base = _describe_base(geo, y, mf, nn, ux, uy, uz, w, sigma_m, w_min, wk)
    _describe(out, ux, uy, uz, cost, nn, base, ax, ay, az, aw, w_min)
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
        if far[4] <= cost + CONSISTENT_SIGMA2 * sigma_m * sigma_m:
            _describe(out, ux, uy, uz, cost, nn, base, far[0], far[1], far[2], far[3] + 1.0, w_min)


@jit
def _row_ok(row: Float64Array) -> bool:
    """A finite direction and range > 0 (the reference's test), and, for rows whose arrival
    times overflow the arithmetic (their squares reach inf; the reference raised
    ``ZeroDivisionError`` there): a unit direction and finite spreads and covariance. Always
    true together for real data (the covariance is floored finite)."""
    for q in range(14):
        if not math.isfinite(row[q]):
            return False
    unit: float = row[0] * row[0] + row[1] * row[1] + row[2] * row[2]
    r: float = row[3]
    return r > 0.0 and abs(unit - 1.0) < 1e-6


@jit
def solve_rows(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    sigma_m: float,
    max_range_m: float,
    rel_std: float,
    outliers: bool,
) -> tuple[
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
]:
    """Solve every row of ``arrivals_s`` (N, s) (C-contiguous float64; validated by the
    caller): the fields of Solutions, in its order (position, covariance, direction, range,
    range std, angle std, range_valid, ok, residual, receivers used, inverse range, its std)."""
    n_rows, s = arrivals_s.shape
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
    # the emitter is outside our receiver sphere: no interior aliases
    w_max = 1.0 / max(MIN_RANGE_M, math.sqrt(b_max))
    w_min = 1.0 / max_range_m
    wk = np.empty((_NW, s))
    cands = np.empty((max(s, 3), 5))
    keys = np.empty(max(s, 3))
    y = np.empty(s)
    m = np.empty(s)
    row = np.empty(16)
    position = np.full((n_rows, 3), np.nan)
    covariance = np.full((n_rows, 3, 3), np.nan)
    direction = np.full((n_rows, 3), np.nan)
    range_m = np.full(n_rows, np.nan)
    range_std = np.full(n_rows, np.nan)
    angle_std = np.full(n_rows, np.nan)
    valid = np.zeros(n_rows, dtype=np.bool_)
    ok = np.zeros(n_rows, dtype=np.bool_)
    residual = np.full(n_rows, np.nan)
    used = np.zeros(n_rows, dtype=np.int64)
    inv_range = np.full(n_rows, np.nan)
    inv_range_std = np.full(n_rows, np.nan)
    for k in range(n_rows):
        t = arrivals_s[k]
        k_used = 0
        t_ref = np.inf
        for i in range(s):
            if math.isfinite(t[i]):
                k_used += 1
                if t[i] < t_ref:
                    t_ref = t[i]
        used[k] = k_used
        if k_used < 4:
            continue
        for i in range(s):
            if math.isfinite(t[i]):
                y[i] = (t[i] - t_ref) * _C
                m[i] = 1.0
            else:
                y[i] = 0.0
                m[i] = 0.0
        _finish(
            geo, y, m, float(k_used), sigma_m, w_max, w_min, outliers, rel_std, wk, cands, keys, row
        )
        used[k] = int(row[7])
        if not _row_ok(row):
            continue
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
    return (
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
    )


def warm_up() -> None:
    """Compile (or load from the on-disk cache) the kernel on a tiny input."""
    rec = np.array(
        [[0.2, 0.0, 0.0], [0.0, 0.2, 0.0], [0.0, 0.0, 0.2], [-0.1, -0.1, -0.1], [0.1, -0.2, 0.05]]
    )
    arr = np.linalg.norm(rec - np.array([2.0, 1.0, 0.5]), axis=1)[None, :] / _C
    solve_rows(np.ascontiguousarray(arr), rec, 0.05, 50.0, 0.3, True)
