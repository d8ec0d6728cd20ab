"""Compiled kernels of the tracker: every track's mixture in persistent arrays, one call per
``update`` / ``tracks``.

Stage: pure maths of the tracker (its hot path), compiled with numba (``uwb_companion._jit``).
The equations are those of :mod:`mixture` (numbered there), written as loops over the
components of one track with the structure of ``F`` and ``H`` used (as the numpy version before
them did): predict as row/column operations on the position/velocity blocks; the bearing's
``H`` non-zero in its position block only, its 2×2 innovation covariance inverted by formula;
the Joseph form as ``A = P − K (H P)``, ``P⁺ = A − (A Hᵀ − K R) Kᵀ`` (identical to
``(I − KH) P (I − KH)ᵀ + K R Kᵀ``; upper triangle computed, mirrored); the 3×3 position
innovation inverted by cofactors.
Differences from ``mixture`` are rounding only.

State (the arrays ``Tracker`` allocates and grows): track slot ``s`` owns ``X[s, :nc]``
(K, 7), ``P[s, :nc]`` (K, 7, 7), ``LW[s, :nc]`` (log weights, normalised), ``LR[s, :nc]``
(range-evidence log weights: the prior times the range measurements' likelihoods), its
integers ``IS[s]`` (columns ``I_*``), ``OS[s]`` (columns ``O_*``: Σ relative baseline and Σ its
outer product at the fused packets, the curvature information, the neighbour's reported
displacement and velocity, the bias std, the inverse-range filter) and ``ALTN[s]`` (the
neighbour's known altitude from the static table, NaN if none). Components stay
packed at the front, in order. A kernel call allocates its outputs and a few scratch arrays
(and one small array per new track), never raises on bad numbers (divisions are guarded: a
degenerate component is dropped, a degenerate measurement rejected, as ``mixture.update``
does), and releases the GIL.

Rows are fused one after the other in time order; tracks are independent, so a call's results
and counters are those of one packet per call. Counters (``C_*``) are added into an int64
array in place.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array, IntArray

__all__ = [
    "CF_SIZE",
    "CI_SIZE",
    "I_SIZE",
    "NEVER",
    "fuse_rows",
    "outputs",
    "update_iso",
]

STATE_DIM: Final = 7
NEVER: Final = -(2**63)
"""``last_position_ns`` / ``last_altitude_ns`` of a track that never had one."""

# IS columns
I_EID: Final = 0
I_ALIVE: Final = 1
I_NC: Final = 2
I_T: Final = 3
I_CREATED: Final = 4
I_LU: Final = 5
I_PF: Final = 6
I_RECV: Final = 7
I_GIR: Final = 8
I_LP: Final = 9
I_LA: Final = 10
I_OWN_N: Final = 11
I_VERSION: Final = 12
I_LC: Final = 13
"""time of the last fused inverse range (curvature)"""
I_LV: Final = 14
"""time of the last fused payload velocity"""
I_LPA: Final = 15
"""time of the last fused payload altitude"""
I_LRHO: Final = 16
"""time of the inverse-range filter's state"""
I_SIZE: Final = 17

# OS columns beyond the own-position sums (0-11)
O_CURV_INFO: Final = 12
"""Σ 1/σ_ρ² of the fused inverse ranges, forgotten with ``_CURVATURE_MEMORY_S``"""
O_DISP: Final = 13
"""(3) the neighbour's displacement integrated from its reported velocity"""
O_VEL: Final = 16
"""(3) its last reported velocity"""
O_BIAS_STD: Final = 19
"""the track's altitude-bias std (static table or payload)"""
O_RHO: Final = 20
"""the inverse-range filter (curvature alone): mean, 1/m, ..."""
O_RHO_VAR: Final = 21
"""... and variance"""
O_RHO_RATE: Final = 22
"""... and its random walk's rate (m/s) since its last packet: ``range_rate_std_m_s``, or
``landed_range_rate_std_m_s`` while we and the neighbour were both landed"""
O_DISP_VAR: Final = 23
"""the variance (per axis, m²) the reported velocities' noise put into ``O_DISP``"""
O_SIZE: Final = 24

# float parameters (cf)
F_ACCEL: Final = 0
F_BIAS_STD: Final = 1
F_BIAS_TAU: Final = 2
F_RMIN: Final = 3
F_RMAX: Final = 4
F_SPEED_STD: Final = 5
F_ALT_NOISE: Final = 6
F_GATE1: Final = 7
F_GATE2: Final = 8
F_GATE3: Final = 9
F_FLOOR2: Final = 10
F_VALID_FRACTION: Final = 11
F_DIST_ALPHA: Final = 12
"""1 − distance_probability: the lower bound's tail"""
F_PAY_BIAS_STD: Final = 13
F_PAY_ALT_NOISE: Final = 14
F_PAY_VEL_NOISE: Final = 15
F_PAY_MISALIGN: Final = 16
F_DIST_Z: Final = 17
"""the normal quantile of distance_probability"""
F_RANGE_RATE: Final = 18
"""range_rate_std_m_s: how fast a neighbour may close or leave, unseen"""
F_ALT_Z: Final = 19
"""the normal quantile of 1 − (1 − distance_probability)·MIXTURE_ALPHA: the altitude bound's
two factors (altitude difference, elevation) are each taken at it"""
F_VALID_SCALE: Final = 20
"""F_DIST_Z / F_ALT_Z: the lower bound's margin (range − bound) scaled from the bounds'
quantile to ``distance_probability``'s, for the ``range_valid`` band test"""
CF_SIZE: Final = 21

# integer parameters (ci)
P_TIMEOUT: Final = 0
P_COAST: Final = 1
P_REINIT: Final = 2
P_USE_ALT: Final = 3
P_USE_OWN: Final = 4
P_COMPONENTS: Final = 5
P_ALT_GAP: Final = 6
P_USE_CURV: Final = 7
P_USE_PAYLOAD: Final = 8
CI_SIZE: Final = 9

# counters, in tracker._COUNTERS order
C_FUSED: Final = 1
C_FUSED_BEARING: Final = 2
C_FUSED_POSITION: Final = 3
C_FUSED_ALTITUDE: Final = 4
C_GATED: Final = 5
C_GATED_ALTITUDE: Final = 6
C_SKIPPED_NOT_OK: Final = 7
C_SKIPPED_INVALID: Final = 8
C_RANGE_TOO_SHORT: Final = 9
C_RANGE_TOO_LONG: Final = 10
C_OUT_OF_ORDER: Final = 11
C_CREATED: Final = 12
C_REINITIALISED: Final = 13
C_DROPPED: Final = 14
C_FUSED_CURVATURE: Final = 18
C_GATED_CURVATURE: Final = 19
C_FUSED_PAYLOAD_ALTITUDE: Final = 20
C_GATED_PAYLOAD_ALTITUDE: Final = 21
C_FUSED_PAYLOAD_VELOCITY: Final = 22
C_GATED_PAYLOAD_VELOCITY: Final = 23

_OUT_OF_ORDER_NS: Final = 100_000_000
_MAX_EXTRAPOLATION_NS: Final = 250_000_000
_MIN_RANGE_M: Final = 0.05
_LOG_CONSIDER: Final = math.log(1e3)
_LOG_PRUNE: Final = math.log(1e-4)
_EVIDENCE_FOR_WEIGHTS: Final = 1.0
_CURVATURE_MEMORY_S: Final = 10.0
"""the inverse-range information fades with this time constant (the neighbour may move)"""
_HUBER: Final = 2.0
_RHO_RATE_FLOOR_PER_M: Final = 0.5
"""The inverse-range filter's random walk has at least the rate of a neighbour this near
(1/ρ = 2 m) closing at ``range_rate_std_m_s``. Taken at the estimate alone, the rate is the
smallest exactly where the estimate lags a closing neighbour (far) and shrinks further as the
packets' noise pulls ρ down: the filter locked on a far range (measured with
``benchmarks/bench_range.py``: 10 % of outputs above the truth for neighbours closing at
1-3 m/s, 2-tick noise; 0 % with the floor). Keep equal to
``mixture.RHO_RATE_FLOOR_PER_M``."""
MIXTURE_ALPHA: Final = 0.1
"""The mixture's bound is taken at this share of ``1 − distance_probability``: its linearised
range std is optimistic where altitude or velocity make the range observable (measured with
``benchmarks/bench_range.py``: 3 % of outputs above the truth at α itself; at α/4 0.65-0.97 %
in the Gaussian 2-tick payload rows, at α/10 0.11-0.22 %, the medians 1-2 % lower)."""
_VALID_BAND: Final = 1.5
"""``range_valid`` needs the range within this factor of the truth at ``distance_probability``:
``range − (range − range_lower_m)·F_VALID_SCALE ≥ range / _VALID_BAND`` (the mixture's and
the altitude's bound margin scaled from their quantile, α/10, to the distance probability's;
the curvature's, at α, as it is; issue 13: no valid range beyond 1.5×
the truth). The std test alone (``range_valid_fraction`` 0.25, a 1σ test) passed ranges
1.5× too long at 1.3σ: measured, altitude ranges with a 2-3σ barometric offset between the
drones (docs/tracker.md, "Altitude ranges and the barometric offset")."""
_PAYLOAD_RECENT_NS: Final = 1_000_000_000
"""a reported velocity older than this is not integrated into the displacement"""
_SRC_SOLVER: Final = 0x01
_SRC_CURVATURE: Final = 0x02
_SRC_PARALLAX: Final = 0x04
_SRC_ALTITUDE: Final = 0x08
_SRC_VELOCITY: Final = 0x10
_MIXTURE_SOURCES: Final = _SRC_SOLVER | _SRC_PARALLAX | _SRC_ALTITUDE | _SRC_VELOCITY
_MAX_ANGLE_STD_RAD: Final = 0.5 * math.pi
_MAX_VAR_M2: Final = 1e8
_MAX_RANGE_M: Final = 1e6


