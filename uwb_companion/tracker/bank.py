"""The mixture maths of ``mixture``, vectorised over the components of *several* tracks at once.

Stage: pure maths of the tracker (its hot path). Same equations as :mod:`mixture` (numbered
there), computed on a flat bank: the components of T tracks stacked as ``x`` (M, 7), ``P``
(M, 7, 7), ``log_w`` (M,), track ``t`` owning rows ``starts[t]:starts[t+1]``. Tracks are
independent, so one set of numpy operations updates every track of a round (the daemon hands
the tracker every packet of a step at once; each neighbour's packets are taken in time order,
one per round), and the cost per packet falls to a few µs instead of a few hundred.

Differences from ``mixture`` are rounding only (closed-form 2×2 inverse and determinant,
structured products that skip the zero blocks of ``F`` and ``H``):

- predict (1-2): ``F P Fᵀ`` written as row and column operations on the position / velocity
  blocks; components with ``dt = 0`` are unchanged;
- bearing update (3, 6-7): ``H`` is non-zero in its position block only, so ``P Hᵀ`` uses
  ``P[:, :, :3]``; ``S`` (2×2) is inverted by formula; the Joseph form is
  ``A = P − K (H P)``, ``P⁺ = A − (A Hᵀ) Kᵀ + K R Kᵀ`` (identical to ``(I − KH) P (I − KH)ᵀ +
  K R Kᵀ``);
- moments: only the position block of the mixture covariance (all the outputs use).
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from uwb_companion.model import BoolArray, Float64Array, IntArray
from uwb_companion.tracker.mixture import tangent_basis

__all__ = [
    "Moments",
    "bearing_update",
    "moments",
    "predict",
    "tangent_bases",
]

_MIN_RANGE_M: Final = 0.05
_LOG_CONSIDER: Final = math.log(1e3)
_IDX3: Final = np.arange(3)


def tangent_bases(u: Float64Array) -> Float64Array:  # (N, 3) -> (N, 3, 2)
    """``mixture.tangent_basis`` of every row (same branches, same formulas)."""
    if u.shape[0] <= 2:  # scalar arithmetic is cheaper for a row or two
        return np.array([tangent_basis(r) for r in u]).reshape(-1, 3, 2)
    ux, uy, uz = u[:, 0], u[:, 1], u[:, 2]
    near_x = np.abs(ux) >= 0.9
    zero = np.zeros_like(ux)
    e1x = np.where(near_x, -uz, zero)
    e1y = np.where(near_x, zero, uz)
    e1z = np.where(near_x, ux, -uy)
    n = np.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / n, e1y / n, e1z / n
    out = np.empty((u.shape[0], 3, 2))
    out[:, 0, 0], out[:, 1, 0], out[:, 2, 0] = e1x, e1y, e1z
    out[:, 0, 1] = uy * e1z - uz * e1y
    out[:, 1, 1] = uz * e1x - ux * e1z
    out[:, 2, 1] = ux * e1y - uy * e1x
    return out


def predict(
    x: Float64Array,  # (M, 7)
    P: Float64Array,  # (M, 7, 7)
    dt_s: Float64Array,  # (M,) >= 0
    accel_noise_m_s2: float,
    bias_std_m: float,
    bias_tau_s: float,
) -> tuple[Float64Array, Float64Array]:
    """Equations 1-2 on every component (new arrays; the inputs are not modified)."""
    dt = dt_s
    phi = np.exp(-dt / bias_tau_s)
    xn = x.copy()
    xn[:, :3] += dt[:, None] * x[:, 3:6]
    xn[:, 6] *= phi
    pn = P.copy()  # F P, then (F P) Fᵀ in place (the columns read are not those written)
    pn[:, :3, :] += dt[:, None, None] * P[:, 3:6, :]
    pn[:, 6, :] *= phi[:, None]
    pn[:, :, :3] += dt[:, None, None] * pn[:, :, 3:6]
    pn[:, :, 6] *= phi[:, None]
    q = accel_noise_m_s2**2
    i, j = _IDX3, _IDX3 + 3
    pn[:, i, i] += (q * dt**3 / 3.0)[:, None]
    cross = (q * dt**2 / 2.0)[:, None]
    pn[:, i, j] += cross
    pn[:, j, i] += cross
    pn[:, j, j] += (q * dt)[:, None]
    pn[:, 6, 6] += bias_std_m**2 * (1.0 - phi * phi)
    out = pn + np.swapaxes(pn, 1, 2)
    out *= 0.5
    return xn, out


def _seg_logsumexp(v: Float64Array, starts: IntArray, seg: IntArray) -> Float64Array:
    top = np.maximum.reduceat(v, starts)
    safe = np.where(np.isfinite(top), top, 0.0)
    s = np.add.reduceat(np.exp(v - safe[seg]), starts)
    out: Float64Array = safe + np.log(s)  # callers silence divide by zero
    return out


def bearing_update(
    x: Float64Array,
    P: Float64Array,
    log_w: Float64Array,
    starts: IntArray,
    seg: IntArray,
    own: Float64Array,
    u: Float64Array,
    basis: Float64Array,
    R: Float64Array,
    gate_d2: float,
) -> tuple[BoolArray, Float64Array, Float64Array, Float64Array, BoolArray]:
    """Equations 3 and 6-7 for one bearing per track, with ``mixture.update``'s gate.

    Arguments as ``_bearing_update``. Non-finite intermediate values (a degenerate
    component) are expected and silenced: such components are dropped, or the track's
    measurement rejected, exactly as ``mixture.update`` does.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        return _bearing_update(x, P, log_w, starts, seg, own, u, basis, R, gate_d2)


