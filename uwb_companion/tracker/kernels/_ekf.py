"""The mixture EKF on one track: predict (equations 1-2), the bearing and linear updates
(equations 3-4, 6-7, Joseph form), prune and the range-evidence weights, compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array
from uwb_companion.tracker.kernels._layout import (
    _LOG_CONSIDER,
    _LOG_PRUNE,
    _MIN_RANGE_M,
    F_ACCEL,
    F_BIAS_TAU,
    STATE_DIM,
)


@jit(inline=True)
def _predict(
    x: Float64Array, P: Float64Array, nc: int, dt: float, cf: Float64Array, bias_std: float
) -> None:
    """Equations 1-2 on the ``nc`` components, in place (``dt`` > 0); ``bias_std``: the
    track's altitude-bias std."""
    phi = math.exp(-dt / cf[F_BIAS_TAU])
    q = cf[F_ACCEL] ** 2
    q3 = q * dt**3 / 3.0
    q2 = q * dt**2 / 2.0
    q1 = q * dt
    qb = bias_std**2 * (1.0 - phi * phi)
    for k in range(nc):
        for i in range(3):
            x[k, i] += dt * x[k, 3 + i]
        x[k, 6] *= phi
        for i in range(3):  # F P: rows 0-2 += dt rows 3-5 (read before any write to them)
            for c in range(STATE_DIM):
                P[k, i, c] += dt * P[k, 3 + i, c]
        for c in range(STATE_DIM):
            P[k, 6, c] *= phi
        for r in range(STATE_DIM):  # (F P) Fᵀ: columns likewise
            for i in range(3):
                P[k, r, i] += dt * P[k, r, 3 + i]
            P[k, r, 6] *= phi
        for i in range(3):
            P[k, i, i] += q3
            P[k, i, 3 + i] += q2
            P[k, 3 + i, i] += q2
            P[k, 3 + i, 3 + i] += q1
        P[k, 6, 6] += qb
        for r in range(STATE_DIM):  # _symmetrise(P[k]), without the view
            for c in range(r + 1, STATE_DIM):
                v = (P[k, r, c] + P[k, c, r]) * 0.5
                P[k, r, c] = v
                P[k, c, r] = v


@jit
def _predict_position(
    x: Float64Array,
    P: Float64Array,
    nc: int,
    dt: float,
    cf: Float64Array,
    xs: Float64Array,
    ps: Float64Array,
) -> None:
    """``_predict`` of the position and its covariance block only (all the outputs read),
    into ``xs[:, :3]``, ``ps[:, :3, :3]``: the same operations in the same order, so the same
    values."""
    q3 = cf[F_ACCEL] ** 2 * dt**3 / 3.0
    for k in range(nc):
        for i in range(3):
            xs[k, i] = x[k, i] + dt * x[k, 3 + i]
        for i in range(3):
            for j in range(3):
                a = P[k, i, j] + dt * P[k, 3 + i, j]  # F P, rows
                a3 = P[k, i, 3 + j] + dt * P[k, 3 + i, 3 + j]
                ps[k, i, j] = a + dt * a3  # (F P) Fᵀ, columns
            ps[k, i, i] += q3
        for i in range(3):
            for j in range(i + 1, 3):
                v = (ps[k, i, j] + ps[k, j, i]) * 0.5
                ps[k, i, j] = v
                ps[k, j, i] = v


@jit(inline=True)
def _symmetrise(p: Float64Array, n: int) -> None:
    """``p[:n, :n] = (p + pᵀ) / 2``, in place."""
    for r in range(n):
        for c in range(r + 1, n):
            v = (p[r, c] + p[c, r]) * 0.5
            p[r, c] = v
            p[c, r] = v


