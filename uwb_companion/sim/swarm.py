"""A seeded swarm of UWB emitters around our drone, with ground truth per packet.

Stage: pure simulation (numpy; randomness from the ``np.random.Generator`` given at
construction; time is an argument, never sampled).

Frames and time:
- Sim time is integer ns from 0 (the caller maps it to host time; the daemon's host time in
  ``simulate`` is ``start + sim time``).
- World frame: local NED with its origin at our start position. Neighbours move in it; our
  own drone moves in it with its own attitude (``q_body_to_ned``). A packet's geometry is the
  neighbour's position relative to us, rotated into our body FRD frame:
  ``p_body = R(q)ᵀ (p_neighbour - p_own)``; the receivers are fixed in body FRD.
- The board clock (:class:`BoardClock`) counts DW1000 ticks: ``start + t_ns × 63.8976``,
  exact integer arithmetic; reported ticks are wrapped to 40 bits, so a run crosses the wrap
  every 17.2 s and a set can straddle it.

Motions (neighbours): ``static``; ``hover``: bounded smooth motion within ``hover_radius_m``
(the paper's δ exploration: a hovering drone keeps moving a little); ``circle``: a horizontal
circle; ``random-walk``: a mean-reverting random walk; ``mixed``: the four in turn;
``approach``: static until ``approach_start_s``, then straight at our start position at
``approach_speed_m_s`` up to ``approach_stop_m`` from it (a collision course: constant bearing,
only the curvature and the payloads say it closes).
Our drone: ``static`` (level, facing north), ``hover`` (a few cm and a few degrees of wobble),
``yaw-sweep`` (360° per ``yaw_sweep_period_s`` with a little pitch: the calibration manoeuvre),
``circle`` (heading along the path, banked).

Emissions: each neighbour emits at ``rate_hz`` with interval jitter ``rate_jitter`` and a random
phase; seq numbers count every emission (u8). With ``collisions``, two packets starting less than
``frame_time_us`` apart are both lost (pure ALOHA, no capture); our own beacons
(:meth:`Swarm.set_own_beacon`, the board's BEACON_CONFIG interval) take part in that.

Determinism: the trajectories and emission schedules come from per-neighbour generators, so
they do not depend on how :meth:`Swarm.advance` is chunked; the arrival noise is drawn per call
from the swarm's generator, so a seed and the same sequence of ``advance`` calls give the same
packets.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
import numpy.typing as npt

from uwb_companion.config import SimConfig
from uwb_companion.geometry import quaternion_to_matrix
from uwb_companion.model import (
    MAX_RECEIVERS,
    ArrivalSet,
    AttitudeSample,
    NeighbourState,
    NeighbourStateFlag,
    OwnPositionSample,
)
from uwb_companion.sim.noise import NoiseModel, aloha_collided, noise_model, simulate_receptions
from uwb_companion.timebase import WRAP_TICKS

__all__ = [
    "MOTIONS",
    "BoardClock",
    "SimPacket",
    "Swarm",
    "euler_to_quaternion_array",
    "noise_model_from_config",
]

Float64Array = npt.NDArray[np.float64]
Int64Array = npt.NDArray[np.int64]

MOTIONS: Final = ("static", "hover", "circle", "random-walk")
_TICK_NUM: Final = 39_936  # ticks per ns = 63.8976 = 39936 / 625, exactly
_TICK_DEN: Final = 625
_WALK_DT_S: Final = 0.05
_WALK_BLOCK: Final = 400  # steps generated at a time (20 s)
_SCHED_BLOCK: Final = 64  # emissions generated at a time per neighbour
_GRAVITY_M_S2: Final = 9.80665


@dataclass(frozen=True, slots=True, kw_only=True)
class BoardClock:
    """The board's tick counter as a function of sim time (unwrapped; wrap with ``% 2^40``)."""

    start_ticks: int = 0

    def ticks_at(self, t_ns: int) -> int:
        """Unwrapped integer tick count at sim time ``t_ns`` (floor)."""
        return self.start_ticks + (t_ns * _TICK_NUM) // _TICK_DEN

    def wrapped_at(self, t_ns: int) -> int:
        """The 40-bit counter value at ``t_ns``."""
        return self.ticks_at(t_ns) % WRAP_TICKS

    def ticks_array(self, t_ns: Int64Array) -> tuple[Int64Array, Float64Array]:
        """``(integer ticks, sub-tick fraction)`` for an array of sim times (t < 64 h)."""
        num = np.asarray(t_ns, dtype=np.int64) * _TICK_NUM
        whole: Int64Array = self.start_ticks + num // _TICK_DEN
        frac: Float64Array = (num % _TICK_DEN).astype(np.float64) / _TICK_DEN
        return whole, frac


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class SimPacket:
    """One emitted UWB packet and its truth.

    ``arrival`` is what the board reports (``host_time_ns`` = emission sim time, ticks wrapped
    to 40 bits, powers in whole dBm, NaN where not received; ``rx_mask`` 0 when ``lost``).
    ``position_ned_m`` is the neighbour relative to us in local NED, ``position_body_m`` the
    same in our body FRD at emission. ``nlos_mask`` marks receptions with an NLOS delay.
    """

    emitter_id: int
    seq: int
    time_ns: int
    arrival: ArrivalSet
    position_body_m: Float64Array  # (3,)
    position_ned_m: Float64Array  # (3,)
    own_q_body_to_ned: tuple[float, float, float, float]
    own_position_ned_m: Float64Array  # (3,)
    collided: bool
    lost: bool
    nlos_mask: int = 0
    state: NeighbourState | None = None
    """The state this packet's payload carries (protocol 2), ``None`` for a packet without one."""


