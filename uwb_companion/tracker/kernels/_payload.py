"""Payload fusion: the neighbour's reported velocity (equation 8), compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array, IntArray, NeighbourStateFlag
from uwb_companion.tracker.kernels._ekf import _follow, _linear_update
from uwb_companion.tracker.kernels._layout import (
    C_FUSED_PAYLOAD_VELOCITY,
    C_GATED_PAYLOAD_VELOCITY,
    C_REINITIALISED_VELOCITY,
    F_GATE3,
    F_PAY_MISALIGN,
    F_PAY_VEL_NOISE,
    I_GVR,
    I_LV,
    I_NC,
    I_VERSION,
    O_VEL,
    STATE_DIM,
)

_ALTITUDE_VALID: Final = int(NeighbourStateFlag.ALTITUDE_VALID)
_VELOCITY_VALID: Final = int(NeighbourStateFlag.VELOCITY_VALID)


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
    reinit: int,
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
    rotation error ∝ speed); whether it was fused (counted either way). After ``reinit``
    reports gated in a row the velocity along the line of sight is the report's
    (``_reset_velocity``): the motion model's acceleration noise cannot follow a neighbour
    that starts or stops hard at a constant bearing, which nothing else restarts, and its
    track's narrow velocity would then gate every later report, true or not."""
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
        IS[s, I_GVR] = 0
        for i in range(3):
            OS[s, O_VEL + i] = vel[i]
        counts[C_FUSED_PAYLOAD_VELOCITY] += 1
        return True
    counts[C_GATED_PAYLOAD_VELOCITY] += 1
    IS[s, I_GVR] += 1
    if IS[s, I_GVR] < reinit:
        return False
    _reset_velocity(X[s], P[s], nc0, own, vel, R, wm[5][0], wm[5][1])
    IS[s, I_LV] = t
    IS[s, I_GVR] = 0
    for i in range(3):
        OS[s, O_VEL + i] = vel[i]
    counts[C_REINITIALISED_VELOCITY] += 1
    return True


@jit
def _reset_velocity(
    x: Float64Array,
    P: Float64Array,
    nc: int,
    own: Float64Array,
    vel: Float64Array,
    R: Float64Array,
    h: Float64Array,
    ph: Float64Array,
) -> None:
    """The report's velocity along each component's line of sight taken, its tangential part
    left to the bearings: the motion model's process noise grown by the radial difference
    ``Δv`` (``Δv² u uᵀ`` added to the velocity block, the manoeuvre it did not allow), then the
    report's radial component fused without a gate (``h = [0, uᵀ, 0]``, noise ``uᵀ R u``). A
    neighbour closing or stopping at a constant bearing is followed; one reporting a sideways
    velocity the bearings deny cannot move the direction this way. ``h``, ``ph``: scratch
    (≥ STATE_DIM)."""
    for k in range(nc):
        xk = x[k]
        p = P[k]
        r0, r1, r2 = xk[0] - own[0], xk[1] - own[1], xk[2] - own[2]
        n = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        if not n > 0.0:
            continue
        u0, u1, u2 = r0 / n, r1 / n, r2 / n
        dv = u0 * (vel[0] - xk[3]) + u1 * (vel[1] - xk[4]) + u2 * (vel[2] - xk[5])
        uu = (u0, u1, u2)
        for i in range(3):
            for j in range(3):
                p[3 + i, 3 + j] += dv * dv * uu[i] * uu[j]
        for c in range(STATE_DIM):
            h[c] = 0.0
        h[3], h[4], h[5] = u0, u1, u2
        r = 0.0
        for i in range(3):
            for j in range(3):
                r += uu[i] * R[i, j] * uu[j]
        for c in range(STATE_DIM):
            acc = 0.0
            for j in range(STATE_DIM):
                acc += p[c, j] * h[j]
            ph[c] = acc
        sv = h[3] * ph[3] + h[4] * ph[4] + h[5] * ph[5] + r
        if not sv > 0.0:
            continue
        y = u0 * vel[0] + u1 * vel[1] + u2 * vel[2] - (u0 * xk[3] + u1 * xk[4] + u2 * xk[5])
        for c in range(STATE_DIM):
            xk[c] += ph[c] / sv * y
        for c in range(STATE_DIM):
            for j in range(c, STATE_DIM):
                v = p[c, j] - ph[c] * ph[j] / sv
                p[c, j] = v
                p[j, c] = v


@jit
def payload_columns(
    present: BoolArray,  # (n,)
    flags: IntArray,  # (n,)
    altitude: Float64Array,  # (n,)
    velocity: Float64Array,  # (n, 3)
    age_ms: IntArray,  # (n,)
    max_age_ms: int,
) -> tuple[Float64Array, Float64Array, int]:
    """Per row: the payload's altitude (n,) and velocity (n, 3), NaN where absent, not valid
    (its flag clear, not finite, beyond 10⁶ m or 10³ m/s) or older than ``max_age_ms``; and
    the number of present rows that were too old (``Tracker._payload_arrays``, one call
    instead of ~20 numpy ones on the step's columns)."""
    n = present.shape[0]
    alt = np.empty(n)
    vel = np.empty((n, 3))
    stale = 0
    for i in range(n):
        fresh = bool(present[i]) and age_ms[i] <= max_age_ms
        if present[i] and not fresh:
            stale += 1
        a = altitude[i]
        a_ok = fresh and (flags[i] & _ALTITUDE_VALID) != 0 and math.isfinite(a) and abs(a) < 1e6
        alt[i] = a if a_ok else math.nan
        v_ok = fresh and (flags[i] & _VELOCITY_VALID) != 0
        for c in range(3):
            v = velocity[i, c]
            v_ok = v_ok and math.isfinite(v) and abs(v) < 1e3
        for c in range(3):
            vel[i, c] = velocity[i, c] if v_ok else math.nan
    return alt, vel, stale
