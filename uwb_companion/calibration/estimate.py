"""Receiver delay calibration: the estimator.

Stage: pure core (numpy only; no I/O, clocks or randomness).

Model (ticks). Receiver ``j`` reports packet ``i`` at

    m_ij = tau_i + D_ij / TICK_M + o_j + e_ij

where ``tau_i`` is the packet's unknown origin (emission time on our clock plus the row's
reference), ``D_ij`` the geometric path (metres), ``o_j`` receiver ``j``'s delay offset
(``reported = true + offset``, the sign of ``[receivers] offsets_ticks``) and ``e_ij`` the
timestamp error. Because every ``tau_i`` is free, adding a constant to every offset changes
nothing: **only differences are observable; the gauge is fixed by ``o_0 = 0``** (receiver 0).

- *Surveyed* mode: the emitter position ``p_i`` (body FRD) is known, ``D_ij = |p_i - s_j|``. The
  offsets follow by weighted least squares (linear; with ``refine_positions`` the receiver
  positions ``s_j`` join and it becomes a small Gauss-Newton problem).
- *Self-calibration*: no survey. Each packet has an unknown direction ``u_i`` (unit vector) and
  ``D_ij = f(kappa_i, a = u_i . s_j, q = |s_j|^2)``, ``f = (sqrt(1 - 2 kappa a + kappa^2 q) - 1)
  / kappa``, the exact spherical wave ``|u/kappa - s| - 1/kappa`` in the curvature ``kappa = 1/r``;
  ``kappa = 0`` is the plane wave ``-u . s``. The range model is ``"far"`` (kappa = 0),
  ``"known"`` (per-packet ranges given) or ``"per-emitter"`` (one unknown range per emitter,
  for a neighbour hovering while we turn). Offsets and directions are estimated jointly.
  Offset patterns of the form ``c + b . s_j`` are absorbed by the directions except through the
  unit-norm constraint ``|u_i| = 1``: they are observable only from a wide spread of directions,
  which is what the conditioning guard checks.

Solution: Gauss-Newton over all packets at once, with the per-packet parameters (``tau_i``,
two tangent-plane angles of ``u_i``) eliminated by the Schur complement (bundle-adjustment
structure): a (g, g) system in the global parameters (offsets, optional receiver positions with
a Gaussian prior of ``position_prior_m``, optional per-emitter curvatures). Robustness: IRLS on
leverage-standardised residuals, Huber first (convex, from the start), then Tukey's biweight
(rejects NLOS receptions outright); the scale is 1.4826 × MAD.

Uncertainties are ``sigma^2 S^-1`` (S: the reduced normal matrix at the solution). The
condition number reported is that of S after Jacobi (diagonal) scaling, i.e. of the correlation
structure: it does not depend on units.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt
from scipy import sparse

from uwb_companion.errors import UwbCompanionError
from uwb_companion.timebase import TICK_M

__all__ = [
    "CalibrationError",
    "CalibrationOptions",
    "CalibrationResult",
    "Mode",
    "RangeModel",
    "RobustLoss",
    "calibrate_self",
    "calibrate_surveyed",
]

Float64Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

Mode = Literal["surveyed", "self"]
RangeModel = Literal["far", "known", "per-emitter"]
RobustLoss = Literal["none", "huber", "tukey"]

_MAD_TO_SIGMA: Final = 1.482602218505602
_MIN_SCALE_TICKS: Final = 0.3  # about the quantisation floor (1/sqrt(12) tick)
_SERIES_KAPPA: Final = 1e-4  # below this curvature (1/m) the series form of f is used
_MIN_RANGE_M: Final = 1.0  # per-emitter ranges are kept at or beyond this (and 4 radii)
_AMBIGUOUS: Final = 0.01  # mirrored solutions whose scales differ less than this: refuse


class CalibrationError(UwbCompanionError):
    """The data cannot determine the offsets (too few packets, directions too narrow, ...).

    ``condition_number`` is the Jacobi-scaled condition number of the reduced normal matrix
    when it could be computed (``inf`` when singular, ``nan`` when not reached).
    """

    def __init__(self, message: str, *, condition_number: float = math.nan) -> None:
        super().__init__(message)
        self.condition_number = condition_number


@dataclass(frozen=True, slots=True, kw_only=True)
class CalibrationOptions:
    """Estimator settings and the guard's thresholds.

    ``min_packets``: usable packets needed (surveyed: ≥ 2 receivers; self: ≥ 4 receivers).
    ``min_receptions``: receptions each receiver needs. ``max_condition``: Jacobi-scaled
    condition number above which the data are refused. ``max_offset_std_ticks``: refuse when any
    offset's standard deviation exceeds it (the directions were too narrow to pin it down).
    ``position_prior_m``: std of the prior on the given receiver positions with
    ``refine_positions`` (it also fixes the positions' own gauge: a common translation and, in
    self-calibration, a common rotation are not observable).
    """

    robust: RobustLoss = "tukey"
    huber_k: float = 1.345
    tukey_c: float = 4.685
    refine_positions: bool = False
    position_prior_m: float = 0.02
    max_iterations: int = 100
    min_packets: int = 50
    min_receptions: int = 20
    max_condition: float = 1e6
    max_offset_std_ticks: float = 2.0

    def __post_init__(self) -> None:
        for name in ("huber_k", "tukey_c", "position_prior_m", "max_condition"):
            v = getattr(self, name)
            if not v > 0:
                raise ValueError(f"CalibrationOptions.{name} must be > 0, got {v}")
        if self.max_iterations < 1:
            raise ValueError(f"max_iterations must be >= 1, got {self.max_iterations}")
        if self.min_packets < 1 or self.min_receptions < 1:
            raise ValueError("min_packets and min_receptions must be >= 1")
        if not self.max_offset_std_ticks > 0:
            raise ValueError(f"max_offset_std_ticks must be > 0, got {self.max_offset_std_ticks}")


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class CalibrationResult:
    """What the calibration found. Offsets are in the gauge ``offsets_ticks[0] == 0``.

    Residuals are in ticks, leverage-standardised per packet fit; "before" uses the initial
    offsets (the config's) and positions with per-packet parameters re-fitted, "after" the
    estimate. The RMS figures are over the receptions kept (weight > 0 after the fit) for
    ``*_inlier_*`` and over every usable reception otherwise. Per-packet arrays have one row per
    input row (NaN where a row was not used).
    """

    mode: Mode
    range_model: RangeModel
    offsets_ticks: Float64Array  # (s,)
    offsets_std_ticks: Float64Array  # (s,), 0 for receiver 0 (the gauge)
    covariance_ticks2: Float64Array  # (s, s)
    initial_offsets_ticks: Float64Array  # (s,)
    receivers_m: Float64Array  # (s, 3) refined (or as given)
    initial_receivers_m: Float64Array  # (s, 3)
    receivers_std_m: Float64Array | None  # (s, 3) with refine_positions
    emitter_ranges_m: dict[int, float]  # per-emitter range model: estimated range per emitter
    sigma_ticks: float  # robust scale of one timestamp's error after calibration
    residual_before_rms_ticks: float
    residual_after_rms_ticks: float
    residual_before_inlier_rms_ticks: float
    residual_after_inlier_rms_ticks: float
    residual_before_per_receiver_ticks: Float64Array  # (s,) RMS over inliers
    residual_after_per_receiver_ticks: Float64Array  # (s,)
    condition_number: float
    direction_spread: Float64Array  # (3,) eigenvalues of the mean of u u^T, ascending
    packets_total: int
    packets_used: int
    receptions_used: int
    receptions_rejected: int  # weight 0 (Tukey) or below 0.01
    iterations: int
    converged: bool
    used: BoolArray  # (N,)
    directions_body: Float64Array  # (N, 3) estimated (self) or from the survey (surveyed)
    residuals_before_ticks: Float64Array  # (N, s)
    residuals_after_ticks: Float64Array  # (N, s)
    weights: Float64Array  # (N, s) robust weights after the fit (0 = rejected)
    notes: tuple[str, ...] = field(default=())


# ---------------------------------------------------------------------------------------------
# small helpers


def _tangent_basis(u: Float64Array) -> tuple[Float64Array, Float64Array]:
    """Two unit vectors orthogonal to each row of ``u`` (N, 3) and to each other."""
    ref = np.zeros_like(u)
    use_y = np.abs(u[:, 0]) > 0.9
    ref[~use_y, 0] = 1.0
    ref[use_y, 1] = 1.0
    e1 = np.cross(u, ref)
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    e2: Float64Array = np.cross(u, e1)
    return e1, e2


def _batched_inverse(a: Float64Array) -> Float64Array:
    """Inverse of (N, k, k) SPD blocks with a small relative ridge (degenerate packets)."""
    k = a.shape[-1]
    tr = np.trace(a, axis1=1, axis2=2)[:, None, None] / k
    eye = np.eye(k)[None, :, :]
    out: Float64Array = np.linalg.inv(a + eye * (1e-10 * tr + 1e-12))
    return out


def _jacobi_condition(s: Float64Array) -> float:
    """Condition number of ``s`` after scaling it to unit diagonal."""
    d = np.sqrt(np.clip(np.diag(s), 1e-300, None))
    c = s / np.outer(d, d)
    ev = np.linalg.eigvalsh((c + c.T) / 2)
    if ev[0] <= ev[-1] * 1e-15:
        return math.inf
    return float(ev[-1] / ev[0])


def _weighted_rms(r: Float64Array, mask: BoolArray) -> float:
    if not np.any(mask):
        return math.nan
    return float(np.sqrt(np.mean(r[mask] ** 2)))


def _per_receiver_rms(r: Float64Array, mask: BoolArray) -> Float64Array:
    s = r.shape[1]
    out: Float64Array = np.full(s, np.nan)
    for j in range(s):
        m = mask[:, j]
        if np.any(m):
            out[j] = float(np.sqrt(np.mean(r[m, j] ** 2)))
    return out


# ---------------------------------------------------------------------------------------------
# the problem


@dataclass(slots=True)
class _State:
    tau: Float64Array  # (N,)
    ub: Float64Array  # (B, 3) unit direction of each direction block at its reference time
    wb: Float64Array  # (B, 3) angular rate of each block (tangent to ub), 1/s
    offsets: Float64Array  # (s,) with offsets[0] == 0
    receivers: Float64Array  # (s, 3)
    kappa_emitter: Float64Array  # (E,) per-emitter curvature (1/m)

    def copy(self) -> _State:
        return _State(
            self.tau.copy(),
            self.ub.copy(),
            self.wb.copy(),
            self.offsets.copy(),
            self.receivers.copy(),
            self.kappa_emitter.copy(),
        )


@dataclass(slots=True)
class _Problem:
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

    def kappa(self, st: _State) -> Float64Array:
        if self.mode == "self" and self.range_model == "per-emitter":
            out: Float64Array = st.kappa_emitter[self.emitter_index]
            return out
        return self.kappa_known

    def directions(self, st: _State) -> tuple[Float64Array, Float64Array]:
        """Per-packet unit directions (N, 3) and the norm of the unnormalised vector (N,)."""
        v = st.ub[self.block] + self.dt_s[:, None] * st.wb[self.block]
        nv = np.linalg.norm(v, axis=1)
        u: Float64Array = v / nv[:, None]
        return u, nv

    def evaluate(
        self, st: _State, jacobian: bool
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
                e1, e2 = _tangent_basis(st.ub)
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
        self, st: _State, dtau: Float64Array, dd: Float64Array, dg: Float64Array, t: float
    ) -> _State:
        new = st.copy()
        new.tau = st.tau + t * dtau
        if self.kd:
            e1, e2 = _tangent_basis(st.ub)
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

    def prior_terms(self, st: _State) -> tuple[Float64Array, Float64Array]:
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


@dataclass(slots=True)
class _Fit:
    state: _State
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
class _Normal:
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


def _block_sum(prob: _Problem, x: Float64Array) -> Float64Array:
    """Sum per-packet arrays (N, ...) into their direction blocks (B, ...)."""
    n = x.shape[0]
    flat = x.reshape(n, -1)
    if prob.n_blocks == n and prob.block_is_identity:
        return x.copy()
    out: Float64Array = np.asarray(prob.block_matrix @ flat, dtype=np.float64)
    return out.reshape((prob.n_blocks, *x.shape[1:]))


def _normal_equations(
    prob: _Problem, st: _State, w: Float64Array, *, leverage: bool = False
) -> _Normal:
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
    ainv = _batched_inverse(a) if kd else a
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
            avinv = _batched_inverse(av)[prob.block]
            h = h + np.einsum("nsk,nsk->ns", np.matmul(jdv, avinv), jdv) * wv
    return _Normal(
        rt, h, (s_red + s_red.T) / 2, rhs, ainv, ainv_b, bd, wsum, rbar, jdbar, jgbar, jd
    )


def _standardize(prob: _Problem, ne: _Normal) -> Float64Array:
    """Residuals (tau at its optimum) divided by sqrt(1 - leverage)."""
    out: Float64Array = np.where(prob.valid, ne.r / np.sqrt(np.clip(1.0 - ne.h, 0.05, None)), 0.0)
    return out


def _solve_step(prob: _Problem, ne: _Normal) -> tuple[Float64Array, Float64Array, Float64Array]:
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


def _fit(prob: _Problem, st0: _State, opts: CalibrationOptions) -> _Fit:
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
        ne = _normal_equations(prob, st, w, leverage=True)
        st.tau = st.tau + ne.rbar
        t_std = _standardize(prob, ne)
        loss = phases[phase]
        if loss != "tukey":  # the scale is frozen in the redescending phase
            med = float(np.median(np.abs(t_std[valid]))) if np.any(valid) else 1.0
            scale = max(_MAD_TO_SIGMA * med, _MIN_SCALE_TICKS)
            prob.noise_scale = scale
        w = _robust_weights(t_std, valid, scale, loss, opts)
        ne = _normal_equations(prob, st, w)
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
    ne = _normal_equations(prob, st, w, leverage=True)
    st.tau = st.tau + ne.rbar
    t_std = _standardize(prob, ne)
    w = _robust_weights(t_std, valid, scale, phases[phase], opts)
    ne = _normal_equations(prob, st, w)
    return _Fit(st, ne.r, t_std, w, scale, ne.s_red, iterations, converged)


def _cost(prob: _Problem, st: _State, w: Float64Array) -> float:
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


# ---------------------------------------------------------------------------------------------
# entry points


def _check_inputs(
    arrivals_ticks: Float64Array, receivers_m: Float64Array, min_receivers: int
) -> tuple[Float64Array, Float64Array]:
    arr = np.asarray(arrivals_ticks, dtype=np.float64)
    rec = np.asarray(receivers_m, dtype=np.float64)
    if arr.ndim != 2:
        raise ValueError(f"arrivals_ticks must be (N, s), got shape {arr.shape}")
    if rec.shape != (arr.shape[1], 3):
        raise ValueError(
            f"receivers_m must be ({arr.shape[1]}, 3) to match arrivals_ticks, got {rec.shape}"
        )
    if not np.all(np.isfinite(rec)):
        raise ValueError("receivers_m must be finite")
    if arr.shape[1] < min_receivers:
        raise ValueError(f"need at least {min_receivers} receivers, got {arr.shape[1]}")
    return arr, rec


def _initial_offsets(initial: Float64Array | None, s: int) -> Float64Array:
    if initial is None:
        return np.zeros(s)
    o = np.asarray(initial, dtype=np.float64).reshape(-1)
    if o.shape != (s,) or not np.all(np.isfinite(o)):
        raise ValueError(f"initial_offsets_ticks must be {s} finite values, got {initial!r}")
    out: Float64Array = o - o[0]  # the gauge
    return out


def _usable_rows(
    arr: Float64Array, k: int, opts: CalibrationOptions, mode: Mode
) -> tuple[BoolArray, BoolArray]:
    """(valid receptions (N, s), used rows (N,)); refuses with a clear message when too few."""
    valid = np.isfinite(arr)
    used = valid.sum(axis=1) >= k + 1
    valid &= used[:, None]
    n_used = int(used.sum())
    need = "2 receivers" if mode == "surveyed" else "4 receivers"
    if n_used < opts.min_packets:
        raise CalibrationError(
            f"too few packets to calibrate: {n_used} usable (heard by at least {need}) of "
            f"{arr.shape[0]}, need at least {opts.min_packets}"
        )
    per_rx = valid.sum(axis=0)
    short = [j for j in range(arr.shape[1]) if per_rx[j] < opts.min_receptions]
    if short:
        detail = ", ".join(f"receiver {j}: {int(per_rx[j])}" for j in short)
        raise CalibrationError(
            f"too few receptions to calibrate ({detail}); each receiver needs at least "
            f"{opts.min_receptions} in usable packets"
            + (" (receiver 0 fixes the gauge, so it must be heard too)" if 0 in short else "")
        )
    return valid, used


def _plane_wave_directions(
    meas: Float64Array, valid: BoolArray, offsets: Float64Array, rec: Float64Array
) -> Float64Array:
    """Per-packet unconstrained plane-wave fit ``m - o = tau - v . s / TICK_M``, normalised."""
    s = meas.shape[1]
    x = np.concatenate([np.ones((s, 1)), -rec / TICK_M], axis=1)  # (s, 4)
    wv = valid.astype(np.float64)
    a = np.einsum("sk,ns,sl->nkl", x, wv, x)
    y = np.where(valid, meas - offsets[None, :], 0.0)
    b = np.einsum("sk,ns,ns->nk", x, wv, y)
    sol = np.einsum("nkl,nl->nk", _batched_inverse(a), b)
    v = sol[:, 1:]
    nv = np.linalg.norm(v, axis=1, keepdims=True)
    u: Float64Array = np.where(nv > 1e-9, v / np.where(nv > 1e-9, nv, 1.0), [[1.0, 0.0, 0.0]])
    return u


def _fit_scale(prob: _Problem, fit: _Fit) -> float:
    """Robust scale of a fit's standardised residuals (1.4826 MAD): the yardstick between
    candidate solutions."""
    v = np.abs(fit.standardized[prob.valid])
    return float(_MAD_TO_SIGMA * np.median(v)) if v.size else math.inf


def _mirror_shifts(u: Float64Array, emitter: IntArray) -> list[Float64Array]:
    """Shifts ``b`` mapping directions on a cone about ``n`` to the mirrored cone.

    Directions that all make one angle with an axis ``n`` (a neighbour at one elevation
    while we yaw) also fit ``u - b`` with ``b = 2 (u . n) n`` and offsets ``o - b . s``: the
    mirror solution. Only the direction spread off the cone (pitch, several elevations)
    tells the two apart, so both are fitted and the better kept.
    """
    out: list[Float64Array] = []
    groups = [np.ones(u.shape[0], dtype=bool)] + [emitter == e for e in np.unique(emitter)]
    for g in groups:
        ug = u[g]
        if ug.shape[0] < 10:
            continue
        cov = np.cov(ug.T)
        _, vecs = np.linalg.eigh(cov)
        n = vecs[:, 0]
        c = float(np.mean(ug @ n))
        if abs(c) < 0.05:
            continue
        b: Float64Array = 2.0 * c * n
        if all(float(np.linalg.norm(b - x)) > 0.1 for x in out):
            out.append(b)
    return out


def _best_of_mirrors(
    prob: _Problem, first: _Fit, used: BoolArray, opts: CalibrationOptions, notes: list[str]
) -> _Fit:
    """Fit from each mirrored start too; keep the best; refuse when they tie."""
    u, _ = prob.directions(first.state)
    best, best_scale = first, _fit_scale(prob, first)
    s_first = best_scale
    same_basin = 3.0 * opts.max_offset_std_ticks
    short = dataclasses.replace(opts, max_iterations=min(12, opts.max_iterations))
    for b in _mirror_shifts(u[used], prob.emitter_index[used]):
        st = first.state.copy()
        ub = st.ub - b[None, :]
        st.ub = ub / np.clip(np.linalg.norm(ub, axis=1, keepdims=True), 1e-9, None)
        st.wb = st.wb - np.sum(st.wb * st.ub, axis=1, keepdims=True) * st.ub
        o = st.offsets - (st.receivers @ b) / TICK_M
        st.offsets = o - o[0]
        # a short fit first: a start that falls back into the first basin is dropped cheaply
        cand = _fit(prob, st, short)
        if float(np.max(np.abs(cand.state.offsets - first.state.offsets))) < same_basin:
            continue
        cand = _fit(prob, cand.state, opts)
        if float(np.max(np.abs(cand.state.offsets - first.state.offsets))) < same_basin:
            continue
        sc = _fit_scale(prob, cand)
        if abs(sc - s_first) < _AMBIGUOUS * min(sc, s_first):
            cond = _jacobi_condition(first.reduced)
            raise CalibrationError(
                "the data cannot determine the offsets: two mirrored solutions (emitter "
                f"elevations flipped) fit equally well (residual scale {s_first:.2f} vs "
                f"{sc:.2f} ticks; condition number {cond:.3g}); the directions are too "
                "narrow: pitch more during the yaw sweep, or use neighbours at several heights",
                condition_number=cond,
            )
        if sc < best_scale:
            best, best_scale = cand, sc
    if best is not first:
        notes.append(
            f"a mirrored start fitted better (residual scale {best_scale:.2f} vs "
            f"{s_first:.2f} ticks) and was kept"
        )
    return best


def _direction_blocks(
    used: BoolArray, ids: IntArray, times_s: Float64Array | None, window_s: float
) -> tuple[IntArray, Float64Array, int]:
    """Direction blocks: per packet, or per emitter and time window of ``window_s``.

    Returns (block of each row, time from the block's reference time, number of blocks).
    Unused rows get blocks of their own (they carry no weight).
    """
    n = used.shape[0]
    if times_s is None or window_s <= 0:
        return np.arange(n, dtype=np.int64), np.zeros(n), n
    block = np.full(n, -1, dtype=np.int64)
    nb = 0
    for e in np.unique(ids):
        rows = np.flatnonzero((ids == e) & used)
        rows = rows[np.argsort(times_s[rows], kind="stable")]
        start = -math.inf
        for i in rows:
            if times_s[i] - start > window_s:
                start = float(times_s[i])
                nb += 1
            block[i] = nb - 1
    rest = np.flatnonzero(block < 0)
    block[rest] = nb + np.arange(rest.size)
    nb += rest.size
    tref = np.zeros(nb)
    cnt = np.zeros(nb)
    np.add.at(tref, block, times_s)
    np.add.at(cnt, block, 1.0)
    tref /= np.maximum(cnt, 1.0)
    dt: Float64Array = times_s - tref[block]
    return block, dt, nb


def _init_blocks(
    u_pkt: Float64Array, valid_rows: BoolArray, block: IntArray, dt: Float64Array, nb: int
) -> tuple[Float64Array, Float64Array]:
    """Block directions and rates from per-packet directions (mean, and a slope in time)."""
    wr = valid_rows.astype(np.float64)
    sm = np.zeros((nb, 3))
    np.add.at(sm, block, u_pkt * wr[:, None])
    nrm = np.linalg.norm(sm, axis=1, keepdims=True)
    ub: Float64Array = np.where(nrm > 1e-9, sm / np.where(nrm > 1e-9, nrm, 1.0), [[1.0, 0, 0]])
    num = np.zeros((nb, 3))
    den = np.zeros(nb)
    np.add.at(num, block, (u_pkt - ub[block]) * (dt * wr)[:, None])
    np.add.at(den, block, dt * dt * wr)
    wb = num / np.where(den > 0, den, 1.0)[:, None]
    wb = np.where(den[:, None] > 0, wb, 0.0)
    wb = wb - np.sum(wb * ub, axis=1, keepdims=True) * ub
    return ub, wb


def _result(
    prob: _Problem,
    before: _Fit,
    after: _Fit,
    used: BoolArray,
    initial_offsets: Float64Array,
    initial_receivers: Float64Array,
    emitter_keys: list[int],
    opts: CalibrationOptions,
    notes: list[str],
) -> CalibrationResult:
    n, s = prob.meas.shape
    g, pos0, _, n_off = prob.global_layout()
    cond = _jacobi_condition(after.reduced)
    try:
        cov_g = after.scale**2 * np.linalg.inv(after.reduced)
    except np.linalg.LinAlgError:
        cov_g = np.full((g, g), np.inf)
    cov: Float64Array = np.zeros((s, s))
    cov[1:, 1:] = cov_g[:n_off, :n_off]
    std: Float64Array = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    if not np.all(np.isfinite(std)) or not math.isfinite(cond) or cond > opts.max_condition:
        raise CalibrationError(
            f"the data cannot determine the offsets: condition number {cond:.3g} "
            f"(limit {opts.max_condition:.3g}); "
            + (
                "the directions are too narrow: turn through 360° of yaw and pitch a little"
                if prob.mode == "self"
                else "add packets from more positions"
            ),
            condition_number=cond,
        )
    worst = int(np.argmax(std))
    if std[worst] > opts.max_offset_std_ticks:
        raise CalibrationError(
            f"the data cannot determine the offsets well enough: receiver {worst}'s offset "
            f"std is {std[worst]:.2f} ticks (limit {opts.max_offset_std_ticks:g}; condition "
            f"number {cond:.3g}); "
            + (
                "the directions are too narrow or too few: record longer, turn through 360° "
                "of yaw and pitch a little"
                if prob.mode == "self"
                else "record more packets"
            ),
            condition_number=cond,
        )
    rec_std: Float64Array | None = None
    if pos0 >= 0:
        rec_std = np.sqrt(np.clip(np.diag(cov_g)[pos0 : pos0 + 3 * s], 0.0, None)).reshape(s, 3)
    ranges: dict[int, float] = {}
    if prob.mode == "self" and prob.range_model == "per-emitter":
        for e, key in enumerate(emitter_keys):
            kap = float(after.state.kappa_emitter[e])
            ranges[key] = 1.0 / kap if kap > 0 else math.inf
    if prob.mode == "self":
        dirs = prob.directions(after.state)[0]
    else:
        if prob.emitters_m is None:
            raise RuntimeError("surveyed problem without emitter positions")
        dirs = prob.emitters_m / np.clip(
            np.linalg.norm(prob.emitters_m, axis=1, keepdims=True), 1e-12, None
        )
    du = dirs[used]
    spread: Float64Array = np.asarray(
        np.linalg.eigvalsh(du.T @ du / max(len(du), 1)), dtype=np.float64
    )
    valid = prob.valid
    inl_b = valid & (before.weights > 0.01)
    inl_a = valid & (after.weights > 0.01)

    def full(x: Float64Array) -> Float64Array:
        out: Float64Array = np.where(valid, x, np.nan)
        out[~used] = np.nan
        return out

    dir_full: Float64Array = np.full((n, 3), np.nan)
    dir_full[used] = dirs[used]
    if not after.converged:
        notes.append(
            f"the estimator stopped after {after.iterations} iterations without meeting its "
            "convergence test; the result may be off"
        )
    return CalibrationResult(
        mode=prob.mode,
        range_model=prob.range_model,
        offsets_ticks=after.state.offsets.copy(),
        offsets_std_ticks=std,
        covariance_ticks2=cov,
        initial_offsets_ticks=initial_offsets,
        receivers_m=after.state.receivers.copy(),
        initial_receivers_m=initial_receivers,
        receivers_std_m=rec_std,
        emitter_ranges_m=ranges,
        sigma_ticks=after.scale,
        residual_before_rms_ticks=_weighted_rms(before.standardized, valid),
        residual_after_rms_ticks=_weighted_rms(after.standardized, valid),
        residual_before_inlier_rms_ticks=_weighted_rms(before.standardized, inl_b),
        residual_after_inlier_rms_ticks=_weighted_rms(after.standardized, inl_a),
        residual_before_per_receiver_ticks=_per_receiver_rms(before.standardized, inl_b),
        residual_after_per_receiver_ticks=_per_receiver_rms(after.standardized, inl_a),
        condition_number=cond,
        direction_spread=spread,
        packets_total=n,
        packets_used=int(used.sum()),
        receptions_used=int(valid.sum()),
        receptions_rejected=int((valid & (after.weights <= 0.01)).sum()),
        iterations=after.iterations,
        converged=after.converged,
        used=used,
        directions_body=dir_full,
        residuals_before_ticks=full(before.standardized),
        residuals_after_ticks=full(after.standardized),
        weights=np.where(valid, after.weights, 0.0),
        notes=tuple(notes),
    )


def _guard_start(prob: _Problem, st: _State, opts: CalibrationOptions) -> None:
    """Refuse before iterating when the problem is singular at the starting point."""
    ne = _normal_equations(prob, st, prob.valid.astype(np.float64))
    cond = _jacobi_condition(ne.s_red)
    if not math.isfinite(cond) or cond > opts.max_condition:
        raise CalibrationError(
            f"the data cannot determine the offsets: condition number {cond:.3g} at the start "
            f"(limit {opts.max_condition:.3g}); "
            + (
                "the directions are too narrow: turn through 360° of yaw and pitch a little"
                if prob.mode == "self"
                else "the emitter positions do not separate the receivers"
            ),
            condition_number=cond,
        )


def _relative(arr: Float64Array, valid: BoolArray) -> Float64Array:
    """Rows shifted to start near 0 (the per-packet origin is free); 0 where missing."""
    ref = np.nanmin(np.where(valid, arr, np.nan), axis=1, initial=np.inf)
    ref = np.where(np.isfinite(ref), ref, 0.0)
    out: Float64Array = np.where(valid, arr - ref[:, None], 0.0)
    return out


def calibrate_surveyed(
    arrivals_ticks: Float64Array,
    receivers_m: Float64Array,
    emitters_body_m: Float64Array,
    *,
    initial_offsets_ticks: Float64Array | None = None,
    options: CalibrationOptions | None = None,
) -> CalibrationResult:
    """Offsets (and optionally receiver positions) from packets whose emitter position is known.

    Parameters
    ----------
    arrivals_ticks : ndarray (N, s)
        Raw arrival times, ticks, any origin per row (offsets not removed), NaN = missing.
    receivers_m : ndarray (s, 3)
        Receiver positions, body FRD, metres (the starting point with ``refine_positions``).
    emitters_body_m : ndarray (N, 3)
        The emitter's position at each packet, body FRD, metres (the survey). Rows with a
        non-finite position are not used.
    initial_offsets_ticks : ndarray (s,), optional
        The offsets in use (the config's): the "before" residual is computed with them.
    options : CalibrationOptions, optional

    Returns
    -------
    CalibrationResult
        Offsets in the gauge ``offsets_ticks[0] == 0``.

    Raises
    ------
    CalibrationError
        Too few packets or receptions, or the offsets are not determined.
    """
    opts = options or CalibrationOptions()
    arr, rec = _check_inputs(arrivals_ticks, receivers_m, 2)
    emit = np.asarray(emitters_body_m, dtype=np.float64)
    if emit.shape != (arr.shape[0], 3):
        raise ValueError(f"emitters_body_m must be ({arr.shape[0]}, 3), got {emit.shape}")
    arr = np.where(np.all(np.isfinite(emit), axis=1)[:, None], arr, np.nan)
    emit = np.where(np.isfinite(emit), emit, 1.0)
    n, s = arr.shape
    valid, used = _usable_rows(arr, 1, opts, "surveyed")
    o0 = _initial_offsets(initial_offsets_ticks, s)
    prob = _Problem(
        mode="surveyed",
        range_model="known",
        meas=_relative(arr, valid),
        valid=valid,
        emitters_m=emit,
        kappa_known=np.zeros(n),
        emitter_index=np.zeros(n, dtype=np.int64),
        n_emitters=1,
        block=np.zeros(n, dtype=np.int64),
        dt_s=np.zeros(n),
        n_blocks=1,
        kd=0,
        refine_positions=opts.refine_positions,
        prior_receivers=rec.copy(),
        position_prior_m=opts.position_prior_m,
    )
    st = _State(np.zeros(n), np.zeros((1, 3)), np.zeros((1, 3)), o0.copy(), rec.copy(), np.zeros(1))
    prob.fit_globals = False
    before = _fit(prob, st.copy(), opts)
    prob.fit_globals = True
    _guard_start(prob, st, opts)
    after = _fit(prob, st.copy(), opts)
    return _result(prob, before, after, used, o0, rec.copy(), [0], opts, [])


def calibrate_self(
    arrivals_ticks: Float64Array,
    receivers_m: Float64Array,
    *,
    emitter_ids: npt.ArrayLike | None = None,
    times_s: npt.ArrayLike | None = None,
    window_s: float = 0.5,
    range_model: RangeModel = "far",
    ranges_m: npt.ArrayLike | None = None,
    initial_offsets_ticks: Float64Array | None = None,
    options: CalibrationOptions | None = None,
) -> CalibrationResult:
    """Offsets jointly with the emitter directions (no survey).

    Needs packets from a wide spread of directions (a neighbour hovering while we yaw through
    360° and pitch a little) and at least 4 receivers per packet.

    With ``times_s``, the direction of each emitter is modelled per time window of
    ``window_s`` as a direction and a constant angular rate (4 parameters per window instead of
    2 per packet). Use it: with one free direction per packet the estimate is biased (the
    incidental-parameter problem: a few ticks at 10 ticks of noise when the directions are
    mostly horizontal), with windows the bias falls with the number of packets per window.
    Without ``times_s`` (or ``window_s <= 0``) each packet has its own direction.

    Parameters
    ----------
    arrivals_ticks : ndarray (N, s)
        Raw arrival times, ticks, any origin per row (offsets not removed), NaN = missing.
    receivers_m : ndarray (s, 3)
        Receiver positions, body FRD, metres.
    emitter_ids : array (N,), optional
        Emitter of each packet (windows and ranges are per emitter).
    times_s : array (N,), optional
        Packet times, seconds (host clock), for the per-window direction model.
    window_s : float
        Window length, seconds; the direction must turn smoothly within it.
    range_model : {"far", "known", "per-emitter"}
        ``"far"``: plane wave. ``"known"``: ``ranges_m`` (N,) or a scalar gives each packet's
        range. ``"per-emitter"``: one unknown range per emitter (a hovering neighbour),
        estimated jointly.
    initial_offsets_ticks : ndarray (s,), optional
        The offsets in use (the config's), for the "before" residual and as the start.
    options : CalibrationOptions, optional

    Returns
    -------
    CalibrationResult
        Offsets in the gauge ``offsets_ticks[0] == 0``.

    Raises
    ------
    CalibrationError
        Too few packets or receptions, or directions too narrow to determine the offsets.
    """
    opts = options or CalibrationOptions()
    arr, rec = _check_inputs(arrivals_ticks, receivers_m, 4)
    n, s = arr.shape
    kappa_known = np.zeros(n)
    if range_model == "known":
        if ranges_m is None:
            raise ValueError('range_model="known" needs ranges_m')
        rr = np.broadcast_to(np.asarray(ranges_m, dtype=np.float64), (n,))
        arr = np.where(np.isfinite(rr)[:, None], arr, np.nan)
        kappa_known = np.where(np.isfinite(rr) & (rr > 0), 1.0 / np.where(rr > 0, rr, 1.0), 0.0)
        rmax = float(np.max(np.linalg.norm(rec, axis=1)))
        kappa_known = np.clip(kappa_known, 0.0, 1.0 / (1.5 * rmax))
    elif range_model not in ("far", "per-emitter"):
        raise ValueError(
            f"range_model must be 'far', 'known' or 'per-emitter', got {range_model!r}"
        )
    ids = np.zeros(n, dtype=np.int64) if emitter_ids is None else np.asarray(emitter_ids)
    if ids.shape != (n,):
        raise ValueError(f"emitter_ids must be ({n},), got {ids.shape}")
    tt: Float64Array | None = None
    if times_s is not None:
        tt = np.asarray(times_s, dtype=np.float64)
        if tt.shape != (n,) or not np.all(np.isfinite(tt)):
            raise ValueError(f"times_s must be ({n},) finite values")
    keys = sorted({int(x) for x in ids})
    index = np.searchsorted(np.asarray(keys), ids).astype(np.int64)
    valid, used = _usable_rows(arr, 3, opts, "self")
    o0 = _initial_offsets(initial_offsets_ticks, s)
    meas = _relative(arr, valid)
    block, dt, nb = _direction_blocks(used, ids, tt, window_s)
    kd = 4 if nb < n else 2
    prob = _Problem(
        mode="self",
        range_model=range_model,
        meas=meas,
        valid=valid,
        emitters_m=None,
        kappa_known=kappa_known,
        emitter_index=index,
        n_emitters=len(keys),
        block=block,
        dt_s=dt,
        n_blocks=nb,
        kd=kd,
        refine_positions=opts.refine_positions,
        prior_receivers=rec.copy(),
        position_prior_m=opts.position_prior_m,
    )
    u_pkt = _plane_wave_directions(meas, valid, o0, rec)
    ub, wb = _init_blocks(u_pkt, used, block, dt, nb)
    if kd == 2:
        ub, wb = u_pkt, np.zeros_like(u_pkt)
    st = _State(np.zeros(n), ub, wb, o0.copy(), rec.copy(), np.zeros(len(keys)))
    prob.fit_globals = False
    before = _fit(prob, st.copy(), opts)
    prob.fit_globals = True
    _guard_start(prob, before.state, opts)
    after = _fit(prob, before.state.copy(), opts)
    notes: list[str] = []
    after = _best_of_mirrors(prob, after, used, opts, notes)
    if kd == 2:
        notes.append(
            "one direction per packet (no packet times): expect a bias of a few ticks at "
            "10 ticks of noise; give times for the per-window model"
        )
    return _result(prob, before, after, used, o0, rec.copy(), keys, opts, notes)