def euler_to_quaternion_array(
    roll_rad: Float64Array, pitch_rad: Float64Array, yaw_rad: Float64Array
) -> Float64Array:  # (n, 4)
    """Vectorised aerospace ZYX Euler angles to ``(w, x, y, z)`` (as geometry's scalar one)."""
    cr, sr = np.cos(roll_rad / 2), np.sin(roll_rad / 2)
    cp, sp = np.cos(pitch_rad / 2), np.sin(pitch_rad / 2)
    cy, sy = np.cos(yaw_rad / 2), np.sin(yaw_rad / 2)
    q: Float64Array = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return q


def noise_model_from_config(cfg: SimConfig, *, bias_seed: int | None = None) -> NoiseModel:
    """The :class:`NoiseModel` of a ``[sim]`` section."""
    return noise_model(
        cfg.noise,
        noise_ticks=cfg.noise_ticks,
        nlos_fraction=cfg.nlos_fraction,
        miss_probability=cfg.miss_probability,
        packet_loss=cfg.packet_loss,
        orientation_bias_ticks=cfg.orientation_bias_ticks,
        bias_seed=cfg.seed if bias_seed is None else bias_seed,
    )


class _Wobble:
    """Bounded smooth motion: per axis a weighted sum of 3 sines; |offset| ≤ radius."""

    def __init__(self, rng: np.random.Generator, radius: float, f_lo: float, f_hi: float) -> None:
        self.amp = radius / math.sqrt(3.0)
        w = rng.random((3, 3)) + 0.2
        self.w = w / w.sum(axis=1, keepdims=True)  # per axis, weights sum to 1
        self.f = rng.uniform(f_lo, f_hi, size=(3, 3))
        self.phi = rng.uniform(0, 2 * math.pi, size=(3, 3))

    def __call__(self, t_s: Float64Array) -> Float64Array:  # (n, 3)
        arg = 2 * math.pi * self.f[None, :, :] * t_s[:, None, None] + self.phi[None, :, :]
        out: Float64Array = self.amp * np.sum(self.w[None] * np.sin(arg), axis=2)
        return out


