"""The default TDoA solver's per-row arithmetic, written once for two back-ends.

Stage: pure core, private to :mod:`uwb_companion.solver.default`: the Python reference
(``default.solve_reference``) that the compiled kernel (:mod:`._compiled`) transcribes and is
tested against, and the covariance of the baselines.

Every quantity of one packet is a Python ``float`` (the one-packet path, ~50 ns per operation)
or an ``(N,)`` float64 array (the batched path, one numpy call per operation over N packets);
per-receiver values are a list of s floats or an ``(s, N)`` array (row i = receiver i). The
same function bodies run on both; the receiver loops have a batched twin (``_*_a``) that does,
element by element, the same operations in the same order over the ``(s, N)`` arrays.
IEEE-754 ``+ - * /`` and ``sqrt`` are correctly rounded in Python and in numpy, so a row
gets bit-identical results whether it is solved alone or in any batch (the replay golden test
relies on it, and ``tests/solver/test_default.py`` and ``test_batch_paths.py`` check it).
Hence the rules here:
no transcendental functions, no numpy reductions (sums over receivers are sequential), no
NaN or inf inside (missing receivers are zeros with a 0/1 mask), and no division that can be
by zero.

Model (all lengths in metres, ``y_i = c·t_i``): the emitter is at ``x = u / w`` (unit direction
``u``, inverse range ``w``) in body FRD; receiver ``i`` at ``p_i`` hears it at

    y_i = k + |x - p_i| = k' + f_i(u, w),     f_i = (S_i - 1) / w = (w b_i - 2 a_i) / (S_i + 1)
    a_i = u·p_i,  b_i = |p_i|²,  S_i = sqrt(1 - 2 w a_i + w² b_i) = |u - w p_i|       (1)

with the unknown emission time in ``k'``. ``f_i`` is smooth through ``w = 0`` (plane wave,
``f_i = -a_i``), which is why the inverse range behaves where range is unobservable. The
nuisance ``k'`` is removed by centring over the receivers used (the projection ``P``), so the
residual of row is ``r = P(y - f)`` and its Fisher information for (direction, w) is
``Jᵀ P J / (c σ_s)²`` (the Schur complement that accounts for the unknown emission time):

    ∂f_i/∂a_i = -1 / S_i,   ∂f_i/∂w = (b_i + a_i f_i) / (S_i (S_i + 1))                    (2)
"""

from __future__ import annotations

import functools
import math
from typing import Any, Final

import numpy as np

# A value: float (one packet) or (N,) float64 array (a batch). ``Any`` keeps one body for both.
V = Any
# Per-receiver values: a list of s values (one packet) or an (s, N) float64 array (a batch,
# row i = receiver i). ``Any`` again: indexing ``[i]`` gives receiver i in both.
VL = Any

# The constants of the default method live in ``_compiled`` (shared by this reference and the
# compiled kernel): numba bakes globals into its on-disk cache and only notices a change of the
# file that defines the kernel, so they must be defined there.
from uwb_companion.solver._compiled import (  # noqa: E402
    _S2_MIN,
    TINY,
)


class ScalarOps:
    """Back-end for one packet: Python floats."""

    @staticmethod
    def sqrt(x: V) -> V:
        return math.sqrt(x)

    @staticmethod
    def where(cond: V, a: V, b: V) -> V:
        return a if cond else b

    @staticmethod
    def logical_not(c: V) -> V:
        return not c

    @staticmethod
    def select_list(cond: V, a: VL, b: VL) -> VL:
        return a if cond else b

    @staticmethod
    def drop_receiver(m: VL, j: int) -> VL:
        return [0.0 * m[i] if i == j else m[i] for i in range(len(m))]

    @staticmethod
    def stack_receivers(m: VL) -> VL:
        return m

    @staticmethod
    def any(c: V) -> bool:
        return bool(c)

    @staticmethod
    def const(x: float, like: V) -> V:  # noqa: ARG004 - same signature as ArrayOps
        return x


class ArrayOps:
    """Back-end for a batch: (N,) float64 arrays."""

    @staticmethod
    def sqrt(x: V) -> V:
        return np.sqrt(x)

    @staticmethod
    def where(cond: V, a: V, b: V) -> V:
        return np.where(cond, a, b)

    @staticmethod
    def logical_not(c: V) -> V:
        return np.logical_not(c)

    @staticmethod
    def select_list(cond: V, a: V, b: V) -> V:
        # receiver "lists" are (s, N) arrays here: one call for all receivers
        return np.where(cond, a, b)

    @staticmethod
    def drop_receiver(m: V, j: int) -> V:
        out = np.array(m, copy=True)
        out[j] = 0.0 * m[j]
        return out

    @staticmethod
    def stack_receivers(m: VL) -> V:
        return np.stack(m)

    @staticmethod
    def any(c: V) -> bool:
        return bool(np.any(c))

    @staticmethod
    def const(x: float, like: V) -> V:
        return np.full(np.shape(like), x)