@jit(inline=True)
def _normalise(lw: Float64Array, nc: int) -> None:
    """``lw[:nc]`` -= its logsumexp."""
    top = -math.inf
    for k in range(nc):
        top = max(top, lw[k])
    if not math.isfinite(top):
        top = 0.0
    s = 0.0
    for k in range(nc):
        s += math.exp(lw[k] - top)
    lse = top + math.log(s) if s > 0.0 else -math.inf
    for k in range(nc):
        lw[k] = lw[k] - lse


@jit(inline=True)
def _finite_state(xn: Float64Array, Pn: Float64Array, k: int) -> bool:
    for i in range(STATE_DIM):
        if not math.isfinite(xn[k, i]):
            return False
        for j in range(STATE_DIM):
            if not math.isfinite(Pn[k, i, j]):
                return False
    return True


@jit(inline=True)
def _commit(
    x: Float64Array,
    P: Float64Array,
    lw: Float64Array,
    nc: int,
    xn: Float64Array,
    Pn: Float64Array,
    lwn: Float64Array,
    keep: BoolArray,
) -> int:
    """Copy the kept components of the updated mixture into the track; its new count."""
    m = 0
    for k in range(nc):
        if keep[k]:
            for i in range(STATE_DIM):  # x[m] = xn[k], P[m] = Pn[k], without views
                x[m, i] = xn[k, i]
                for j in range(STATE_DIM):
                    P[m, i, j] = Pn[k, i, j]
            lw[m] = lwn[k]
            m += 1
    if m < nc:
        _normalise(lw, m)
    return m


@jit(inline=True)
def _a_minus_khp(
    P: Float64Array, K: Float64Array, HP: Float64Array, d: int, Pn: Float64Array, k: int
) -> None:
    """``Pn[k] = A = P[k] − K (H P)``, the first half of the Joseph form (``K`` (7, d)).
    The stacks and an index, not ``P[k]``: no view (and its reference counts) per call."""
    for r in range(STATE_DIM):
        for c in range(STATE_DIM):
            v = 0.0
            for a in range(d):
                v += K[r, a] * HP[a, c]
            Pn[k, r, c] = P[k, r, c] - v


@jit(inline=True)
def _minus_mkt(Pn: Float64Array, k: int, M: Float64Array, K: Float64Array, d: int) -> None:
    """``Pn[k] = A − M Kᵀ`` with ``Pn[k]`` holding ``A`` and ``M = A Hᵀ − K R``: the Joseph form
    ``A − (A Hᵀ) Kᵀ + K R Kᵀ``, symmetric, so its upper triangle is computed and mirrored."""
    for r in range(STATE_DIM):
        for c in range(r, STATE_DIM):
            v = 0.0
            for a in range(d):
                v += M[r, a] * K[c, a]
            v = Pn[k, r, c] - v
            Pn[k, r, c] = v
            Pn[k, c, r] = v


