"""The per-neighbour filter: a range-parametrised EKF (a Gaussian mixture of Cartesian EKFs).

Stage: pure maths of the tracker, vectorised over the K components of one track.

Why this filter
---------------
One UWB packet gives a precise direction and, beyond a few metres, almost no range (paper §3.2,
§4.1: the hyperbolas' intersection is an oblong area along the line of sight). A single Cartesian
EKF started at a guessed range with a huge range variance linearises the bearing measurement at
the wrong range and becomes overconfident (the classic bearings-only instability). The
range-parametrised EKF (Peach, IEE Proc. Radar Sonar Navig. 142(2), 1995) splits the range
interval ``[r_min, r_max]`` into K geometric sub-intervals, one EKF each: every component then
has a small coefficient of variation ``σ_r / r`` (≈ 0.22 for 8 components over 0.5-50 m), where
its linearisation holds. Each component gets the same measurements; the weights follow the
measurement likelihoods. While range is unobservable the weights stay at their prior and the
mixture's range spread is honest; once parallax (our own motion), a near-field range or the
altitude difference makes range observable, the weights concentrate and unlikely components are
pruned, so the cost falls to about one EKF.

State (local NED, gravity-aligned, origin of the autopilot's LOCAL_POSITION_NED)
-------------------------------------------------------------------------------
``x = [p (3), v (3), b (1)]``: the neighbour's position and velocity in local NED, and the bias of
its known altitude (used only with the altitude source). Our own position ``o(t)`` is a known
input, so the relative position is ``r = p - o(t)``: our motion moves ``o`` and changes the
bearing to a fixed ``p``, which is exactly bearing parallax; a hovering neighbour keeps
``v ≈ 0`` whatever we do.

Motion model (white acceleration, Bar-Shalom §6.2.2; Gauss-Markov bias)::

    p' = p + dt v,  v' = v,  b' = φ b,  φ = exp(-dt / τ_b)                     (1)
    Q_pv = q [[dt³/3 I, dt²/2 I], [dt²/2 I, dt I]],  q = σ_a²;  Q_b = σ_b² (1 - φ²)   (2)

Measurements (each component k linearised at its own mean)::

    bearing  (range not valid): y = -Eᵀ h(x),  h = r/|r|,  H = Eᵀ (I - h hᵀ) / |r|   (3)
             E: 3×2 orthonormal basis ⟂ the measured direction u; R: 2×2 angular covariance
    position (range valid):     y = z - (p - o),  H = [I 0 0],  R = solver covariance    (4)
    altitude:                   y = z - (p_z - o_z + b),  z = our altitude - its altitude  (5)
    velocity (payload):         y = z - v,  H = [0 I 0],  R = σ_v² I + (σ_ψ |v_h|)² on N, E  (8)
    inverse range (curvature):  y = z - 1/|r|,  H = -rᵀ/|r|³ (position block),  R = σ_ρ²     (9)

The inverse-range filter (one per track, beside the mixture: the curvature alone, without the
mixture's bearing-driven outward drift; its upper quantile bounds the range from below)::

    ρ' = ρ,  var' = var + (v max(ρ, ρ_f)²)² dt;  y = z - ρ (gated, clipped at 2σ: Huber)  (10)
    bound: r ≥ 1/(max(ρ, 1/r_max) + z_p σ),  ρ_f = RHO_RATE_FLOOR_PER_M (0.5 /m)

Update (Joseph form keeps P symmetric positive semi-definite)::

    S = H P Hᵀ + R,  K = P Hᵀ S⁻¹,  x += K y,  P = (I - K H) P (I - K H)ᵀ + K R Kᵀ       (6)
    d² = yᵀ S⁻¹ y (Mahalanobis),  log w_k += -½ (d² + log det S), normalised            (7)

Weights while the range is unobservable (measured; see docs/tracker.md)
-----------------------------------------------------------------------
With bearings only and no parallax, the components differ only in how far the neighbour's metric
motion noise spreads their predicted direction (``σ_θ ∝ 1/r``): the exact weight update (7)
then slowly favours the far components (a steady bearing is likelier far away under the motion
model), so the mixture's range drifts towards the far end of the prior while its std stays of
the order of the range: ``range_valid`` is False and the range must be read as unknown. Dropping
the ``log det S`` term (``occam=False``) turns the drift towards near ranges but lets the
angularly noisier near components dominate the direction (measured: 3.3° instead of 2.9° after
2 s); the direction is the product, so the exact update is the default.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np

from uwb_companion.model import BoolArray, Float64Array

__all__ = [
    "RHO_RATE_FLOOR_PER_M",
    "STATE_DIM",
    "Mixture",
    "angle_moments",
    "bearing_model",
    "init_from_bearing",
    "init_from_position",
    "inverse_range_model",
    "lower_bound",
    "moments",
    "packet_weight_variance",
    "predict",
    "prune",
    "rho_filter_update",
    "rho_lower_bound",
    "tangent_basis",
    "update",
    "velocity_model",
]

STATE_DIM: Final = 7
RHO_RATE_FLOOR_PER_M: Final = 0.5
"""Equation 10's random walk has at least the rate of a neighbour at 1/ρ = 2 m (the kernels'
``_RHO_RATE_FLOOR_PER_M``; why: docs/tracker.md, "Conservative distance")."""
RHO_RATE_FAR_PER_M: Final = 0.8
"""... taken at ``max(ρ, 0.8 /m) − σ``, σ the filter's std (the kernels'
``_RHO_RATE_FAR_PER_M``; why: docs/tracker.md, "issue 13, ninth session")."""
_MIN_RANGE_M: Final = 0.05
_PRUNE_WEIGHT: Final = 1e-4
_I7: Final = np.eye(STATE_DIM)


@dataclass(slots=True, eq=False)
class Mixture:
    """K weighted Gaussian components: means ``x`` (K, 7), covariances ``P`` (K, 7, 7)."""

    x: Float64Array  # (K, 7)
    P: Float64Array  # (K, 7, 7)
    log_w: Float64Array  # (K,) normalised: logsumexp = 0

    def copy(self) -> Mixture:
        return Mixture(x=self.x.copy(), P=self.P.copy(), log_w=self.log_w.copy())

    @property
    def weights(self) -> Float64Array:  # (K,)
        w: Float64Array = np.exp(self.log_w)
        return w


def tangent_basis(u: Float64Array) -> Float64Array:  # (3,) -> (3, 2)
    """Two orthonormal vectors perpendicular to the unit vector ``u`` (columns).

    ``e1 = u × a`` normalised with ``a`` the x axis (the y axis when ``u`` is near x), and
    ``e2 = u × e1``; written out (``np.cross`` costs more than the whole update).
    """
    ux, uy, uz = float(u[0]), float(u[1]), float(u[2])
    if abs(ux) < 0.9:  # a = x: u × a = (0, uz, -uy)
        e1x, e1y, e1z = 0.0, uz, -uy
    else:  # a = y: u × a = (-uz, 0, ux)
        e1x, e1y, e1z = -uz, 0.0, ux
    n = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / n, e1y / n, e1z / n
    e2x = uy * e1z - uz * e1y
    e2y = uz * e1x - ux * e1z
    e2z = ux * e1y - uy * e1x
    out: Float64Array = np.array([[e1x, e2x], [e1y, e2y], [e1z, e2z]])
    return out


def _prior_tail(
    k: int, speed_std_m_s: float, bias_std_m: float
) -> tuple[Float64Array, Float64Array]:
    x = np.zeros((k, STATE_DIM))
    P = np.zeros((k, STATE_DIM, STATE_DIM))
    P[:, 3:6, 3:6] = np.eye(3) * speed_std_m_s**2
    P[:, 6, 6] = bias_std_m**2
    return x, P


def init_from_bearing(
    own_ned_m: Float64Array,
    u_ned: Float64Array,
    basis_ned: Float64Array,
    angle_cov_rad2: Float64Array,
    *,
    range_min_m: float,
    range_max_m: float,
    components: int,
    speed_std_m_s: float,
    bias_std_m: float,
) -> Mixture:
    """A track from one direction-only packet: K components spread in range along ``u_ned``.

    Component k covers ``[b_k, b_k+1]`` with ``b_k = r_min (r_max/r_min)^(k/K)``: mean at its
    middle, range std its width / √12 (a uniform interval's), cross-range covariance the
    measurement's angular covariance scaled by the range². Prior weights are equal
    (log-uniform in range: no range scale is preferred).
    """
    b = range_min_m * (range_max_m / range_min_m) ** (np.arange(components + 1) / components)
    r = 0.5 * (b[:-1] + b[1:])
    sr = (b[1:] - b[:-1]) / math.sqrt(12.0)
    x, P = _prior_tail(components, speed_std_m_s, bias_std_m)
    x[:, :3] = own_ned_m + r[:, None] * u_ned
    cross = basis_ned @ angle_cov_rad2 @ basis_ned.T  # (3, 3) per rad² of angle
    along = np.outer(u_ned, u_ned)
    P[:, :3, :3] = sr[:, None, None] ** 2 * along + r[:, None, None] ** 2 * cross
    log_w = np.full(components, -math.log(components))
    return Mixture(x=x, P=P, log_w=log_w)


def init_from_position(
    own_ned_m: Float64Array,
    z_ned_m: Float64Array,
    cov_ned_m2: Float64Array,
    *,
    speed_std_m_s: float,
    bias_std_m: float,
) -> Mixture:
    """A track from one packet with a valid range: one component at the solver's position."""
    x, P = _prior_tail(1, speed_std_m_s, bias_std_m)
    x[0, :3] = own_ned_m + z_ned_m
    P[0, :3, :3] = cov_ned_m2
    return Mixture(x=x, P=P, log_w=np.zeros(1))


def predict(
    m: Mixture, dt_s: float, accel_noise_m_s2: float, bias_std_m: float, bias_tau_s: float
) -> None:
    """Propagate every component by ``dt_s`` (equations 1-2), in place. ``dt_s`` >= 0."""
    if dt_s <= 0.0:
        return
    F = np.eye(STATE_DIM)
    F[0:3, 3:6] = np.eye(3) * dt_s
    phi = math.exp(-dt_s / bias_tau_s)
    F[6, 6] = phi
    q = accel_noise_m_s2**2
    Q = np.zeros((STATE_DIM, STATE_DIM))
    Q[0:3, 0:3] = np.eye(3) * (q * dt_s**3 / 3.0)
    Q[0:3, 3:6] = Q[3:6, 0:3] = np.eye(3) * (q * dt_s**2 / 2.0)
    Q[3:6, 3:6] = np.eye(3) * (q * dt_s)
    Q[6, 6] = bias_std_m**2 * (1.0 - phi * phi)
    m.x = m.x @ F.T
    P = F @ m.P @ F.T + Q
    m.P = 0.5 * (P + np.swapaxes(P, 1, 2))


def bearing_model(
    m: Mixture, own_ned_m: Float64Array, u_ned: Float64Array, basis_ned: Float64Array
) -> tuple[Float64Array, Float64Array, BoolArray]:
    """Residuals (K, 2), Jacobians (K, 2, 7) and a validity mask (K,) for equation 3.

    A component whose predicted direction is more than 90° from the measured one is invalid
    (the tangent-plane residual would fold over).
    """
    r = m.x[:, :3] - own_ned_m
    n = np.maximum(np.linalg.norm(r, axis=1), _MIN_RANGE_M)
    h = r / n[:, None]
    eh = h @ basis_ned  # (K, 2) = Eᵀ h
    y: Float64Array = -eh
    H = np.zeros((m.x.shape[0], 2, STATE_DIM))
    H[:, :, :3] = (basis_ned.T[None, :, :] - eh[:, :, None] * h[:, None, :]) / n[:, None, None]
    valid: BoolArray = (h @ u_ned) > 0.0
    return y, H, valid


def update(
    m: Mixture,
    y: Float64Array,  # (K, d)
    H: Float64Array,  # (K, d, 7)
    R: Float64Array,  # (d, d)
    gate_d2: float,
    valid: BoolArray | None = None,  # (K,)
    *,
    occam: bool = True,
) -> tuple[bool, float]:
    """Equations 6-7 on every component, in place, if the measurement passes the gate.

    ``occam=False`` leaves the ``log det S`` term out of the weight update (see the module
    docstring, "Weights while the range is unobservable").

    The gate: at least one component (with weight ≥ 1e-3 of the largest, and valid) has
    ``d² <= gate_d2``. Returns ``(accepted, smallest d²)``; a rejected measurement leaves the
    mixture unchanged.
    """
    PHt = m.P @ np.swapaxes(H, 1, 2)  # (K, 7, d)
    S = H @ PHt + R
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    try:
        S_inv = np.linalg.inv(S)
        sign, logdet = np.linalg.slogdet(S)
    except np.linalg.LinAlgError:
        return False, math.inf
    d2 = np.einsum("ki,kij,kj->k", y, S_inv, y)
    ok = np.isfinite(d2) & (sign > 0)
    if valid is not None:
        ok &= valid.astype(bool)
    w = m.log_w
    considered = ok & (w >= w.max() - math.log(1e3))
    d2_min = float(np.min(d2[considered])) if np.any(considered) else math.inf
    if not d2_min <= gate_d2:
        return False, d2_min
    Kg = PHt @ S_inv  # (K, 7, d)
    x = m.x + np.einsum("kij,kj->ki", Kg, y)
    IKH = _I7 - Kg @ H
    P = IKH @ m.P @ np.swapaxes(IKH, 1, 2) + Kg @ R @ np.swapaxes(Kg, 1, 2)
    P = 0.5 * (P + np.swapaxes(P, 1, 2))
    log_w = np.where(ok, w - 0.5 * (d2 + logdet if occam else d2), -np.inf)
    top = float(np.max(log_w))
    log_w = log_w - (top + math.log(float(np.sum(np.exp(log_w - top)))))
    good = np.isfinite(log_w) & np.all(np.isfinite(x), axis=1) & np.all(np.isfinite(P), axis=(1, 2))
    if not np.any(good):
        return False, d2_min
    m.x, m.P, m.log_w = x, P, log_w
    if not np.all(good):
        _keep(m, good)
    return True, d2_min


def _keep(m: Mixture, keep: BoolArray) -> None:
    m.x, m.P, lw = m.x[keep], m.P[keep], m.log_w[keep]
    top = float(np.max(lw))
    m.log_w = lw - (top + math.log(float(np.sum(np.exp(lw - top)))))


def prune(m: Mixture, min_weight: float = _PRUNE_WEIGHT) -> None:
    """Drop components whose weight fell below ``min_weight`` (at least one stays)."""
    keep = m.log_w >= math.log(min_weight)
    if not np.all(keep):
        if not np.any(keep):
            keep = m.log_w == m.log_w.max()
        _keep(m, keep)


def moments(m: Mixture) -> tuple[Float64Array, Float64Array]:  # (7,), (7, 7)
    """Mean and covariance of the mixture (moment matching)."""
    w = m.weights
    mean: Float64Array = w @ m.x
    d = m.x - mean
    cov: Float64Array = np.einsum("k,kij->ij", w, m.P) + (d.T * w) @ d
    cov = 0.5 * (cov + cov.T)
    return mean, cov


def range_moments(m: Mixture, own_ned_m: Float64Array, range_m: float) -> float:
    """Std of the range about ``range_m``: within-component (along each line of sight) and
    between-component spread."""
    r = m.x[:, :3] - own_ned_m
    n = np.maximum(np.linalg.norm(r, axis=1), _MIN_RANGE_M)
    u = r / n[:, None]
    var_k = np.einsum("ki,kij,kj->k", u, m.P[:, :3, :3], u)
    var = float(m.weights @ (var_k + (n - range_m) ** 2))
    return math.sqrt(max(var, 0.0))


def angle_moments(m: Mixture, own_ned_m: Float64Array, u: Float64Array) -> Float64Array:  # (2, 2)
    """Angular covariance (rad²) of the mixture about the direction ``u``, in ``tangent_basis(u)``.

    Per component, its cross-range covariance over its own range², plus the spread of the
    components' directions: unlike the metric covariance over the mean range², it does not
    mistake the range spread for an angle spread.
    """
    e = tangent_basis(u)
    r = m.x[:, :3] - own_ned_m
    n = np.maximum(np.linalg.norm(r, axis=1), _MIN_RANGE_M)
    d = (r / n[:, None]) @ e  # (K, 2) direction offsets
    a = np.einsum("ia,kij,jb->kab", e, m.P[:, :3, :3], e) / (n**2)[:, None, None]
    w = m.weights
    dm = w @ d
    dd = d - dm
    out: Float64Array = np.einsum("k,kab->ab", w, a) + (dd.T * w) @ dd
    return out


def inverse_range_model(
    m: Mixture, own_ned_m: Float64Array, z_per_m: float
) -> tuple[Float64Array, Float64Array]:
    """Residuals (K, 1) and Jacobians (K, 1, 7) of equation 9 (a packet's inverse range)."""
    r = m.x[:, :3] - own_ned_m
    n = np.maximum(np.linalg.norm(r, axis=1), _MIN_RANGE_M)
    y: Float64Array = (z_per_m - 1.0 / n)[:, None]
    H = np.zeros((m.x.shape[0], 1, STATE_DIM))
    H[:, 0, :3] = -r / (n**3)[:, None]
    return y, H


def velocity_model(
    m: Mixture, z_m_s: Float64Array, noise_m_s: float, misalignment_rad: float
) -> tuple[Float64Array, Float64Array, Float64Array]:
    """Residuals (K, 3), Jacobians (K, 3, 7) and noise (3, 3) of equation 8 (a neighbour's
    reported velocity: its heading misalignment a rotation error ∝ horizontal speed)."""
    y: Float64Array = z_m_s[None, :] - m.x[:, 3:6]
    H = np.zeros((m.x.shape[0], 3, STATE_DIM))
    H[:, :, 3:6] = np.eye(3)
    mis2 = misalignment_rad**2 * float(z_m_s[0] ** 2 + z_m_s[1] ** 2)
    R: Float64Array = np.diag([noise_m_s**2 + mis2, noise_m_s**2 + mis2, noise_m_s**2])
    return y, H, R


def rho_filter_update(
    rho: float,
    var: float,
    dt_s: float,
    z: float,
    vz: float,
    speed_m_s: float,
    gate_d2: float,
    rho_max_per_m: float,
    drift_m_s: float = 0.0,
    range_max_m: float = math.inf,
) -> tuple[float, float]:
    """Equation 10: one step of the 1-D inverse-range filter (the range moved by the known
    range rate ``drift_m_s`` over ``dt_s``, ``r → r + ṙ dt``, the density carried along: not
    nearer than ``1/rho_max``, and a mean at or below ``1/range_max_m`` left alone; then a
    random walk of rate ``speed · ρ_c²``, ``ρ_c = max(ρ, RHO_RATE_FAR_PER_M) − σ`` within
    ``[RHO_RATE_FLOOR_PER_M, rho_max]``, then
    the packet's inverse range, gated, its innovation clipped at 2σ). ``vz``: the variance the
    packet is weighted with; the tracker passes :func:`packet_weight_variance`'s, not the
    packet's own (docs/tracker.md, "Equal weights").
    Returns (mean, variance)."""
    dt = max(dt_s, 0.0)
    if drift_m_s != 0.0 and dt > 0.0 and rho > 1.0 / range_max_m:
        r_new = max(1.0 / rho + drift_m_s * dt, 1.0 / rho_max_per_m)
        slope = (rho * r_new) ** -2  # dρ'/dρ of ρ' = 1/(1/ρ + ṙ dt)
        rho, var = 1.0 / r_new, var * slope * slope
    rc = max(rho, RHO_RATE_FAR_PER_M) - math.sqrt(max(var, 0.0))
    rate = speed_m_s * min(max(rc, RHO_RATE_FLOOR_PER_M), rho_max_per_m) ** 2
    var = var + rate * rate * dt
    y = z - rho
    if y * y > gate_d2 * (var + vz):
        return rho, var
    c = 2.0 * math.sqrt(var + vz)  # Huber
    y = max(-c, min(c, y))
    k = var / (var + vz)
    return rho + k * y, var - k * var


def packet_weight_variance(
    log_mean: float, n: float, vz: float, memory: int
) -> tuple[float, float, float]:
    """The variance a packet of variance ``vz`` is weighted with in the inverse-range filter:
    the larger of ``vz`` and the running geometric mean of the packets' variances over at most
    ``memory`` packets (this one included). Returns (that variance, the new log-mean, count)."""
    n = min(n + 1.0, float(memory))
    log_mean = log_mean + (math.log(vz) - log_mean) / n
    return max(vz, math.exp(log_mean)), log_mean, n


def rho_lower_bound(
    rho: float, var: float, z: float, range_min_m: float, range_max_m: float
) -> float:
    """The inverse-range filter's bound: ``1/(max(ρ, 1/range_max) + z σ)`` within
    ``[range_min, range_max]`` (ρ averaging below ``1/range_max`` says "far", not "beyond the
    prior's far end")."""
    up = max(rho, 1.0 / range_max_m) + z * math.sqrt(max(var, 0.0))
    return max(min(1.0 / up, range_max_m), range_min_m)


def lower_bound(
    ranges_m: Float64Array, stds_m: Float64Array, weights: Float64Array, alpha: float
) -> float:
    """The one-sided lower confidence bound at ``1 − alpha`` of a mixture of ranges, each
    component Gaussian in inverse range (``1/r_k``, ``σ_k/r_k²``): ``1/ρ*`` with ``ρ*`` its
    upper ``alpha`` quantile (bisection on the CDF; the kernels' Newton gives the same)."""
    rho = 1.0 / np.maximum(ranges_m, _MIN_RANGE_M)
    s = np.maximum(stds_m, 1e-9) * rho**2
    w = weights / np.sum(weights)

    def cdf(x: float) -> float:
        v = (x - rho) / s
        return float(np.sum(w * 0.5 * np.vectorize(math.erfc)(-v / math.sqrt(2.0))))

    lo, hi = float(np.min(rho - 9 * s)), float(np.max(rho + 9 * s))
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if cdf(mid) > 1.0 - alpha:
            hi = mid
        else:
            lo = mid
    x = 0.5 * (lo + hi)
    return math.inf if x <= 0 else 1.0 / x