Ops = type[ScalarOps] | type[ArrayOps]


def sym3_inverse(
    xp: Ops, a11: V, a12: V, a13: V, a22: V, a23: V, a33: V
) -> tuple[V, V, V, V, V, V, V]:
    """Inverse of a symmetric 3×3 by cofactors: (i11, i12, i13, i22, i23, i33, det).

    A singular matrix gets its determinant floored (relative to its scale), so the inverse is
    huge but finite: an unobservable direction shows up as a huge variance, never as NaN.
    """
    c11 = a22 * a33 - a23 * a23
    c12 = a13 * a23 - a12 * a33
    c13 = a12 * a23 - a13 * a22
    c22 = a11 * a33 - a13 * a13
    c23 = a12 * a13 - a11 * a23
    c33 = a11 * a22 - a12 * a12
    det = a11 * c11 + a12 * c12 + a13 * c13
    scale = a11 + a22 + a33
    floor = scale * scale * scale * 1e-24 + TINY
    det = xp.where(det > floor, det, floor)
    return c11 / det, c12 / det, c13 / det, c22 / det, c23 / det, c33 / det, det


def tangent_basis(xp: Ops, ux: V, uy: V, uz: V) -> tuple[V, V, V, V, V, V]:
    """Two unit vectors ``e1, e2`` completing ``u`` to a right-handed orthonormal basis."""
    near_pole = abs(uz) > 0.9
    # e1 = u × ẑ / |…| away from the poles, u × x̂ / |…| near them.
    ax = xp.where(near_pole, 0.0 * ux, uy)
    ay = xp.where(near_pole, uz, -ux)
    az = xp.where(near_pole, -uy, 0.0 * ux)
    n = xp.sqrt(ax * ax + ay * ay + az * az)
    e1x, e1y, e1z = ax / n, ay / n, az / n
    e2x = uy * e1z - uz * e1y
    e2y = uz * e1x - ux * e1z
    e2z = ux * e1y - uy * e1x
    return e1x, e1y, e1z, e2x, e2y, e2z


class Geometry:
    """Receiver positions as Python floats (constants shared by every row)."""

    __slots__ = ("b", "cb", "cx", "cy", "cz", "px", "py", "pz", "s")

    def __init__(self, receivers_m: np.ndarray[Any, Any]) -> None:
        self.s = int(receivers_m.shape[0])
        self.px = [float(v) for v in receivers_m[:, 0]]
        self.py = [float(v) for v in receivers_m[:, 1]]
        self.pz = [float(v) for v in receivers_m[:, 2]]
        self.b = [
            self.px[i] * self.px[i] + self.py[i] * self.py[i] + self.pz[i] * self.pz[i]
            for i in range(self.s)
        ]
        # the same constants as (s, 1) columns for the batched back-end's (s, N) arrays
        self.cx = np.array(self.px, dtype=np.float64)[:, None]
        self.cy = np.array(self.py, dtype=np.float64)[:, None]
        self.cz = np.array(self.pz, dtype=np.float64)[:, None]
        self.cb = np.array(self.b, dtype=np.float64)[:, None]
        for col in (self.cx, self.cy, self.cz, self.cb):
            col.flags.writeable = False


def geometry_for(receivers_m: np.ndarray[Any, Any]) -> Geometry:
    """The :class:`Geometry` of a receiver layout, built once per layout.

    A ``functools`` cache keyed on the positions' bytes (a layout rarely changes, and a changed
    one is simply a new key), so the one-packet path does not rebuild the constants on every
    call. Geometry objects are never modified after construction, so sharing them is safe;
    this is the solver's only cross-call state.
    """
    rec = np.ascontiguousarray(receivers_m, dtype=np.float64)
    return _geometry_cached(rec.tobytes(), int(rec.shape[0]))


@functools.lru_cache(maxsize=16)
def _geometry_cached(key: bytes, s: int) -> Geometry:
    return Geometry(np.frombuffer(key, dtype=np.float64).reshape(s, 3))


def _rsum(terms: V, init: V) -> V:
    """Sums over receivers of (…, s, N) terms, in the scalar loops' order
    ``acc = init; for i: acc = acc + t_i`` (so bit-identical to them; never ``np.sum``, whose
    pairwise summation reorders, nor ``np.add.accumulate`` over a strided axis, which is slow).
    """
    acc = init + terms[..., 0, :]
    for i in range(1, terms.shape[-2]):
        np.add(acc, terms[..., i, :], out=acc)
    return acc