class _Walk:
    """Mean-reverting random walk (OU velocity, weak pull to p0), generated in blocks."""

    def __init__(
        self, rng: np.random.Generator, p0: Float64Array, speed: float, min_dist: float
    ) -> None:
        self.rng = rng
        self.p0 = p0
        self.speed = speed
        self.min_dist = min_dist
        self.tau_v = 2.0
        self.tau_p = 15.0
        self.grid = np.empty((_WALK_BLOCK + 1, 3))
        self.grid[0] = p0
        self.count = 1
        self.vel = np.zeros(3)

    def _extend(self) -> None:
        dt = _WALK_DT_S
        a = math.exp(-dt / self.tau_v)
        kick = self.speed * math.sqrt(1 - a * a)
        noise = self.rng.standard_normal((_WALK_BLOCK, 3))
        p = self.grid[self.count - 1].copy()
        v = self.vel
        if self.count + _WALK_BLOCK > self.grid.shape[0]:
            grown = np.empty((2 * self.grid.shape[0] + _WALK_BLOCK, 3))
            grown[: self.count] = self.grid[: self.count]
            self.grid = grown
        for k in range(_WALK_BLOCK):
            v = a * v + kick * noise[k] - (p - self.p0) * (dt / self.tau_p)
            v[2] *= 0.3  # drones change altitude less
            p = p + v * dt
            n = float(np.linalg.norm(p))
            if n < self.min_dist:
                p = p * (self.min_dist / max(n, 1e-9))
            self.grid[self.count + k] = p
        self.vel = v
        self.count += _WALK_BLOCK

    def __call__(self, t_s: Float64Array) -> Float64Array:
        need = int(np.max(t_s, initial=0.0) / _WALK_DT_S) + 2
        while self.count < need:
            self._extend()
        x = t_s / _WALK_DT_S
        i = np.floor(x).astype(np.int64)
        f = (x - i)[:, None]
        out: Float64Array = self.grid[i] * (1 - f) + self.grid[i + 1] * f
        return out


class _Schedule:
    """Emission times: intervals period × (1 ± U(jitter)), generated in fixed blocks so the
    sequence does not depend on how far ahead it is asked for."""

    def __init__(
        self, rng: np.random.Generator, period_ns: float, jitter: float, first_ns: int
    ) -> None:
        self.rng = rng
        self.period_ns = period_ns
        self.jitter = jitter
        self.times: Int64Array = np.array([first_ns], dtype=np.int64)

    def extend_until(self, horizon_ns: int) -> None:
        while self.times[-1] <= horizon_ns:
            iv = self.period_ns * (1 + self.rng.uniform(-self.jitter, self.jitter, _SCHED_BLOCK))
            new = self.times[-1] + np.cumsum(np.rint(iv)).astype(np.int64)
            self.times = np.concatenate([self.times, new])

    def take_until(self, until_ns: int) -> Int64Array:
        k = int(np.searchsorted(self.times, until_ns, side="right"))
        out, self.times = self.times[:k], self.times[k:]
        return out

    def peek(self, lo_ns: int, hi_ns: int) -> Int64Array:
        a = int(np.searchsorted(self.times, lo_ns, side="right"))
        b = int(np.searchsorted(self.times, hi_ns, side="right"))
        return self.times[a:b]


