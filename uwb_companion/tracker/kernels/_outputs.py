"""The ``Track`` values of the tracks (``outputs``), compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math

import numpy as np

from uwb_companion._jit import jit
from uwb_companion.model import BoolArray, Float64Array, IntArray
from uwb_companion.tracker.kernels._altitude import _altitude_bound
from uwb_companion.tracker.kernels._bounds import _lower_bound
from uwb_companion.tracker.kernels._ekf import _predict_position, _symmetrise
from uwb_companion.tracker.kernels._inverse_range import _rho_bound
from uwb_companion.tracker.kernels._layout import (
    _EVIDENCE_FOR_WEIGHTS,
    _MIXTURE_SOURCES,
    _SRC_ALTITUDE,
    _VALID_BAND,
    F_ALT_Z,
    F_DIST_ALPHA,
    F_RMAX,
    F_VALID_FRACTION,
    F_VALID_SCALE,
    I_EID,
    I_LU,
    I_NC,
    I_PF,
    I_RECV,
    I_T,
    MIXTURE_ALPHA,
    O_BIAS_STD,
    P_COAST,
    P_TIMEOUT,
    P_USE_OWN,
    STATE_DIM,
    Outputs,
)
from uwb_companion.tracker.kernels._own import _matrix_at, _own_at
from uwb_companion.tracker.kernels._track import _evidence, _moments, _workspace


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
        ev, bits, ev_range = _evidence(IS, OS, s, t, u, rng, ang_std, e, cf, timeout, wm)
        by_evidence = ev >= _EVIDENCE_FOR_WEIGHTS and nc > 1
        # the range reported: from the range-evidence weights also while only an altitude
        # fix at an elevation not known to itself claims to measure it (``_evidence``)
        range_by_evidence = ev_range >= _EVIDENCE_FOR_WEIGHTS and nc > 1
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
        if range_by_evidence:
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
