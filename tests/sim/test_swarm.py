"""The swarm: seeded, geometry and attitude right, motions, rates, collisions, the 40-bit wrap."""

from __future__ import annotations

import itertools
import math
from dataclasses import replace

import numpy as np
import pytest

from uwb_companion.config import SimConfig
from uwb_companion.geometry import quaternion_to_matrix, thomson_layout_m
from uwb_companion.sim.noise import noise_model
from uwb_companion.sim.swarm import SimPacket, Swarm
from uwb_companion.timebase import TICK_M, WRAP_TICKS, wrap_diff_ticks

RX = thomson_layout_m(5, 0.25)
S = 1_000_000_000


def _run(cfg: SimConfig, seed: int, chunks: list[int], **kw: object) -> list[SimPacket]:
    sw = Swarm(cfg, RX, rng=np.random.default_rng(seed), **kw)  # type: ignore[arg-type]
    out: list[SimPacket] = []
    for c in chunks:
        out += sw.advance(c)
    return out


def _key(p: SimPacket) -> tuple[object, ...]:
    return (p.emitter_id, p.seq, p.time_ns, p.arrival.rx_mask, p.arrival.ticks, p.collided)


def test_same_seed_same_packets() -> None:
    cfg = SimConfig(neighbours=8, rate_hz=20, nlos_fraction=0.1, collisions=True)
    steps = [k * 50_000_000 for k in range(1, 41)]
    a = _run(cfg, 5, steps)
    b = _run(cfg, 5, steps)
    assert [_key(p) for p in a] == [_key(p) for p in b]
    assert all(
        np.array_equal(p.position_ned_m, q.position_ned_m) for p, q in zip(a, b, strict=True)
    )
    c = _run(cfg, 6, steps)
    assert [_key(p) for p in a] != [_key(p) for p in c]


def test_schedule_and_truth_do_not_depend_on_chunking() -> None:
    cfg = SimConfig(neighbours=6, rate_hz=25, collisions=True, own_motion="circle")
    a = _run(cfg, 3, [4 * S])
    b = _run(cfg, 3, [k * 7_000_000 for k in range(1, 572)] + [4 * S])
    assert [(p.emitter_id, p.seq, p.time_ns, p.collided) for p in a] == [
        (p.emitter_id, p.seq, p.time_ns, p.collided) for p in b
    ]
    for p, q in zip(a, b, strict=True):
        np.testing.assert_allclose(p.position_body_m, q.position_body_m, atol=1e-12)


def test_rates_ids_seq_and_time_order() -> None:
    cfg = SimConfig(neighbours=4, rate_hz=40, first_emitter_id=0x100)
    sw = Swarm(cfg, RX, rng=np.random.default_rng(1))
    assert sw.neighbour_ids == [0x100, 0x101, 0x102, 0x103]
    pk = sw.advance(10 * S)
    times = [p.time_ns for p in pk]
    assert times == sorted(times)
    for nid in sw.neighbour_ids:
        mine = [p for p in pk if p.emitter_id == nid]
        assert len(mine) == pytest.approx(400, abs=2)
        seqs = [p.seq for p in mine]
        assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(seqs))


@pytest.mark.parametrize("own_motion", ["static", "hover", "yaw-sweep", "circle"])
def test_geometry_noise_free_ticks_give_the_exact_tdoa(own_motion: str) -> None:
    cfg = SimConfig(neighbours=6, rate_hz=10, own_motion=own_motion)  # type: ignore[arg-type]
    sw = Swarm(cfg, RX, rng=np.random.default_rng(2), noise=noise_model("none"))
    pk = sw.advance(5 * S)
    assert pk
    for p in pk:
        q = np.array(p.own_q_body_to_ned)
        np.testing.assert_allclose(
            quaternion_to_matrix(q) @ p.position_body_m, p.position_ned_m, atol=1e-9
        )
        att = sw.own_attitude(p.time_ns)
        np.testing.assert_allclose(att.q_body_to_ned, q, atol=1e-12)
        truth = sw.neighbour_positions_ned(p.time_ns)[p.emitter_id]
        np.testing.assert_allclose(truth, p.position_ned_m, atol=1e-9)
        d = np.linalg.norm(p.position_body_m[None] - RX, axis=1) / TICK_M
        t = p.arrival.ticks
        for i in range(1, 5):
            meas = wrap_diff_ticks(t[i], t[0])
            assert abs(meas - (d[i] - d[0])) <= 1.0 + 1e-6