def plane_wave(xp: Ops, g: Geometry, y: VL, m: VL, inv_n: V, w_max: float) -> tuple[V, V, V, V]:
    """Far-field least-squares direction, then a linear inverse-range guess: (ux, uy, uz, w).

    ``y_c ≈ -P p · v`` is linear in ``v`` (≈ u) and always has a solution with ≥ 4 receivers
    not all in one plane; the curvature term ``y_c + a_c ≈ w (b - a²)_c / 2`` gives ``w``.
    """
    if xp is ArrayOps:
        return _plane_wave_a(g, y, m, inv_n, w_max)
    s = g.s
    mx = my = mz = my_ = 0.0 * inv_n
    for i in range(s):
        mx = mx + m[i] * g.px[i]
        my = my + m[i] * g.py[i]
        mz = mz + m[i] * g.pz[i]
        my_ = my_ + m[i] * y[i]
    mx, my, mz, my_ = mx * inv_n, my * inv_n, mz * inv_n, my_ * inv_n
    a11 = a12 = a13 = a22 = a23 = a33 = g1 = g2 = g3 = 0.0 * inv_n
    for i in range(s):
        cx = m[i] * (g.px[i] - mx)
        cy = m[i] * (g.py[i] - my)
        cz = m[i] * (g.pz[i] - mz)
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
    i11, i12, i13, i22, i23, i33, _ = sym3_inverse(xp, a11, a12, a13, a22, a23, a33)
    vx = i11 * g1 + i12 * g2 + i13 * g3
    vy = i12 * g1 + i22 * g2 + i23 * g3
    vz = i13 * g1 + i23 * g2 + i33 * g3
    vn = xp.sqrt(vx * vx + vy * vy + vz * vz)
    bad = vn < 1e-12
    vn = xp.where(bad, 1.0, vn)
    ux = xp.where(bad, 1.0, vx / vn)
    uy = xp.where(bad, 0.0, vy / vn)
    uz = xp.where(bad, 0.0, vz / vn)
    # curvature: e_i = y_c + a_c ≈ w q_c / 2 with q = b - a²
    a = [ux * g.px[i] + uy * g.py[i] + uz * g.pz[i] for i in range(s)]
    q = [g.b[i] - a[i] * a[i] for i in range(s)]
    ma = mq = 0.0 * inv_n
    for i in range(s):
        ma = ma + m[i] * a[i]
        mq = mq + m[i] * q[i]
    ma, mq = ma * inv_n, mq * inv_n
    num = den = 0.0 * inv_n
    for i in range(s):
        e = m[i] * ((y[i] - my_) + (a[i] - ma))
        h = m[i] * (0.5 * (q[i] - mq))
        num = num + e * h
        den = den + h * h
    w = num / (den + TINY)
    w = xp.where(w > 0.0, w, 0.0)
    w = xp.where(w < w_max, w, w_max)
    return ux, uy, uz, w


def residuals(
    xp: Ops, g: Geometry, y: VL, m: VL, inv_n: V, ux: V, uy: V, uz: V, w: V
) -> tuple[VL, V, VL, VL]:
    """Centred residuals ``r_i = P(y - f)``, their sum of squares, and ``S_i``, ``a_i``."""
    if xp is ArrayOps:
        return _residuals_a(g, y, m, inv_n, ux, uy, uz, w)
    s = g.s
    where, sqrt = xp.where, xp.sqrt
    px, py, pz, pb = g.px, g.py, g.pz, g.b
    z: VL = []
    ss: VL = []
    aa: VL = []
    zbar = 0.0 * inv_n
    ww = w * w
    w2 = 2.0 * w
    for i in range(s):
        a = ux * px[i] + uy * py[i] + uz * pz[i]
        s2 = 1.0 - w2 * a + ww * pb[i]
        s2 = where(s2 > _S2_MIN, s2, _S2_MIN)
        si = sqrt(s2)
        f = (w * pb[i] - 2.0 * a) / (si + 1.0)  # eq. (1)
        zi = y[i] - f
        z.append(zi)
        ss.append(si)
        aa.append(a)
        zbar = zbar + m[i] * zi
    zbar = zbar * inv_n
    r: VL = []
    cost = 0.0 * inv_n
    for i in range(s):
        ri = m[i] * (z[i] - zbar)
        r.append(ri)
        cost = cost + ri * ri
    return r, cost, ss, aa