class _Neighbour:
    def __init__(self, emitter_id: int, motion: str, cfg: SimConfig, seed: int) -> None:
        ss = np.random.SeedSequence(seed)
        # the 5th child is new (payload errors): the first four, and so every trajectory and
        # schedule of a seed, are what they were before payloads existed
        geo_ss, sched_ss, walk_ss, rate_ss, pay_ss = ss.spawn(5)
        g = np.random.default_rng(geo_ss)
        self.id = emitter_id
        self.motion = motion
        az = g.uniform(-math.pi, math.pi)
        el_max = math.radians(cfg.elevation_max_deg)
        el = math.asin(g.uniform(-math.sin(el_max), math.sin(el_max)))  # uniform on the band
        u = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])
        lo, hi = cfg.distance_min_m, cfg.distance_max_m
        if motion == "circle":
            lo = lo + cfg.circle_radius_m
            hi = max(hi - cfg.circle_radius_m, lo)
        self.p0: Float64Array = u * g.uniform(lo, hi)
        self.wobble = _Wobble(g, cfg.hover_radius_m, 0.05, 0.5)
        self.circle_r = cfg.circle_radius_m
        self.circle_w = (
            2
            * math.pi
            / (cfg.circle_period_s * g.uniform(0.8, 1.2))
            * (1 if g.random() < 0.5 else -1)
        )
        self.circle_phi = g.uniform(0, 2 * math.pi)
        self.walk = _Walk(np.random.default_rng(walk_ss), self.p0, cfg.walk_speed_m_s, lo)
        self.approach_speed = cfg.approach_speed_m_s
        self.approach_start = cfg.approach_start_s
        self.approach_stop = cfg.approach_stop_m
        # emission schedule
        sched_rng = np.random.default_rng(sched_ss)
        spread = cfg.rate_spread
        self.rate_hz = cfg.rate_hz * np.random.default_rng(rate_ss).uniform(1 - spread, 1 + spread)
        period_ns = 1e9 / self.rate_hz
        first = sched_rng.uniform(0.0, period_ns)
        self.next_seq = int(sched_rng.integers(0, 256))
        self.sched = _Schedule(sched_rng, period_ns, cfg.rate_jitter, round(first))
        # payload (protocol 2): this drone's errors, as a real swarm has them
        pg = np.random.default_rng(pay_ss)
        self.pay_rng = pg
        self.has_payload = True  # the swarm clears it for its last payload_absent_neighbours
        self.alt_offset_m = float(pg.normal(0.0, cfg.payload_altitude_offset_std_m))
        self.alt_drift_m_s = float(pg.normal(0.0, cfg.payload_altitude_drift_std_m_s))
        self.misalign_rad = float(
            pg.normal(0.0, math.radians(cfg.payload_heading_misalignment_deg))
        )
        self.heading0_rad = float(pg.uniform(0.0, 2 * math.pi))

    def states(
        self, t_ns: Int64Array, own_origin_alt_m: float, cfg: SimConfig
    ) -> list[NeighbourState | None]:
        """The state each packet emitted at ``t_ns`` carries (``None``: no payload).

        What the emitter's autopilot knows, in its own frames: altitude ``base − down`` plus its
        barometric offset and drift against us; velocity in its local NED, which is yawed by
        ``misalign_rad`` from ours, plus white noise; heading (along its path when it moves
        fast, else a fixed yaw) in the same frame; LANDED with ``[sim].landed`` (a swarm on the
        ground). A stale state is the state ``age`` ago.
        """
        n = t_ns.shape[0]
        if not self.has_payload or n == 0:
            return [None] * n
        g = self.pay_rng
        draws: Float64Array = g.random((2, n))
        missing = (draws[0] < cfg.payload_missing_fraction).tolist()
        stale = draws[1] < cfg.payload_stale_fraction
        age_s = np.where(stale, g.uniform(0.3, 3.0, n), g.uniform(0.0, 0.05, n))
        vel_noise = g.normal(0.0, cfg.payload_velocity_noise_m_s, (n, 3))
        t_s = np.maximum(t_ns.astype(np.float64) * 1e-9 - age_s, 0.0)
        h = 5e-3
        p_a = self.positions_ned(np.maximum(t_s - h, 0.0))
        p_b = self.positions_ned(t_s + h)
        p = 0.5 * (p_a + p_b)
        v = (p_b - p_a) / (np.maximum(t_s + h, 0.0) - np.maximum(t_s - h, 0.0))[:, None]
        c, si = math.cos(self.misalign_rad), math.sin(self.misalign_rad)
        vn = c * v[:, 0] - si * v[:, 1]
        ve = si * v[:, 0] + c * v[:, 1]
        speed = np.hypot(v[:, 0], v[:, 1])
        heading = np.where(speed > 0.3, np.arctan2(v[:, 1], v[:, 0]), self.heading0_rad)
        heading = np.mod(heading + self.misalign_rad, 2 * math.pi)
        alt = own_origin_alt_m - p[:, 2] + self.alt_offset_m + self.alt_drift_m_s * t_s
        fresh = (age_s <= 1.0).tolist()
        flags_ok = int(
            NeighbourStateFlag.ALTITUDE_VALID
            | NeighbourStateFlag.VELOCITY_VALID
            | NeighbourStateFlag.HEADING_VALID
            | (NeighbourStateFlag.LANDED if cfg.landed else 0)
        )
        out: list[NeighbourState | None] = []
        rows = np.stack(
            [alt, vn + vel_noise[:, 0], ve + vel_noise[:, 1], v[:, 2] + vel_noise[:, 2], heading],
            axis=1,
        ).tolist()
        ages = np.minimum(np.round(age_s * 1000.0), 65535).astype(np.int64).tolist()
        for i in range(n):
            if missing[i]:
                out.append(None)
                continue
            a, n_, e, d, hd = rows[i]
            out.append(
                NeighbourState(
                    flags=flags_ok if fresh[i] else 0,
                    altitude_m=a,
                    velocity_ned_m_s=(n_, e, d),
                    heading_rad=hd,
                    age_ms=int(ages[i]),
                )
            )
        return out

    def positions_ned(self, t_s: Float64Array) -> Float64Array:  # (n, 3), world NED
        if self.motion == "static":
            return np.broadcast_to(self.p0, (t_s.shape[0], 3)).copy()
        if self.motion == "hover":
            out: Float64Array = self.p0[None, :] + self.wobble(t_s)
            return out
        if self.motion == "circle":
            a = self.circle_w * t_s + self.circle_phi
            c = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], axis=1)
            circ: Float64Array = self.p0[None, :] + self.circle_r * c
            return circ
        if self.motion == "approach":
            r0 = float(np.linalg.norm(self.p0))
            gone = self.approach_speed * np.maximum(t_s - self.approach_start, 0.0)
            r = np.maximum(r0 - gone, min(self.approach_stop, r0))
            line: Float64Array = self.p0[None, :] * (r / max(r0, 1e-9))[:, None]
            return line
        return self.walk(t_s)


