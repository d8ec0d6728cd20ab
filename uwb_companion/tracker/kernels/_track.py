"""A track slot: its initialisation, moments, range evidence, pruning and own-position
sums; the per-track scratch (``_workspace``), compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math

import numpy as np

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array, IntArray
from uwb_companion.tracker.kernels._ekf import _prune, _symmetrise
from uwb_companion.tracker.kernels._layout import (
    _CURVATURE_MEMORY_S,
    _EVIDENCE_FOR_WEIGHTS,
    _LOG_PRUNE,
    _MIN_RANGE_M,
    _SRC_ALTITUDE,
    _SRC_CURVATURE,
    _SRC_PARALLAX,
    _SRC_SOLVER,
    _SRC_VELOCITY,
    F_RANGE_RATE,
    F_RMAX,
    F_RMIN,
    F_SPEED_STD,
    I_GVR,
    I_LA,
    I_LC,
    I_LP,
    I_LPA,
    I_LRHO,
    I_LV,
    I_NC,
    I_OWN_N,
    I_VERSION,
    NEVER,
    O_BIAS_STD,
    O_CURV_INFO,
    O_DISP,
    O_DISP_VAR,
    O_RHO,
    O_RHO_RATE,
    O_RHO_VAR,
    STATE_DIM,
)
from uwb_companion.tracker.kernels._own import _tangent_basis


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
) -> tuple[float, int, float]:
    """The relative range std (σ_r / r) the measured sources alone can give (inf if none),
    the ``RangeSource`` bits of the sources that constrain the range, and that std again with
    the altitude's taking the direction's own uncertainty too (below).

    A valid solver range within the timeout: 0; an altitude fix within it:
    ``σ_alt / (r |sin el|)``; the inverse ranges (curvature): ``r σ_ρ``; the parallax of our
    positions at the fused packets across the line of sight (less the neighbour's reported
    displacement, with velocity payloads): ``r σ_θ / σ_baseline`` (docs/tracker.md, "While
    the range is unobservable"). CURVATURE is set once the inverse ranges alone bound ρ to a
    third of the prior's largest one (they then move the lower bound), the others when their
    evidence is < 1.

    The third value: the altitude's range ``r_down / sin el`` is known no better than the
    elevation, ``σ_r / r ≥ σ_θ cos el / |sin el|`` (``ang_std``: the track's direction std),
    which ``σ_alt / (r |sin el|)`` leaves out, so at a low elevation an altitude fix looked
    like a measured range; worse, ``r`` is the mixture's own, so a mixture drifted outwards
    under bearings made it look better still (traced, dw1000, a neighbour 0.36 m below us at
    6 m: from 2.95 s the output took the drifted mixture's 15.2 m). ``outputs`` chooses the
    weights of the range it reports by this one, and everything else (the bits, the bound,
    the valid flag, pruning) by the first (docs/tracker.md, "Where the tracker loses against
    the bound")."""
    recent = t - timeout_ns
    bits = 0
    best = math.inf
    best_r = math.inf
    if IS[s, I_LP] >= recent:
        best = 0.0
        best_r = 0.0
        bits |= _SRC_SOLVER
    if IS[s, I_LC] >= recent:
        info = OS[s, O_CURV_INFO] * math.exp(-(t - IS[s, I_LC]) * 1e-9 / _CURVATURE_MEMORY_S)
        if info > 0.0 and rng > 0.0:
            best = min(best, rng / math.sqrt(info))
            best_r = min(best_r, rng / math.sqrt(info))
            if info >= 9.0 * cf[F_RMIN] ** 2:
                bits |= _SRC_CURVATURE
    if IS[s, I_LA] >= recent or IS[s, I_LPA] >= recent:
        sin_el = abs(u[2])
        if sin_el > 0.0 and rng > 0.0:
            ev_a = OS[s, O_BIAS_STD] / (rng * sin_el)
            best = min(best, ev_a)
            cos_el = math.sqrt(max(1.0 - sin_el * sin_el, 0.0))
            best_r = min(best_r, math.hypot(ev_a, ang_std * cos_el / sin_el))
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
            best_r = min(best_r, ev_b)
            if ev_b < _EVIDENCE_FOR_WEIGHTS:
                bits |= _SRC_VELOCITY if IS[s, I_LV] >= recent else _SRC_PARALLAX
    return best, bits, best_r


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
            ev, _, _ = _evidence(IS, OS, s, t, u, sc[0], sc[1], e, cf, timeout_ns, wm)
            both = not ev < _EVIDENCE_FOR_WEIGHTS
    nn = _prune(LW[s], X[s], P[s], nc, LR[s], both)
    if nn != nc:
        IS[s, I_NC] = nn
        IS[s, I_VERSION] += 1


@jit(inline=True)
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
    IS[s, I_GVR] = 0
    IS[s, I_LRHO] = t
    OS[s, :] = 0.0
    OS[s, O_BIAS_STD] = bias_std
    rho_max = 1.0 / cf[F_RMIN]
    OS[s, O_RHO] = 0.5 * rho_max
    OS[s, O_RHO_VAR] = rho_max * rho_max  # weak: the bound is clipped to the prior's support
    OS[s, O_RHO_RATE] = cf[F_RANGE_RATE]