Outputs = tuple[
    IntArray, Float64Array, Float64Array, Float64Array, Float64Array, Float64Array, BoolArray
]
"""What ``outputs`` returns (see there)."""

# -- own state: the histories' interpolation (history.py), one time at a time ----------------


@jit
def _bracket(times: IntArray, t: int) -> tuple[int, int, float]:
    """``history._Series.bracket`` (needs a non-empty series)."""
    n = times.shape[0]
    j = int(np.searchsorted(times, t))
    if j == 0:
        return 0, 0, 0.0
    if j >= n:
        return n - 1, n - 1, 0.0
    i = j - 1
    return i, j, (t - times[i]) / (times[j] - times[i])


@jit
def _own_at(pos_t: IntArray, pos_v: Float64Array, use_own: bool, t: int, out: Float64Array) -> None:
    """Our position at ``t`` (``PositionHistory.position``); zeros without samples or with
    ``use_own_motion`` off."""
    if not use_own or pos_t.shape[0] == 0:
        out[0] = out[1] = out[2] = 0.0
        return
    i, j, f = _bracket(pos_t, t)
    if i != j:
        for c in range(3):
            out[c] = pos_v[i, c] + f * (pos_v[j, c] - pos_v[i, c])
        return
    dt_ns = t - pos_t[i]
    if dt_ns > 0:
        dt_s = min(dt_ns, _MAX_EXTRAPOLATION_NS) * 1e-9
        for c in range(3):
            out[c] = pos_v[i, c] + dt_s * pos_v[i, 3 + c]
    else:
        for c in range(3):
            out[c] = pos_v[i, c]


@jit
def _altitude_at(alt_t: IntArray, alt_v: Float64Array, max_gap_ns: int, t: int) -> float:
    """``AltitudeHistory.altitude`` (NaN for ``None``)."""
    if alt_t.shape[0] == 0:
        return math.nan
    i, j, f = _bracket(alt_t, t)
    if i == j:
        if abs(t - alt_t[i]) > max_gap_ns:
            return math.nan
        return float(alt_v[i])
    a, b = alt_v[i], alt_v[j]
    return float(a + f * (b - a))


@jit
def _matrix_at(att_t: IntArray, att_q: Float64Array, t: int, R: Float64Array) -> None:
    """``AttitudeHistory.matrix``: body FRD -> local NED at ``t`` (slerp, held at the ends)."""
    if att_t.shape[0] == 0:
        for r in range(3):
            for c in range(3):
                R[r, c] = 1.0 if r == c else 0.0
        return
    i, j, f = _bracket(att_t, t)
    w, x, y, z = att_q[i, 0], att_q[i, 1], att_q[i, 2], att_q[i, 3]
    if i != j:
        a0, a1, a2, a3 = w, x, y, z
        b0, b1, b2, b3 = att_q[j, 0], att_q[j, 1], att_q[j, 2], att_q[j, 3]
        na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
        nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3)
        a0, a1, a2, a3 = a0 / na, a1 / na, a2 / na, a3 / na
        b0, b1, b2, b3 = b0 / nb, b1 / nb, b2 / nb, b3 / nb
        dot = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
        if dot < 0.0:
            b0, b1, b2, b3, dot = -b0, -b1, -b2, -b3, -dot
        if dot > 0.9995:
            w, x = a0 + f * (b0 - a0), a1 + f * (b1 - a1)
            y, z = a2 + f * (b2 - a2), a3 + f * (b3 - a3)
            n = math.sqrt(w * w + x * x + y * y + z * z)
            w, x, y, z = w / n, x / n, y / n, z / n
        else:
            theta = math.acos(min(dot, 1.0))
            s = math.sin(theta)
            ka, kb = math.sin((1 - f) * theta) / s, math.sin(f * theta) / s
            w, x = ka * a0 + kb * b0, ka * a1 + kb * b1
            y, z = ka * a2 + kb * b2, ka * a3 + kb * b3
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@jit
def _tangent_basis(ux: float, uy: float, uz: float, out: Float64Array) -> None:
    """``mixture.tangent_basis`` into ``out`` (3, 2)."""
    if abs(ux) < 0.9:
        e1x, e1y, e1z = 0.0, uz, -uy
    else:
        e1x, e1y, e1z = -uz, 0.0, ux
    n = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / n, e1y / n, e1z / n
    out[0, 0], out[1, 0], out[2, 0] = e1x, e1y, e1z
    out[0, 1] = uy * e1z - uz * e1y
    out[1, 1] = uz * e1x - ux * e1z
    out[2, 1] = ux * e1y - uy * e1x


# -- mixture maths on one track ------------------------------------------------------------


@jit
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
        p = P[k]
        for i in range(3):  # F P: rows 0-2 += dt rows 3-5 (read before any write to them)
            for c in range(STATE_DIM):
                p[i, c] += dt * p[3 + i, c]
        for c in range(STATE_DIM):
            p[6, c] *= phi
        for r in range(STATE_DIM):  # (F P) Fᵀ: columns likewise
            for i in range(3):
                p[r, i] += dt * p[r, 3 + i]
            p[r, 6] *= phi
        for i in range(3):
            p[i, i] += q3
            p[i, 3 + i] += q2
            p[3 + i, i] += q2
            p[3 + i, 3 + i] += q1
        p[6, 6] += qb
        _symmetrise(p, STATE_DIM)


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
        p = P[k]
        o = ps[k]
        for i in range(3):
            for j in range(3):
                a = p[i, j] + dt * p[3 + i, j]  # F P, rows
                a3 = p[i, 3 + j] + dt * p[3 + i, 3 + j]
                o[i, j] = a + dt * a3  # (F P) Fᵀ, columns
            o[i, i] += q3
        for i in range(3):
            for j in range(i + 1, 3):
                v = (o[i, j] + o[j, i]) * 0.5
                o[i, j] = v
                o[j, i] = v


@jit
def _symmetrise(p: Float64Array, n: int) -> None:
    """``p[:n, :n] = (p + pᵀ) / 2``, in place."""
    for r in range(n):
        for c in range(r + 1, n):
            v = (p[r, c] + p[c, r]) * 0.5
            p[r, c] = v
            p[c, r] = v


@jit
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


@jit
def _finite_state(xn: Float64Array, Pn: Float64Array, k: int) -> bool:
    for i in range(STATE_DIM):
        if not math.isfinite(xn[k, i]):
            return False
        for j in range(STATE_DIM):
            if not math.isfinite(Pn[k, i, j]):
                return False
    return True


@jit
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
            x[m] = xn[k]
            P[m] = Pn[k]
            lw[m] = lwn[k]
            m += 1
    if m < nc:
        _normalise(lw, m)
    return m


@jit
def _a_minus_khp(
    p: Float64Array, K: Float64Array, HP: Float64Array, d: int, out: Float64Array
) -> None:
    """``out = A = P − K (H P)``, the first half of the Joseph form (``K`` (7, d))."""
    for r in range(STATE_DIM):
        for c in range(STATE_DIM):
            v = 0.0
            for a in range(d):
                v += K[r, a] * HP[a, c]
            out[r, c] = p[r, c] - v


