"""Receiver delay calibration: the estimation problem (residuals and Jacobians).

Stage: pure core (numpy, scipy.sparse). :class:`Problem` predicts every reception from a
:class:`State` (per-packet origins, direction blocks, offsets, receiver positions, per-emitter
curvatures) with the model of :mod:`uwb_companion.calibration.estimate` (ticks), and gives the
Jacobians the Gauss-Newton of :mod:`uwb_companion.calibration.gauss_newton` needs.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final

import numpy as np
from scipy import sparse

from uwb_companion.calibration.types import (
    BoolArray,
    Float64Array,
    IntArray,
    Mode,
    RangeModel,
)
from uwb_companion.timebase import TICK_M

__all__ = ["Problem", "State", "tangent_basis"]

_SERIES_KAPPA: Final = 1e-4  # below this curvature (1/m) the series form of f is used
_MIN_RANGE_M: Final = 1.0  # per-emitter ranges are kept at or beyond this (and 4 radii)


def tangent_basis(u: Float64Array) -> tuple[Float64Array, Float64Array]:
    """Two unit vectors orthogonal to each row of ``u`` (N, 3) and to each other."""
    ref = np.zeros_like(u)
    use_y = np.abs(u[:, 0]) > 0.9
    ref[~use_y, 0] = 1.0
    ref[use_y, 1] = 1.0
    e1 = np.cross(u, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2: Float64Array = np.cross(u, e1)
    return e1, e2


@dataclass(slots=True)
class State:
    tau: Float64Array  # (N,)
    ub: Float64Array  # (B, 3) unit direction of each direction block at its reference time
    wb: Float64Array  # (B, 3) angular rate of each block (tangent to ub), 1/s
    offsets: Float64Array  # (s,) with offsets[0] == 0
    receivers: Float64Array  # (s, 3)
    kappa_emitter: Float64Array  # (E,) per-emitter curvature (1/m)

    def copy(self) -> State:
        return State(
            self.tau.copy(),
            self.ub.copy(),
            self.wb.copy(),
            self.offsets.copy(),
            self.receivers.copy(),
            self.kappa_emitter.copy(),
        )


@dataclass(slots=True)
class Problem:
    """The estimation problem. Direction blocks: one per packet (``kd = 2``: two tangent angles)
    or one per time window (``kd = 4``: angles and angular rates); surveyed: ``kd = 0``."""

    mode: Mode
    range_model: RangeModel
    meas: Float64Array  # (N, s) ticks, 0 where missing
    valid: BoolArray  # (N, s)
    emitters_m: Float64Array | None  # (N, 3) surveyed
    kappa_known: Float64Array  # (N,) known curvature (0 = far)
    emitter_index: IntArray  # (N,) index into kappa_emitter
    n_emitters: int
    block: IntArray  # (N,) direction block of each packet
    dt_s: Float64Array  # (N,) time from the block's reference time
    n_blocks: int
    kd: int
    refine_positions: bool
    prior_receivers: Float64Array  # (s, 3)
    position_prior_m: float
    fit_globals: bool = True
    noise_scale: float = 10.0  # ticks: the prior is weighted against residuals in these units
    block_matrix: Any = None  # scipy.sparse (B, N) indicator, built in __post_init__
    block_is_identity: bool = False

    def __post_init__(self) -> None:
        n = self.meas.shape[0]
        self.block_is_identity = self.n_blocks == n and bool(
            np.array_equal(self.block, np.arange(n))
        )
        self.block_matrix = sparse.csr_matrix(
            (np.ones(n), (self.block, np.arange(n))), shape=(self.n_blocks, n)
        )

    @property
    def s(self) -> int:
        return int(self.meas.shape[1])

    def global_layout(self) -> tuple[int, int, int, int]:
        """(g, start of the positions block or -1, start of the kappa block or -1, offsets)."""
        n_off = self.s - 1
        g = n_off
        pos0 = -1
        kap0 = -1
        if self.refine_positions:
            pos0 = g
            g += 3 * self.s
        if self.mode == "self" and self.range_model == "per-emitter":
            kap0 = g
            g += self.n_emitters
        if not self.fit_globals:
            return 0, -1, -1, 0
        return g, pos0, kap0, n_off

    def kappa(self, st: State) -> Float64Array:
        if self.mode == "self" and self.range_model == "per-emitter":
            out: Float64Array = st.kappa_emitter[self.emitter_index]
            return out
        return self.kappa_known

    def directions(self, st: State) -> tuple[Float64Array, Float64Array]:
        """Per-packet unit directions (N, 3) and the norm of the unnormalised vector (N,)."""
        v = st.ub[self.block] + self.dt_s[:, None] * st.wb[self.block]
        nv = np.linalg.norm(v, axis=1)
        u: Float64Array = v / nv[:, None]
        return u, nv

    def evaluate(
        self, st: State, jacobian: bool
    ) -> tuple[Float64Array, Float64Array | None, Float64Array | None]:
        """Residuals (N, s) = meas - prediction (without tau's Jacobian, which is 1) and the
        Jacobians of the prediction: direction block (N, s, kd) and globals (N, s, g)."""
        n, s = self.meas.shape
        g, pos0, kap0, n_off = self.global_layout()
        rec = st.receivers
        jd: Float64Array | None = None
        jg: Float64Array | None = None
        if jacobian:
            jd = np.zeros((n, s, self.kd))
            jg = np.zeros((n, s, g))
        if self.mode == "surveyed":
            if self.emitters_m is None:
                raise RuntimeError("surveyed problem without emitter positions")
            diff = self.emitters_m[:, None, :] - rec[None, :, :]  # (N, s, 3)
            d = np.linalg.norm(diff, axis=2)
            geo = d / TICK_M
            if jg is not None and pos0 >= 0:
                dd = -diff / np.clip(d, 1e-9, None)[:, :, None] / TICK_M
                for j in range(s):
                    jg[:, j, pos0 + 3 * j : pos0 + 3 * j + 3] = dd[:, j, :]
        else:
            kap = self.kappa(st)  # (N,)
            u, nv = self.directions(st)
            a = u @ rec.T  # (N, s)
            q = np.sum(rec * rec, axis=1)[None, :]  # (1, s)
            kk = kap[:, None]
            gg = np.clip(1.0 - 2.0 * kk * a + kk * kk * q, 1e-6, None)
            sg = np.sqrt(gg)
            small = np.abs(kk) < _SERIES_KAPPA
            safe_k = np.where(small, 1.0, kk)
            f_exact = (sg - 1.0) / safe_k
            f_series = -a + kk * (q - a * a) / 2 + kk * kk * a * (q - a * a) / 2
            geo = np.where(small, f_series, f_exact) / TICK_M
            if jd is not None and jg is not None:
                # d f / d u = -s_j / sqrt(g); d u / d v = (I - u u^T) / |v|
                e1, e2 = tangent_basis(st.ub)
                e1p, e2p = e1[self.block], e2[self.block]
                pe1 = (e1p - np.sum(u * e1p, axis=1, keepdims=True) * u) / nv[:, None]
                pe2 = (e2p - np.sum(u * e2p, axis=1, keepdims=True) * u) / nv[:, None]
                df_da = -1.0 / sg / TICK_M  # (N, s)
                jd[:, :, 0] = df_da * (pe1 @ rec.T)
                jd[:, :, 1] = df_da * (pe2 @ rec.T)
                if self.kd == 4:
                    jd[:, :, 2] = jd[:, :, 0] * self.dt_s[:, None]
                    jd[:, :, 3] = jd[:, :, 1] * self.dt_s[:, None]
                if pos0 >= 0:
                    # d f / d s_j = (kappa s_j - u) / sqrt(g)
                    dfs = (kk[:, :, None] * rec[None, :, :] - u[:, None, :]) / sg[:, :, None]
                    for j in range(s):
                        jg[:, j, pos0 + 3 * j : pos0 + 3 * j + 3] = dfs[:, j, :] / TICK_M
                if kap0 >= 0:
                    gprime = -2.0 * a + 2.0 * kk * q
                    dk_exact = (safe_k * gprime / (2.0 * sg) - (sg - 1.0)) / (safe_k * safe_k)
                    dk_series = (q - a * a) / 2 + kk * a * (q - a * a)
                    dk = np.where(small, dk_series, dk_exact) / TICK_M
                    for e in range(self.n_emitters):
                        rows = self.emitter_index == e
                        jg[rows, :, kap0 + e] = dk[rows, :]
        pred = st.tau[:, None] + st.offsets[None, :] + geo
        r: Float64Array = np.where(self.valid, self.meas - pred, 0.0)
        if jg is not None:
            for j in range(1, n_off + 1):
                jg[:, j, j - 1] = 1.0
        return r, jd, jg

    def apply_step(
        self, st: State, dtau: Float64Array, dd: Float64Array, dg: Float64Array, t: float
    ) -> State:
        new = st.copy()
        new.tau = st.tau + t * dtau
        if self.kd:
            e1, e2 = tangent_basis(st.ub)
            ub = st.ub + t * (dd[:, 0:1] * e1 + dd[:, 1:2] * e2)
            new.ub = ub / np.linalg.norm(ub, axis=1, keepdims=True)
            if self.kd == 4:
                wb = st.wb + t * (dd[:, 2:3] * e1 + dd[:, 3:4] * e2)
                new.wb = wb - np.sum(wb * new.ub, axis=1, keepdims=True) * new.ub
        g, pos0, kap0, n_off = self.global_layout()
        if g:
            new.offsets = st.offsets.copy()
            new.offsets[1:] = st.offsets[1:] + t * dg[:n_off]
            if pos0 >= 0:
                new.receivers = st.receivers + t * dg[pos0 : pos0 + 3 * self.s].reshape(-1, 3)
            if kap0 >= 0:
                kmax = 1.0 / max(
                    _MIN_RANGE_M, 4.0 * float(np.max(np.linalg.norm(st.receivers, axis=1)))
                )
                new.kappa_emitter = np.clip(
                    st.kappa_emitter + t * dg[kap0 : kap0 + self.n_emitters], 0.0, kmax
                )
        return new

    def prior_terms(self, st: State) -> tuple[Float64Array, Float64Array]:
        """Information matrix (g, g) and gradient (g,) of the receiver-position prior."""
        g, pos0, _, _ = self.global_layout()
        info: Float64Array = np.zeros((g, g))
        grad: Float64Array = np.zeros(g)
        if pos0 >= 0:
            # the data term is sum w r^2 (ticks^2, robust weights without 1/sigma^2), so the
            # prior enters as sigma^2 / prior^2 to keep the posterior in proportion
            w = self.noise_scale**2 / self.position_prior_m**2
            idx = np.arange(pos0, pos0 + 3 * self.s)
            info[idx, idx] = w
            grad[idx] = -w * (st.receivers - self.prior_receivers).ravel()
        return info, grad