def _bearing_update(
    x: Float64Array,  # (M, 7)
    P: Float64Array,  # (M, 7, 7)
    log_w: Float64Array,  # (M,)
    starts: IntArray,  # (T,) first row of each track
    seg: IntArray,  # (M,) track of each row
    own: Float64Array,  # (M, 3) our position at each row's packet
    u: Float64Array,  # (M, 3) measured direction (NED)
    basis: Float64Array,  # (M, 3, 2) tangent basis of u
    R: Float64Array,  # (M, 2, 2) angular covariance
    gate_d2: float,
) -> tuple[BoolArray, Float64Array, Float64Array, Float64Array, BoolArray]:
    """Equations 3 and 6-7 for one bearing per track, with ``mixture.update``'s gate.

    Returns ``(accepted (T,), x, P, log_w, keep (M,))``: for an accepted track its rows of the
    new arrays are its updated mixture once restricted to ``keep`` (components with a finite
    weight and state; ``log_w`` is then renormalised over them by the caller via
    ``renormalise``); a rejected track's rows are to be ignored (its mixture is unchanged).
    """
    r = x[:, :3] - own
    n = np.maximum(np.sqrt(np.einsum("mi,mi->m", r, r)), _MIN_RANGE_M)
    h = r / n[:, None]
    eh = np.einsum("mi,mia->ma", h, basis)  # (M, 2) = Eᵀ h
    y = -eh
    H3 = (np.swapaxes(basis, 1, 2) - eh[:, :, None] * h[:, None, :]) / n[:, None, None]  # (M,2,3)
    valid = np.einsum("mi,mi->m", h, u) > 0.0
    PHt = P[:, :, :3] @ np.swapaxes(H3, 1, 2)  # (M, 7, 2)
    S = H3 @ PHt[:, :3, :] + R
    a, b, d = S[:, 0, 0], 0.5 * (S[:, 0, 1] + S[:, 1, 0]), S[:, 1, 1]  # S symmetrised
    det = a * d - b * b
    inv_det = 1.0 / det
    Si = np.empty_like(S)
    Si[:, 0, 0] = d * inv_det
    Si[:, 1, 1] = a * inv_det
    Si[:, 0, 1] = Si[:, 1, 0] = -b * inv_det
    d2 = np.einsum("mi,mij,mj->m", y, Si, y)
    logdet = np.log(np.where(det > 0.0, det, 1.0))
    ok = np.isfinite(d2) & (det > 0.0) & valid
    wmax = np.maximum.reduceat(log_w, starts)
    considered = ok & (log_w >= wmax[seg] - _LOG_CONSIDER)
    d2_min = np.minimum.reduceat(np.where(considered, d2, np.inf), starts)
    accepted: BoolArray = d2_min <= gate_d2
    Kg = PHt @ Si  # (M, 7, 2)
    xn = x + np.einsum("mij,mj->mi", Kg, y)
    A = P - Kg @ (H3 @ P[:, :3, :])
    Pn = A - (A[:, :, :3] @ np.swapaxes(H3, 1, 2)) @ np.swapaxes(Kg, 1, 2)
    Pn += Kg @ R @ np.swapaxes(Kg, 1, 2)
    Pn = 0.5 * (Pn + np.swapaxes(Pn, 1, 2))
    lw = np.where(ok, log_w - 0.5 * (np.where(ok, d2, 0.0) + logdet), -np.inf)
    lw = lw - _seg_logsumexp(lw, starts, seg)[seg]  # a track with no finite weight: NaN
    keep: BoolArray = (
        np.isfinite(lw)
        & np.all(np.isfinite(xn), axis=1)
        & np.all(np.isfinite(Pn.reshape(Pn.shape[0], -1)), axis=1)
    )
    accepted &= np.logical_or.reduceat(keep, starts)
    return accepted, xn, Pn, lw, keep


