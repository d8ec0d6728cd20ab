"""The batch driver: rows fused one after the other into the tracks (``_fuse``, ``fuse_rows``),
compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math

import numpy as np

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array, IntArray
from uwb_companion.tracker.kernels._altitude import _fuse_altitude
from uwb_companion.tracker.kernels._ekf import _bearing_update, _follow, _linear_update, _predict
from uwb_companion.tracker.kernels._inverse_range import _fuse_curvature, _rho_update
from uwb_companion.tracker.kernels._layout import (
    _OUT_OF_ORDER_NS,
    _PAYLOAD_RECENT_NS,
    C_CREATED,
    C_DROPPED,
    C_FUSED,
    C_FUSED_BEARING,
    C_FUSED_POSITION,
    C_GATED,
    C_OUT_OF_ORDER,
    C_REINITIALISED,
    F_BIAS_STD,
    F_GATE2,
    F_GATE3,
    F_PAY_BIAS_STD,
    F_PAY_MISALIGN,
    F_PAY_VEL_NOISE,
    I_ALIVE,
    I_CREATED,
    I_GIR,
    I_LP,
    I_LU,
    I_LV,
    I_NC,
    I_PF,
    I_RECV,
    I_T,
    I_VERSION,
    NEVER,
    O_BIAS_STD,
    O_DISP,
    O_DISP_VAR,
    O_VEL,
    P_COMPONENTS,
    P_REINIT,
    P_TIMEOUT,
    P_USE_ALT,
    P_USE_CURV,
    P_USE_OWN,
    P_USE_PAYLOAD,
    STATE_DIM,
    Outputs,
)
from uwb_companion.tracker.kernels._outputs import _changed_outputs
from uwb_companion.tracker.kernels._own import _own_velocity_at
from uwb_companion.tracker.kernels._payload import _fuse_velocity
from uwb_companion.tracker.kernels._track import (
    _init_track,
    _maybe_prune,
    _note_own,
    _reset_slot,
    _workspace,
)


@jit(inline=True)
def _known_range_rate(
    IS: IntArray,
    OS: Float64Array,
    s: int,
    t: int,
    u: Float64Array,
    pos_t: IntArray,
    pos_v: Float64Array,
    cf: Float64Array,
    ci: IntArray,
    vo: Float64Array,
) -> float:
    """The range rate the payloads give (m/s): ``u · (v − v_own)``, the neighbour's last
    velocity report that equation 8 accepted (within ``_PAYLOAD_RECENT_NS``) less ours
    (LOCAL_POSITION_NED's) along the row's bearing ``u`` (local NED); 0 without either, and 0
    within twice the reports' noise (``payload_velocity_noise_m_s``): a static neighbour's
    noisy zero reports would otherwise walk the filter by a drift its variance does not hold
    (measured: on the ground, after 10 s, 123 → 251 outputs below 0.6 m at dw1000 noise).
    ``vo``: scratch (≥ 3)."""
    if (
        ci[P_USE_PAYLOAD] == 0
        or IS[s, I_LV] == NEVER
        or not 0 <= t - IS[s, I_LV] <= (_PAYLOAD_RECENT_NS)
    ):
        return 0.0
    if not _own_velocity_at(pos_t, pos_v, ci[P_USE_OWN] != 0, t, vo):
        return 0.0
    r = 0.0
    for a in range(3):
        r += u[a] * (OS[s, O_VEL + a] - vo[a])
    if not math.isfinite(r) or abs(r) <= 2.0 * cf[F_PAY_VEL_NOISE]:
        return 0.0
    return r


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
    u_row: Float64Array,
    pos_t: IntArray,
    pos_v: Float64Array,
    zw: float,
    vw: float,
    rate: float,
    fused_position: bool,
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
    rdot = 0.0
    if curv:
        rdot = _known_range_rate(IS, OS, s, t, u_row, pos_t, pos_v, cf, ci, wv[7])
    vz_w = _rho_update(OS, IS, s, t, zw, vw, rate, rdot, cf) if curv else vw
    if curv and not fused_position:
        # a row fused as a position has given its range already; weighted as in the
        # inverse-range filter (``_rho_update``: a packet's own σ_w tracks its error)
        _fuse_curvature(
            X,
            P,
            LW,
            LR,
            IS,
            OS,
            s,
            t,
            o,
            zw,
            vz_w,
            cf,
            counts,
            xn,
            Pn,
            lwn,
            keep,
            wv,
            wb,
            wm,
        )
    _maybe_prune(X, P, LW, LR, IS, OS, s, t, o, cf, timeout, wv, wm)
    use_pay = ci[P_USE_PAYLOAD] != 0
    has_vel = math.isfinite(vel[0]) and math.isfinite(vel[1]) and math.isfinite(vel[2])
    if (
        use_pay
        and has_vel
        and _fuse_velocity(
            X,
            P,
            LW,
            LR,
            IS,
            OS,
            s,
            t,
            o,
            vel,
            ci[P_REINIT],
            cf,
            counts,
            xn,
            Pn,
            lwn,
            keep,
            wv,
            wb,
            wm,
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
def _start_track(
    X: Float64Array,
    P: Float64Array,
    LW: Float64Array,
    LR: Float64Array,
    IS: IntArray,
    s: int,
    o: Float64Array,
    u: Float64Array,
    e: Float64Array,
    A: Float64Array,
    has_pos: bool,
    zp: Float64Array,
    zc: Float64Array,
    cf: Float64Array,
    components: int,
    bias_std: float,
) -> None:
    """Slot ``s``'s mixture (re)started from the row (``_init_track``), its range-evidence log
    weights at the prior's."""
    nc = _init_track(X[s], P[s], LW[s], o, u, e, A, has_pos, zp, zc, cf, components, bias_std)
    IS[s, I_NC] = nc
    for j in range(nc):
        LR[s, j] = LW[s, j]


@jit
def _predict_track(
    X: Float64Array,
    P: Float64Array,
    IS: IntArray,
    OS: Float64Array,
    s: int,
    t: int,
    nc: int,
    dt: float,
    cf: Float64Array,
) -> None:
    """Slot ``s`` predicted over ``dt`` > 0 (equations 1-2); while the neighbour's velocity
    report is recent, its reported displacement integrated, with the noise."""
    _predict(X[s], P[s], nc, dt, cf, OS[s, O_BIAS_STD])
    if IS[s, I_LV] >= t - _PAYLOAD_RECENT_NS:  # the reported displacement
        for i in range(3):
            OS[s, O_DISP + i] += dt * OS[s, O_VEL + i]
        # ... and its noise: each report's (velocity noise, heading misalignment × the
        # horizontal speed, as equation 8) integrated over dt
        sp2 = OS[s, O_VEL] ** 2 + OS[s, O_VEL + 1] ** 2
        v2 = cf[F_PAY_VEL_NOISE] ** 2 + cf[F_PAY_MISALIGN] ** 2 * sp2
        OS[s, O_DISP_VAR] += dt * dt * v2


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
    pos_t: IntArray,  # our LOCAL_POSITION_NED samples: times
    pos_v: Float64Array,  # ... position and velocity (m, 6)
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
            _start_track(
                X,
                P,
                LW,
                LR,
                IS,
                s,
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
                u[k],
                pos_t,
                pos_v,
                zw[k],
                vw[k],
                rate[k],
                bool(has_pos[k]),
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
            _predict_track(X, P, IS, OS, s, t, nc, dt, cf)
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
            _start_track(
                X,
                P,
                LW,
                LR,
                IS,
                s,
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
            u[k],
            pos_t,
            pos_v,
            zw[k],
            vw[k],
            rate[k],
            bool(has_pos[k]),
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