@jit
def _bearing_update(
    x: Float64Array,
    P: Float64Array,
    lw: Float64Array,
    nc: int,
    own: Float64Array,
    u: Float64Array,
    e: Float64Array,
    R: Float64Array,
    gate_d2: float,
    xn: Float64Array,
    Pn: Float64Array,
    lwn: Float64Array,
    keep: BoolArray,
    wv: Float64Array,
    wb: BoolArray,
    wm: Float64Array,
) -> int:
    """Equations 3 and 6-7 with ``mixture.update``'s gate. Returns the new component count
    (0: rejected, the mixture unchanged)."""
    d2s, oks, h = wv[0], wb[0], wv[1]
    # 7×7 scratch, the parts used: H3 (2, 3), PHt (7, 2), K (7, 2), HP (2, 7), A Hᵀ (7, 2)
    H3, PHt, K, HP, AHt = wm[0], wm[1], wm[2], wm[3], wm[4]
    wmax = -math.inf
    for k in range(nc):
        wmax = max(wmax, lw[k])
    d2_min = math.inf
    for k in range(nc):
        r0, r1, r2 = x[k, 0] - own[0], x[k, 1] - own[1], x[k, 2] - own[2]
        nn = max(math.sqrt(r0 * r0 + r1 * r1 + r2 * r2), _MIN_RANGE_M)
        h[0], h[1], h[2] = r0 / nn, r1 / nn, r2 / nn
        eh0 = h[0] * e[0, 0] + h[1] * e[1, 0] + h[2] * e[2, 0]
        eh1 = h[0] * e[0, 1] + h[1] * e[1, 1] + h[2] * e[2, 1]
        y0, y1 = -eh0, -eh1
        for i in range(3):
            H3[0, i] = (e[i, 0] - eh0 * h[i]) / nn
            H3[1, i] = (e[i, 1] - eh1 * h[i]) / nn
        valid = h[0] * u[0] + h[1] * u[1] + h[2] * u[2] > 0.0
        for r in range(STATE_DIM):
            for a in range(2):
                PHt[r, a] = P[k, r, 0] * H3[a, 0] + P[k, r, 1] * H3[a, 1] + P[k, r, 2] * H3[a, 2]
        s00 = H3[0, 0] * PHt[0, 0] + H3[0, 1] * PHt[1, 0] + H3[0, 2] * PHt[2, 0] + R[0, 0]
        s01 = H3[0, 0] * PHt[0, 1] + H3[0, 1] * PHt[1, 1] + H3[0, 2] * PHt[2, 1] + R[0, 1]
        s10 = H3[1, 0] * PHt[0, 0] + H3[1, 1] * PHt[1, 0] + H3[1, 2] * PHt[2, 0] + R[1, 0]
        s11 = H3[1, 0] * PHt[0, 1] + H3[1, 1] * PHt[1, 1] + H3[1, 2] * PHt[2, 1] + R[1, 1]
        sa, sb, sd = s00, 0.5 * (s01 + s10), s11
        det = sa * sd - sb * sb
        if not det > 0.0:  # a degenerate component: dropped (weight -inf)
            oks[k] = False
            d2s[k] = math.nan
            continue
        inv_det = 1.0 / det
        i00, i11, i01 = sd * inv_det, sa * inv_det, -sb * inv_det
        d2 = y0 * (i00 * y0 + i01 * y1) + y1 * (i01 * y0 + i11 * y1)
        ok = math.isfinite(d2) and valid
        oks[k] = ok
        d2s[k] = d2
        if ok and lw[k] >= wmax - _LOG_CONSIDER:
            d2_min = min(d2_min, d2)
        if not ok:
            continue
        lwn[k] = lw[k] - 0.5 * (d2 + math.log(det))
        for r in range(STATE_DIM):
            K[r, 0] = PHt[r, 0] * i00 + PHt[r, 1] * i01
            K[r, 1] = PHt[r, 0] * i01 + PHt[r, 1] * i11
            xn[k, r] = x[k, r] + (K[r, 0] * y0 + K[r, 1] * y1)
        for a in range(2):
            for c in range(STATE_DIM):
                HP[a, c] = H3[a, 0] * P[k, 0, c] + H3[a, 1] * P[k, 1, c] + H3[a, 2] * P[k, 2, c]
        _a_minus_khp(P, K, HP, 2, Pn, k)  # Pn[k] = A
        for r in range(STATE_DIM):  # M = A Hᵀ − K R
            for a in range(2):
                AHt[r, a] = (
                    Pn[k, r, 0] * H3[a, 0] + Pn[k, r, 1] * H3[a, 1] + Pn[k, r, 2] * H3[a, 2]
                ) - (K[r, 0] * R[0, a] + K[r, 1] * R[1, a])
        _minus_mkt(Pn, k, AHt, K, 2)
    if not d2_min <= gate_d2:
        return 0
    for k in range(nc):
        if not oks[k]:
            lwn[k] = -math.inf
    _normalise(lwn, nc)
    kept = 0
    for k in range(nc):
        keep[k] = oks[k] and math.isfinite(lwn[k]) and _finite_state(xn, Pn, k)
        if keep[k]:
            kept += 1
    if kept == 0:
        return 0
    return _commit(x, P, lw, nc, xn, Pn, lwn, keep)