@jit
def _minus_mkt(pn: Float64Array, M: Float64Array, K: Float64Array, d: int) -> None:
    """``pn = A − M Kᵀ`` with ``pn`` holding ``A`` and ``M = A Hᵀ − K R``: the Joseph form
    ``A − (A Hᵀ) Kᵀ + K R Kᵀ``, symmetric, so its upper triangle is computed and mirrored."""
    for r in range(STATE_DIM):
        for c in range(r, STATE_DIM):
            v = 0.0
            for a in range(d):
                v += M[r, a] * K[c, a]
            v = pn[r, c] - v
            pn[r, c] = v
            pn[c, r] = v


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
        xk = x[k]
        p = P[k]
        r0, r1, r2 = xk[0] - own[0], xk[1] - own[1], xk[2] - own[2]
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
                PHt[r, a] = p[r, 0] * H3[a, 0] + p[r, 1] * H3[a, 1] + p[r, 2] * H3[a, 2]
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
            xn[k, r] = xk[r] + (K[r, 0] * y0 + K[r, 1] * y1)
        for a in range(2):
            for c in range(STATE_DIM):
                HP[a, c] = H3[a, 0] * p[0, c] + H3[a, 1] * p[1, c] + H3[a, 2] * p[2, c]
        pn = Pn[k]
        _a_minus_khp(p, K, HP, 2, pn)  # pn = A
        for r in range(STATE_DIM):  # M = A Hᵀ − K R
            for a in range(2):
                AHt[r, a] = (pn[r, 0] * H3[a, 0] + pn[r, 1] * H3[a, 1] + pn[r, 2] * H3[a, 2]) - (
                    K[r, 0] * R[0, a] + K[r, 1] * R[1, a]
                )
        _minus_mkt(pn, AHt, K, 2)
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
        xk = x[k]
        p = P[k]
        if d == 3:
            for i in range(3):
                y[i] = z[i] - (xk[off + i] - own[i] if off == 0 else xk[off + i])
                for c in range(STATE_DIM):
                    HP[i, c] = p[off + i, c]
        else:
            y[0] = z[0] - (xk[2] - own[2] + xk[6])
            for c in range(STATE_DIM):
                HP[0, c] = p[2, c] + p[6, c]
        for r in range(STATE_DIM):
            if d == 3:
                PHt[r, 0], PHt[r, 1], PHt[r, 2] = p[r, off], p[r, off + 1], p[r, off + 2]
            else:
                PHt[r, 0] = p[r, 2] + p[r, 6]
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
            xn[k, r] = xk[r] + v
        pn = Pn[k]
        _a_minus_khp(p, K, HP, d, pn)  # pn = A
        for r in range(STATE_DIM):  # M = A Hᵀ − K R
            for a in range(d):
                v = 0.0
                for b in range(d):
                    v += K[r, b] * R[b, a]
                AHt[r, a] = (pn[r, 2] + pn[r, 6] if d == 1 else pn[r, off + a]) - v
        _minus_mkt(pn, AHt, K, d)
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
                x[m] = x[k]
                P[m] = P[k]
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


@jit
def _inverse_range_update(
    x: Float64Array,
    P: Float64Array,
    lw: Float64Array,
    nc: int,
    own: Float64Array,
    z: float,
    var: float,
    gate_d2: float,
    xn: Float64Array,
    Pn: Float64Array,
    lwn: Float64Array,
    keep: BoolArray,
    wv: Float64Array,
    wb: BoolArray,
    wm: Float64Array,
) -> int:
    """Equation 9: the packet's inverse range ``z`` (variance ``var``) against
    ``h = 1/|p − o|``, ``H = −(p − o)ᵀ/|p − o|³`` (position block), 6-7 with
    ``mixture.update``'s gate. Returns the new component count (0: rejected)."""
    oks = wb[0]
    PHt, K = wm[1], wm[2]
    H = wv[8]
    wmax = -math.inf
    for k in range(nc):
        wmax = max(wmax, lw[k])
    d2_min = math.inf
    for k in range(nc):
        xk = x[k]
        p = P[k]
        r0, r1, r2 = xk[0] - own[0], xk[1] - own[1], xk[2] - own[2]
        nn = max(math.sqrt(r0 * r0 + r1 * r1 + r2 * r2), _MIN_RANGE_M)
        inv = 1.0 / nn
        c3 = inv * inv * inv
        H[0], H[1], H[2] = -r0 * c3, -r1 * c3, -r2 * c3
        y = z - inv
        for r in range(STATE_DIM):
            PHt[r, 0] = p[r, 0] * H[0] + p[r, 1] * H[1] + p[r, 2] * H[2]
        sv = H[0] * PHt[0, 0] + H[1] * PHt[1, 0] + H[2] * PHt[2, 0] + var
        if not sv > 0.0 or not math.isfinite(sv):
            oks[k] = False
            continue
        si = 1.0 / sv
        d2 = y * y * si
        ok = math.isfinite(d2)
        oks[k] = ok
        if ok and lw[k] >= wmax - _LOG_CONSIDER:
            d2_min = min(d2_min, d2)
        if not ok:
            continue
        lwn[k] = lw[k] - 0.5 * (d2 + math.log(sv))
        for r in range(STATE_DIM):
            K[r, 0] = PHt[r, 0] * si
            xn[k, r] = xk[r] + K[r, 0] * y
        # P⁺ = P − S K Kᵀ = P − (P Hᵀ)(P Hᵀ)ᵀ / S: the Joseph form's value with the optimal
        # gain of a scalar measurement (equal up to rounding), symmetric by construction
        pn = Pn[k]
        for r in range(STATE_DIM):
            a = PHt[r, 0] * si
            for c in range(r, STATE_DIM):
                v = p[r, c] - a * PHt[c, 0]
                pn[r, c] = v
                pn[c, r] = v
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
def _norm_cdf(v: float) -> float:
    return 0.5 * math.erfc(-v * 0.7071067811865476)


@jit
def _lower_bound(
    nr: Float64Array,
    sd: Float64Array,
    w: Float64Array,
    nc: int,
    alpha: float,
    rho: Float64Array,
    srho: Float64Array,
    r_cap: float,
) -> float:
    """The one-sided lower confidence bound of the range at ``1 − alpha``: ``1/ρ*`` with
    ``ρ*`` the upper ``alpha`` quantile of the inverse range, each component (range
    ``N(nr_k, sd_k²)``, weight ``w_k``) taken as Gaussian in inverse range (``1/nr_k``,
    ``sd_k/nr_k²``: the space where the packets' curvature is Gaussian, and a wide component
    puts no mass at ranges ≤ 0). Safeguarded Newton on the CDF, bisection when a step leaves
    the bracket; ``r_cap`` when ``ρ* ≤ 1/r_cap``. ``rho``, ``srho``: scratch (≥ nc)."""
    lo = math.inf
    hi = -math.inf
    for k in range(nc):
        n = max(nr[k], _MIN_RANGE_M)
        rho[k] = 1.0 / n
        srho[k] = max(sd[k], 1e-9) / (n * n)
        if w[k] > 0.0:
            lo = min(lo, rho[k] - 9.0 * srho[k])
            hi = max(hi, rho[k] + 9.0 * srho[k])
    if not lo < hi:
        return 0.0
    target = 1.0 - alpha
    x = 0.5 * (lo + hi)
    for _ in range(80):
        c = 0.0
        dens = 0.0
        for k in range(nc):
            if w[k] > 0.0:
                v = (x - rho[k]) / srho[k]
                c += w[k] * _norm_cdf(v)
                dens += w[k] * math.exp(-0.5 * v * v) * 0.3989422804014327 / srho[k]
        f = c - target
        if f > 0.0:
            hi = x
        else:
            lo = x
        nxt = x - f / dens if dens > 0.0 else 0.5 * (lo + hi)
        if not lo < nxt < hi:
            nxt = 0.5 * (lo + hi)
        done = abs(nxt - x) <= 1e-7 * max(abs(x), 1e-3) or hi - lo <= 1e-10
        x = nxt
        if done:
            break
    if x <= 1.0 / r_cap:
        return r_cap
    return 1.0 / x


