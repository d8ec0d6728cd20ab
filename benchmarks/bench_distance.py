"""The distance the autopilot receives: issue 13's targets, measured end to end.

    .venv/bin/python benchmarks/bench_distance.py               # 30 flights per row (~10 min)
    .venv/bin/python benchmarks/bench_distance.py --flights 8   # quicker look
    .venv/bin/python benchmarks/bench_distance.py --only static-no-payload,moving-payload
    .venv/bin/python benchmarks/bench_distance.py --flights 300 --only moving-payload-10m --tail

Every flight is the production path with nothing mocked: the seeded swarm (``sim/swarm.py``,
neighbour states with a real swarm's errors in protocol 2) -> the simulated board's CAN frames
(``sim/board.py``, FD or classic, ARRIVAL_PAYLOAD after each packet) -> ``Pipeline.step``
(codec, assembler, solver, tracker) every 10 ms, our own attitude (50 Hz), LOCAL_POSITION_NED
and ALTITUDE (10 Hz) from the simulated own drone -> every 50 ms (20 Hz, the
OBSTACLE_DISTANCE_3D rate) the message ``outputs.obstacle_distance_3d`` builds for each track,
whose vector length is compared with the neighbour's true range at that instant.

Per row (≥ 30 seeded flights; dw1000-measured noise, and Gaussian σ = 2 ticks):
- ``over``: share of outputs whose distance exceeds the true range (target ≤ 1.5 % at the
  default ``[tracker].distance_probability`` = 0.99);
- ``block``: outputs after 2 s below 0.6 m (ArduPilot's pre-arm distance) for neighbours truly
  beyond 1.5 m (target 0 for a static swarm);
- ``sent/true`` median after 2 s and after 3 s;
- ``rms@3s``: RMS of (range − truth)/truth after 3 s over the tracks (all of them: a range the
  tracker does not call valid counts too), and the share with ``range_valid``;
- ``kept``: outputs after 3 s over the neighbours that should be out (the "in-flight" row:
  none dropped); the direction error after 3 s (RMS and worst); outputs whose range is valid
  but beyond 1.5× the truth;
- ``block 10 s``: as ``block``, after 10 s (the 20 s "ground" rows: a swarm on the ground,
  ``[sim].landed``, our attitude saying landed; "ground-payload" neighbours say LANDED in their
  payloads (all of them send payloads there: one without is a "ground-no-payload" neighbour),
  "ground-no-payload" ones cannot).
- ``ideal``: static rows only: the outputs an ideal curvature-only estimator (told that the
  neighbours are static: no random walk; equal weights over every packet) would send below
  0.6 m for neighbours beyond 1.5 m after 2 s. A reference, not a floor: it has no gate nor
  clip, and the solver's occasional wild rows move its mean (at 2 ticks it blocks more than
  the tracker).
- ``payload senders``: protocol 2 rows, the "usable" target's population: sent/true median and
  range RMS after 3 s over the neighbours that send payloads (``[sim]
  payload_absent_neighbours`` = 1 of the 5 never does; the columns above count it too, and
  its curvature-only range dominates their RMS).
- ``bound``: moving and hover rows, over the payload senders after 3 s: the RMS of the
  Cramér-Rao bound on the range's relative std from the flight's own packets (direction,
  inverse range, and the altitude difference with the barometric offset as its error), with
  the relative velocity known exactly / known up to the heading misalignment
  (``_RangeBound``). No estimator does better on average; a real one also has the payloads'
  white velocity noise. The third figure (``_RangeBound.linear``) is a linear estimator's:
  the angle noise at its mean square instead of its Gaussian core, and the reports' white
  velocity noise (a random walk of the relative position), with the heading and the offset.
- ``--tail`` (opt-in; the table above is unchanged): a second table, per moving or hover row,
  of the payload senders' error per track (one neighbour in one flight) against its own linear
  bound: the RMS is a tail statistic (docs/tracker.md, "The 300-flight tail"), and this says
  how much of it the worst tracks carry.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse
import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from statistics import NormalDist

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from uwb_companion.config import Config, ObstacleDistance3dConfig, load_config
from uwb_companion.geometry import quaternion_to_matrix, receivers_from_config
from uwb_companion.model import AltitudeSample, AttitudeSample, OwnPositionSample
from uwb_companion.outputs.messages import obstacle_distance_3d
from uwb_companion.pipeline import Pipeline
from uwb_companion.sim.board import SimBoard
from uwb_companion.sim.swarm import Swarm

STEP_NS = 10_000_000
OUTPUT_NS = 50_000_000
ATTITUDE_NS = 20_000_000
POSITION_NS = 100_000_000


@dataclass(frozen=True, kw_only=True)
class Scenario:
    """One row: a swarm, a board protocol, and how our own state starts."""

    name: str
    sim: dict[str, object]
    protocol: int
    seconds: float = 6.0
    own_offset_ned_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    position_from_s: float = 0.0
    min_alt_diff_m: float = 0.0
    """count only neighbours at least this far above or below us (the hover-altitude row)"""
    landed: bool = False
    """we are on the ground (our attitude samples say so; ``[sim].landed`` for the swarm)"""


_APPROACH: dict[str, object] = {
    "motion": "approach",
    "elevation_max_deg": 0.0,
    "distance_min_m": 6.0,
    "distance_max_m": 10.0,
    "approach_speed_m_s": 2.0,
    "approach_start_s": 1.0,
    "approach_stop_m": 1.0,
}
"""the approach rows' swarm: 6-10 m away, straight at us at 2 m/s from 1 s, stopping at 1 m"""