class _Own:
    """Our own drone: position (world NED) and attitude as functions of time."""

    def __init__(self, cfg: SimConfig, g: np.random.Generator) -> None:
        self.motion = cfg.own_motion
        self.wobble = _Wobble(g, cfg.own_hover_radius_m, 0.05, 0.4)
        self.att_f = g.uniform(0.05, 0.3, size=3)
        self.att_phi = g.uniform(0, 2 * math.pi, size=3)
        self.yaw0 = g.uniform(-math.pi, math.pi) if self.motion == "hover" else 0.0
        self.cfg = cfg
        self.circle_w = 2 * math.pi / cfg.own_circle_period_s
        self.circle_phi = g.uniform(0, 2 * math.pi)

    def position(self, t_s: Float64Array) -> Float64Array:
        n = t_s.shape[0]
        if self.motion == "hover":
            out: Float64Array = self.wobble(t_s)
            return out
        if self.motion == "circle":
            r = self.cfg.own_circle_radius_m
            a = self.circle_w * t_s + self.circle_phi
            c0, s0 = math.cos(self.circle_phi), math.sin(self.circle_phi)
            c = np.stack([np.cos(a) - c0, np.sin(a) - s0, np.zeros(n)], axis=1)
            circ: Float64Array = r * c  # starts at the origin
            return circ
        return np.zeros((n, 3))

    def euler(self, t_s: Float64Array) -> tuple[Float64Array, Float64Array, Float64Array]:
        z = np.zeros_like(t_s)
        if self.motion == "hover":
            w = 2 * math.pi * self.att_f
            d = math.radians(1.0)
            roll = 2 * d * np.sin(w[0] * t_s + self.att_phi[0])
            pitch = 2 * d * np.sin(w[1] * t_s + self.att_phi[1])
            yaw = self.yaw0 + 5 * d * np.sin(w[2] * t_s + self.att_phi[2])
            return roll, pitch, yaw
        if self.motion == "yaw-sweep":
            period = self.cfg.yaw_sweep_period_s
            yaw = np.mod(2 * math.pi * t_s / period + math.pi, 2 * math.pi) - math.pi
            pitch = math.radians(self.cfg.yaw_sweep_pitch_deg) * np.sin(6 * math.pi * t_s / period)
            return z, pitch, yaw
        if self.motion == "circle":
            a = self.circle_w * t_s + self.circle_phi
            yaw = a + math.pi / 2  # velocity direction of (cos a, sin a) for w > 0
            v2_over_r = self.circle_w**2 * self.cfg.own_circle_radius_m
            roll = np.full_like(t_s, math.atan(v2_over_r / _GRAVITY_M_S2))
            return roll, z, np.mod(yaw + math.pi, 2 * math.pi) - math.pi
        return z, z, z

    def quaternion(self, t_s: Float64Array) -> Float64Array:
        roll, pitch, yaw = self.euler(t_s)
        return euler_to_quaternion_array(roll, pitch, yaw)