@jit
def _altitude_bound(
    rel: Float64Array,
    cov: Float64Array,
    u: Float64Array,
    e: Float64Array,
    ang: Float64Array,
    bias_std: float,
    z: float,
) -> float:
    """The range's lower bound from the altitude difference alone, ``r = Δh / sin el``: ``Δh``
    the mixture's relative down ``rel[2]`` with its std at least the barometric offset's prior
    ``bias_std`` (the packets do not tell the offset), ``sin el = |u_down|`` with its std from
    the angular covariance ``ang`` in the tangent basis ``e`` (``σ_el / tan el`` relative: it
    dominates at low elevation with dw1000 noise). Fieller's one-sided bound of a ratio of two
    Gaussians at the quantile ``z``: the smaller root of ``(Δh − r s)² = z² (σ_Δh² + r² σ_s²)``,
    i.e. the smallest ``r`` the linear statistic ``Δh − r s`` does not reject; 0 when ``Δh`` is
    not known to be nonzero at ``z``."""
    d = abs(rel[2])
    vd = max(cov[2, 2], bias_std * bias_std)
    z2 = z * z
    c = d * d - z2 * vd
    if not c > 0.0:
        return 0.0
    e0, e1 = e[2, 0], e[2, 1]
    vs = max(e0 * (ang[0, 0] * e0 + ang[0, 1] * e1) + e1 * (ang[1, 0] * e0 + ang[1, 1] * e1), 0.0)
    sn = abs(u[2])
    a = sn * sn - z2 * vs
    b = d * sn
    disc = b * b - a * c
    den = b + math.sqrt(max(disc, 0.0))
    if not den > 0.0:
        return 0.0
    out: float = c / den
    return out


@jit
def _init_track(
    x: Float64Array,
    P: Float64Array,
    lw: Float64Array,
    own: Float64Array,
    u: Float64Array,
    e: Float64Array,
    A: Float64Array,
    has_pos: bool,
    z: Float64Array,
    Z: Float64Array,
    cf: Float64Array,
    components: int,
    bias_std: float,
) -> int:
    """``mixture.init_from_position`` / ``init_from_bearing``; returns the component count."""
    nc = 1 if has_pos else components
    speed2 = cf[F_SPEED_STD] ** 2
    bias2 = bias_std**2
    for k in range(nc):
        for i in range(STATE_DIM):
            x[k, i] = 0.0
            for j in range(STATE_DIM):
                P[k, i, j] = 0.0
        for i in range(3, 6):
            P[k, i, i] = speed2
        P[k, 6, 6] = bias2
    if has_pos:
        for i in range(3):
            x[0, i] = own[i] + z[i]
            for j in range(3):
                P[0, i, j] = Z[i, j]
        lw[0] = 0.0
        return 1
    cross = np.empty((3, 3))  # E A Eᵀ: the cross-range covariance per rad² of angle
    for i in range(3):
        for j in range(3):
            v = 0.0
            for a in range(2):
                ea = 0.0
                for b in range(2):
                    ea += e[i, b] * A[b, a]
                v += ea * e[j, a]
            cross[i, j] = v
    rmin, rmax = cf[F_RMIN], cf[F_RMAX]
    ratio = rmax / rmin
    w0 = -math.log(nc)
    for k in range(nc):
        b0 = rmin * ratio ** (k / nc)
        b1 = rmin * ratio ** ((k + 1) / nc)
        r = 0.5 * (b0 + b1)
        sr = (b1 - b0) / math.sqrt(12.0)
        for i in range(3):
            x[k, i] = own[i] + r * u[i]
            for j in range(3):
                P[k, i, j] = sr**2 * (u[i] * u[j]) + r**2 * cross[i, j]
        lw[k] = w0
    return nc


@jit
def _moments(
    x: Float64Array,
    P: Float64Array,
    lw: Float64Array,
    lr: Float64Array,
    nc: int,
    own: Float64Array,
    rel: Float64Array,  # out (3,)
    cov: Float64Array,  # out (3, 3)
    u: Float64Array,  # out (3,)
    e: Float64Array,  # out (3, 2)
    ang: Float64Array,  # out (2, 2)
    sc: Float64Array,  # out: rng, ang_std, rng_std, evidence rng, evidence rng std
    wv: Float64Array,
    wm: Float64Array,
) -> None:
    """What the outputs need of a mixture (position block only): the moment-matched mean and
    covariance (``mixture.moments``), range and direction, the angular covariance about it in
    its tangent basis (``mixture.angle_moments``) and its largest std, the range std
    (``mixture.range_moments``), and the range and range std with the range-evidence weights
    ``lr`` (the prior times the range measurements' likelihoods: no bearing-only drift).
    Leaves each component's range in ``wv[1]`` and its variance along it in ``wv[3]``."""
    w, nr, n, var_k, dk0, dk1 = wv[0], wv[1], wv[2], wv[3], wv[4], wv[5]
    mean, hh = wv[6], wv[8]
    mean[:] = 0.0
    for k in range(nc):
        w[k] = math.exp(lw[k])
        for i in range(3):
            mean[i] += w[k] * x[k, i]
    for i in range(3):
        for j in range(3):
            cov[i, j] = 0.0
    for k in range(nc):
        wk = w[k]
        for i in range(3):
            wdi = wk * (x[k, i] - mean[i])
            for j in range(3):
                cov[i, j] += wk * P[k, i, j] + wdi * (x[k, j] - mean[j])
    _symmetrise(cov, 3)
    for i in range(3):
        rel[i] = mean[i] - own[i]
    rng = math.sqrt(rel[0] * rel[0] + rel[1] * rel[1] + rel[2] * rel[2])
    if rng > 1e-9:
        u[0], u[1], u[2] = rel[0] / rng, rel[1] / rng, rel[2] / rng
    else:
        u[0], u[1], u[2] = 1.0, 0.0, 0.0
    _tangent_basis(u[0], u[1], u[2], e)
    dm0 = 0.0
    dm1 = 0.0
    for a in range(2):
        for b in range(2):
            ang[a, b] = 0.0
    pe = wm[0]
    for k in range(nc):
        r0, r1, r2 = x[k, 0] - own[0], x[k, 1] - own[1], x[k, 2] - own[2]
        nr[k] = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        n[k] = max(nr[k], _MIN_RANGE_M)
        h0, h1, h2 = r0 / n[k], r1 / n[k], r2 / n[k]
        dk0[k] = h0 * e[0, 0] + h1 * e[1, 0] + h2 * e[2, 0]
        dk1[k] = h0 * e[0, 1] + h1 * e[1, 1] + h2 * e[2, 1]
        dm0 += w[k] * dk0[k]
        dm1 += w[k] * dk1[k]
        for i in range(3):
            for b in range(2):
                pe[i, b] = P[k, i, 0] * e[0, b] + P[k, i, 1] * e[1, b] + P[k, i, 2] * e[2, b]
        n2 = n[k] ** 2
        for a in range(2):
            for b in range(2):
                ak = (e[0, a] * pe[0, b] + e[1, a] * pe[1, b] + e[2, a] * pe[2, b]) / n2
                ang[a, b] += w[k] * ak
        hh[0], hh[1], hh[2] = h0, h1, h2
        v = 0.0
        for i in range(3):
            for j in range(3):
                v += hh[i] * P[k, i, j] * hh[j]
        var_k[k] = v
    var = 0.0
    for k in range(nc):
        dd0, dd1 = dk0[k] - dm0, dk1[k] - dm1
        ang[0, 0] += (w[k] * dd0) * dd0
        ang[0, 1] += (w[k] * dd0) * dd1
        ang[1, 0] += (w[k] * dd1) * dd0
        ang[1, 1] += (w[k] * dd1) * dd1
        var += w[k] * (var_k[k] + (n[k] - rng) ** 2)
    a00, a10, a11 = ang[0, 0], ang[1, 0], ang[1, 1]
    half = 0.5 * (a00 - a11)
    lam = 0.5 * (a00 + a11) + math.sqrt(half * half + a10 * a10)
    sc[0] = rng
    sc[1] = min(math.sqrt(max(lam, 0.0)), math.pi)
    sc[2] = math.sqrt(max(var, 0.0))
    pr = 0.0
    wsum = 0.0
    for k in range(nc):
        wr = math.exp(lr[k])
        pr += wr * nr[k]
        wsum += wr
    pr /= wsum
    pvar = 0.0
    for k in range(nc):
        pvar += math.exp(lr[k]) * (var_k[k] + (n[k] - pr) ** 2)
    sc[3] = pr
    sc[4] = math.sqrt(max(pvar / wsum, 0.0))