SCENARIOS: tuple[Scenario, ...] = (
    Scenario(
        name="static-no-payload",
        sim={"motion": "static", "elevation_max_deg": 0.0, "distance_min_m": 1.5},
        protocol=1,
    ),
    Scenario(
        name="static-payload",
        sim={"motion": "static", "elevation_max_deg": 0.0, "distance_min_m": 1.5},
        protocol=2,
    ),
    Scenario(
        name="hover-payload-10m",
        sim={"motion": "hover", "distance_min_m": 10.0, "distance_max_m": 10.0},
        protocol=2,
        min_alt_diff_m=1.0,
    ),
    Scenario(
        name="hover-no-payload",
        sim={"motion": "hover", "distance_min_m": 1.5},
        protocol=1,
    ),
    Scenario(
        name="moving-payload",
        sim={
            "motion": "circle",
            "circle_radius_m": 4.0,
            "circle_period_s": 12.0,
            "distance_min_m": 3.0,
            "distance_max_m": 10.0,
        },
        protocol=2,
    ),
    Scenario(
        name="moving-payload-10m",
        sim={
            "motion": "circle",
            "circle_radius_m": 4.0,
            "circle_period_s": 12.0,
            "distance_min_m": 6.0,
            "distance_max_m": 6.0,
        },
        protocol=2,
    ),
    Scenario(
        name="moving-no-payload",
        sim={
            "motion": "circle",
            "circle_radius_m": 4.0,
            "circle_period_s": 12.0,
            "distance_min_m": 3.0,
            "distance_max_m": 10.0,
        },
        protocol=1,
    ),
    Scenario(
        name="approach-no-payload",
        sim=_APPROACH,
        protocol=1,
    ),
    Scenario(
        name="approach-payload",
        sim=_APPROACH,
        protocol=2,
    ),
    Scenario(
        name="ground-no-payload",
        sim={
            "motion": "static",
            "elevation_max_deg": 0.0,
            "distance_min_m": 1.5,
            "own_motion": "static",
            "landed": True,
        },
        protocol=1,
        seconds=20.0,
        landed=True,
    ),
    Scenario(
        name="ground-payload",
        sim={
            "motion": "static",
            "elevation_max_deg": 0.0,
            "distance_min_m": 1.5,
            "own_motion": "static",
            "landed": True,
            "payload_absent_neighbours": 0,
        },
        protocol=2,
        seconds=20.0,
        landed=True,
    ),
    Scenario(
        name="in-flight",
        sim={
            "motion": "static",
            "neighbours": 20,
            "distance_min_m": 2.0,
            "distance_max_m": 9.0,
            "own_motion": "hover",
        },
        protocol=2,
        own_offset_ned_m=(0.0, 0.0, -10.0),
        position_from_s=0.3,
    ),
)


