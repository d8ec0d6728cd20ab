"""Simulated flights for the tracker's end-to-end tests and its benchmark.

Real arrival noise (:mod:`uwb_companion.sim.noise`) and the real solver
(:func:`uwb_companion.solver.solve`); the trajectories are ours so a scenario can ask for exactly
"1 m of own lateral motion" or "a known altitude difference":

- the neighbour hovers at ``p0`` (local NED) with a smooth random motion of ``hover_m`` RMS per
  axis (sum of random sinusoids, 0.1-0.5 Hz: the paper's δ exploration);
- we hover at the origin with a little attitude wobble (a few degrees of roll / pitch, a random
  heading and a slow yaw), and optionally move sideways (perpendicular to the line of sight):
  ``y(t) = (lateral_m / 2) sin(2π t / lateral_period_s)``;
- our altitude sample is ``-own_z + noise``; the neighbour's known altitude is its mean one;
- optionally the neighbour flies at a constant ``velocity_m_s``, and its packets carry its state
  (``payload``): its altitude with a barometric offset against ours (N(0,
  ``payload_offset_std_m``)), its velocity with white noise and yawed by a heading misalignment
  of N(0, ``payload_misalignment_deg``) between the two NED frames;
- ``own_origin_m``: the autopilot's local position of our start (a daemon started in flight);
  positions then arrive only from ``position_start_s`` on.

Packets at ``rate_hz``; the tracker gets the attitude at 50 Hz and the position and altitude at
10 Hz, as the autopilot link would deliver them.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from uwb_companion.config import ReceiversConfig, TrackerConfig
from uwb_companion.geometry import euler_to_quaternion, quaternion_to_matrix, receivers_from_config
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    Float64Array,
    NeighbourState,
    NeighbourStateFlag,
    OwnPositionSample,
    Solutions,
    Track,
)
from uwb_companion.sim.noise import NoiseModel, noise_model, simulate_arrivals_s
from uwb_companion.solver import solve
from uwb_companion.timebase import TICK_S
from uwb_companion.tracker import Tracker

EMITTER_ID = 12


@dataclass(frozen=True, slots=True, kw_only=True)
class Flight:
    """One scenario; see the module docstring."""

    p0_ned_m: tuple[float, float, float]
    duration_s: float = 5.0
    rate_hz: float = 10.0
    hover_m: float = 0.05
    lateral_m: float = 0.0
    lateral_period_s: float = 2.5
    tilt_deg: float = 3.0
    yaw_rate_deg_s: float = 5.0
    altitude_noise_m: float = 0.05
    use_altitude: bool = False
    noise: str = "dw1000-measured"
    noise_ticks: float = 5.0
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    payload: bool = False
    payload_offset_std_m: float = 0.5
    payload_velocity_noise_m_s: float = 0.1
    payload_misalignment_deg: float = 3.0
    own_origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_start_s: float = 0.0
    tracker: TrackerConfig = field(default_factory=TrackerConfig)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Sample:
    """At each packet: truth, the single-packet solution and the track after it."""

    t_s: float
    truth_body_m: Float64Array  # (3,)
    truth_ned_m: Float64Array  # (3,) relative to us
    single_direction_body: Float64Array  # (3,), NaN when the solver failed
    single_ok: bool
    track: Track | None


class _Smooth:
    """Sum of random sinusoids, RMS ``rms`` per axis."""

    def __init__(self, rng: np.random.Generator, rms: float, f_lo: float, f_hi: float) -> None:
        k = 4
        self._f = rng.uniform(f_lo, f_hi, size=(k, 3))
        self._ph = rng.uniform(0, 2 * math.pi, size=(k, 3))
        self._a = rms * math.sqrt(2.0 / k)

    def __call__(self, t_s: float) -> Float64Array:
        out: Float64Array = self._a * np.sin(2 * math.pi * self._f * t_s + self._ph).sum(axis=0)
        return out


def fly(
    f: Flight,
    rng: np.random.Generator,
    *,
    receivers_m: Float64Array | None = None,
    on_packet: Callable[[Tracker, Sample], None] | None = None,
) -> list[Sample]:
    """Run one flight through noise -> solver -> tracker; one ``Sample`` per packet."""
    rec = receivers_from_config(ReceiversConfig()) if receivers_m is None else receivers_m
    model: NoiseModel = noise_model(f.noise, f.noise_ticks)
    sigma_s = max(model.sigma_ticks, 0.3) * TICK_S
    p0 = np.asarray(f.p0_ned_m, dtype=np.float64)
    los = p0 / np.linalg.norm(p0)
    side = np.cross(los, [0.0, 0.0, 1.0])
    side = side / np.linalg.norm(side) if np.linalg.norm(side) > 1e-6 else np.array([0.0, 1, 0])
    wobble_n = _Smooth(rng, f.hover_m, 0.1, 0.5)
    wobble_own = _Smooth(rng, 0.02, 0.1, 0.5)
    tilt = _Smooth(rng, math.radians(f.tilt_deg), 0.2, 1.0)
    yaw0 = rng.uniform(-math.pi, math.pi)
    alt_n = -float(p0[2])
    vel_n = np.asarray(f.velocity_m_s, dtype=np.float64)
    origin = np.asarray(f.own_origin_m, dtype=np.float64)
    alt_offset = float(rng.normal(0.0, f.payload_offset_std_m))
    mis = math.radians(float(rng.normal(0.0, f.payload_misalignment_deg)))
    cm, sm = math.cos(mis), math.sin(mis)
    cfg = f.tracker
    if f.use_altitude:
        cfg = _replace(cfg, use_altitude=True)
    trk = Tracker(cfg, neighbour_altitude_m={EMITTER_ID: alt_n})

    def own_pos(t: float) -> tuple[Float64Array, Float64Array]:
        w = 2 * math.pi / f.lateral_period_s
        p = wobble_own(t) + side * (0.5 * f.lateral_m * math.sin(w * t))
        v = side * (0.5 * f.lateral_m * w * math.cos(w * t))
        return p, v

    def own_q(t: float) -> Float64Array:
        a = tilt(t)
        return euler_to_quaternion(a[0], a[1], yaw0 + math.radians(f.yaw_rate_deg_s) * t)

    samples: list[Sample] = []
    n_packets = round(f.duration_s * f.rate_hz) + 1
    dt_att, dt_pos = 0.02, 0.1
    next_att = next_pos = 0.0
    phase = rng.uniform(0, 1.0 / f.rate_hz)
    for k in range(n_packets):
        t = phase + k / f.rate_hz
        while next_att <= t:
            trk.push_attitude(
                AttitudeSample(
                    host_time_ns=int(next_att * 1e9), q_body_to_ned=tuple(own_q(next_att))
                )
            )
            next_att += dt_att
        while next_pos <= t:
            p, v = own_pos(next_pos)
            tn = int(next_pos * 1e9)
            if next_pos >= f.position_start_s:
                trk.push_position(
                    OwnPositionSample(
                        host_time_ns=tn,
                        position_ned_m=tuple(p + origin),
                        velocity_ned_m_s=tuple(v),
                    )
                )
            alt = -float(p[2]) + float(rng.normal(0.0, f.altitude_noise_m))
            trk.push_altitude(AltitudeSample(host_time_ns=tn, altitude_m=alt))
            next_pos += dt_pos
        p_own, _ = own_pos(t)
        rel = p0 + vel_n * t + wobble_n(t) - p_own
        R = quaternion_to_matrix(own_q(t))
        body = R.T @ rel
        arr = simulate_arrivals_s(body[None, :], rec, model, rng)
        sol: Solutions = solve(arr, rec, sigma_s=sigma_s)
        tn = int(t * 1e9)
        if f.payload:
            vn = vel_n + rng.normal(0.0, f.payload_velocity_noise_m_s, size=3)
            vr = (cm * vn[0] - sm * vn[1], sm * vn[0] + cm * vn[1], float(vn[2]))
            state = NeighbourState(
                flags=int(NeighbourStateFlag.ALTITUDE_VALID | NeighbourStateFlag.VELOCITY_VALID),
                altitude_m=-float(p0[2] + vel_n[2] * t) + alt_offset,
                velocity_ned_m_s=(float(vr[0]), float(vr[1]), vr[2]),
                heading_rad=0.0,
                age_ms=int(rng.integers(0, 100)),
            )
            trk.update([EMITTER_ID], [tn], sol, [state])
        else:
            trk.update([EMITTER_ID], [tn], sol)
        live = [tr for tr in trk.tracks(tn) if tr.emitter_id == EMITTER_ID]
        s = Sample(
            t_s=t,
            truth_body_m=body,
            truth_ned_m=rel,
            single_direction_body=sol.direction[0],
            single_ok=bool(sol.ok[0]),
            track=live[0] if live else None,
        )
        samples.append(s)
        if on_packet is not None:
            on_packet(trk, s)
    return samples


def _replace(cfg: TrackerConfig, **kw: object) -> TrackerConfig:
    return dataclasses.replace(cfg, **kw)  # type: ignore[arg-type]


def angle_between_rad(a: Float64Array, b: Float64Array) -> float:
    """Angle between two vectors (0 .. π)."""
    na, nb = float(np.linalg.norm(a)), float(np.linalg.norm(b))
    c = float(np.dot(a, b)) / (na * nb)
    s = float(np.linalg.norm(np.cross(a, b))) / (na * nb)
    return math.atan2(s, c)


def at_time(samples: list[Sample], t_s: float) -> Sample:
    """The last sample at or before ``t_s`` (after the first packet)."""
    t_first = samples[0].t_s
    best = samples[0]
    for s in samples:
        if s.t_s - t_first <= t_s + 1e-9:
            best = s
    return best