@jit
def _evidence(
    IS: IntArray,
    OS: Float64Array,
    s: int,
    t: int,
    u: Float64Array,
    rng: float,
    ang_std: float,
    e: Float64Array,
    cf: Float64Array,
    timeout_ns: int,
    wm: Float64Array,
) -> tuple[float, int]:
    """The relative range std (σ_r / r) the measured sources alone can give (inf if none),
    and the ``RangeSource`` bits of the sources that constrain the range.

    A valid solver range within the timeout: 0; an altitude fix within it:
    ``σ_alt / (r |sin el|)``; the inverse ranges (curvature): ``r σ_ρ``; the parallax of our
    positions at the fused packets across the line of sight (less the neighbour's reported
    displacement, with velocity payloads): ``r σ_θ / σ_baseline`` (docs/tracker.md, "While
    the range is unobservable"). CURVATURE is set once the inverse ranges alone bound ρ to a
    third of the prior's largest one (they then move the lower bound), the others when their
    evidence is < 1."""
    recent = t - timeout_ns
    bits = 0
    best = math.inf
    if IS[s, I_LP] >= recent:
        best = 0.0
        bits |= _SRC_SOLVER
    if IS[s, I_LC] >= recent:
        info = OS[s, O_CURV_INFO] * math.exp(-(t - IS[s, I_LC]) * 1e-9 / _CURVATURE_MEMORY_S)
        if info > 0.0 and rng > 0.0:
            best = min(best, rng / math.sqrt(info))
            if info >= 9.0 * cf[F_RMIN] ** 2:
                bits |= _SRC_CURVATURE
    if IS[s, I_LA] >= recent or IS[s, I_LPA] >= recent:
        sin_el = abs(u[2])
        if sin_el > 0.0 and rng > 0.0:
            ev_a = OS[s, O_BIAS_STD] / (rng * sin_el)
            best = min(best, ev_a)
            if ev_a < _EVIDENCE_FOR_WEIGHTS:
                bits |= _SRC_ALTITUDE
    n_own = IS[s, I_OWN_N]
    if n_own >= 2:
        st = OS[s]
        m0, m1, m2 = st[0] / n_own, st[1] / n_own, st[2] / n_own
        mean = (m0, m1, m2)
        c = wm[1]
        for i in range(3):
            for j in range(3):
                c[i, j] = st[3 + 3 * i + j] / n_own - mean[i] * mean[j]
        m = wm[2]
        for a in range(2):
            for b in range(2):
                v = 0.0
                for i in range(3):
                    ce = c[i, 0] * e[0, b] + c[i, 1] * e[1, b] + c[i, 2] * e[2, b]
                    v += e[i, a] * ce
                m[a, b] = v
        a_, b_, d_ = m[0, 0], m[1, 0], m[1, 1]
        half = 0.5 * (a_ - d_)
        # the spread across the line of sight, less what the reported velocities' noise alone
        # puts there (their integrated variance, ≈ 6× the spread a random walk of it has about
        # its mean: noise is not parallax; a static neighbour reporting a noisy zero velocity
        # was taken for a measured baseline, and the mixture's outward-drifting range for a
        # measured one: 1.3-1.5 % of outputs above the truth on the ground at 2 ticks)
        base2 = 0.5 * (a_ + d_) + math.sqrt(half * half + b_ * b_) - OS[s, O_DISP_VAR]
        base = math.sqrt(max(base2, 0.0))
        if base > 0.0:
            ev_b = rng * ang_std / base
            best = min(best, ev_b)
            if ev_b < _EVIDENCE_FOR_WEIGHTS:
                bits |= _SRC_VELOCITY if IS[s, I_LV] >= recent else _SRC_PARALLAX
    return best, bits


@jit
def _maybe_prune(
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    OS: Float64Array,
    s: int,
    t: int,
    own: Float64Array,
    cf: Float64Array,
    timeout_ns: int,
    wv: Float64Array,
    wm: Float64Array,
) -> None:
    """Drop negligible components (``mixture.prune``): those whose weight and range-evidence
    weight are both negligible; those of negligible weight alone only once a measured source
    tells the range (evidence < 1): before that the weights moved on the motion model
    alone."""
    nc = IS[s, I_NC]
    if nc < 2:
        return
    low = False
    only_lw = False
    for k in range(nc):
        if LW[s, k] < _LOG_PRUNE:
            low = True
            only_lw |= LR[s, k] >= _LOG_PRUNE
    if not low:
        return
    both = True
    if only_lw:
        both = False
        if IS[s, I_LP] < t - timeout_ns:
            rel, cov, u = wv[9], wm[4], wv[10]
            e, ang, sc = wm[5], wm[6], wv[11]
            _moments(X[s], P[s], LW[s], LR[s], nc, own, rel, cov, u, e, ang, sc, wv, wm)
            ev, _ = _evidence(IS, OS, s, t, u, sc[0], sc[1], e, cf, timeout_ns, wm)
            both = not ev < _EVIDENCE_FOR_WEIGHTS
    nn = _prune(LW[s], X[s], P[s], nc, LR[s], both)
    if nn != nc:
        IS[s, I_NC] = nn
        IS[s, I_VERSION] += 1


@jit
def _note_own(OS: Float64Array, IS: IntArray, s: int, own: Float64Array) -> None:
    """Our position at a fused packet, less the neighbour's reported displacement (the
    relative baseline: parallax, or the neighbour's known motion)."""
    IS[s, I_OWN_N] += 1
    b0 = own[0] - OS[s, O_DISP]
    b1 = own[1] - OS[s, O_DISP + 1]
    b2 = own[2] - OS[s, O_DISP + 2]
    OS[s, 0] += b0
    OS[s, 1] += b1
    OS[s, 2] += b2
    b = (b0, b1, b2)
    for i in range(3):
        for j in range(3):
            OS[s, 3 + 3 * i + j] += b[i] * b[j]


@jit
def _reset_slot(
    IS: IntArray, OS: Float64Array, s: int, t: int, bias_std: float, cf: Float64Array
) -> None:
    """A (re)started track's sums and times; its inverse-range filter at a weak prior (the
    middle of ``[0, 1/range_prior_min_m]``, std its width)."""
    IS[s, I_LP] = IS[s, I_LA] = IS[s, I_LC] = IS[s, I_LV] = IS[s, I_LPA] = NEVER
    IS[s, I_OWN_N] = 0
    IS[s, I_LRHO] = t
    OS[s, :] = 0.0
    OS[s, O_BIAS_STD] = bias_std
    rho_max = 1.0 / cf[F_RMIN]
    OS[s, O_RHO] = 0.5 * rho_max
    OS[s, O_RHO_VAR] = rho_max * rho_max  # weak: the bound is clipped to the prior's support
    OS[s, O_RHO_RATE] = cf[F_RANGE_RATE]


@jit
def _rho_predicted_var(OS: Float64Array, IS: IntArray, s: int, t: int, cf: Float64Array) -> float:
    """The inverse-range filter's variance at ``t``: a random walk of rate ``v ρ²`` (a
    neighbour closing or leaving at ``v`` = ``O_RHO_RATE``, ``range_rate_std_m_s`` unless both
    drones are landed, moves ρ by ``v ρ²``), ρ
    within ``[_RHO_RATE_FLOOR_PER_M, 1/range_prior_min_m]``. (Taking ρ at its upper 2σ there
    was measured worse: the rate feeds its own σ, and at dw1000 noise the bound runs to
    range_prior_min_m.)"""
    dt = max(t - IS[s, I_LRHO], 0) * 1e-9
    var = OS[s, O_RHO_VAR]
    rho = min(max(OS[s, O_RHO], _RHO_RATE_FLOOR_PER_M), 1.0 / cf[F_RMIN])
    rate = OS[s, O_RHO_RATE] * rho * rho
    return float(var + rate * rate * dt)


@jit
def _rho_bound(OS: Float64Array, IS: IntArray, s: int, t: int, cf: Float64Array) -> float:
    """The inverse-range filter's bound (curvature alone) at ``t``, within the prior's support
    (``mixture.rho_lower_bound``): ρ taken at least ``1/range_prior_max_m`` (packets whose ρ
    averages below it say "far", not "beyond the prior's far end": without this the bound
    jumped to range_prior_max_m, 50 m)."""
    rho_up = max(OS[s, O_RHO], 1.0 / cf[F_RMAX]) + cf[F_DIST_Z] * math.sqrt(
        max(_rho_predicted_var(OS, IS, s, t, cf), 0.0)
    )
    return float(max(min(1.0 / rho_up, cf[F_RMAX]), cf[F_RMIN]))