@dataclass
class Tally:
    outputs: int = 0
    over: int = 0
    block: int = 0
    block_10s: int = 0
    ratio_2s: list[float] = field(default_factory=list)
    ratio_3s: list[float] = field(default_factory=list)
    rel_err_3s: list[float] = field(default_factory=list)
    valid_3s: int = 0
    tracked_3s: int = 0
    expected_3s: int = 0
    worst_dir_deg: float = 0.0
    dir_err_deg_3s: list[float] = field(default_factory=list)
    valid_far: int = 0
    ideal_block: int = 0
    """static rows: outputs an ideal curvature-only estimator would send below 0.6 m (see
    ``_ideal_block``)"""
    bound_rel_3s: list[float] = field(default_factory=list)
    """moving rows: per output after 3 s, the Cramér-Rao bound on the range's relative std
    given the packets so far and the true relative velocity (see ``_RangeBound``)"""
    bound_heading_rel_3s: list[float] = field(default_factory=list)
    """the same bound with the velocity known up to the heading misalignment"""
    bound_linear_rel_3s: list[float] = field(default_factory=list)
    """a linear estimator's: the angle noise at its mean square, the reports' white velocity
    noise too (``_RangeBound.linear``)"""
    sender_ratio_3s: list[float] = field(default_factory=list)
    """protocol 2: sent/true after 3 s over the neighbours that send payloads (the "usable"
    target's population; ``[sim] payload_absent_neighbours`` never do)"""
    sender_rel_err_3s: list[float] = field(default_factory=list)
    sender_tracks: list[tuple[int, int, float, int, float, int]] = field(default_factory=list)
    """per payload sender of each flight (``--tail``): seed, neighbour, the sum of its squared
    relative range errors after 3 s and their count, the same of its linear bound"""

    def merge(self, o: Tally) -> None:
        for f in dataclasses.fields(self):
            a, b = getattr(self, f.name), getattr(o, f.name)
            if isinstance(a, list):
                a.extend(b)
            elif f.name == "worst_dir_deg":
                self.worst_dir_deg = max(a, b)
            else:
                setattr(self, f.name, a + b)