@jit(inline=True)
def _inv3(s: Float64Array, out: Float64Array) -> float:
    """Inverse of the 3×3 ``s`` into ``out`` by cofactors; returns det (``out`` unset if 0)."""
    c00 = s[1, 1] * s[2, 2] - s[1, 2] * s[2, 1]
    c01 = s[1, 2] * s[2, 0] - s[1, 0] * s[2, 2]
    c02 = s[1, 0] * s[2, 1] - s[1, 1] * s[2, 0]
    det: float = s[0, 0] * c00 + s[0, 1] * c01 + s[0, 2] * c02
    if det == 0.0 or not math.isfinite(det):
        return det
    inv = 1.0 / det
    out[0, 0] = c00 * inv
    out[1, 0] = c01 * inv
    out[2, 0] = c02 * inv
    out[0, 1] = (s[0, 2] * s[2, 1] - s[0, 1] * s[2, 2]) * inv
    out[1, 1] = (s[0, 0] * s[2, 2] - s[0, 2] * s[2, 0]) * inv
    out[2, 1] = (s[0, 1] * s[2, 0] - s[0, 0] * s[2, 1]) * inv
    out[0, 2] = (s[0, 1] * s[1, 2] - s[0, 2] * s[1, 1]) * inv
    out[1, 2] = (s[0, 2] * s[1, 0] - s[0, 0] * s[1, 2]) * inv
    out[2, 2] = (s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]) * inv
    return det


@jit
def _linear_update(
    x: Float64Array,
    P: Float64Array,
    lw: Float64Array,
    nc: int,
    own: Float64Array,
    z: Float64Array,
    R: Float64Array,
    d: int,
    gate_d2: float,
    xn: Float64Array,
    Pn: Float64Array,
    lwn: Float64Array,
    keep: BoolArray,
    wv: Float64Array,
    wb: BoolArray,
    wm: Float64Array,
    off: int = 0,
) -> int:
    """Equations 4 (``d`` = 3, ``off`` = 0: ``z`` our relative position, ``R`` its
    covariance), 8 (``d`` = 3, ``off`` = 3: ``z`` the neighbour's reported velocity) or 5
    (``d`` = 1: ``z[0]`` the relative down from the altitudes, ``R[0, 0]`` its variance), 6-7,
    with ``mixture.update``'s gate. Returns the new component count (0: rejected)."""
    oks, y = wb[0], wv[0]
    S, Si = wm[6], wm[7]  # the top-left (d, d) of 7×7 scratch (one array type for all)
    PHt, K, HP, AHt = wm[1], wm[2], wm[3], wm[4]
    wmax = -math.inf
    for k in range(nc):
        wmax = max(wmax, lw[k])
    d2_min = math.inf
    for k in range(nc):
        if d == 3:
            for i in range(3):
                y[i] = z[i] - (x[k, off + i] - own[i] if off == 0 else x[k, off + i])
                for c in range(STATE_DIM):
                    HP[i, c] = P[k, off + i, c]
        else:
            y[0] = z[0] - (x[k, 2] - own[2] + x[k, 6])
            for c in range(STATE_DIM):
                HP[0, c] = P[k, 2, c] + P[k, 6, c]
        for r in range(STATE_DIM):
            if d == 3:
                PHt[r, 0], PHt[r, 1], PHt[r, 2] = P[k, r, off], P[k, r, off + 1], P[k, r, off + 2]
            else:
                PHt[r, 0] = P[k, r, 2] + P[k, r, 6]
        for a in range(d):
            for b in range(d):
                S[a, b] = (PHt[2, b] + PHt[6, b] if d == 1 else PHt[off + a, b]) + R[a, b]
        for a in range(d):
            for b in range(a + 1, d):
                v = 0.5 * (S[a, b] + S[b, a])
                S[a, b] = v
                S[b, a] = v
        if d == 3:
            det = _inv3(S, Si)
        else:
            det = S[0, 0]
            if det != 0.0:
                Si[0, 0] = 1.0 / det
        if det == 0.0:  # singular: np.linalg.inv raised, the measurement is rejected
            return 0
        if not det > 0.0 or not math.isfinite(det):
            oks[k] = False
            continue
        d2 = 0.0
        for a in range(d):
            v = 0.0
            for b in range(d):
                v += Si[a, b] * y[b]
            d2 += y[a] * v
        ok = math.isfinite(d2)
        oks[k] = ok
        if ok and lw[k] >= wmax - _LOG_CONSIDER:
            d2_min = min(d2_min, d2)
        if not ok:
            continue
        lwn[k] = lw[k] - 0.5 * (d2 + math.log(det))
        for r in range(STATE_DIM):
            v = 0.0
            for a in range(d):
                kv = 0.0
                for b in range(d):
                    kv += PHt[r, b] * Si[b, a]
                K[r, a] = kv
                v += kv * y[a]
            xn[k, r] = x[k, r] + v
        _a_minus_khp(P, K, HP, d, Pn, k)  # Pn[k] = A
        for r in range(STATE_DIM):  # M = A Hᵀ − K R
            for a in range(d):
                v = 0.0
                for b in range(d):
                    v += K[r, b] * R[b, a]
                AHt[r, a] = (Pn[k, r, 2] + Pn[k, r, 6] if d == 1 else Pn[k, r, off + a]) - v
        _minus_mkt(Pn, k, AHt, K, d)
    if not d2_min <= gate_d2:
        return 0
    for k in range(nc):
        if not oks[k]:
            lwn[k] = -math.inf
    _normalise(lwn, nc)
    kept = 0
    for k in range(nc):
        keep[k] = oks[k] and math.isfinite(lwn[k]) and _finite_state(xn, Pn, k)
        if keep[k]:
            kept += 1
    if kept == 0:
        return 0
    return _commit(x, P, lw, nc, xn, Pn, lwn, keep)