def test_offsets_from_config_and_spread() -> None:
    cfg = SimConfig(neighbours=1, offsets_ticks=(0.0, 10.0, 20.0, 30.0, 40.0))
    sw = Swarm(cfg, RX, rng=np.random.default_rng(1))
    np.testing.assert_array_equal(sw.offsets_ticks, [0, 10, 20, 30, 40])
    sw2 = Swarm(SimConfig(neighbours=1, offset_spread_ticks=46.0), RX, rng=np.random.default_rng(1))
    assert np.std(sw2.offsets_ticks) > 5
    pk = Swarm(cfg, RX, rng=np.random.default_rng(1), noise=noise_model("none")).advance(S)
    p = pk[0]
    d = np.linalg.norm(p.position_body_m[None] - RX, axis=1) / TICK_M
    assert abs(wrap_diff_ticks(p.arrival.ticks[4], p.arrival.ticks[0]) - (d[4] - d[0] + 40)) <= 1
    with pytest.raises(ValueError, match="offsets_ticks"):
        Swarm(cfg, RX, rng=np.random.default_rng(1), offsets_ticks=[1.0, 2.0])


def test_motions_hover_stays_within_delta_circle_keeps_radius() -> None:
    base = SimConfig(neighbours=1, rate_hz=50, own_motion="static", hover_radius_m=0.05)
    pos = {}
    for motion in ("static", "hover", "circle", "random-walk"):
        sw = Swarm(replace(base, motion=motion), RX, rng=np.random.default_rng(4))
        pos[motion] = np.array([p.position_ned_m for p in sw.advance(30 * S)])
    assert np.ptp(pos["static"], axis=0).max() == 0
    centre = pos["hover"].mean(axis=0)
    dev = np.linalg.norm(pos["hover"] - centre, axis=1)
    assert 0.01 < dev.max() <= 0.1  # moves, within the δ ball (diameter 2δ)
    c = pos["circle"]
    r = np.linalg.norm(c[:, :2] - (c[:, :2].max(axis=0) + c[:, :2].min(axis=0)) / 2, axis=1)
    assert r == pytest.approx(2.0, rel=0.05)
    w = pos["random-walk"]
    assert np.linalg.norm(w[-1] - w[0]) > 0.2 or np.ptp(w, axis=0).max() > 0.5
    assert np.all(np.linalg.norm(w, axis=1) >= base.distance_min_m - 0.05)


def test_approach_flies_straight_at_us_at_its_speed_and_stops() -> None:
    cfg = SimConfig(
        neighbours=3,
        rate_hz=50,
        motion="approach",
        own_motion="static",
        distance_min_m=6.0,
        distance_max_m=8.0,
        approach_speed_m_s=2.0,
        approach_start_s=1.0,
        approach_stop_m=1.5,
    )
    sw = Swarm(cfg, RX, rng=np.random.default_rng(5))
    by_id: dict[int, list[tuple[float, np.ndarray]]] = {}
    for p in sw.advance(6 * S):
        by_id.setdefault(p.emitter_id, []).append((p.time_ns / S, np.array(p.position_ned_m)))
    assert len(by_id) == 3
    for rows in by_id.values():
        t = np.array([r[0] for r in rows])
        pos = np.array([r[1] for r in rows])
        rng_m = np.linalg.norm(pos, axis=1)
        u = pos / rng_m[:, None]
        assert np.abs(u - u[0]).max() < 1e-9  # a constant bearing: a collision course
        before = t < 1.0
        assert np.ptp(rng_m[before]) == 0.0
        r0 = rng_m[0]
        moving = (t > 1.05) & (rng_m > 1.5 + 1e-6)
        assert rng_m[moving] == pytest.approx(r0 - 2.0 * (t[moving] - 1.0), abs=1e-6)
        assert rng_m.min() == pytest.approx(1.5)
        assert t[-1] > 1.0 + (r0 - 1.5) / 2.0  # stopped before the end, and stays