class _RangeBound:
    """The best range any estimator could have from one flight's packets, with the neighbours'
    relative velocities known: exactly (``known``), or up to the heading misalignment between
    the drones' NED frames, a constant unknown yaw of prior σ ``[sim]
    payload_heading_misalignment_deg`` (``heading``). Both are lower bounds for a real
    tracker: its payloads also carry white velocity noise (``payload_velocity_noise_m_s``),
    and our own hover's few centimetres count as known.

    The velocity known up to the yaw ψ, every packet measures the same unknowns, the relative
    trajectory's offset ``p₀`` and ψ, through the position at its own time, ``p₀ + R(ψ) Δₖ``
    (``Δₖ`` the true relative displacement since the neighbour's first packet; its derivative
    in ψ at 0 is ``e_z × Δₖ``): its direction (isotropic angular noise σ_θ: information
    ``(I − u uᵀ) / (r² σ_θ²)`` in the position) and its inverse range (σ_w: ``u uᵀ / (r⁴
    σ_w²)``), at the true ``u`` and ``r``; protocol 2 adds the altitude difference once, its
    error the barometric offset between the drones (a constant: ``e_z e_zᵀ / σ_off²``). The
    bound on the range at ``t`` is ``aᵀ J⁻¹ a``, ``a = ∂r(t)/∂(p₀, ψ)``. ``σ_θ`` is each
    packet's reported ``angle_std_rad`` (its largest axis) scaled by the flight's own
    calibration: the median of ``angle error / angle_std_rad`` over ``√(2 ln 2)`` (a
    Rayleigh's median: the Gaussian core; the solver's rare wild rows only hurt a real
    estimator more)."""

    def __init__(
        self, altitude_std_m: float | None, heading_std_rad: float, velocity_std_m_s: float = 0.0
    ) -> None:
        self._alt = altitude_std_m
        self._heading = heading_std_rad
        self._first: dict[int, np.ndarray] = {}
        self._ratios: list[float] = []
        self._vel_std = velocity_std_m_s
        self._rows: dict[int, list[tuple[int, np.ndarray, float, np.ndarray, float, float]]] = {}
        """per neighbour, its packets: time, u, r, g, reported angle std, inverse-range std"""
        self._outs: list[tuple[int, int, np.ndarray]] = []
        """outputs after 3 s: neighbour, its packets so far, ``a = ∂r(t)/∂(p₀, ψ) / r``"""
        self.linear_ids: list[int] = []
        """the neighbour of each figure ``linear`` returned (``--tail``)"""

    @staticmethod
    def _lift(m: np.ndarray, g: np.ndarray) -> np.ndarray:
        """Information ``m`` (3, 3) on a position whose derivative in ψ is ``g``: (4, 4)."""
        out = np.empty((4, 4))
        out[:3, :3] = m
        mg = m @ g
        out[:3, 3] = mg
        out[3, :3] = mg
        out[3, 3] = g @ mg
        return out

    def _g(self, nid: int, v: np.ndarray) -> np.ndarray:
        d = v - self._first.setdefault(nid, v.copy())
        return np.array([-d[1], d[0], 0.0])  # e_z × Δ (NED, z down)

    def packets(
        self, out: object, truth_ned: dict[int, np.ndarray], r_body_to_ned: np.ndarray
    ) -> None:
        sol = out.solutions  # type: ignore[attr-defined]
        if sol is None:
            return
        for k, st in enumerate(out.arrival_sets):  # type: ignore[attr-defined]
            v = truth_ned.get(st.emitter_id)
            a_std, w_std = float(sol.angle_std_rad[k]), float(sol.inverse_range_std_per_m[k])
            if v is None or not sol.ok[k] or not (a_std > 0 and math.isfinite(a_std)):
                continue
            v = np.asarray(v, dtype=np.float64)
            r = float(np.linalg.norm(v))
            u = v / r
            d = r_body_to_ned @ sol.direction[k]
            c = float(np.dot(d, u) / max(float(np.linalg.norm(d)), 1e-12))
            self._ratios.append(math.acos(max(-1.0, min(1.0, c))) / a_std)
            g = self._g(st.emitter_id, v)
            self._rows.setdefault(st.emitter_id, []).append(
                (int(st.host_time_ns), u, r, g, a_std, w_std)
            )

    def output(self, nid: int, true_ned: np.ndarray) -> None:
        """Remember an output after 3 s: the neighbour's packets so far and the range's
        derivative (the bound needs the flight's calibration: see ``finish``)."""
        rows = self._rows.get(nid)
        if not rows:
            return
        v = np.asarray(true_ned, dtype=np.float64)
        u = v / float(np.linalg.norm(v))
        a = np.append(u, u @ self._g(nid, v)) / float(np.linalg.norm(v))  # relative std
        self._outs.append((nid, len(rows), a))

    def linear(self) -> list[float]:
        """Per output: the relative range std of the best *linear* estimator given what the
        bound of ``finish`` leaves out: the angle noise at its mean square (``E[(error /
        angle_std)²] / 2`` over the flight; a linear estimator's error follows the noise's
        variance, and the solver's heavy tail at dw1000 noise puts it 1.1× above the Gaussian
        core's), and the reports' white velocity noise (σ_v per axis per report: the relative
        position a random walk of ``σ_v² dt²`` per axis between packets), with the heading
        misalignment (``ψ``) and the barometric offset (``b``) as in ``finish``, the altitude
        difference then measured at every packet (2 cm: the simulator's is the offset and its
        drift). The linearised model is linear-Gaussian in (relative position, ψ, b), so a
        Kalman filter at the true geometry gives its posterior covariance exactly. Still
        optimistic: stale and missing payloads (5 % each) count as fresh."""
        if not self._ratios:
            return []
        rr = np.asarray(self._ratios)
        cal = float(np.mean(rr * rr)) / 2.0
        post: dict[int, list[np.ndarray]] = {}
        for nid, rows in self._rows.items():
            c = np.zeros((5, 5))
            c[:3, :3] = np.eye(3) * 1e8
            c[3, 3] = self._heading**2
            c[4, 4] = self._alt**2 if self._alt is not None else 1e8
            covs: list[np.ndarray] = []
            t_prev = rows[0][0]
            for t_ns, u, r, g, a_std, w_std in rows:
                dt = (t_ns - t_prev) * 1e-9
                t_prev = t_ns
                c[:3, :3] += np.eye(3) * (self._vel_std * dt) ** 2
                h = np.zeros((3, 5))
                h[:, :3] = np.eye(3)
                h[:, 3] = g
                uu = np.outer(u, u)
                info = (np.eye(3) - uu) / (r * r * a_std * a_std * cal)
                if w_std > 0 and math.isfinite(w_std):
                    info += uu / (r**4 * w_std * w_std)
                j = np.linalg.inv(c) + h.T @ info @ h
                if self._alt is not None:
                    ha = np.array([0.0, 0.0, 1.0, g[2], 1.0])
                    j += np.outer(ha, ha) / 0.02**2
                c_new: np.ndarray = np.linalg.inv(j)
                c = 0.5 * (c_new + c_new.T)
                covs.append(c.copy())
            post[nid] = covs
        out: list[float] = []
        self.linear_ids = []
        for nid, k, a in self._outs:
            covs = post.get(nid, [])
            if k == 0 or k > len(covs):
                continue
            a5 = np.append(a, 0.0)
            var = float(a5 @ covs[k - 1] @ a5)
            if var >= 0 and math.isfinite(var):
                out.append(math.sqrt(var))
                self.linear_ids.append(nid)
        return out

    def finish(self) -> tuple[list[float], list[float]]:
        """Per output: the relative range std bound with the velocity known, and known up to
        the heading misalignment."""
        if not self._ratios:
            return [], []
        cal = (float(np.median(self._ratios)) / math.sqrt(2.0 * math.log(2.0))) ** 2
        prior = np.zeros((4, 4))
        if self._alt is not None:
            prior[2, 2] = 1.0 / self._alt**2
        # per neighbour, the direction's and the inverse range's information after each packet
        cum: dict[int, list[tuple[np.ndarray, np.ndarray]]] = {}
        for nid, rows in self._rows.items():
            ja, jw = np.zeros((4, 4)), np.zeros((4, 4))
            after = cum[nid] = []
            for _t, u, r, g, a_std, w_std in rows:
                uu = np.outer(u, u)
                ja = ja + self._lift((np.eye(3) - uu) / (r * r * a_std * a_std), g)
                if w_std > 0 and math.isfinite(w_std):
                    jw = jw + self._lift(uu / (r**4 * w_std * w_std), g)
                after.append((ja, jw))
        known: list[float] = []
        heading: list[float] = []
        for nid, k, a in self._outs:
            ja, jw = cum[nid][k - 1]
            j = ja / cal + jw + prior
            try:
                var_k = float(a[:3] @ np.linalg.solve(j[:3, :3], a[:3]))
                jh = j.copy()
                jh[3, 3] += 1.0 / self._heading**2
                var_h = float(a @ np.linalg.solve(jh, a))
            except np.linalg.LinAlgError:
                continue
            if var_k >= 0 and var_h >= 0 and math.isfinite(var_h):
                known.append(math.sqrt(var_k))
                heading.append(math.sqrt(var_h))
        return known, heading