@jit
def _prune(
    lw: Float64Array, x: Float64Array, P: Float64Array, nc: int, lr: Float64Array, both: bool
) -> int:
    """``mixture.prune``: drop components below 1e-4 of weight (at least one stays); with
    ``both``, only those below it in the range-evidence weights ``lr`` too. ``lr`` follows."""
    top = -math.inf
    kept = 0
    for k in range(nc):
        top = max(top, lw[k])
        if lw[k] >= _LOG_PRUNE or (both and lr[k] >= _LOG_PRUNE):
            kept += 1
    if kept == nc:
        return nc
    m = 0
    for k in range(nc):
        alive = lw[k] >= _LOG_PRUNE or (both and lr[k] >= _LOG_PRUNE)
        if alive if kept > 0 else (lw[k] == top):
            if m != k:
                for i in range(STATE_DIM):  # x[m] = x[k], P[m] = P[k], without views
                    x[m, i] = x[k, i]
                    for j in range(STATE_DIM):
                        P[m, i, j] = P[k, i, j]
                lw[m] = lw[k]
                lr[m] = lr[k]
            m += 1
    _normalise(lw, m)
    _normalise(lr, m)
    return m


@jit
def _follow(
    lr: Float64Array,
    lw_before: Float64Array,
    lwn: Float64Array,
    keep: BoolArray,
    nc: int,
    add: bool,
) -> None:
    """The range-evidence log weights ``lr`` after an update of ``nc`` components that kept
    ``keep``: compacted alike, and (``add``: a range measurement) given the same likelihood
    terms the update gave the weights (``lwn − lw_before``, up to a constant)."""
    m = 0
    for k in range(nc):
        if keep[k]:
            lr[m] = lr[k] + (lwn[k] - lw_before[k] if add else 0.0)
            m += 1
    _normalise(lr, m)
