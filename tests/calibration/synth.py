"""Synthetic calibration data (our own generator, independent of the simulator)."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from uwb_companion.geometry import euler_to_quaternion, quaternion_to_matrix, thomson_layout_m
from uwb_companion.timebase import TICK_M

Float64Array = npt.NDArray[np.float64]

RECEIVERS_M: Float64Array = thomson_layout_m(5, 0.25)


def arrivals(
    emitters_body_m: Float64Array,
    offsets_ticks: Float64Array,
    rng: np.random.Generator,
    *,
    sigma_ticks: float = 10.0,
    receivers_m: Float64Array = RECEIVERS_M,
    nlos_fraction: float = 0.0,
    nlos_mean_ticks: float = 80.0,
) -> Float64Array:  # (N, s) ticks with a random origin per row
    """Reported ticks = origin + path + offset + noise (+ NLOS delays), rounded."""
    d = np.linalg.norm(emitters_body_m[:, None, :] - receivers_m[None, :, :], axis=2) / TICK_M
    n, s = d.shape
    t = d + offsets_ticks[None, :] + rng.normal(0.0, sigma_ticks, (n, s))
    t += rng.uniform(0.0, 1e6, (n, 1))
    if nlos_fraction:
        t += (rng.random((n, s)) < nlos_fraction) * rng.exponential(nlos_mean_ticks, (n, s))
    out: Float64Array = np.round(t)
    return out


def yaw_sweep(
    duration_s: float = 60.0,
    rate_hz: float = 10.0,
    *,
    neighbour_ned_m: tuple[float, float, float] = (3.0, 0.0, -1.2),
    pitch_deg: float = 10.0,
    turns: float = 3.0,
) -> tuple[Float64Array, Float64Array]:  # times (N,), positions body (N, 3)
    """A neighbour fixed in NED while we yaw ``turns`` times and pitch sinusoidally."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    yaw = 2 * np.pi * turns * t / duration_s
    pitch = np.radians(pitch_deg) * np.sin(2 * np.pi * t / 7.0)
    p_ned = np.asarray(neighbour_ned_m)
    pos = np.array(
        [
            quaternion_to_matrix(euler_to_quaternion(0.0, float(p), float(y))).T @ p_ned
            for p, y in zip(pitch, yaw, strict=True)
        ]
    )
    return t, pos


def random_positions(rng: np.random.Generator, n: int, r_lo: float, r_hi: float) -> Float64Array:
    """Emitters in random directions at ranges in [r_lo, r_hi]."""
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    out: Float64Array = u * rng.uniform(r_lo, r_hi, (n, 1))
    return out