def jacobian(
    g: Geometry,
    m: VL,
    inv_n: V,
    basis: tuple[V, V, V, V, V, V],
    w: V,
    ss: VL,
    aa: VL,
) -> tuple[VL, VL, VL]:
    """Centred Jacobian columns of ``f`` for (δ1, δ2, w): ``P ∂f/∂θ`` (eq. 2)."""
    if isinstance(m, np.ndarray):
        return _jacobian_a(g, m, inv_n, basis, w, ss, aa)
    e1x, e1y, e1z, e2x, e2y, e2z = basis
    s = g.s
    j1: VL = []
    j2: VL = []
    j3: VL = []
    b1 = b2 = b3 = 0.0 * inv_n
    for i in range(s):
        si = ss[i]
        a = aa[i]
        f = (w * g.b[i] - 2.0 * a) / (si + 1.0)
        d1 = -(g.px[i] * e1x + g.py[i] * e1y + g.pz[i] * e1z) / si
        d2 = -(g.px[i] * e2x + g.py[i] * e2y + g.pz[i] * e2z) / si
        d3 = (g.b[i] + a * f) / (si * (si + 1.0))
        j1.append(d1)
        j2.append(d2)
        j3.append(d3)
        b1 = b1 + m[i] * d1
        b2 = b2 + m[i] * d2
        b3 = b3 + m[i] * d3
    b1, b2, b3 = b1 * inv_n, b2 * inv_n, b3 * inv_n
    for i in range(s):
        j1[i] = m[i] * (j1[i] - b1)
        j2[i] = m[i] * (j2[i] - b2)
        j3[i] = m[i] * (j3[i] - b3)
    return j1, j2, j3


def normal_matrix(j1: VL, j2: VL, j3: VL, r: VL | None) -> tuple[V, V, V, V, V, V, V, V, V]:
    """``H = JᵀJ`` (6 entries) and ``Jᵀr`` (3 entries; zeros when ``r`` is None)."""
    if isinstance(j1, np.ndarray) and j1.ndim == 2:
        return _normal_matrix_a(j1, j2, j3, r)
    h11 = h12 = h13 = h22 = h23 = h33 = g1 = g2 = g3 = 0.0 * j1[0]
    for i in range(len(j1)):
        h11 = h11 + j1[i] * j1[i]
        h12 = h12 + j1[i] * j2[i]
        h13 = h13 + j1[i] * j3[i]
        h22 = h22 + j2[i] * j2[i]
        h23 = h23 + j2[i] * j3[i]
        h33 = h33 + j3[i] * j3[i]
        if r is not None:
            g1 = g1 + j1[i] * r[i]
            g2 = g2 + j2[i] * r[i]
            g3 = g3 + j3[i] * r[i]
    return h11, h12, h13, h22, h23, h33, g1, g2, g3


def _lm_step(
    xp: Ops,
    g: Geometry,
    y: VL,
    m: VL,
    inv_n: V,
    st: list[Any],
    w_max: V,
    tol_m2: float,
) -> list[Any]:
    """One LM iteration on the state [ux, uy, uz, w, cost, lam, nu, active, r, ss, aa]."""
    ux, uy, uz, w, cost, lam, nu, active, r, ss, aa = st
    basis = tangent_basis(xp, ux, uy, uz)
    j1, j2, j3 = jacobian(g, m, inv_n, basis, w, ss, aa)
    h11, h12, h13, h22, h23, h33, g1, g2, g3 = normal_matrix(j1, j2, j3, r)
    d11 = h11 + lam * (h11 + 1e-18)
    d22 = h22 + lam * (h22 + 1e-18)
    d33 = h33 + lam * (h33 + 1e-18)
    i11, i12, i13, i22, i23, i33, _ = sym3_inverse(xp, d11, h12, h13, d22, h23, d33)
    s1 = i11 * g1 + i12 * g2 + i13 * g3
    s2 = i12 * g1 + i22 * g2 + i23 * g3
    s3 = i13 * g1 + i23 * g2 + i33 * g3
    # active set: at a bound of w with the step pushing out, step the direction alone
    pinned = ((w <= 0.0) & (s3 < 0.0)) | ((w >= w_max) & (s3 > 0.0))
    det2 = d11 * d22 - h12 * h12
    det2 = xp.where(det2 > TINY, det2, TINY)
    s1 = xp.where(pinned, (d22 * g1 - h12 * g2) / det2, s1)
    s2 = xp.where(pinned, (d11 * g2 - h12 * g1) / det2, s2)
    s3 = xp.where(pinned, 0.0 * s3, s3)
    e1x, e1y, e1z, e2x, e2y, e2z = basis
    tx = ux + s1 * e1x + s2 * e2x
    ty = uy + s1 * e1y + s2 * e2y
    tz = uz + s1 * e1z + s2 * e2z
    tn = xp.sqrt(tx * tx + ty * ty + tz * tz)
    tx, ty, tz = tx / tn, ty / tn, tz / tn
    tw = w + s3
    tw = xp.where(tw > 0.0, tw, 0.0)
    tw = xp.where(tw < w_max, tw, w_max)
    tr, tcost, tss, taa = residuals(xp, g, y, m, inv_n, tx, ty, tz, tw)
    keep = active & (tcost < cost)
    gain = cost - tcost
    # predicted decrease of the linearised step (≥ 0): small = nothing left to gain
    predicted = s1 * g1 + s2 * g2 + s3 * g3
    ux = xp.where(keep, tx, ux)
    uy = xp.where(keep, ty, uy)
    uz = xp.where(keep, tz, uz)
    w = xp.where(keep, tw, w)
    cost = xp.where(keep, tcost, cost)
    r = xp.select_list(keep, tr, r)
    ss = xp.select_list(keep, tss, ss)
    aa = xp.select_list(keep, taa, aa)
    # Nielsen's damping update from the gain ratio ρ = actual / predicted decrease
    pred2 = 2.0 * predicted - (
        s1 * (h11 * s1 + h12 * s2 + h13 * s3)
        + s2 * (h12 * s1 + h22 * s2 + h23 * s3)
        + s3 * (h13 * s1 + h23 * s2 + h33 * s3)
    )
    rho = gain / xp.where(pred2 > TINY, pred2, TINY)
    rho = xp.where(rho < 1.0, rho, 1.0)
    rho = xp.where(rho > 0.0, rho, 0.0)
    t = 2.0 * rho - 1.0
    shrink = 1.0 - t * t * t
    shrink = xp.where(shrink > 1.0 / 3.0, shrink, 1.0 / 3.0)
    lam = xp.where(keep, lam * shrink, lam * nu)
    nu = xp.where(keep, 2.0 + 0.0 * nu, nu * 2.0)
    lam = xp.where(lam > 1e-9, lam, 1e-9)
    lam = xp.where(lam < 1e12, lam, 1e12)  # frozen rows keep their state: no overflow
    nu = xp.where(nu < 1e6, nu, 1e6)
    done = (
        (keep & (gain < tol_m2))
        | (xp.logical_not(keep) & (predicted < tol_m2))
        | (lam > 1e10)
        | (cost <= 0.0)
    )
    active = active & xp.logical_not(done)
    return [ux, uy, uz, w, cost, lam, nu, active, r, ss, aa]


