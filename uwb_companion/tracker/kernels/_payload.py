"""Payload fusion: the neighbour's reported velocity (equation 8), compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array, IntArray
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
    reports gated in a row the velocity is the report's (``_reset_velocity``): the motion
    model's acceleration noise cannot follow a neighbour that starts, stops or turns hard,
    and its track's narrow velocity would then gate every later report, true or not."""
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
    _reset_velocity(X[s], P[s], nc0, vel, R)
    IS[s, I_LV] = t
    IS[s, I_GVR] = 0
    for i in range(3):
        OS[s, O_VEL + i] = vel[i]
    counts[C_REINITIALISED_VELOCITY] += 1
    return True


@jit
def _reset_velocity(
    x: Float64Array, P: Float64Array, nc: int, vel: Float64Array, R: Float64Array
) -> None:
    """Every component's velocity set to the report, its covariance the report's ``R``, its
    correlations with the position and the altitude bias dropped (the rest of ``P`` is a
    principal block of a PSD matrix, so ``P`` stays PSD)."""
    for k in range(nc):
        p = P[k]
        for i in range(3):
            x[k, 3 + i] = vel[i]
            for c in range(STATE_DIM):
                p[3 + i, c] = 0.0
                p[c, 3 + i] = 0.0
        for i in range(3):
            for j in range(3):
                p[3 + i, 3 + j] = R[i, j]