def renormalise(log_w: Float64Array) -> Float64Array:
    """``log_w`` normalised (logsumexp = 0), as ``mixture._keep``."""
    top = float(np.max(log_w))
    out: Float64Array = log_w - (top + math.log(float(np.sum(np.exp(log_w - top)))))
    return out


class Moments:
    """What the outputs need of T mixtures (``Tracker._estimate``), computed for all at once.

    Attributes (T rows): ``rel`` (T, 3) relative mean position, ``cov`` (T, 3, 3) its covariance
    (position block of the moment-matched mixture), ``rng`` (T,), ``u`` (T, 3) direction,
    ``ang`` (T, 2, 2) angular covariance about ``u`` in ``tangent_bases(u)``, ``ang_std`` (T,),
    ``rng_std`` (T,); and, for the prior-weight range of an unobserved track, ``prior()``.
    """

    __slots__ = (
        "_lazy",
        "ang",
        "ang_std",
        "basis",
        "cov",
        "rel",
        "rng",
        "rng_std",
        "u",
    )

    def __init__(
        self,
        x: Float64Array,
        P: Float64Array,
        log_w: Float64Array,
        starts: IntArray,
        seg: IntArray,
        counts: IntArray,
        own_t: Float64Array,  # (T, 3)
    ) -> None:
        w = np.exp(log_w)
        p3 = x[:, :3]
        P3 = P[:, :3, :3]
        mean = np.add.reduceat(w[:, None] * p3, starts)  # (T, 3)
        dp = p3 - mean[seg]
        cov = np.add.reduceat(
            w[:, None, None] * P3 + (w[:, None] * dp)[:, :, None] * dp[:, None, :], starts
        )
        self.cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
        rel = mean - own_t
        rng = np.sqrt(np.einsum("ti,ti->t", rel, rel))
        tiny = ~(rng > 1e-9)
        u = rel / np.where(tiny, 1.0, rng)[:, None]
        u[tiny] = (1.0, 0.0, 0.0)
        self.rel, self.rng, self.u = rel, rng, u
        e = tangent_bases(u)  # (T, 3, 2)
        self.basis = e
        r = p3 - own_t[seg]
        nr = np.sqrt(np.einsum("mi,mi->m", r, r))
        n = np.maximum(nr, _MIN_RANGE_M)
        hk = r / n[:, None]
        es = e[seg]
        dk = np.einsum("mi,mia->ma", hk, es)  # (M, 2)
        ak = np.swapaxes(es, 1, 2) @ P3 @ es / (n**2)[:, None, None]  # (M, 2, 2)
        dm = np.add.reduceat(w[:, None] * dk, starts)
        dd = dk - dm[seg]
        ang = np.add.reduceat(
            w[:, None, None] * ak + (w[:, None] * dd)[:, :, None] * dd[:, None, :], starts
        )
        self.ang = ang
        a00, a10, a11 = ang[:, 0, 0], ang[:, 1, 0], ang[:, 1, 1]
        half = 0.5 * (a00 - a11)
        lam = 0.5 * (a00 + a11) + np.sqrt(half * half + a10 * a10)
        self.ang_std = np.minimum(np.sqrt(np.maximum(lam, 0.0)), math.pi)
        var_k = np.einsum("mi,mij,mj->m", hk, P3, hk)
        var = np.add.reduceat(w * (var_k + (n - rng[seg]) ** 2), starts)
        self.rng_std = np.sqrt(np.maximum(var, 0.0))
        self._lazy = (nr, n, var_k, starts, seg, counts)

    def prior(self) -> tuple[Float64Array, Float64Array]:
        """(range, range std) of each mixture with its components' prior (equal) weights."""
        nr, n, var_k, starts, seg, counts = self._lazy
        prior_rng: Float64Array = np.add.reduceat(nr, starts) / counts
        pvar = np.add.reduceat(var_k + (n - prior_rng[seg]) ** 2, starts) / counts
        return prior_rng, np.sqrt(np.maximum(pvar, 0.0))


def moments(
    xs: list[Float64Array],
    Ps: list[Float64Array],
    lws: list[Float64Array],
    own_t: Float64Array,
    flat: tuple[Float64Array, Float64Array, Float64Array] | None = None,
) -> Moments:
    """``Moments`` of the mixtures ``(xs[t], Ps[t], lws[t])``; ``flat``: the same stacked."""
    counts = np.fromiter((a.shape[0] for a in xs), dtype=np.int64, count=len(xs))
    starts = np.zeros(len(xs), dtype=np.int64)
    np.cumsum(counts[:-1], out=starts[1:])
    seg = np.repeat(np.arange(len(xs)), counts)
    if flat is not None:
        x, P, lw = flat
    elif len(xs) == 1:
        x, P, lw = xs[0], Ps[0], lws[0]
    else:
        x, P, lw = np.concatenate(xs), np.concatenate(Ps), np.concatenate(lws)
    return Moments(x, P, lw, starts, seg, counts, own_t)