def fly(base: Config, sc: Scenario, noise: dict[str, object], fd: bool, seed: int) -> Tally:
    """One flight through the whole pipeline; see the module docstring."""
    sim_noise = {k: v for k, v in noise.items() if k != "sigma_ticks"}
    sim_over = {"neighbours": 5, "seed": seed, "own_motion": "hover", **sc.sim, **sim_noise}
    sim = dataclasses.replace(base.sim, **sim_over, fd=fd)  # type: ignore[arg-type]
    # the solver is told the timestamp noise a user would configure: the default 10 ticks for
    # the dw1000-measured preset (7.19 fitted plus its tail), the true sigma for the Gaussian
    sigma = float(noise.get("sigma_ticks", base.receivers.sigma_ticks))  # type: ignore[arg-type]
    cfg = dataclasses.replace(
        base,
        sim=sim,
        can=dataclasses.replace(base.can, fd=fd),
        receivers=dataclasses.replace(base.receivers, sigma_ticks=sigma),
    )
    receivers = receivers_from_config(cfg.receivers)
    swarm = Swarm(sim, receivers, rng=np.random.default_rng(seed))
    board = SimBoard(
        cfg.can.base_id,
        fd,
        receivers.shape[0],
        0,
        np.random.default_rng([seed, 1]),
        clock=swarm.clock,
        protocol_version=sc.protocol,
        bus_limit=False,
    )
    pipe = Pipeline(cfg)
    out_cfg = cfg.mavlink.obstacle_distance_3d
    off = np.asarray(sc.own_offset_ned_m)
    tally = Tally()
    static = sc.sim.get("motion") == "static"
    ideal: dict[int, list[float]] = {}
    z_dist = NormalDist().inv_cdf(cfg.tracker.distance_probability)  # as the tracker
    moving = sc.sim.get("motion") in ("circle", "approach", "hover")
    ids = swarm.neighbour_ids
    senders = set(ids[: len(ids) - sim.payload_absent_neighbours]) if sc.protocol == 2 else set()
    bound = _RangeBound(
        sim.payload_altitude_offset_std_m if sc.protocol == 2 else None,
        math.radians(max(sim.payload_heading_misalignment_deg, 1e-3)),
        sim.payload_velocity_noise_m_s if sc.protocol == 2 else 0.0,
    )
    sender_ids_3s: list[int] = []
    """the neighbour of each ``tally.sender_rel_err_3s`` (the per-track figures of ``--tail``)"""
    t0 = 1_000_000_000  # host time of sim time 0 (> 0, like a monotonic clock)
    end = int(sc.seconds * 1e9)
    t = 0
    next_att = next_pos = next_out = 0
    while t <= end:
        host = t0 + t
        if t >= next_att:
            a = swarm.own_attitude(t)
            pipe.push_attitude(
                AttitudeSample(
                    host_time_ns=host,
                    q_body_to_ned=a.q_body_to_ned,
                    landed=True if sc.landed else None,
                )
            )
            next_att += ATTITUDE_NS
        if t >= next_pos:
            next_pos += POSITION_NS
            if t >= sc.position_from_s * 1e9:
                p = swarm.own_position(t)
                pos = np.asarray(p.position_ned_m) + off
                pipe.push_position(
                    OwnPositionSample(
                        host_time_ns=host,
                        position_ned_m=(float(pos[0]), float(pos[1]), float(pos[2])),
                        velocity_ned_m_s=p.velocity_ned_m_s,
                    )
                )
                alt = sim.altitude_base_m - float(p.position_ned_m[2])
                pipe.push_altitude(AltitudeSample(host_time_ns=host, altitude_m=alt, amsl_m=alt))
        packets = swarm.advance(t)
        frames = [
            dataclasses.replace(f, host_time_ns=f.host_time_ns + t0)
            for f in board.frames(packets, t)
        ]
        out = pipe.step(frames, host)
        if moving:
            q = np.asarray(swarm.own_attitude(t).q_body_to_ned)
            bound.packets(out, swarm.neighbour_positions_ned(t), quaternion_to_matrix(q))
        if static and out.solutions is not None:
            for k, st in enumerate(out.arrival_sets):
                w, sw = (
                    out.solutions.inverse_range_per_m[k],
                    out.solutions.inverse_range_std_per_m[k],
                )
                if out.solutions.ok[k] and math.isfinite(w) and math.isfinite(sw):
                    acc = ideal.setdefault(st.emitter_id, [0, 0.0, 0.0])
                    acc[0] += 1
                    acc[1] += float(w)
                    acc[2] += float(sw) ** 2
        if t >= next_out:
            next_out += OUTPUT_NS
            _score(
                pipe,
                swarm,
                sc,
                t,
                host,
                out_cfg,
                tally,
                bound if moving else None,
                senders,
                sender_ids_3s,
            )
            if static and t >= 2_000_000_000:
                tally.ideal_block += _ideal_block(swarm, t, ideal, float(z_dist))
        t += STEP_NS
    tally.bound_rel_3s, tally.bound_heading_rel_3s = bound.finish()
    tally.bound_linear_rel_3s = bound.linear()
    per: dict[int, list[float]] = {}
    for nid, e in zip(sender_ids_3s, tally.sender_rel_err_3s, strict=True):
        acc = per.setdefault(nid, [0.0, 0, 0.0, 0])
        acc[0] += e * e
        acc[1] += 1
    for nid, b in zip(bound.linear_ids, tally.bound_linear_rel_3s, strict=True):
        if nid in per:
            per[nid][2] += b * b
            per[nid][3] += 1
    tally.sender_tracks = [
        (seed, nid, acc[0], int(acc[1]), acc[2], int(acc[3])) for nid, acc in sorted(per.items())
    ]
    return tally