def levenberg_marquardt(
    xp: Ops,
    g: Geometry,
    y: VL,
    m: VL,
    inv_n: V,
    start: tuple[V, V, V, V],
    w_max: V,
    max_iter: int,
    tol_m2: float,
) -> tuple[V, V, V, V, V]:
    """Bounded LM on (direction, inverse range): returns (ux, uy, uz, w, cost).

    Direction steps live in the tangent plane of ``u`` and are renormalised; ``w`` is projected
    onto ``[0, w_max]`` (at a bound, the direction steps alone). Marquardt damping
    ``λ diag(H)``; a step is kept only if it lowers the cost. A row stops (is frozen) once a
    kept step gains, or a rejected step promises, less than ``tol_m2`` of cost (set by the
    caller to a small fraction of σ², so the estimate no longer moves on the scale of its own
    uncertainty), or its damping blows up. Frozen rows never change again, so a row's result
    does not depend on how many iterations the other rows of its batch need; in the batched
    back-end frozen rows are dropped from the working set as they accumulate.
    """
    ux, uy, uz, w = start
    r, cost, ss, aa = residuals(xp, g, y, m, inv_n, ux, uy, uz, w)
    lam = xp.const(1e-3, inv_n)
    nu = xp.const(2.0, inv_n)
    active = xp.const(1.0, inv_n) > 0.0
    st: list[Any] = [ux, uy, uz, w, cost, lam, nu, active, r, ss, aa]
    if xp is ScalarOps:
        for _ in range(max_iter):
            st = _lm_step(xp, g, y, m, inv_n, st, w_max, tol_m2)
            if not st[7]:
                break
        return st[0], st[1], st[2], st[3], st[4]
    # batched: keep the final (ux, uy, uz, w, cost) of every row; iterate on the active ones
    final = [np.array(v, dtype=np.float64, copy=True) for v in st[:5]]
    idx = np.arange(np.shape(inv_n)[0])
    yw, mw, nw, wmw = y, m, inv_n, w_max
    left = max_iter
    while left > 0:
        if idx.size <= LM_SCALAR_ROWS:
            # a few rows left: finish them one by one with Python floats (a numpy step costs
            # as much as ~15 scalar row-steps); the same arithmetic, so the same bits
            _lm_finish_scalar(g, yw, mw, nw, st, wmw, tol_m2, left, idx, final)
            break
        st = _lm_step(xp, g, yw, mw, nw, st, wmw, tol_m2)
        left -= 1
        act = st[7]
        n_act = int(np.count_nonzero(act))
        if n_act == 0 or n_act < 0.7 * idx.size or left == 0:
            for q in range(5):
                final[q][idx] = st[q]
            if n_act == 0 or left == 0:
                break
            keep = np.flatnonzero(act)
            idx = idx[keep]
            yw = yw[:, keep]
            mw = mw[:, keep]
            nw = nw[keep]
            if not isinstance(wmw, float):
                wmw = wmw[keep]
            st = [
                *(v[keep] for v in st[:8]),
                *(v[:, keep] for v in st[8:]),
            ]
    return final[0], final[1], final[2], final[3], final[4]


