"""Plain-numpy arrival simulation for the solver tests and benchmark (no dependency on sim/)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from uwb_companion.model import Float64Array
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S, TICK_S


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Packets:
    emitters_m: Float64Array  # (N, 3)
    arrivals_s: Float64Array  # (N, s), NaN = missed
    directions: Float64Array  # (N, 3)
    ranges_m: Float64Array  # (N,)


def random_directions(rng: np.random.Generator, n: int) -> Float64Array:
    u = rng.normal(size=(n, 3))
    out: Float64Array = u / np.linalg.norm(u, axis=1, keepdims=True)
    return out


def simulate(
    rng: np.random.Generator,
    receivers_m: Float64Array,
    n: int,
    *,
    range_m: tuple[float, float] = (1.0, 10.0),
    noise: str = "gaussian",
    noise_ticks: float = 5.0,
    miss_probability: float = 0.0,
    nlos_delay_m: float = 0.0,
    nlos_fraction: float = 0.0,
    quantise: bool = False,
) -> Packets:
    """Emitters uniform in direction and in range; arrivals with a random origin per row.

    ``noise``: "gaussian" (σ = noise_ticks), "uniform" (integer in ±noise_ticks, the paper's
    aX), or "none". ``quantise`` rounds to whole ticks (the DW1000 resolution).
    """
    s = receivers_m.shape[0]
    u = random_directions(rng, n)
    r = rng.uniform(range_m[0], range_m[1], n)
    x = u * r[:, None]
    d = np.linalg.norm(x[:, None, :] - receivers_m[None, :, :], axis=2)
    ticks = d / SPEED_OF_LIGHT_M_S / TICK_S + rng.uniform(0.0, 1e6, (n, 1))
    if nlos_fraction > 0:
        hit = rng.random((n, s)) < nlos_fraction
        ticks = ticks + hit * (nlos_delay_m / SPEED_OF_LIGHT_M_S / TICK_S)
    if quantise:
        ticks = np.round(ticks)
    if noise == "gaussian":
        ticks = ticks + rng.normal(size=(n, s)) * noise_ticks
    elif noise == "uniform":
        a = round(noise_ticks)
        ticks = ticks + rng.integers(-a, a + 1, size=(n, s))
    elif noise != "none":
        raise ValueError(noise)
    t = ticks * TICK_S
    if miss_probability > 0:
        t = np.where(rng.random((n, s)) < miss_probability, np.nan, t)
    return Packets(emitters_m=x, arrivals_s=t, directions=u, ranges_m=r)