def _ideal_block(swarm: Swarm, t: int, ideal: dict[int, list[float]], z: float) -> int:
    """A reference curvature-only bound for static neighbours: an estimator told they are
    static (no random walk), at equal weights over every packet since the first, its variance
    the packets' mean σ_w² over their count: ``1/(max(ρ̄, 1/50) + z σ̄_w/√n)``. Returns how many
    neighbours truly beyond 1.5 m it would send below 0.6 m at ``t``."""
    n_block = 0
    for nid, v in swarm.neighbour_positions_ned(t).items():
        acc = ideal.get(nid)
        if acc is None or acc[0] == 0:
            continue
        n, s_w, s_v = acc
        bound = 1.0 / (max(s_w / n, 1.0 / 50.0) + z * math.sqrt(s_v / n / n))
        n_block += float(np.linalg.norm(v)) > 1.5 and bound < 0.6
    return n_block


def _score(
    pipe: Pipeline,
    swarm: Swarm,
    sc: Scenario,
    t: int,
    host: int,
    out_cfg: ObstacleDistance3dConfig,
    tally: Tally,
    bound: _RangeBound | None = None,
    senders: set[int] | frozenset[int] = frozenset(),
    sender_ids: list[int] | None = None,
) -> None:
    truth_ned = swarm.neighbour_positions_ned(t)
    q = np.asarray(swarm.own_attitude(t).q_body_to_ned)
    r_body_to_ned = quaternion_to_matrix(q)
    tracks = {tr.emitter_id: tr for tr in pipe.tracks(host)}
    counted = {nid for nid, v in truth_ned.items() if abs(float(v[2])) >= sc.min_alt_diff_m}
    if t >= 3_000_000_000:
        tally.expected_3s += len(counted)
    for nid, tr in tracks.items():
        if nid not in counted:
            continue
        true_ned = truth_ned[nid]
        true_r = float(np.linalg.norm(true_ned))
        msg = obstacle_distance_3d(tr, time_boot_ms=host // 1_000_000, cfg=out_cfg)
        if msg is None:
            continue
        d = math.sqrt(msg.x * msg.x + msg.y * msg.y + msg.z * msg.z)
        tally.outputs += 1
        tally.over += d > true_r
        if t >= 2_000_000_000:
            tally.ratio_2s.append(d / true_r)
            if true_r > 1.5 and d < 0.6:
                tally.block += 1
                tally.block_10s += t >= 10_000_000_000
        if t >= 3_000_000_000:
            tally.ratio_3s.append(d / true_r)
            tally.rel_err_3s.append((tr.range_m - true_r) / true_r)
            if nid in senders:
                tally.sender_ratio_3s.append(d / true_r)
                tally.sender_rel_err_3s.append((tr.range_m - true_r) / true_r)
                if sender_ids is not None:
                    sender_ids.append(nid)
                if bound is not None:
                    bound.output(nid, true_ned)
            tally.tracked_3s += 1
            tally.valid_3s += tr.range_valid
            true_body = r_body_to_ned.T @ true_ned
            c = float(np.dot(tr.direction_body, true_body) / true_r)
            err_deg = math.degrees(math.acos(min(1.0, c)))
            tally.worst_dir_deg = max(tally.worst_dir_deg, err_deg)
            tally.dir_err_deg_3s.append(err_deg)
            if tr.range_valid and tr.range_m > 1.5 * true_r:
                tally.valid_far += 1


def _fmt_row(name: str, tl: Tally, flights: int) -> str:
    def med(x: list[float]) -> str:
        return f"{float(np.median(x)):.2f}" if x else "-"

    rms = math.sqrt(float(np.mean(np.square(tl.rel_err_3s)))) if tl.rel_err_3s else math.nan

    def pct_rms(x: list[float], digits: int = 0) -> str:
        return f"{100 * math.sqrt(float(np.mean(np.square(x)))):.{digits}f} %" if x else "-"

    bound = (
        f"{pct_rms(tl.bound_rel_3s)} / {pct_rms(tl.bound_heading_rel_3s)} / "
        f"{pct_rms(tl.bound_linear_rel_3s)}"
    )
    senders = f"{med(tl.sender_ratio_3s)} / {pct_rms(tl.sender_rel_err_3s, 1)}"
    over = 100.0 * tl.over / tl.outputs if tl.outputs else math.nan
    valid = 100.0 * tl.valid_3s / tl.tracked_3s if tl.tracked_3s else math.nan
    kept = 100.0 * tl.tracked_3s / tl.expected_3s if tl.expected_3s else math.nan
    dir_rms = (
        math.sqrt(float(np.mean(np.square(tl.dir_err_deg_3s)))) if tl.dir_err_deg_3s else math.nan
    )
    return (
        f"| {name} | {flights} | {tl.outputs} | {over:.2f} % | {tl.block} | {med(tl.ratio_2s)} | "
        f"{med(tl.ratio_3s)} | {100 * rms:.0f} % | {valid:.0f} % | {kept:.1f} % | "
        f"{dir_rms:.1f}° / {tl.worst_dir_deg:.1f}° | {tl.valid_far} | {tl.block_10s} | "
        f"{tl.ideal_block if tl.ideal_block or 'static' in name else '-'} | {senders} | {bound} |"
    )


def _fmt_tail(name: str, tl: Tally) -> str | None:
    """``--tail``: where a row's payload senders' squared range error after 3 s comes from, per
    track (one neighbour in one flight): the median and mean of its RMS over the RMS of its
    linear bound, the tracks beyond 2× their bound, the share of the row's squared error the
    worst 1 / 5 / 10 % of tracks (by squared error) carry and the RMS without them, the worst
    three (seed/neighbour: RMS / bound)."""
    tr = [x for x in tl.sender_tracks if x[3] > 0 and x[5] > 0]
    if not tr:
        return None
    sq = np.array([x[2] for x in tr])
    n = np.array([x[3] for x in tr], dtype=np.float64)
    rms = np.sqrt(sq / n)
    brms = np.sqrt(np.array([x[4] / x[5] for x in tr]))
    ratio = rms / brms
    total = float(sq.sum())
    order = np.argsort(-sq, kind="stable")

    def share(frac: float) -> str:
        m = max(1, round(frac * len(tr)))
        top, rest = order[:m], order[m:]
        without = math.sqrt(float(sq[rest].sum() / n[rest].sum())) if len(rest) else math.nan
        return f"{100 * float(sq[top].sum()) / total:.0f} % / {100 * without:.1f} %"

    far = ratio > 2.0
    rest = ~far
    without_far = math.sqrt(float(sq[rest].sum() / n[rest].sum())) if rest.any() else math.nan
    worst = ", ".join(
        f"{tr[i][0]}/{tr[i][1]}: {100 * rms[i]:.0f} / {100 * brms[i]:.0f} %" for i in order[:3]
    )
    return (
        f"| {name} | {len(tr)} | {100 * math.sqrt(total / float(n.sum())):.1f} % | "
        f"{float(np.median(ratio)):.2f} / {float(np.mean(ratio)):.2f} | "
        f"{int(far.sum())}: {100 * float(sq[far].sum()) / total:.0f} % / "
        f"{100 * without_far:.1f} % | "
        f"{share(0.01)} | {share(0.05)} | {share(0.10)} | {worst} |"
    )


NOISES: dict[str, dict[str, object]] = {
    "dw1000": {"noise": "dw1000-measured"},
    "gauss2": {"noise": "gaussian", "noise_ticks": 2.0, "sigma_ticks": 2.0},
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--flights", type=int, default=30)
    ap.add_argument("--only", default="", help="comma-separated scenario names")
    ap.add_argument("--noise", default="dw1000,gauss2", help="dw1000, gauss2 (comma-separated)")
    ap.add_argument(
        "--classic",
        default="static-no-payload,moving-payload",
        help="scenarios also run on classic CAN (comma-separated; 'all', 'none')",
    )
    ap.add_argument("--config", type=Path, default=None)
    ap.add_argument(
        "--tail",
        action="store_true",
        help="after the table, the payload senders' range error per track (see _fmt_tail)",
    )
    args = ap.parse_args(argv)
    base = load_config(args.config)
    Pipeline.warm_up()
    only = {s for s in args.only.split(",") if s}
    classic = {s for s in args.classic.split(",") if s}
    print(
        "| scenario | flights | outputs | sent > true | blocking (< 0.6 m, truth > 1.5 m, "
        "after 2 s) | sent/true median 2 s | 3 s | range RMS 3 s | range_valid 3 s | "
        "kept 3 s | direction RMS / worst 3 s | valid > 1.5× truth | blocking after 10 s | "
        "ideal static estimator: blocking after 2 s | "
        "payload senders: sent/true median / range RMS 3 s | "
        "their range RMS bound 3 s: velocity known / up to heading / linear, velocity noise |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    tails: list[str] = []
    for noise_name in [n for n in args.noise.split(",") if n]:
        for sc in SCENARIOS:
            if only and sc.name not in only:
                continue
            buses = [True]
            if "all" in classic or sc.name in classic:
                buses.append(False)
            for fd in buses:
                t_start = time.perf_counter()
                total = Tally()
                for k in range(args.flights):
                    total.merge(fly(base, sc, NOISES[noise_name], fd, seed=1000 + k))
                label = f"{sc.name}, {noise_name}, {'FD' if fd else 'classic'}"
                print(_fmt_row(label, total, args.flights), flush=True)
                tail = _fmt_tail(label, total) if args.tail else None
                if tail is not None:
                    tails.append(tail)
                print(f"<!-- {time.perf_counter() - t_start:.0f} s -->", file=sys.stderr)
    if tails:
        print()
        print(
            "| payload senders per track (after 3 s) | tracks | range RMS | "
            "RMS / linear bound: median / mean | beyond 2× the bound: tracks: share of the "
            "squared error / RMS without them | worst 1 %: share / RMS without | worst 5 % | "
            "worst 10 % | worst three: RMS / bound |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
        print("\n".join(tails))
    return 0


if __name__ == "__main__":
    sys.exit(main())