LM_SCALAR_ROWS: Final = 12
"""The batched LM hands its working set to the scalar back-end once this few rows are left."""


def _lm_finish_scalar(
    g: Geometry,
    y: V,
    m: V,
    inv_n: V,
    st: list[Any],
    w_max: V,
    tol_m2: float,
    left: int,
    idx: np.ndarray[Any, Any],
    final: list[np.ndarray[Any, Any]],
) -> None:
    """Run the remaining ``left`` LM iterations of the batched rows ``idx`` one row at a time
    in the scalar back-end, writing each row's (ux, uy, uz, w, cost) into ``final``."""
    cols = [v.tolist() for v in st[:8]]
    lists = [v.T.tolist() for v in st[8:]]
    yr, mr, nr = y.T.tolist(), m.T.tolist(), inv_n.tolist()
    wm = [w_max] * idx.size if isinstance(w_max, float) else w_max.tolist()
    for j in range(idx.size):
        row: list[Any] = [c[j] for c in cols] + [lst[j] for lst in lists]
        if row[7]:
            for _ in range(left):
                row = _lm_step(ScalarOps, g, yr[j], mr[j], nr[j], row, wm[j], tol_m2)
                if not row[7]:
                    break
        i = idx[j]
        for q in range(5):
            final[q][i] = row[q]


def chan_roots(
    xp: Ops, g: Geometry, y: VL, m: VL, inv_n: V, w_max: float
) -> tuple[tuple[V, V, V, V], tuple[V, V, V, V], V]:
    """The two closed-form (Chan-style) candidates, as (ux, uy, uz, w) starts, and ``real``.

    ``|x - p_i| = y_i - k`` squared is linear in (x, k, ρ = |x|² - k²):
    ``2 x·p_i - 2 k y_i - ρ = b_i - y_i²``. Centring removes ρ; least squares in ``x`` for a
    given ``k`` gives ``x = α + k β``; putting ρ back gives a quadratic in ``k``. With 4
    receivers its two roots are the two exact TDoA solutions (the two-root ambiguity); with
    more, they are approximate. Where the quadratic has no real root (noise), both candidates
    are its vertex and ``real`` is false.
    """
    if xp is ArrayOps:
        mx, my, mz, ybar, c0, a11, a12, a13, a22, a23, a33, hx, hy, hz, gx, gy, gz = _chan_sums_a(
            g, y, m, inv_n
        )
        return _chan_finish(
            xp, mx, my, mz, ybar, c0, a11, a12, a13, a22, a23, a33, hx, hy, hz, gx, gy, gz, w_max
        )
    s = g.s
    mx = my = mz = ybar = c0 = 0.0 * inv_n
    for i in range(s):
        mx = mx + m[i] * g.px[i]
        my = my + m[i] * g.py[i]
        mz = mz + m[i] * g.pz[i]
        ybar = ybar + m[i] * y[i]
        c0 = c0 + m[i] * (g.b[i] - y[i] * y[i])
    mx, my, mz, ybar, c0 = mx * inv_n, my * inv_n, mz * inv_n, ybar * inv_n, c0 * inv_n
    a11 = a12 = a13 = a22 = a23 = a33 = 0.0 * inv_n
    hx = hy = hz = gx = gy = gz = 0.0 * inv_n
    for i in range(s):
        cx = m[i] * (g.px[i] - mx)
        cy = m[i] * (g.py[i] - my)
        cz = m[i] * (g.pz[i] - mz)
        yc = m[i] * (y[i] - ybar)
        hc = m[i] * ((g.b[i] - y[i] * y[i]) - c0)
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
    return _chan_finish(
        xp, mx, my, mz, ybar, c0, a11, a12, a13, a22, a23, a33, hx, hy, hz, gx, gy, gz, w_max
    )