def test_neighbours_start_within_the_distance_band_and_elevation() -> None:
    cfg = SimConfig(neighbours=200, motion="static", own_motion="static", elevation_max_deg=30)
    sw = Swarm(cfg, RX, rng=np.random.default_rng(5))
    p = np.array(list(sw.neighbour_positions_ned(0).values()))
    r = np.linalg.norm(p, axis=1)
    assert np.all((r >= cfg.distance_min_m) & (r <= cfg.distance_max_m))
    el = np.degrees(np.arcsin(-p[:, 2] / r))
    assert np.all(np.abs(el) <= 30 + 1e-9)
    assert np.ptp(el) > 40


def test_yaw_sweep_turns_360_degrees_with_a_little_pitch() -> None:
    cfg = SimConfig(
        neighbours=0, own_motion="yaw-sweep", yaw_sweep_period_s=20, yaw_sweep_pitch_deg=10
    )
    sw = Swarm(cfg, RX, rng=np.random.default_rng(1))
    yaws, pitches = [], []
    for t in np.linspace(0, 20 * S, 401).astype(np.int64):
        w, x, y, z = sw.own_attitude(int(t)).q_body_to_ned
        yaws.append(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
        pitches.append(math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x)))))
    unwrapped = np.unwrap(yaws)
    assert unwrapped[-1] - unwrapped[0] == pytest.approx(2 * math.pi, abs=0.02)
    assert max(abs(np.degrees(p)) for p in pitches) == pytest.approx(10, abs=0.2)
    pos = sw.own_position(5 * S)
    assert pos.position_ned_m == (0.0, 0.0, 0.0)


def test_own_circle_velocity_matches_the_path() -> None:
    cfg = SimConfig(
        neighbours=0, own_motion="circle", own_circle_radius_m=3, own_circle_period_s=30
    )
    sw = Swarm(cfg, RX, rng=np.random.default_rng(1))
    assert np.allclose(sw.own_position(0).position_ned_m, 0, atol=1e-12)
    v = np.array(sw.own_position(7 * S).velocity_ned_m_s)
    assert np.linalg.norm(v) == pytest.approx(2 * math.pi * 3 / 30, rel=1e-4)
    w, x, y, z = sw.own_attitude(7 * S).q_body_to_ned
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    assert math.atan2(v[1], v[0]) == pytest.approx(yaw, abs=1e-3)


def test_collisions_at_high_offered_load_follow_aloha() -> None:
    cfg = SimConfig(neighbours=100, rate_hz=20, collisions=True, noise="none")
    sw = Swarm(cfg, RX, rng=np.random.default_rng(6))
    pk: list[SimPacket] = []
    for k in range(1, 51):
        pk += sw.advance(k * 100_000_000)
    frac = np.mean([p.collided for p in pk])
    g = 100 * 20 * 137.4e-6
    assert frac == pytest.approx(1 - math.exp(-2 * g), abs=0.03)
    assert all(p.lost and p.arrival.rx_mask == 0 for p in pk if p.collided)
    assert sw.counters()["collided"] == sum(p.collided for p in pk)
    no = Swarm(replace(cfg, collisions=False), RX, rng=np.random.default_rng(6)).advance(S)
    assert not any(p.collided for p in no)


def test_loss_and_misses_reach_the_packets() -> None:
    cfg = SimConfig(neighbours=10, rate_hz=50, packet_loss=0.2, miss_probability=0.1)
    pk = Swarm(cfg, RX, rng=np.random.default_rng(7)).advance(10 * S)
    lost = np.mean([p.lost for p in pk])
    assert lost == pytest.approx(0.2, abs=0.03)
    heard = [p for p in pk if not p.lost]
    per_rx = 1 - np.mean([p.arrival.rx_mask.bit_count() for p in heard]) / 5
    assert per_rx == pytest.approx(0.1, abs=0.02)
    p = heard[0]
    for i in range(8):
        if not p.arrival.rx_mask >> i & 1:
            assert p.arrival.ticks[i] == 0
            assert p.arrival.rx_power_dbm is not None
            assert math.isnan(p.arrival.rx_power_dbm[i])


