"""The range's one-sided lower confidence bound of a mixture, compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math

from uwb_companion._jit import jit
from uwb_companion.model import Float64Array
from uwb_companion.tracker.kernels._layout import _MIN_RANGE_M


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
