"""One ``update`` call with isotropic direction noise (``update_iso``), compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math

import numpy as np

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array, IntArray
from uwb_companion.tracker.kernels._fuse import _fuse
from uwb_companion.tracker.kernels._layout import (
    _MAX_ANGLE_STD_RAD,
    _MAX_RANGE_M,
    _MAX_VAR_M2,
    C_RANGE_TOO_LONG,
    C_RANGE_TOO_SHORT,
    C_SKIPPED_INVALID,
    C_SKIPPED_NOT_OK,
    F_FLOOR2,
    F_RANGE_RATE,
    F_RMAX,
    F_RMIN,
    P_ALT_GAP,
    P_USE_ALT,
    P_USE_OWN,
    P_USE_PAYLOAD,
    POSITION_MAX_REL_STD,
    Outputs,
)
from uwb_companion.tracker.kernels._outputs import _changed_outputs
from uwb_companion.tracker.kernels._own import _altitude_at, _matrix_at, _own_at, _tangent_basis


@jit
def _bounded(a: Float64Array, limit: float) -> bool:
    ok = True
    for v in a.ravel():
        ok = ok and math.isfinite(v) and bool(abs(v) <= limit)
    return ok


@jit
def _range_var(p: Float64Array, c: Float64Array) -> float:
    """The variance of ``c`` along ``p`` (the range's, m²)."""
    v = 0.0
    for a in range(3):
        v += p[a] * (c[a, 0] * p[0] + c[a, 1] * p[1] + c[a, 2] * p[2])
    return float(v / (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]))


@jit
def _is_pd3(c: Float64Array) -> bool:
    """Cholesky of the symmetric 3×3 ``c`` succeeds (``np.linalg.cholesky``)."""
    l00 = c[0, 0]
    if not l00 > 0.0:
        return False
    l00 = math.sqrt(l00)
    l10 = c[1, 0] / l00
    l20 = c[2, 0] / l00
    d1 = c[1, 1] - l10 * l10
    if not d1 > 0.0:
        return False
    l11 = math.sqrt(d1)
    l21 = (c[2, 1] - l20 * l10) / l11
    d2: float = c[2, 2] - l20 * l20 - l21 * l21
    return d2 > 0.0