@jit
def _rho_update(
    OS: Float64Array,
    IS: IntArray,
    s: int,
    t: int,
    z: float,
    vz: float,
    rate: float,
    cf: Float64Array,
) -> None:
    """Equation 10: the packet's inverse range into the track's 1-D inverse-range filter
    (static ρ plus the random walk of ``_rho_predicted_var``), gated at the 1-dof gate. It
    ignores the motion model's bearing-driven range drift, so its upper quantile of ρ bounds
    the range from below while nothing else measures it. Robust: the innovation is clipped
    at ``_HUBER`` σ. ``rate``: the random walk's rate at this packet (m/s); the interval since
    the previous packet takes the larger of it and the previous one (a neighbour that takes off
    is at the flight rate from its first packet that no longer says landed)."""
    if t < IS[s, I_LRHO]:
        return
    OS[s, O_RHO_RATE] = max(OS[s, O_RHO_RATE], rate)
    var = _rho_predicted_var(OS, IS, s, t, cf)
    OS[s, O_RHO_RATE] = rate
    y = z - OS[s, O_RHO]
    sv = var + vz
    IS[s, I_LRHO] = t
    OS[s, O_RHO_VAR] = var
    if y * y > cf[F_GATE1] * sv:
        return
    # Huber: the innovation clipped at 2σ (the solver's inverse ranges have a tail towards
    # near ranges: 1.3-1.9 % beyond 3σ at dw1000-measured noise)
    c = _HUBER * math.sqrt(sv)
    y = max(-c, min(c, y))
    k = var / sv
    OS[s, O_RHO] += k * y
    OS[s, O_RHO_VAR] = var - k * var


@jit
def _fuse_altitude(
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    ALTN: Float64Array,
    s: int,
    t: int,
    own: Float64Array,
    alt_own: float,
    alt_payload: float,
    use_table: bool,
    cf: Float64Array,
    counts: IntArray,
    xn: Float64Array,
    Pn: Float64Array,
    lwn: Float64Array,
    keep: BoolArray,
    wv: Float64Array,
    wb: BoolArray,
    wm: Float64Array,
) -> bool:
    """Equation 5: our altitude minus the neighbour's (its static table entry with
    ``use_table``, else its payload's) is its relative down plus the bias; whether an altitude
    was fused (counted either way)."""
    alt_n = ALTN[s] if use_table else math.nan
    table = not math.isnan(alt_n)
    if not table:
        alt_n = alt_payload
    if math.isnan(alt_n) or math.isnan(alt_own):
        return False
    z = wv[7]
    z[0] = alt_own - alt_n
    R = wm[0]
    R[0, 0] = cf[F_ALT_NOISE] ** 2 + (0.0 if table else cf[F_PAY_ALT_NOISE] ** 2)
    nc0 = IS[s, I_NC]
    lwb = wv[6]
    for k in range(nc0):
        lwb[k] = LW[s, k]
    nc = _linear_update(
        X[s], P[s], LW[s], nc0, own, z, R, 1, cf[F_GATE1], xn, Pn, lwn, keep, wv, wb, wm
    )
    IS[s, I_VERSION] += 1
    if nc > 0:
        _follow(LR[s], lwb, lwn, keep, nc0, True)
        IS[s, I_NC] = nc
        if table:
            IS[s, I_LA] = t
            counts[C_FUSED_ALTITUDE] += 1
        else:
            IS[s, I_LPA] = t
            counts[C_FUSED_PAYLOAD_ALTITUDE] += 1
        return True
    counts[C_GATED_ALTITUDE if table else C_GATED_PAYLOAD_ALTITUDE] += 1
    return False


@jit
def _fuse_velocity(
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    OS: Float64Array,
    s: int,
    t: int,
    own: Float64Array,
    vel: Float64Array,
    cf: Float64Array,
    counts: IntArray,
    xn: Float64Array,
    Pn: Float64Array,
    lwn: Float64Array,
    keep: BoolArray,
    wv: Float64Array,
    wb: BoolArray,
    wm: Float64Array,
) -> bool:
    """Equation 8: the neighbour's reported velocity measures its velocity state, with the
    noise of the report plus the heading misalignment between the two NED frames (a
    rotation error ∝ speed); whether it was fused (counted either way)."""
    sp2 = vel[0] * vel[0] + vel[1] * vel[1]
    R = wm[0]
    for a in range(3):
        for b in range(3):
            R[a, b] = 0.0
    v2 = cf[F_PAY_VEL_NOISE] ** 2
    mis2 = cf[F_PAY_MISALIGN] ** 2 * sp2
    R[0, 0] = v2 + mis2
    R[1, 1] = v2 + mis2
    R[2, 2] = v2
    nc0 = IS[s, I_NC]
    lwb = wv[6]
    for k in range(nc0):
        lwb[k] = LW[s, k]
    nc = _linear_update(
        X[s], P[s], LW[s], nc0, own, vel, R, 3, cf[F_GATE3], xn, Pn, lwn, keep, wv, wb, wm, 3
    )
    IS[s, I_VERSION] += 1
    if nc > 0:
        _follow(LR[s], lwb, lwn, keep, nc0, True)
        IS[s, I_NC] = nc
        IS[s, I_LV] = t
        for i in range(3):
            OS[s, O_VEL + i] = vel[i]
        counts[C_FUSED_PAYLOAD_VELOCITY] += 1
        return True
    counts[C_GATED_PAYLOAD_VELOCITY] += 1
    return False


@jit
def _fuse_curvature(
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    OS: Float64Array,
    s: int,
    t: int,
    own: Float64Array,
    zw: float,
    vw: float,
    cf: Float64Array,
    counts: IntArray,
    xn: Float64Array,
    Pn: Float64Array,
    lwn: Float64Array,
    keep: BoolArray,
    wv: Float64Array,
    wb: BoolArray,
    wm: Float64Array,
) -> bool:
    """Equation 9 on the track (gated, counted), its information noted for the evidence."""
    nc0 = IS[s, I_NC]
    lwb = wv[6]
    for k in range(nc0):
        lwb[k] = LW[s, k]
    nc = _inverse_range_update(
        X[s], P[s], LW[s], nc0, own, zw, vw, cf[F_GATE1], xn, Pn, lwn, keep, wv, wb, wm
    )
    IS[s, I_VERSION] += 1
    if nc == 0:
        counts[C_GATED_CURVATURE] += 1
        return False
    _follow(LR[s], lwb, lwn, keep, nc0, True)
    IS[s, I_NC] = nc
    info = OS[s, O_CURV_INFO]
    if IS[s, I_LC] != NEVER:
        info *= math.exp(-(t - IS[s, I_LC]) * 1e-9 / _CURVATURE_MEMORY_S)
    OS[s, O_CURV_INFO] = info + 1.0 / vw
    IS[s, I_LC] = t
    counts[C_FUSED_CURVATURE] += 1
    return True


@jit
def _workspace(kmax: int) -> tuple[Float64Array, BoolArray, Float64Array]:
    """Scratch of the per-track functions (allocated once per kernel call): vectors (12, ≥ K),
    flags (1, K), 7×7 matrices (8) of which each function uses a top-left block. Whole rows
    and matrices only, so every function is compiled for C-contiguous arrays alone."""
    return (
        np.empty((12, max(kmax, 5))),
        np.empty((1, kmax), dtype=np.bool_),
        np.empty((8, STATE_DIM, STATE_DIM)),
    )


@jit
def _measure(
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    OS: Float64Array,
    ALTN: Float64Array,
    s: int,
    t: int,
    o: Float64Array,
    alt_own: float,
    alt_pay: float,
    vel: Float64Array,
    zw: float,
    vw: float,
    rate: float,
    cf: Float64Array,
    ci: IntArray,
    counts: IntArray,
    xn: Float64Array,
    Pn: Float64Array,
    lwn: Float64Array,
    keep: BoolArray,
    wv: Float64Array,
    wb: BoolArray,
    wm: Float64Array,
) -> None:
    """After a row's direction or position: its inverse range (gated), then a prune, the
    neighbour's payload velocity, then the altitude (table or payload), each gated and
    followed by a prune."""
    timeout = ci[P_TIMEOUT]
    curv = ci[P_USE_CURV] != 0 and math.isfinite(zw) and vw > 0.0 and math.isfinite(vw)
    if curv:
        _rho_update(OS, IS, s, t, zw, vw, rate, cf)
        _fuse_curvature(
            X, P, LW, LR, IS, OS, s, t, o, zw, vw, cf, counts, xn, Pn, lwn, keep, wv, wb, wm
        )
    _maybe_prune(X, P, LW, LR, IS, OS, s, t, o, cf, timeout, wv, wm)
    use_pay = ci[P_USE_PAYLOAD] != 0
    has_vel = math.isfinite(vel[0]) and math.isfinite(vel[1]) and math.isfinite(vel[2])
    if (
        use_pay
        and has_vel
        and _fuse_velocity(
            X, P, LW, LR, IS, OS, s, t, o, vel, cf, counts, xn, Pn, lwn, keep, wv, wb, wm
        )
    ):
        _maybe_prune(X, P, LW, LR, IS, OS, s, t, o, cf, timeout, wv, wm)
    use_table = ci[P_USE_ALT] != 0
    if (use_table or use_pay) and _fuse_altitude(
        X,
        P,
        LW,
        LR,
        IS,
        ALTN,
        s,
        t,
        o,
        alt_own,
        alt_pay if use_pay else math.nan,
        use_table,
        cf,
        counts,
        xn,
        Pn,
        lwn,
        keep,
        wv,
        wb,
        wm,
    ):
        _maybe_prune(X, P, LW, LR, IS, OS, s, t, o, cf, timeout, wv, wm)