def test_ticks_wrap_at_40_bits_every_17_2_s() -> None:
    cfg = SimConfig(neighbours=3, rate_hz=20, clock_start_ticks=WRAP_TICKS - 64_000_000_000)
    sw = Swarm(cfg, RX, rng=np.random.default_rng(8))
    pk = sw.advance(3 * S)  # the counter wraps ~1 s in
    assert sw.clock.wrapped_at(0) == WRAP_TICKS - 64_000_000_000
    firsts = [p.arrival.ticks[0] for p in pk if p.arrival.rx_mask & 1]
    assert all(0 <= t < WRAP_TICKS for p in pk for t in p.arrival.ticks)
    assert min(firsts) < 10**12 // 2 < max(firsts)  # both sides of the wrap
    assert sw.clock.wrapped_at(round(17.2074 * S)) == pytest.approx(
        sw.clock.wrapped_at(0), abs=10**8
    )


def test_a_set_straddling_the_wrap() -> None:
    cfg = SimConfig(neighbours=1, rate_hz=10, noise="none", motion="static", clock_start_ticks=0)
    probe = Swarm(cfg, RX, rng=np.random.default_rng(9)).advance(S)[0]
    emit = Swarm(cfg, RX, rng=np.random.default_rng(9)).clock.ticks_at(probe.time_ns)
    rel = [t - emit for t in probe.arrival.ticks[:5]]
    start = WRAP_TICKS - min(rel) - 1 - (emit - 0)  # lowest arrival at 2^40 - 1
    sw = Swarm(replace(cfg, clock_start_ticks=start), RX, rng=np.random.default_rng(9))
    p = sw.advance(S)[0]
    t = p.arrival.ticks[:5]
    assert min(t) < 1000
    assert max(t) > WRAP_TICKS - 1000
    d = np.linalg.norm(p.position_body_m[None] - RX, axis=1) / TICK_M
    for i in range(1, 5):
        assert abs(wrap_diff_ticks(t[i], t[0]) - (d[i] - d[0])) <= 1


def test_advance_backwards_is_an_error() -> None:
    sw = Swarm(SimConfig(neighbours=1), RX, rng=np.random.default_rng(1))
    sw.advance(S)
    with pytest.raises(ValueError, match="before"):
        sw.advance(S - 1)


def test_own_beacons_take_their_share_of_the_channel() -> None:
    cfg = SimConfig(neighbours=20, rate_hz=10, collisions=True, noise="none")
    base = Swarm(cfg, RX, rng=np.random.default_rng(12))
    ours = Swarm(cfg, RX, rng=np.random.default_rng(12))
    ours.set_own_beacon(2)  # 500 beacons/s of 137.4 µs: P(hit) ≈ 1 - exp(-2 · 500 · 137.4e-6)
    pa = base.advance(20 * S)
    pb = ours.advance(20 * S)
    assert [p.time_ns for p in pa] == [p.time_ns for p in pb]  # same emissions
    extra = np.mean([p.collided for p in pb]) - np.mean([p.collided for p in pa])
    assert extra == pytest.approx(1 - math.exp(-2 * 500 * 137.4e-6), abs=0.03)
    assert ours.counters()["own_beacons"] == pytest.approx(10_000, rel=0.02)
    ours.set_own_beacon(0)
    assert ours.own_beacon_interval_ms == 0


def test_rate_spread_gives_each_neighbour_its_own_rate() -> None:
    cfg = SimConfig(neighbours=30, rate_hz=20, rate_spread=0.5)
    sw = Swarm(cfg, RX, rng=np.random.default_rng(13))
    rates = sw.rates_hz
    assert min(rates.values()) >= 10
    assert max(rates.values()) <= 30
    assert np.std(list(rates.values())) > 3
    pk = sw.advance(10 * S)
    for nid, r in rates.items():
        assert sum(p.emitter_id == nid for p in pk) == pytest.approx(10 * r, abs=4)
    same = Swarm(replace(cfg, rate_spread=0.0), RX, rng=np.random.default_rng(13)).rates_hz
    assert set(same.values()) == {20.0}