@jit
def update_iso(
    slot_all: IntArray,  # (n,) slot of each input row
    t_all: IntArray,  # (n,)
    ok: BoolArray,  # (n,)
    d: Float64Array,  # (n, 3) solver direction, body
    s_ang: Float64Array,  # (n,)
    rv: BoolArray,  # (n,)
    pos: Float64Array,  # (n, 3) solver position, body
    cov: Float64Array,  # (n, 3, 3)
    ru: IntArray,  # (<= n,) receivers used
    w_in: Float64Array,  # (n,) inverse range (NaN: none)
    ws_in: Float64Array,  # (n,) its std
    alt_pay_in: Float64Array,  # (n,) the neighbours' payload altitudes (NaN: none)
    vel_pay_in: Float64Array,  # (n, 3) their payload velocities, local NED (NaN: none)
    rate_in: Float64Array,  # (n,) inverse-range random-walk rate per row, m/s (empty: flight)
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    OS: Float64Array,
    ALTN: Float64Array,
    att_t: IntArray,
    att_q: Float64Array,
    pos_t: IntArray,
    pos_v: Float64Array,
    alt_t: IntArray,
    alt_v: Float64Array,
    cf: Float64Array,
    ci: IntArray,
    counts: IntArray,
) -> Outputs:
    """One ``update`` call with isotropic direction noise: the rows checked, sorted by time,
    put in local NED (direction, tangent basis, angular covariance; a valid range's position
    and covariance when usable, else counted as too short / too long), fused, and the outputs
    of the changed tracks."""
    n = t_all.shape[0]
    order = np.argsort(t_all, kind="mergesort")
    slot = np.empty(n, dtype=np.int64)
    tr = np.empty(n, dtype=np.int64)
    u = np.empty((n, 3))
    e = np.empty((n, 3, 2))
    A = np.zeros((n, 2, 2))
    own = np.empty((n, 3))
    has_pos = np.zeros(n, dtype=np.bool_)
    zp = np.zeros((n, 3))
    zc = np.zeros((n, 3, 3))
    recv = np.empty(n, dtype=np.int64)
    alt_own = np.full(n, math.nan)
    zw = np.full(n, math.nan)
    vw = np.full(n, math.nan)
    alt_pay = np.full(n, math.nan)
    vel_pay = np.full((n, 3), math.nan)
    rate = np.full(n, cf[F_RANGE_RATE])
    has_rate = rate_in.shape[0] == n
    Rb = np.empty((3, 3))
    eb = np.empty((3, 2))
    c = np.empty((3, 3))
    use_own = ci[P_USE_OWN] != 0
    use_alt = ci[P_USE_ALT] != 0 or ci[P_USE_PAYLOAD] != 0
    rmin, rmax = cf[F_RMIN], cf[F_RMAX]
    has_w = w_in.shape[0] == n and ws_in.shape[0] == n
    has_pay = alt_pay_in.shape[0] == n and vel_pay_in.shape[0] == n
    m = 0
    for i in order:
        if not ok[i]:
            counts[C_SKIPPED_NOT_OK] += 1
            continue
        dx, dy, dz = d[i, 0], d[i, 1], d[i, 2]
        s = s_ang[i]
        good = math.isfinite(dx) and math.isfinite(dy) and math.isfinite(dz)
        good = good and max(abs(dx), abs(dy), abs(dz)) <= 2.0
        nd = math.sqrt(dx * dx + dy * dy + dz * dz) if good else 0.0
        if not (good and 0.5 < nd < 1.5 and math.isfinite(s) and s > 0.0):
            counts[C_SKIPPED_INVALID] += 1
            continue
        t = t_all[i]
        ux, uy, uz = dx / nd, dy / nd, dz / nd
        _tangent_basis(ux, uy, uz, eb)
        var = min(s, _MAX_ANGLE_STD_RAD) ** 2 + cf[F_FLOOR2]
        A[m, 0, 0] = A[m, 1, 1] = var
        _matrix_at(att_t, att_q, t, Rb)
        for r in range(3):
            u[m, r] = Rb[r, 0] * ux + Rb[r, 1] * uy + Rb[r, 2] * uz
            for a in range(2):
                e[m, r, a] = Rb[r, 0] * eb[0, a] + Rb[r, 1] * eb[1, a] + Rb[r, 2] * eb[2, a]
        w_ok = False
        if has_w:
            wi, wsi = w_in[i], ws_in[i]
            w_ok = math.isfinite(wi) and math.isfinite(wsi) and 0.0 < wsi < 1e6 and abs(wi) < 1e6
        if rv[i] and _bounded(cov[i], _MAX_VAR_M2):  # as Tracker._position_part
            p = pos[i]
            for a in range(3):
                for b in range(3):
                    c[a, b] = 0.5 * (cov[i, a, b] + cov[i, b, a])
            if _bounded(p, _MAX_RANGE_M) and _is_pd3(c):
                r_pos = math.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2])
                if r_pos < rmin:
                    counts[C_RANGE_TOO_SHORT] += 1
                elif r_pos > 2.0 * rmax or c[0, 0] + c[1, 1] + c[2, 2] > _MAX_VAR_M2:
                    counts[C_RANGE_TOO_LONG] += 1
                elif not w_ok or _range_var(p, c) <= (POSITION_MAX_REL_STD * r_pos) ** 2:
                    has_pos[m] = True
                    for a in range(3):
                        zp[m, a] = Rb[a, 0] * p[0] + Rb[a, 1] * p[1] + Rb[a, 2] * p[2]
                    for a in range(3):
                        for b in range(3):
                            v = 0.0
                            for j in range(3):
                                rc = Rb[a, 0] * c[0, j] + Rb[a, 1] * c[1, j] + Rb[a, 2] * c[2, j]
                                v += rc * Rb[b, j]
                            zc[m, a, b] = v
        recv[m] = ru[i] if i < ru.shape[0] else 0
        _own_at(pos_t, pos_v, use_own, t, own[m])
        if use_alt:
            alt_own[m] = _altitude_at(alt_t, alt_v, ci[P_ALT_GAP], t)
        if w_ok:
            zw[m] = w_in[i]
            vw[m] = ws_in[i] * ws_in[i]
        if has_pay:
            alt_pay[m] = alt_pay_in[i]
            for a in range(3):
                vel_pay[m, a] = vel_pay_in[i, a]
        if has_rate and rate_in[i] > 0.0:
            rate[m] = min(rate_in[i], cf[F_RANGE_RATE])
        slot[m], tr[m] = slot_all[i], t
        m += 1
    changed = np.zeros(IS.shape[0], dtype=np.bool_)
    _fuse(
        slot[:m],
        tr[:m],
        u[:m],
        e[:m],
        A[:m],
        own[:m],
        has_pos[:m],
        zp[:m],
        zc[:m],
        recv[:m],
        alt_own[:m],
        zw[:m],
        vw[:m],
        alt_pay[:m],
        vel_pay[:m],
        rate[:m],
        pos_t,
        pos_v,
        X,
        P,
        LW,
        LR,
        IS,
        OS,
        ALTN,
        cf,
        ci,
        counts,
        changed,
    )
    return _changed_outputs(changed, X, P, LW, LR, IS, OS, att_t, att_q, pos_t, pos_v, cf, ci)