@jit
def _fuse(
    slot: IntArray,  # (n,) track slot of each row, rows in time order
    tr: IntArray,  # (n,)
    u: Float64Array,  # (n, 3) direction, local NED
    e: Float64Array,  # (n, 3, 2) its tangent basis
    A: Float64Array,  # (n, 2, 2) angular covariance
    own: Float64Array,  # (n, 3) our position
    has_pos: BoolArray,  # (n,)
    zp: Float64Array,  # (n, 3) relative position, local NED (where has_pos)
    zc: Float64Array,  # (n, 3, 3) its covariance
    recv: IntArray,  # (n,)
    alt_own: Float64Array,  # (n,) our altitude at the row (NaN: none)
    zw: Float64Array,  # (n,) inverse range (NaN: none)
    vw: Float64Array,  # (n,) its variance
    alt_pay: Float64Array,  # (n,) the neighbour's payload altitude (NaN: none)
    vel_pay: Float64Array,  # (n, 3) its payload velocity, local NED (NaN: none)
    rate: Float64Array,  # (n,) the inverse-range random walk's rate at the row, m/s
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    OS: Float64Array,
    ALTN: Float64Array,
    cf: Float64Array,
    ci: IntArray,
    counts: IntArray,
    changed: BoolArray,  # (cap,) out
) -> None:
    """Fuse the rows one after the other: a silent track is dropped, a new one created from
    the row; else predicted and updated with the bearing or the position (gated; after
    ``reinit_after_gated`` gated rows in a row, restarted from the row), then pruned; then
    the row's inverse range, payload velocity and altitude (``_measure``). Marks the changed
    slots."""
    kmax = X.shape[1]
    xn = np.empty((kmax, STATE_DIM))
    Pn = np.empty((kmax, STATE_DIM, STATE_DIM))
    lwn = np.empty(kmax)
    keep = np.empty(kmax, dtype=np.bool_)
    wv, wb, wm = _workspace(kmax)
    lwb = np.empty(kmax)
    timeout, reinit = ci[P_TIMEOUT], ci[P_REINIT]
    for k in range(slot.shape[0]):
        s, t = slot[k], tr[k]
        o = own[k]
        alive = IS[s, I_ALIVE] != 0
        if alive and t - IS[s, I_LU] > timeout:
            counts[C_DROPPED] += 1
            alive = False
        table = ci[P_USE_ALT] != 0 and not math.isnan(ALTN[s])
        bias_std = cf[F_BIAS_STD] if table else cf[F_PAY_BIAS_STD]
        if not alive:
            nc = _init_track(
                X[s],
                P[s],
                LW[s],
                o,
                u[k],
                e[k],
                A[k],
                has_pos[k],
                zp[k],
                zc[k],
                cf,
                ci[P_COMPONENTS],
                bias_std,
            )
            IS[s, I_NC] = nc
            for j in range(nc):
                LR[s, j] = LW[s, j]
            IS[s, I_ALIVE] = 1
            IS[s, I_T] = IS[s, I_CREATED] = IS[s, I_LU] = t
            IS[s, I_PF] = 1
            IS[s, I_RECV] = recv[k]
            IS[s, I_GIR] = 0
            _reset_slot(IS, OS, s, t, bias_std, cf)
            IS[s, I_LP] = t if has_pos[k] else NEVER
            IS[s, I_VERSION] += 1
            _note_own(OS, IS, s, o)
            counts[C_CREATED] += 1
            counts[C_FUSED] += 1
            changed[s] = True
            _measure(
                X,
                P,
                LW,
                LR,
                IS,
                OS,
                ALTN,
                s,
                t,
                o,
                alt_own[k],
                alt_pay[k],
                vel_pay[k],
                zw[k],
                vw[k],
                rate[k],
                cf,
                ci,
                counts,
                xn,
                Pn,
                lwn,
                keep,
                wv,
                wb,
                wm,
            )
            continue
        dt = 0.0
        if t < IS[s, I_T]:
            if IS[s, I_T] - t > _OUT_OF_ORDER_NS:
                counts[C_OUT_OF_ORDER] += 1
                continue
        else:
            dt = (t - IS[s, I_T]) * 1e-9
            IS[s, I_T] = t
        IS[s, I_VERSION] += 1
        nc = IS[s, I_NC]
        if dt > 0.0:
            _predict(X[s], P[s], nc, dt, cf, OS[s, O_BIAS_STD])
            if IS[s, I_LV] >= t - _PAYLOAD_RECENT_NS:  # the reported displacement
                for i in range(3):
                    OS[s, O_DISP + i] += dt * OS[s, O_VEL + i]
                # ... and its noise: each report's (velocity noise, heading misalignment × the
                # horizontal speed, as equation 8) integrated over dt
                sp2 = OS[s, O_VEL] ** 2 + OS[s, O_VEL + 1] ** 2
                v2 = cf[F_PAY_VEL_NOISE] ** 2 + cf[F_PAY_MISALIGN] ** 2 * sp2
                OS[s, O_DISP_VAR] += dt * dt * v2
        for j in range(nc):
            lwb[j] = LW[s, j]
        if has_pos[k]:
            nn = _linear_update(
                X[s],
                P[s],
                LW[s],
                nc,
                o,
                zp[k],
                zc[k],
                3,
                cf[F_GATE3],
                xn,
                Pn,
                lwn,
                keep,
                wv,
                wb,
                wm,
            )
            kind = C_FUSED_POSITION
        else:
            nn = _bearing_update(
                X[s],
                P[s],
                LW[s],
                nc,
                o,
                u[k],
                e[k],
                A[k],
                cf[F_GATE2],
                xn,
                Pn,
                lwn,
                keep,
                wv,
                wb,
                wm,
            )
            kind = C_FUSED_BEARING
        if nn == 0:
            counts[C_GATED] += 1
            IS[s, I_GIR] += 1
            if IS[s, I_GIR] < reinit:
                continue
            nc = _init_track(
                X[s],
                P[s],
                LW[s],
                o,
                u[k],
                e[k],
                A[k],
                has_pos[k],
                zp[k],
                zc[k],
                cf,
                ci[P_COMPONENTS],
                bias_std,
            )
            IS[s, I_NC] = nc
            for j in range(nc):
                LR[s, j] = LW[s, j]
            IS[s, I_CREATED] = t
            IS[s, I_PF] = 0
            IS[s, I_GIR] = 0
            _reset_slot(IS, OS, s, t, bias_std, cf)
            counts[C_REINITIALISED] += 1
        else:
            _follow(LR[s], lwb, lwn, keep, nc, has_pos[k])
            IS[s, I_NC] = nn
            IS[s, I_GIR] = 0
            counts[kind] += 1
        if has_pos[k]:
            IS[s, I_LP] = t
        _note_own(OS, IS, s, o)
        IS[s, I_PF] += 1
        IS[s, I_LU] = max(IS[s, I_LU], t)
        IS[s, I_RECV] = recv[k]
        counts[C_FUSED] += 1
        changed[s] = True
        _measure(
            X,
            P,
            LW,
            LR,
            IS,
            OS,
            ALTN,
            s,
            t,
            o,
            alt_own[k],
            alt_pay[k],
            vel_pay[k],
            zw[k],
            vw[k],
            rate[k],
            cf,
            ci,
            counts,
            xn,
            Pn,
            lwn,
            keep,
            wv,
            wb,
            wm,
        )


