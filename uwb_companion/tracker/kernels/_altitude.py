"""The altitude model (equation 5) and the range bound from the altitude difference, compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array, IntArray
from uwb_companion.tracker.kernels._ekf import _follow, _linear_update
from uwb_companion.tracker.kernels._layout import (
    C_FUSED_ALTITUDE,
    C_FUSED_PAYLOAD_ALTITUDE,
    C_GATED_ALTITUDE,
    C_GATED_PAYLOAD_ALTITUDE,
    F_ALT_NOISE,
    F_GATE1,
    F_PAY_ALT_NOISE,
    I_LA,
    I_LPA,
    I_NC,
    I_VERSION,
)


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