class Swarm:
    """N neighbours around our drone, emitting packets; see the module docstring.

    Parameters
    ----------
    sim_cfg : the ``[sim]`` section.
    receivers_m : (s, 3) our receivers in body FRD (s ≤ 8), in board slot order.
    offsets_ticks : (s,) true per-receiver delays the board adds; ``None``: ``sim_cfg``'s
        ``offsets_ticks``, else N(0, ``offset_spread_ticks``) draws.
    rng : all randomness.
    noise : overrides the model built from ``sim_cfg``.
    """

    def __init__(
        self,
        sim_cfg: SimConfig,
        receivers_m: Float64Array,
        *,
        offsets_ticks: Float64Array | Sequence[float] | None = None,
        rng: np.random.Generator,
        noise: NoiseModel | None = None,
    ) -> None:
        r = np.asarray(receivers_m, dtype=np.float64).reshape(-1, 3)
        if not 1 <= r.shape[0] <= MAX_RECEIVERS:
            raise ValueError(f"receivers_m must have 1 to {MAX_RECEIVERS} rows, got {r.shape[0]}")
        self.cfg = sim_cfg
        self.receivers_m: Float64Array = r
        self.noise: NoiseModel = noise if noise is not None else noise_model_from_config(sim_cfg)
        self._rng = rng
        s = r.shape[0]
        if offsets_ticks is None and sim_cfg.offsets_ticks:
            offsets_ticks = sim_cfg.offsets_ticks
        if offsets_ticks is None:
            off = rng.normal(0.0, sim_cfg.offset_spread_ticks, size=s)
            if sim_cfg.offset_spread_ticks == 0:
                off = np.zeros(s)
        else:
            off = np.asarray(offsets_ticks, dtype=np.float64)
        if off.shape != (s,):
            raise ValueError(
                f"offsets_ticks must have {s} entries (one per receiver), got {off.shape}"
            )
        self.offsets_ticks: Float64Array = off
        start = sim_cfg.clock_start_ticks
        if start < 0:
            start = int(rng.integers(0, WRAP_TICKS))
        self.clock = BoardClock(start_ticks=start)
        self._own = _Own(sim_cfg, np.random.default_rng(int(rng.integers(0, 2**63))))
        seeds = rng.integers(0, 2**63, size=sim_cfg.neighbours)
        self._neighbours: list[_Neighbour] = []
        for i in range(sim_cfg.neighbours):
            motion = MOTIONS[i % len(MOTIONS)] if sim_cfg.motion == "mixed" else sim_cfg.motion
            self._neighbours.append(
                _Neighbour(sim_cfg.first_emitter_id + i, motion, sim_cfg, int(seeds[i]))
            )
        absent = min(sim_cfg.payload_absent_neighbours, len(self._neighbours))
        for nb in self._neighbours[len(self._neighbours) - absent :]:
            nb.has_payload = False
        self._own_beacon_rng = np.random.default_rng(int(rng.integers(0, 2**63)))
        self._own_sched: _Schedule | None = None
        self._own_interval_ms = 0
        self._frame_ns = sim_cfg.frame_time_us * 1e3
        self._recent: Int64Array = np.zeros(0, dtype=np.int64)
        self._time_ns = -1
        self._next_ns = -1  # earliest pending emission of any neighbour
        self._nexts: Int64Array = np.array(
            [int(nb.sched.times[0]) for nb in self._neighbours], dtype=np.int64
        )  # each neighbour's first pending emission
        self._counts = {"emitted": 0, "collided": 0, "lost": 0, "heard": 0, "own_beacons": 0}

    # ----------------------------------------------------------------------------- truth

    @property
    def neighbour_ids(self) -> list[int]:
        """Emitter ids (802.15.4 short addresses) of the neighbours, in creation order."""
        return [n.id for n in self._neighbours]

    @property
    def rates_hz(self) -> dict[int, float]:
        """Emission rate per neighbour id (``rate_hz``, spread by ``rate_spread``)."""
        return {n.id: float(n.rate_hz) for n in self._neighbours}

    @property
    def motions(self) -> dict[int, str]:
        """Motion kind per neighbour id."""
        return {n.id: n.motion for n in self._neighbours}

    @property
    def time_ns(self) -> int:
        """The sim time of the last :meth:`advance` (−1 before the first)."""
        return self._time_ns

    def counters(self) -> dict[str, int]:
        """emitted, collided, lost (any reason), heard (reached the board), own_beacons."""
        return dict(self._counts)

    @property
    def own_beacon_interval_ms(self) -> int:
        """Our own beacon period (0 = we do not emit); see :meth:`set_own_beacon`."""
        return self._own_interval_ms

    def set_own_beacon(self, interval_ms: int, now_ns: int | None = None) -> None:
        """Our drone emits beacons every ``interval_ms`` (BEACON_CONFIG; 0 stops them) from
        ``now_ns`` (default: the last :meth:`advance`). With ``collisions`` they take their share
        of the channel: a neighbour's packet overlapping one of ours is lost (ALOHA, and our
        receivers are deaf while we transmit). Our beacons are not reported as packets."""
        if interval_ms < 0:
            raise ValueError(f"interval_ms must be >= 0, got {interval_ms}")
        self._own_interval_ms = interval_ms
        if interval_ms == 0:
            self._own_sched = None
            return
        start = max(self._time_ns, 0) if now_ns is None else now_ns
        period_ns = interval_ms * 1e6
        first = start + round(self._own_beacon_rng.uniform(0.0, period_ns))
        self._own_sched = _Schedule(self._own_beacon_rng, period_ns, self.cfg.rate_jitter, first)

    def own_attitude(self, t_ns: int) -> AttitudeSample:
        """Our attitude at sim time ``t_ns``."""
        q = self._own.quaternion(np.array([t_ns * 1e-9]))[0]
        return AttitudeSample(
            host_time_ns=t_ns, q_body_to_ned=(float(q[0]), float(q[1]), float(q[2]), float(q[3]))
        )

    def own_position(self, t_ns: int) -> OwnPositionSample:
        """Our position (world NED, origin at the start) and velocity at sim time ``t_ns``."""
        t = t_ns * 1e-9
        p = self._own.position(np.array([t - 5e-4, t, t + 5e-4]))
        v = (p[2] - p[0]) / 1e-3
        return OwnPositionSample(
            host_time_ns=t_ns,
            position_ned_m=(float(p[1, 0]), float(p[1, 1]), float(p[1, 2])),
            velocity_ned_m_s=(float(v[0]), float(v[1]), float(v[2])),
        )

    def neighbour_positions_ned(self, t_ns: int) -> dict[int, Float64Array]:
        """Each neighbour relative to us, local NED, at sim time ``t_ns``."""
        t = np.array([t_ns * 1e-9])
        own = self._own.position(t)[0]
        return {n.id: n.positions_ned(t)[0] - own for n in self._neighbours}

    # ----------------------------------------------------------------------------- packets

    def advance(self, until_ns: int) -> list[SimPacket]:
        """Every packet emitted in ``(last, until_ns]``, in time order (sim time from 0)."""
        if until_ns < self._time_ns:
            raise ValueError(f"advance: until_ns {until_ns} is before the last {self._time_ns}")
        self._time_ns = until_ns
        if not self._neighbours or until_ns < self._next_ns:
            return []  # nothing due: the cheap path of small real-time steps
        frame = self._frame_ns
        horizon = until_ns + math.ceil(frame)
        times_l: list[Int64Array] = []
        who_l: list[Int64Array] = []
        seq_l: list[Int64Array] = []
        ahead_l: list[Int64Array] = []
        nexts = self._nexts
        for k in np.flatnonzero(nexts <= horizon).tolist():
            nb = self._neighbours[k]
            nb.sched.extend_until(horizon)
            t = nb.sched.take_until(until_ns)
            if t.shape[0]:
                times_l.append(t)
                who_l.append(np.full(t.shape[0], k, dtype=np.int64))
                seq_l.append((nb.next_seq + np.arange(t.shape[0])) % 256)
                nb.next_seq = (nb.next_seq + t.shape[0]) % 256
            if self.cfg.collisions:
                ahead_l.append(nb.sched.peek(until_ns, horizon))
            nexts[k] = nb.sched.times[0]
        empty = np.zeros(0, dtype=np.int64)
        times = np.concatenate(times_l) if times_l else empty
        who = np.concatenate(who_l) if who_l else empty
        seqs = np.concatenate(seq_l) if seq_l else empty
        order = np.argsort(times, kind="stable")
        times, who, seqs = times[order], who[order], seqs[order]
        p = times.shape[0]
        collided = np.zeros(p, dtype=np.bool_)
        own_taken = empty
        if self._own_sched is not None:
            self._own_sched.extend_until(horizon)
            own_taken = self._own_sched.take_until(until_ns)
            ahead_l.append(self._own_sched.peek(until_ns, horizon))
            self._counts["own_beacons"] += own_taken.shape[0]
        if self.cfg.collisions and p:
            everything = np.concatenate([self._recent, times, own_taken, *ahead_l])
            k0 = self._recent.shape[0]
            collided = aloha_collided(everything, frame)[k0 : k0 + p]
        recent = np.concatenate([self._recent, times, own_taken])
        self._recent = recent[recent > until_ns - math.ceil(frame)]
        self._next_ns = int(nexts.min())
        if p == 0:
            return []

        t_s = times.astype(np.float64) * 1e-9
        own_pos = self._own.position(t_s)
        own_q = self._own.quaternion(t_s)
        nb_pos = np.empty((p, 3))
        for k in np.unique(who).tolist():
            sel = who == k
            nb_pos[sel] = self._neighbours[k].positions_ned(t_s[sel])
        rel_ned = nb_pos - own_pos
        rot = quaternion_to_matrix(own_q)  # body -> NED
        body = np.einsum("nji,nj->ni", rot, rel_ned)  # R^T v
        whole, frac = self.clock.ticks_array(times)
        rec = simulate_receptions(
            body,
            self.receivers_m,
            self.noise,
            self._rng,
            offsets_ticks=self.offsets_ticks,
            t0_ticks=whole,
            t0_frac=frac,
            powers=True,
        )
        received = rec.received & ~collided[:, None]
        lost = ~np.any(received, axis=1)
        s = self.receivers_m.shape[0]
        wrapped = rec.ticks % WRAP_TICKS
        bits = (1 << np.arange(s, dtype=np.int64))[None, :]
        masks = np.sum(np.where(received, bits, 0), axis=1)
        nlos_masks = np.sum(np.where(rec.nlos & received, bits, 0), axis=1)
        nan_rows = np.full(received.shape, np.nan)
        rx_db = rec.rx_power_dbm if rec.rx_power_dbm is not None else nan_rows
        fp_db = rec.fp_power_dbm if rec.fp_power_dbm is not None else nan_rows
        rxp = np.where(received, rx_db, np.nan)
        fpp = np.where(received, fp_db, np.nan)
        pad = MAX_RECEIVERS - s
        ids = [nb.id for nb in self._neighbours]
        states: list[NeighbourState | None] = [None] * p
        for k in np.unique(who).tolist():
            idx = np.flatnonzero(who == k)
            for j, st in zip(
                idx.tolist(),
                self._neighbours[k].states(times[idx], self.cfg.altitude_base_m, self.cfg),
                strict=True,
            ):
                states[j] = st
        out: list[SimPacket] = []
        tick_rows = np.where(received, wrapped, 0).tolist()
        rxp_rows = rxp.tolist()
        fpp_rows = fpp.tolist()
        zeros = [0] * pad
        nans = [math.nan] * pad
        for i in range(p):
            t_ns = int(times[i])
            q = own_q[i]
            arr = ArrivalSet(
                emitter_id=ids[int(who[i])],
                seq=int(seqs[i]),
                host_time_ns=t_ns,
                rx_mask=int(masks[i]),
                ticks=tuple(tick_rows[i] + zeros),
                rx_power_dbm=tuple(rxp_rows[i] + nans),
                fp_power_dbm=tuple(fpp_rows[i] + nans),
            )
            out.append(
                SimPacket(
                    emitter_id=arr.emitter_id,
                    seq=arr.seq,
                    time_ns=t_ns,
                    arrival=arr,
                    position_body_m=body[i],
                    position_ned_m=rel_ned[i],
                    own_q_body_to_ned=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                    own_position_ned_m=own_pos[i],
                    collided=bool(collided[i]),
                    lost=bool(lost[i]),
                    nlos_mask=int(nlos_masks[i]),
                    state=states[i],
                )
            )
        self._counts["emitted"] += p
        self._counts["collided"] += int(collided.sum())
        self._counts["lost"] += int(lost.sum())
        self._counts["heard"] += p - int(lost.sum())
        return out
