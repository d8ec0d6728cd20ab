"""The curvature: the 1-D inverse-range filter (equations 9-10), its bound, and its
fusion into a track, compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array, IntArray
from uwb_companion.tracker.kernels._ekf import _commit, _finite_state, _follow, _normalise
from uwb_companion.tracker.kernels._layout import (
    _CURVATURE_MEMORY_S,
    _HUBER,
    _LOG_CONSIDER,
    _MIN_RANGE_M,
    _RHO_RATE_FAR_PER_M,
    _RHO_RATE_FLOOR_PER_M,
    C_FUSED_CURVATURE,
    C_GATED_CURVATURE,
    F_DIST_Z,
    F_GATE1,
    F_RMAX,
    F_RMIN,
    I_LC,
    I_LRHO,
    I_NC,
    I_VERSION,
    NEVER,
    O_CURV_INFO,
    O_RHO,
    O_RHO_DRIFT,
    O_RHO_N,
    O_RHO_RATE,
    O_RHO_VAR,
    O_RHO_VZ,
    RHO_VZ_MEMORY,
    STATE_DIM,
)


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
        r0, r1, r2 = x[k, 0] - own[0], x[k, 1] - own[1], x[k, 2] - own[2]
        nn = max(math.sqrt(r0 * r0 + r1 * r1 + r2 * r2), _MIN_RANGE_M)
        inv = 1.0 / nn
        c3 = inv * inv * inv
        H[0], H[1], H[2] = -r0 * c3, -r1 * c3, -r2 * c3
        y = z - inv
        for r in range(STATE_DIM):
            PHt[r, 0] = P[k, r, 0] * H[0] + P[k, r, 1] * H[1] + P[k, r, 2] * H[2]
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
            xn[k, r] = x[k, r] + K[r, 0] * y
        # P⁺ = P − S K Kᵀ = P − (P Hᵀ)(P Hᵀ)ᵀ / S: the Joseph form's value with the optimal
        # gain of a scalar measurement (equal up to rounding), symmetric by construction
        for r in range(STATE_DIM):
            a = PHt[r, 0] * si
            for c in range(r, STATE_DIM):
                v = P[k, r, c] - a * PHt[c, 0]
                Pn[k, r, c] = v
                Pn[k, c, r] = v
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
def _rho_drifted(
    rho: float, var: float, rdot: float, dt: float, rmin: float, rmax: float
) -> tuple[float, float]:
    """The inverse-range filter's mean and variance moved by a known range rate ``rdot`` (m/s)
    over ``dt`` (s): ``r ← r + ṙ dt`` is ``ρ ← ρ / (1 + ρ ṙ dt)``, its derivative
    ``1/(1 + ρ ṙ dt)²`` scaling the std; not nearer than ``rmin``; a ρ at or below ``1/rmax``
    (the prior's far end, or a negative mean) is left alone."""
    if rdot == 0.0 or dt <= 0.0 or not rho > 1.0 / rmax:
        return rho, var
    den = max(1.0 + rho * rdot * dt, rho * rmin)
    d2 = den * den
    return rho / den, var / (d2 * d2)


@jit
def _rho_predicted(
    OS: Float64Array, IS: IntArray, s: int, t: int, cf: Float64Array
) -> tuple[float, float]:
    """The inverse-range filter's mean and variance at ``t``: moved by the known range rate
    ``O_RHO_DRIFT`` (``_rho_drifted``; 0 without payloads), then a random walk of rate ``v ρ_c²``
    (a neighbour closing or leaving at ``v`` = ``O_RHO_RATE``, ``range_rate_std_m_s`` unless
    both drones are landed, moves ρ by ``v ρ²``), the rate taken at
    ``ρ_c = max(ρ, _RHO_RATE_FAR_PER_M) − σ`` within
    ``[_RHO_RATE_FLOOR_PER_M, 1/range_prior_min_m]`` (see ``_RHO_RATE_FAR_PER_M``; taking ρ at
    its upper 2σ there was measured worse: the rate feeds its own σ, and at dw1000 noise the
    bound runs to range_prior_min_m). The walk's rate is kept whole with a known drift: the
    payload's velocity passed only the mixture's gate, which a bearing-only track's wide velocity
    passes easily; a neighbour reporting the wrong velocity is then no worse off than one
    reporting none, save the drift."""
    dt = max(t - IS[s, I_LRHO], 0) * 1e-9
    rho, var = _rho_drifted(
        OS[s, O_RHO], OS[s, O_RHO_VAR], OS[s, O_RHO_DRIFT], dt, cf[F_RMIN], cf[F_RMAX]
    )
    rc = max(rho, _RHO_RATE_FAR_PER_M) - math.sqrt(max(var, 0.0))
    rc = min(max(rc, _RHO_RATE_FLOOR_PER_M), 1.0 / cf[F_RMIN])
    rate = OS[s, O_RHO_RATE] * rc * rc
    return rho, float(var + rate * rate * dt)


@jit
def _rho_bound(OS: Float64Array, IS: IntArray, s: int, t: int, cf: Float64Array) -> float:
    """The inverse-range filter's bound (curvature alone) at ``t``, within the prior's support
    (``mixture.rho_lower_bound``): ρ taken at least ``1/range_prior_max_m`` (packets whose ρ
    averages below it say "far", not "beyond the prior's far end": without this the bound
    jumped to range_prior_max_m, 50 m)."""
    rho, var = _rho_predicted(OS, IS, s, t, cf)
    rho_up = max(rho, 1.0 / cf[F_RMAX]) + cf[F_DIST_Z] * math.sqrt(max(var, 0.0))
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
    rdot: float,
    cf: Float64Array,
) -> float:
    """Equation 10: the packet's inverse range into the track's 1-D inverse-range filter
    (ρ moved by the known range rate, plus the random walk: ``_rho_predicted``), gated at the
    1-dof gate. ``rdot``: the range rate known at this packet (m/s, 0: none), the drift of
    the interval to the next packet (this interval's is the previous packet's). It
    ignores the motion model's bearing-driven range drift, so its upper quantile of ρ bounds
    the range from below while nothing else measures it. Robust: the innovation is clipped
    at ``_HUBER`` σ. ``rate``: the random walk's rate at this packet (m/s); the interval since
    the previous packet takes the larger of it and the previous one (a neighbour that takes off
    is at the flight rate from its first packet that no longer says landed). Returns the
    variance the packet was weighted with (for a packet older than the filter's state, which
    it skips, the one it would have been), for the mixture's equation 9 to weigh it alike."""
    if t < IS[s, I_LRHO]:
        return max(vz, math.exp(OS[s, O_RHO_VZ])) if OS[s, O_RHO_N] > 0.0 else vz
    OS[s, O_RHO_RATE] = max(OS[s, O_RHO_RATE], rate)
    rho, var = _rho_predicted(OS, IS, s, t, cf)
    OS[s, O_RHO_RATE] = rate
    OS[s, O_RHO_DRIFT] = rdot
    IS[s, I_LRHO] = t
    OS[s, O_RHO] = rho
    OS[s, O_RHO_VAR] = var
    # each packet weighted by the larger of its own σ_w² and the packets' typical one (the
    # running geometric mean: one row of σ_w 12 /m does not blind the filter for seconds).
    # Weighted by its own σ_w alone, the filter leaned on the rows whose inverse range is the
    # most biased (measured at dw1000: the rows the solver's LM ends inside w > 0 have the
    # smaller σ_w, 2.16 against 2.76 /m, and ρ̂ − 1/r +1.36 against −2.19 /m for the rows at
    # the w = 0 bound; so weighted they averaged +0.25 /m above the truth, their plain mean
    # −0.15 /m; docs/tracker.md, "Equal weights")
    n = min(OS[s, O_RHO_N] + 1.0, float(RHO_VZ_MEMORY))
    OS[s, O_RHO_N] = n
    OS[s, O_RHO_VZ] += (math.log(vz) - OS[s, O_RHO_VZ]) / n
    vz_w = max(vz, math.exp(OS[s, O_RHO_VZ]))
    sv = var + vz_w
    y = z - OS[s, O_RHO]
    if y * y > cf[F_GATE1] * sv:
        return vz_w
    # Huber: the innovation clipped at 2σ (the solver's inverse ranges have a tail towards
    # near ranges: 1.3-1.9 % beyond 3σ at dw1000-measured noise)
    c = _HUBER * math.sqrt(sv)
    y = max(-c, min(c, y))
    k = var / sv
    OS[s, O_RHO] += k * y
    OS[s, O_RHO_VAR] = var - k * var
    return vz_w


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