@jit
def outputs(
    slots: IntArray,  # (m,)
    t_out: IntArray,  # (m,) output times (a track behind its time is predicted to it)
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    OS: Float64Array,
    att_t: IntArray,
    att_q: Float64Array,
    pos_t: IntArray,
    pos_v: Float64Array,
    cf: Float64Array,
    ci: IntArray,
) -> Outputs:
    """The ``Track`` values of ``slots`` at ``t_out``: while the range evidence is ≥ 1 the
    range, its std, the range part of the covariance and the lower bound come from the
    range-evidence weights (the prior times the range measurements' likelihoods; docs/
    tracker.md, "While the range is unobservable"), else from the mixture's weights.

    Returns position body (m, 3), covariance body (m, 3, 3), position NED (m, 3), covariance
    NED (m, 3, 3), scalars (m, 4: range, range std, angle std, range lower bound) and flags
    (m, 2: range valid, coasting), after the integers (m, 6: emitter id, time, packets fused,
    receivers used, last update, range sources).
    """
    m = slots.shape[0]
    kmax = X.shape[1]
    pb = np.empty((m, 3))
    cb = np.empty((m, 3, 3))
    rel = np.empty((m, 3))
    cov = np.empty((m, 3, 3))
    sc_out = np.empty((m, 4))
    flags = np.empty((m, 2), dtype=np.bool_)
    ints = np.empty((m, 6), dtype=np.int64)
    wts = np.empty(kmax)
    sds = np.empty(kmax)
    rhos = np.empty(kmax)
    srhos = np.empty(kmax)
    xs = np.empty((kmax, STATE_DIM))
    ps = np.empty((kmax, STATE_DIM, STATE_DIM))
    own = np.empty(3)
    u = np.empty(3)
    e = np.empty((3, 2))
    ang = np.empty((2, 2))
    sc = np.empty(5)
    Rb = np.empty((3, 3))
    tmp = np.empty((3, 3))
    wv, _, wm = _workspace(kmax)
    timeout = ci[P_TIMEOUT]
    f = cf[F_VALID_FRACTION]
    for i in range(m):
        s, t = slots[i], t_out[i]
        nc = IS[s, I_NC]
        x, p = X[s], P[s]
        if t > IS[s, I_T]:
            _predict_position(x, p, nc, (t - IS[s, I_T]) * 1e-9, cf, xs, ps)
            x, p = xs, ps
        _own_at(pos_t, pos_v, ci[P_USE_OWN] != 0, t, own)
        r_i, c_i = rel[i], cov[i]
        _moments(x, p, LW[s], LR[s], nc, own, r_i, c_i, u, e, ang, sc, wv, wm)
        rng, ang_std, rng_std = sc[0], sc[1], sc[2]
        ev, bits = _evidence(IS, OS, s, t, u, rng, ang_std, e, cf, timeout, wm)
        by_evidence = ev >= _EVIDENCE_FOR_WEIGHTS and nc > 1
        for k in range(nc):
            wts[k] = math.exp(LR[s, k] if by_evidence else LW[s, k])
            sds[k] = math.sqrt(max(wv[3, k], 0.0))
        rb = _rho_bound(OS, IS, s, t, cf)
        lower = rb
        if not by_evidence and (bits & _MIXTURE_SOURCES) != 0:
            # a source beyond the curvature measures the range: the mixture's bound; taken
            # alone only once the range is valid (before, the mixture's components drift
            # outwards under bearings: the Cartesian bearings-only range bias)
            mb = _lower_bound(
                wv[1], sds, wts, nc, cf[F_DIST_ALPHA] * MIXTURE_ALPHA, rhos, srhos, cf[F_RMAX]
            )
            lower = mb if (ev < f and rng_std < f * rng) else min(mb, rb)
            if (bits & _MIXTURE_SOURCES) == _SRC_ALTITUDE:
                # the altitude alone: its tail is the barometric offset's, which the mixture's
                # pruned, narrow components under-represent (a 2.8σ offset had weight < 1e-3)
                ab = _altitude_bound(r_i, c_i, u, e, ang, OS[s, O_BIAS_STD], cf[F_ALT_Z])
                lower = min(lower, max(ab, rb))
        if by_evidence:
            rng, rng_std = sc[3], sc[4]
            for a in range(3):
                r_i[a] = u[a] * rng
            for a in range(3):
                for b in range(3):
                    v = 0.0
                    for j in range(2):
                        v += (e[a, 0] * ang[0, j] + e[a, 1] * ang[1, j]) * e[b, j]
                    c_i[a, b] = (rng * rng) * v + (rng_std * rng_std) * (u[a] * u[b])
            _symmetrise(c_i, 3)
        _matrix_at(att_t, att_q, t, Rb)
        for a in range(3):  # Rbᵀ rel, Rbᵀ cov Rb
            pb[i, a] = Rb[0, a] * r_i[0] + Rb[1, a] * r_i[1] + Rb[2, a] * r_i[2]
            for b in range(3):
                tmp[a, b] = c_i[a, 0] * Rb[0, b] + c_i[a, 1] * Rb[1, b] + c_i[a, 2] * Rb[2, b]
        for a in range(3):
            for b in range(3):
                cb[i, a, b] = Rb[0, a] * tmp[0, b] + Rb[1, a] * tmp[1, b] + Rb[2, a] * tmp[2, b]
        _symmetrise(cb[i], 3)
        sc_out[i, 0], sc_out[i, 1], sc_out[i, 2] = rng, rng_std, ang_std
        sc_out[i, 3] = lower
        # within the 1.5× band at distance_probability: the bound's margin, the mixture's and
        # the altitude's taken at α/10 scaled to α (the curvature's is at α already)
        vscale = 1.0 if lower == rb else cf[F_VALID_SCALE]
        band = (rng - lower) * vscale <= rng * (1.0 - 1.0 / _VALID_BAND)
        flags[i, 0] = ev < f and rng_std < f * rng and band
        flags[i, 1] = t - IS[s, I_LU] > ci[P_COAST]
        ints[i, 0], ints[i, 1], ints[i, 2] = IS[s, I_EID], t, IS[s, I_PF]
        ints[i, 3], ints[i, 4] = IS[s, I_RECV], IS[s, I_LU]
        ints[i, 5] = bits
    return ints, pb, cb, rel, cov, sc_out, flags


@jit
def _changed_outputs(
    changed: BoolArray,
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    OS: Float64Array,
    att_t: IntArray,
    att_q: Float64Array,
    pos_t: IntArray,
    pos_v: Float64Array,
    cf: Float64Array,
    ci: IntArray,
) -> Outputs:
    """``outputs`` of the changed slots at their own time, in emitter-id order."""
    idx = np.flatnonzero(changed)
    order = np.argsort(IS[idx, I_EID])
    slots = idx[order]
    t_out = np.empty(slots.shape[0], dtype=np.int64)
    for i in range(slots.shape[0]):
        t_out[i] = IS[slots[i], I_T]
    return outputs(slots, t_out, X, P, LW, LR, IS, OS, att_t, att_q, pos_t, pos_v, cf, ci)


@jit
def fuse_rows(
    slot: IntArray,
    tr: IntArray,
    u: Float64Array,
    e: Float64Array,
    A: Float64Array,
    own: Float64Array,
    has_pos: BoolArray,
    zp: Float64Array,
    zc: Float64Array,
    recv: IntArray,
    alt_own: Float64Array,
    zw: Float64Array,
    vw: Float64Array,
    alt_pay: Float64Array,
    vel_pay: Float64Array,
    rate: Float64Array,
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
    cf: Float64Array,
    ci: IntArray,
    counts: IntArray,
) -> Outputs:
    """Rows prepared by the caller (``direction_noise = "full"``, odd shapes): fuse them, then
    the outputs of the changed tracks (``_changed_outputs``)."""
    changed = np.zeros(IS.shape[0], dtype=np.bool_)
    _fuse(
        slot,
        tr,
        u,
        e,
        A,
        own,
        has_pos,
        zp,
        zc,
        recv,
        alt_own,
        zw,
        vw,
        alt_pay,
        vel_pay,
        rate,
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


@jit
def _bounded(a: Float64Array, limit: float) -> bool:
    ok = True
    for v in a.ravel():
        ok = ok and math.isfinite(v) and bool(abs(v) <= limit)
    return ok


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
                else:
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
        if has_w:
            wi, wsi = w_in[i], ws_in[i]
            if math.isfinite(wi) and math.isfinite(wsi) and 0.0 < wsi < 1e6 and abs(wi) < 1e6:
                zw[m] = wi
                vw[m] = wsi * wsi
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