def _chan_finish(
    xp: Ops,
    mx: V,
    my: V,
    mz: V,
    ybar: V,
    c0: V,
    a11: V,
    a12: V,
    a13: V,
    a22: V,
    a23: V,
    a33: V,
    hx: V,
    hy: V,
    hz: V,
    gx: V,
    gy: V,
    gz: V,
    w_max: float,
) -> tuple[tuple[V, V, V, V], tuple[V, V, V, V], V]:
    """The per-row part of :func:`chan_roots` after its sums over receivers."""
    i11, i12, i13, i22, i23, i33, _ = sym3_inverse(xp, a11, a12, a13, a22, a23, a33)
    hx, hy, hz = 0.5 * hx, 0.5 * hy, 0.5 * hz
    alx = i11 * hx + i12 * hy + i13 * hz
    aly = i12 * hx + i22 * hy + i23 * hz
    alz = i13 * hx + i23 * hy + i33 * hz
    bex = i11 * gx + i12 * gy + i13 * gz
    bey = i12 * gx + i22 * gy + i23 * gz
    bez = i13 * gx + i23 * gy + i33 * gz
    # ρ = mean(2 x·p - 2 k y - (b - y²)) = |x|² - k² with x = α + k β:
    # (|β|² - 1) k² + (2 α·β - 2 β·p̄ + 2 ȳ) k + (|α|² - 2 α·p̄ + c0) = 0
    qa = bex * bex + bey * bey + bez * bez - 1.0
    qb = (
        2.0 * (alx * bex + aly * bey + alz * bez)
        - 2.0 * (bex * mx + bey * my + bez * mz)
        + 2.0 * ybar
    )
    qc = alx * alx + aly * aly + alz * alz - 2.0 * (alx * mx + aly * my + alz * mz) + c0
    disc = qb * qb - 4.0 * qa * qc
    real = disc >= 0.0
    sq = xp.sqrt(xp.where(real, disc, 0.0))
    sgn = xp.where(qb >= 0.0, 1.0, -1.0)
    qq = -0.5 * (qb + sgn * sq)
    qq = xp.where(abs(qq) > 1e-300, qq, 1e-300)
    qa_safe = xp.where(abs(qa) > 1e-12, qa, xp.where(qa >= 0.0, 1e-12, -1e-12))
    k1 = qq / qa_safe
    k2 = qc / qq
    # near-far-field |qa| ≈ 0: the first root runs off to infinity; the second stays finite
    starts = []
    for k in (k1, k2):
        x = alx + k * bex
        yy = aly + k * bey
        z = alz + k * bez
        nrm = xp.sqrt(x * x + yy * yy + z * z)
        bad = nrm < 1e-9
        nrm = xp.where(bad, 1.0, nrm)
        w = xp.where(bad, w_max, 1.0 / nrm)
        w = xp.where(w < w_max, w, w_max)
        starts.append(
            (
                xp.where(bad, 1.0, x / nrm),
                xp.where(bad, 0.0, yy / nrm),
                xp.where(bad, 0.0, z / nrm),
                w,
            )
        )
    return starts[0], starts[1], real


class Subset:
    """Rows of a value meeting ``cond``: all-or-nothing for a float, fancy indexing for arrays.

    Lets one orchestration body run a stage on the rows that need it, in both back-ends.
    """

    __slots__ = ("empty", "idx", "scalar")

    def __init__(self, xp: Ops, cond: V) -> None:
        self.scalar = xp is ScalarOps
        if self.scalar:
            self.idx = None
            self.empty = not bool(cond)
        else:
            self.idx = np.flatnonzero(cond)
            self.empty = self.idx.size == 0

    def take(self, v: V) -> V:
        if self.scalar or isinstance(v, float):
            return v
        return v[self.idx]

    def take_r(self, v: V) -> V:
        """Rows of a receiver list (scalar: the list; batched: columns of the (s, N) array)."""
        if self.scalar:
            return v
        return v[:, self.idx]

    def put(self, full: V, part: V) -> V:
        if self.scalar:
            return part
        out = np.array(full, copy=True)
        out[self.idx] = part
        return out


# -- the batched back-end's receiver loops, vectorised over receivers -------------------------
# Receiver "lists" of the batched back-end are (s, N) arrays (row i = receiver i). These bodies
# perform, element by element, exactly the operations of the scalar loops above, in the same
# order (products and differences broadcast over (s, N); the sums over receivers go through
# ``_rsum``, which is sequential), so a row's result stays bit-identical in both back-ends.


def _plane_wave_a(g: Geometry, y: V, m: V, inv_n: V, w_max: float) -> tuple[V, V, V, V]:
    xp = ArrayOps
    z = 0.0 * inv_n
    mx, my, mz, my_ = _rsum(np.stack((m * g.cx, m * g.cy, m * g.cz, m * y)), z)
    mx, my, mz, my_ = mx * inv_n, my * inv_n, mz * inv_n, my_ * inv_n
    cx = m * (g.cx - mx)
    cy = m * (g.cy - my)
    cz = m * (g.cz - mz)
    yc = m * (y - my_)
    a11, a12, a13, a22, a23, a33, g1, g2, g3 = _rsum(
        np.stack(
            (
                cx * cx,
                cx * cy,
                cx * cz,
                cy * cy,
                cy * cz,
                cz * cz,
                -(cx * yc),
                -(cy * yc),
                -(cz * yc),
            )
        ),
        z,
    )
    i11, i12, i13, i22, i23, i33, _ = sym3_inverse(xp, a11, a12, a13, a22, a23, a33)
    vx = i11 * g1 + i12 * g2 + i13 * g3
    vy = i12 * g1 + i22 * g2 + i23 * g3
    vz = i13 * g1 + i23 * g2 + i33 * g3
    vn = xp.sqrt(vx * vx + vy * vy + vz * vz)
    bad = vn < 1e-12
    vn = xp.where(bad, 1.0, vn)
    ux = xp.where(bad, 1.0, vx / vn)
    uy = xp.where(bad, 0.0, vy / vn)
    uz = xp.where(bad, 0.0, vz / vn)
    a = ux * g.cx + uy * g.cy + uz * g.cz
    q = g.cb - a * a
    ma, mq = _rsum(np.stack((m * a, m * q)), z)
    ma, mq = ma * inv_n, mq * inv_n
    e = m * ((y - my_) + (a - ma))
    h = m * (0.5 * (q - mq))
    num, den = _rsum(np.stack((e * h, h * h)), z)
    w = num / (den + TINY)
    w = xp.where(w > 0.0, w, 0.0)
    w = xp.where(w < w_max, w, w_max)
    return ux, uy, uz, w


