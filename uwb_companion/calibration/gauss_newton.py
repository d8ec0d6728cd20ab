"""Receiver delay calibration: Gauss-Newton with the per-packet parameters eliminated, and IRLS.

Stage: pure core (numpy). The per-packet origins are projected out and the direction blocks
eliminated by the Schur complement (bundle-adjustment structure), leaving a (g, g) system in
the global parameters; robustness is IRLS on leverage-standardised residuals, Huber first, then
Tukey's biweight, with the scale 1.4826 x MAD.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from uwb_companion.calibration.problem import Problem, State
from uwb_companion.calibration.types import (
    BoolArray,
    CalibrationOptions,
    Float64Array,
    RobustLoss,
)

__all__ = ["MAD_TO_SIGMA", "Fit", "Normal", "batched_inverse", "fit", "normal_equations"]

MAD_TO_SIGMA: Final = 1.482602218505602
_MIN_SCALE_TICKS: Final = 0.3  # about the quantisation floor (1/sqrt(12) tick)


def batched_inverse(a: Float64Array) -> Float64Array:
    """Inverse of (N, k, k) SPD blocks with a small relative ridge (degenerate packets)."""
    k = a.shape[-1]
    tr = np.trace(a, axis1=1, axis2=2)[:, None, None] / k
    eye = np.eye(k)[None, :, :]
    out: Float64Array = np.linalg.inv(a + eye * (1e-10 * tr + 1e-12))
    return out


@dataclass(slots=True)
class Fit:
    state: State
    residuals: Float64Array  # (N, s) raw residuals
    standardized: Float64Array  # (N, s)
    weights: Float64Array  # (N, s)
    scale: float
    reduced: Float64Array  # (g, g) reduced normal matrix with robust weights
    iterations: int
    converged: bool


def _robust_weights(
    t: Float64Array, valid: BoolArray, scale: float, loss: RobustLoss, opts: CalibrationOptions
) -> Float64Array:
    z = np.abs(t) / scale
    if loss == "none":
        w = np.ones_like(z)
    elif loss == "huber":
        w = np.minimum(1.0, opts.huber_k / np.clip(z, 1e-12, None))
    else:
        w = np.where(z < opts.tukey_c, (1.0 - (z / opts.tukey_c) ** 2) ** 2, 0.0)
    out: Float64Array = np.where(valid, w, 0.0)
    return out


@dataclass(slots=True)
class Normal:
    r: Float64Array  # (N, s) residuals
    h: Float64Array  # (N, s) hat diagonal of the nuisance fit (validity weights)
    s_red: Float64Array  # (g, g) reduced normal matrix
    rhs: Float64Array  # (g,)
    ainv: Float64Array  # (B, kd, kd)
    ainv_b: Float64Array  # (B, kd, g)
    bd: Float64Array  # (B, kd)
    # for the tau back-substitution: weighted means per packet
    wsum: Float64Array  # (N,)
    rbar: Float64Array  # (N,)
    jdbar: Float64Array  # (N, kd)
    jgbar: Float64Array  # (N, g)
    jd: Float64Array  # (N, s, kd)


def _project_tau(
    w: Float64Array, r: Float64Array, jd: Float64Array, jg: Float64Array
) -> tuple[Float64Array, ...]:
    """Eliminate tau (Jacobian 1 on every receiver) by removing weighted per-packet means."""
    wsum = np.sum(w, axis=1)
    ws = np.where(wsum > 0, wsum, 1.0)
    rbar = np.sum(w * r, axis=1) / ws
    jdbar = np.sum(w[:, :, None] * jd, axis=1) / ws[:, None]
    jgbar = np.sum(w[:, :, None] * jg, axis=1) / ws[:, None]
    return (
        wsum,
        rbar,
        jdbar,
        jgbar,
        r - rbar[:, None],
        jd - jdbar[:, None, :],
        jg - jgbar[:, None, :],
    )


def _block_sum(prob: Problem, x: Float64Array) -> Float64Array:
    """Sum per-packet arrays (N, ...) into their direction blocks (B, ...)."""
    n = x.shape[0]
    flat = x.reshape(n, -1)
    if prob.n_blocks == n and prob.block_is_identity:
        return x.copy()
    out: Float64Array = np.asarray(prob.block_matrix @ flat, dtype=np.float64)
    return out.reshape((prob.n_blocks, *x.shape[1:]))


def normal_equations(
    prob: Problem, st: State, w: Float64Array, *, leverage: bool = False
) -> Normal:
    """Gauss-Newton normal equations: tau projected out, direction blocks eliminated (Schur)."""
    r, jd, jg = prob.evaluate(st, jacobian=True)
    if jd is None or jg is None:
        raise RuntimeError("evaluate(jacobian=True) returned no Jacobian")
    n, s = r.shape
    wsum, rbar, jdbar, jgbar, rt, jdt, jgt = _project_tau(w, r, jd, jg)
    nb, kd = prob.n_blocks, prob.kd
    g = jg.shape[2]
    wjd = w[:, :, None] * jdt  # (N, s, kd)
    wjdT = wjd.transpose(0, 2, 1)  # (N, kd, s)
    a = _block_sum(prob, np.matmul(wjdT, jdt))
    b = _block_sum(prob, np.matmul(wjdT, jgt))
    bd = _block_sum(prob, np.matmul(wjdT, rt[:, :, None])[:, :, 0])
    wjg = (w[:, :, None] * jgt).reshape(n * s, g)
    c = jgt.reshape(n * s, g).T @ wjg
    bg = wjg.T @ rt.reshape(n * s)
    pinfo, pgrad = prob.prior_terms(st)
    ainv = batched_inverse(a) if kd else a
    ainv_b = np.matmul(ainv, b)
    s_red = c + pinfo - b.reshape(nb * kd, g).T @ ainv_b.reshape(nb * kd, g)
    rhs = bg + pgrad - ainv_b.reshape(nb * kd, g).T @ bd.reshape(nb * kd)
    h: Float64Array = np.zeros((n, s))
    if leverage:
        # hat diagonal with validity weights: tau's share plus the direction block's share
        wv = prob.valid.astype(np.float64)
        cnt = np.maximum(wv.sum(axis=1, keepdims=True), 1.0)
        h = wv / cnt
        if kd:
            cntv = np.maximum(wv.sum(axis=1), 1.0)
            jdv = jd - (np.sum(wv[:, :, None] * jd, axis=1) / cntv[:, None])[:, None, :]
            av = _block_sum(prob, np.matmul((wv[:, :, None] * jdv).transpose(0, 2, 1), jdv))
            avinv = batched_inverse(av)[prob.block]
            h = h + np.einsum("nsk,nsk->ns", np.matmul(jdv, avinv), jdv) * wv
    return Normal(rt, h, (s_red + s_red.T) / 2, rhs, ainv, ainv_b, bd, wsum, rbar, jdbar, jgbar, jd)


def _standardize(prob: Problem, ne: Normal) -> Float64Array:
    """Residuals (tau at its optimum) divided by sqrt(1 - leverage)."""
    out: Float64Array = np.where(prob.valid, ne.r / np.sqrt(np.clip(1.0 - ne.h, 0.05, None)), 0.0)
    return out


def _solve_step(prob: Problem, ne: Normal) -> tuple[Float64Array, Float64Array, Float64Array]:
    g = ne.s_red.shape[0]
    dg: Float64Array
    if g:
        try:
            dg = np.asarray(np.linalg.solve(ne.s_red, ne.rhs), dtype=np.float64)
        except np.linalg.LinAlgError:
            dg = np.asarray(np.linalg.lstsq(ne.s_red, ne.rhs, rcond=None)[0], np.float64)
    else:
        dg = np.zeros(0)
    if prob.kd:
        dd: Float64Array = np.einsum("bkl,bl->bk", ne.ainv, ne.bd) - np.einsum(
            "bkg,g->bk", ne.ainv_b, dg
        )
    else:
        dd = np.zeros((prob.n_blocks, 0))
    # tau_i = weighted mean over receivers of (r - J_d dd - J_g dg)
    dtau: Float64Array = ne.rbar - np.einsum("nk,nk->n", ne.jdbar, dd[prob.block])
    if g:
        dtau = dtau - ne.jgbar @ dg
    return dtau, dd, dg


def fit(prob: Problem, st0: State, opts: CalibrationOptions) -> Fit:
    """Gauss-Newton with IRLS (Huber, then Tukey) from ``st0``."""
    s = prob.s
    g = prob.global_layout()[0]
    st = st0
    valid = prob.valid
    w: Float64Array = valid.astype(np.float64)
    phases: list[RobustLoss]
    if opts.robust == "none":
        phases = ["none"]
    elif opts.robust == "huber":
        phases = ["huber"]
    else:
        phases = ["huber", "tukey"]
    phase = 0
    scale = 1.0
    iterations = 0
    converged = False
    calm = 0
    prev_o = st.offsets.copy()
    for it in range(opts.max_iterations):
        iterations = it + 1
        # tau first (exact in one step for the current weights), then standardise
        ne = normal_equations(prob, st, w, leverage=True)
        st.tau = st.tau + ne.rbar
        t_std = _standardize(prob, ne)
        loss = phases[phase]
        if loss != "tukey":  # the scale is frozen in the redescending phase
            med = float(np.median(np.abs(t_std[valid]))) if np.any(valid) else 1.0
            scale = max(MAD_TO_SIGMA * med, _MIN_SCALE_TICKS)
            prob.noise_scale = scale
        w = _robust_weights(t_std, valid, scale, loss, opts)
        ne = normal_equations(prob, st, w)
        dtau, dd, dg = _solve_step(prob, ne)
        cost0 = _cost(prob, st, w)
        t = 1.0
        new = prob.apply_step(st, dtau, dd, dg, t)
        for _half in range(8):
            if _cost(prob, new, w) <= cost0 * (1 + 1e-9) + 1e-9:
                break
            t /= 2
            new = prob.apply_step(st, dtau, dd, dg, t)
        st = new
        step_o = float(np.max(np.abs(st.offsets - prev_o))) if s > 1 else 0.0
        prev_o = st.offsets.copy()
        # converged: offsets still (when estimated) and the weighted cost no longer falling;
        # per-block direction steps are not tested (a block with little weight may wander
        # along a flat direction without changing anything)
        cost1 = _cost(prob, st, w)
        quiet = (step_o < 1e-2 or not g) and (cost0 - cost1) <= 1e-6 * max(cost0, 1e-12)
        calm = calm + 1 if quiet else 0
        if calm >= 2:
            if phase + 1 < len(phases):
                phase += 1
                calm = 0
                continue
            converged = True
            break
    # final residuals, weights and normal matrix at the solution
    ne = normal_equations(prob, st, w, leverage=True)
    st.tau = st.tau + ne.rbar
    t_std = _standardize(prob, ne)
    w = _robust_weights(t_std, valid, scale, phases[phase], opts)
    ne = normal_equations(prob, st, w)
    return Fit(st, ne.r, t_std, w, scale, ne.s_red, iterations, converged)


def _cost(prob: Problem, st: State, w: Float64Array) -> float:
    r, _, _ = prob.evaluate(st, jacobian=False)
    wsum = np.sum(w, axis=1)
    rbar = np.sum(w * r, axis=1) / np.where(wsum > 0, wsum, 1.0)
    rt = r - rbar[:, None]  # tau at its optimum for these weights
    c = float(np.sum(w * rt * rt))
    if prob.refine_positions and prob.fit_globals:
        c += (
            prob.noise_scale**2
            * float(np.sum((st.receivers - prob.prior_receivers) ** 2))
            / prob.position_prior_m**2
        )
    return c
