"""The swarm's neighbour states (protocol 2 payloads): what each packet carries, with the errors
of a real swarm (barometric offset and drift, velocity noise, heading misalignment, stale and
missing payloads, a neighbour without any)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from uwb_companion.config import SimConfig
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import NeighbourState
from uwb_companion.sim.swarm import SimPacket, Swarm


def _fly(cfg: SimConfig, seconds: float = 20.0, seed: int = 3) -> tuple[Swarm, list[SimPacket]]:
    sw = Swarm(cfg, thomson_layout_m(5, 0.25), rng=np.random.default_rng(seed))
    return sw, sw.advance(int(seconds * 1e9))


def test_every_neighbour_but_the_absent_ones_carries_its_state() -> None:
    cfg = SimConfig(neighbours=4, motion="hover", payload_absent_neighbours=1)
    sw, packets = _fly(cfg)
    ids = sw.neighbour_ids
    by_id = {i: [p for p in packets if p.emitter_id == i] for i in ids}
    assert all(p.state is None for p in by_id[ids[-1]])
    for i in ids[:-1]:
        share = np.mean([p.state is not None for p in by_id[i]])
        assert 0.88 < share < 0.99  # payload_missing_fraction = 0.05


def test_altitude_is_the_truth_plus_a_per_drone_offset_and_drift() -> None:
    cfg = SimConfig(
        neighbours=3,
        motion="static",
        payload_absent_neighbours=0,
        payload_stale_fraction=0.0,
        payload_missing_fraction=0.0,
        own_motion="static",
    )
    _, packets = _fly(cfg)
    errs: dict[int, list[tuple[float, float]]] = {}
    for p in packets:
        assert p.state is not None
        assert p.state.altitude_valid
        # own drone static at the origin: its ALTITUDE is altitude_base_m; down is -up
        true_alt = cfg.altitude_base_m - float(p.position_ned_m[2])
        errs.setdefault(p.emitter_id, []).append((p.time_ns * 1e-9, p.state.altitude_m - true_alt))
    offsets = []
    for rows in errs.values():
        t, e = np.array(rows).T
        slope, icept = np.polyfit(t, e, 1)
        assert np.max(np.abs(e - (slope * t + icept))) < 1e-3  # offset + drift only
        offsets.append(icept)
    assert np.std(offsets) > 0.01  # the offsets differ between drones


def test_velocity_is_reported_in_a_misaligned_frame_with_noise() -> None:
    cfg = SimConfig(
        neighbours=1,
        motion="circle",
        circle_radius_m=2.0,
        circle_period_s=8.0,
        payload_absent_neighbours=0,
        payload_stale_fraction=0.0,
        payload_missing_fraction=0.0,
        payload_velocity_noise_m_s=0.0,
        payload_heading_misalignment_deg=10.0,
    )
    _, packets = _fly(cfg, seconds=8.0)
    angles = []
    for p in packets:
        st = p.state
        assert st is not None
        speed = math.hypot(st.velocity_ned_m_s[0], st.velocity_ned_m_s[1])
        assert 1.2 < speed < 2.0  # 2π·2 m / (8 s ± 20 %)
        # the heading follows the path in the same (misaligned) frame as the velocity
        vel_az = math.atan2(st.velocity_ned_m_s[1], st.velocity_ned_m_s[0])
        d = (st.heading_rad - vel_az + math.pi) % (2 * math.pi) - math.pi
        angles.append(d)
    assert np.max(np.abs(angles)) < 0.05


def test_stale_states_say_their_age_and_clear_the_flags_past_one_second() -> None:
    cfg = SimConfig(
        neighbours=2,
        motion="hover",
        payload_absent_neighbours=0,
        payload_stale_fraction=0.3,
        payload_missing_fraction=0.0,
    )
    _, packets = _fly(cfg)
    states = [p.state for p in packets if p.state is not None]
    old = [s for s in states if s.age_ms > 1000]
    fresh = [s for s in states if s.age_ms <= 50]
    assert len(old) > 10
    assert len(fresh) > 100
    assert all(s.flags == 0 for s in old)
    assert all(s.altitude_valid and s.velocity_valid and s.heading_valid for s in fresh)


def test_states_are_deterministic_and_do_not_move_the_trajectories() -> None:
    cfg = SimConfig(neighbours=3, motion="mixed")
    _, a = _fly(cfg, seconds=3.0)
    _, b = _fly(cfg, seconds=3.0)
    assert [p.state for p in a] == [p.state for p in b]
    # payload settings change the payloads only, never the geometry or the arrivals
    _, c = _fly(dataclasses.replace(cfg, payload_velocity_noise_m_s=1.0), seconds=3.0)
    assert [p.time_ns for p in a] == [p.time_ns for p in c]
    assert all(
        np.array_equal(x.position_ned_m, y.position_ned_m) for x, y in zip(a, c, strict=True)
    )
    assert [x.arrival.ticks for x in a] == [y.arrival.ticks for y in c]
    assert any(
        isinstance(x.state, NeighbourState) and x.state != y.state
        for x, y in zip(a, c, strict=True)
    )


def test_a_landed_swarm_says_so_and_flies_the_same() -> None:
    """``[sim].landed``: every fresh state carries LANDED (none does otherwise); the packets,
    their times and the other fields are those of the same swarm not landed."""
    base = SimConfig(neighbours=3, motion="static", own_motion="static")
    _, flying = _fly(base, seconds=5.0)
    _, landed = _fly(dataclasses.replace(base, landed=True), seconds=5.0)
    assert len(flying) == len(landed)
    n_states = 0
    for a, b in zip(flying, landed, strict=True):
        assert (a.emitter_id, a.time_ns, a.seq) == (b.emitter_id, b.time_ns, b.seq)
        assert (a.state is None) == (b.state is None)
        if a.state is None or b.state is None:
            continue
        assert not a.state.landed
        assert b.state.landed == bool(b.state.flags)  # stale states have no flags at all
        assert dataclasses.replace(b.state, flags=a.state.flags) == a.state
        n_states += 1
    assert n_states > 50