def _residuals_a(g: Geometry, y: V, m: V, inv_n: V, ux: V, uy: V, uz: V, w: V) -> tuple[V, V, V, V]:
    z = 0.0 * inv_n
    ww = w * w
    w2 = 2.0 * w
    a = ux * g.cx + uy * g.cy + uz * g.cz
    s2 = 1.0 - w2 * a + ww * g.cb
    s2 = np.where(s2 > _S2_MIN, s2, _S2_MIN)
    si = np.sqrt(s2)
    f = (w * g.cb - 2.0 * a) / (si + 1.0)  # eq. (1)
    zi = y - f
    zbar = _rsum(m * zi, z) * inv_n
    r = m * (zi - zbar)
    cost = _rsum(r * r, z)
    return r, cost, si, a


def _jacobian_a(
    g: Geometry,
    m: V,
    inv_n: V,
    basis: tuple[V, V, V, V, V, V],
    w: V,
    ss: V,
    aa: V,
) -> tuple[V, V, V]:
    e1x, e1y, e1z, e2x, e2y, e2z = basis
    z = 0.0 * inv_n
    f = (w * g.cb - 2.0 * aa) / (ss + 1.0)
    d1 = -(g.cx * e1x + g.cy * e1y + g.cz * e1z) / ss
    d2 = -(g.cx * e2x + g.cy * e2y + g.cz * e2z) / ss
    d3 = (g.cb + aa * f) / (ss * (ss + 1.0))
    t = np.empty((3, *d1.shape))
    np.multiply(m, d1, out=t[0])
    np.multiply(m, d2, out=t[1])
    np.multiply(m, d3, out=t[2])
    b1, b2, b3 = _rsum(t, z)
    b1, b2, b3 = b1 * inv_n, b2 * inv_n, b3 * inv_n
    return m * (d1 - b1), m * (d2 - b2), m * (d3 - b3)


def _normal_matrix_a(j1: V, j2: V, j3: V, r: V | None) -> tuple[V, V, V, V, V, V, V, V, V]:
    z = 0.0 * j1[0]
    t = np.empty((6 if r is None else 9, *j1.shape))
    np.multiply(j1, j1, out=t[0])
    np.multiply(j1, j2, out=t[1])
    np.multiply(j1, j3, out=t[2])
    np.multiply(j2, j2, out=t[3])
    np.multiply(j2, j3, out=t[4])
    np.multiply(j3, j3, out=t[5])
    if r is None:
        h11, h12, h13, h22, h23, h33 = _rsum(t, z)
        return h11, h12, h13, h22, h23, h33, z, z, z
    np.multiply(j1, r, out=t[6])
    np.multiply(j2, r, out=t[7])
    np.multiply(j3, r, out=t[8])
    h11, h12, h13, h22, h23, h33, g1, g2, g3 = _rsum(t, z)
    return h11, h12, h13, h22, h23, h33, g1, g2, g3


def _chan_sums_a(g: Geometry, y: V, m: V, inv_n: V) -> tuple[V, ...]:
    z = 0.0 * inv_n
    bmy = g.cb - y * y
    mx, my, mz, ybar, c0 = _rsum(np.stack((m * g.cx, m * g.cy, m * g.cz, m * y, m * bmy)), z)
    mx, my, mz, ybar, c0 = mx * inv_n, my * inv_n, mz * inv_n, ybar * inv_n, c0 * inv_n
    cx = m * (g.cx - mx)
    cy = m * (g.cy - my)
    cz = m * (g.cz - mz)
    yc = m * (y - ybar)
    hc = m * (bmy - c0)
    sums = _rsum(
        np.stack(
            (
                cx * cx,
                cx * cy,
                cx * cz,
                cy * cy,
                cy * cz,
                cz * cz,
                cx * hc,
                cy * hc,
                cz * hc,
                cx * yc,
                cy * yc,
                cz * yc,
            )
        ),
        z,
    )
    return (mx, my, mz, ybar, c0, *sums)
