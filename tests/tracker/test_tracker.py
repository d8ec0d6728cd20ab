"""Tracker unit tests on synthetic solver outputs (see ``synth``): no solver, no simulator."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from uwb_companion.config import TrackerConfig, parse_config
from uwb_companion.geometry import euler_to_quaternion, quaternion_to_matrix
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    Float64Array,
    OwnPositionSample,
    Track,
)
from uwb_companion.tracker import Tracker
from uwb_companion.tracker.mixture import tangent_basis

from .synth import concat, solutions

NS = 1_000_000_000
DT_NS = 100_000_000  # 10 Hz


def _angle(a: Float64Array, b: Float64Array) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.acos(max(-1.0, min(1.0, c)))


def _own(t_ns: int, p: Float64Array) -> OwnPositionSample:
    return OwnPositionSample(
        host_time_ns=t_ns, position_ned_m=(p[0], p[1], p[2]), velocity_ned_m_s=(0.0, 0.0, 0.0)
    )


def _run_static(
    trk: Tracker,
    target_ned: Float64Array,
    rng: np.random.Generator,
    n: int,
    *,
    angle_std_rad: float = 0.05,
    range_std_m: float = 5.0,
    range_valid: bool = False,
) -> list[Track]:
    out: list[Track] = []
    for k in range(n):
        sol = solutions(
            target_ned[None, :],
            rng,
            angle_std_rad=angle_std_rad,
            range_std_m=range_std_m,
            range_valid=range_valid,
        )
        out += trk.update([7], [k * DT_NS], sol)
    return out


def test_track_created_on_first_packet_with_emitter_id() -> None:
    trk = Tracker(TrackerConfig())
    rng = np.random.default_rng(1)
    out = trk.update([42], [5 * NS], solutions(np.array([[4.0, 1.0, 0.0]]), rng))
    assert [t.emitter_id for t in out] == [42]
    t = out[0]
    assert t.packets_fused == 1
    assert t.host_time_ns == 5 * NS
    assert t.last_update_ns == 5 * NS
    assert not t.coasting
    assert not t.range_valid  # one direction-only packet says nothing of the range
    assert _angle(t.position_body_m, np.array([4.0, 1.0, 0.0])) < 0.2
    assert t.covariance_ned_m2.shape == (3, 3)
    assert trk.counters()["created"] == 1
    assert trk.counters()["tracks"] == 1


def test_rows_not_ok_or_not_finite_are_skipped() -> None:
    trk = Tracker(TrackerConfig())
    rng = np.random.default_rng(2)
    good = solutions(np.array([[3.0, 0.0, 0.0]] * 4), rng)
    direction = good.direction.copy()
    direction[1] = np.nan
    ok = good.ok.copy()
    ok[0] = False
    angle = good.angle_std_rad.copy()
    angle[2] = np.nan
    cov = good.covariance_m2.copy()
    cov[2] = np.nan
    sol = dataclasses.replace(
        good,
        direction=direction,
        ok=ok,
        angle_std_rad=angle,
        covariance_m2=cov,
        position_m=np.full((4, 3), np.nan),
    )
    out = trk.update([1, 1, 1, 1], [0, DT_NS, 2 * DT_NS, 3 * DT_NS], sol)
    c = trk.counters()
    assert c["skipped_not_ok"] == 1
    assert c["skipped_invalid"] == 2
    assert c["created"] == 1
    assert out[0].packets_fused == 1


def test_update_checks_lengths() -> None:
    trk = Tracker(TrackerConfig())
    sol = solutions(np.array([[3.0, 0.0, 0.0]]), np.random.default_rng(0))
    with pytest.raises(ValueError, match="emitter ids"):
        trk.update([1, 2], [0], sol)


def test_direction_is_averaged_over_packets() -> None:
    """20 packets of 3° noise per axis: the fused direction is ~√20 better than one packet."""
    sigma = math.radians(3.0)
    rng = np.random.default_rng(3)
    target = np.array([5.0, 2.0, -1.0])
    errs_fused, errs_single, stds = [], [], []
    for _ in range(40):
        trk = Tracker(TrackerConfig())
        out = _run_static(trk, target, rng, 20, angle_std_rad=sigma)
        t = out[-1]
        errs_fused.append(_angle(t.position_ned_m, target))
        stds.append(t.angle_std_rad)
        one = solutions(target[None, :], rng, angle_std_rad=sigma)
        errs_single.append(_angle(one.direction[0], target))
    rms_fused = math.sqrt(np.mean(np.square(errs_fused)))
    rms_single = math.sqrt(np.mean(np.square(errs_single)))
    assert rms_fused < rms_single / 2.5
    # honest: the reported std (largest axis) is of the order of the per-axis error
    assert 0.5 < np.mean(stds) / (rms_fused / math.sqrt(2)) < 2.5


def test_yawing_drone_does_not_smear_the_track() -> None:
    """Neighbour fixed north-east; we yaw 90°/s and tilt. Body solutions, NED track stable."""
    target_ned = np.array([6.0, 3.0, 0.0])
    rng = np.random.default_rng(4)
    trk = Tracker(TrackerConfig())
    naive = Tracker(TrackerConfig())  # never told the attitude

    def q_at(t_s: float) -> Float64Array:
        return euler_to_quaternion(0.1 * math.sin(3 * t_s), 0.05, math.radians(90.0) * t_s)

    last: Track | None = None
    for k in range(30):
        t_ns = k * DT_NS
        # attitude at 50 Hz, the packet falls between samples
        for j in range(5):
            ta = t_ns - DT_NS + j * 20_000_000 + 10_000_000
            trk.push_attitude(AttitudeSample(host_time_ns=ta, q_body_to_ned=tuple(q_at(ta / NS))))
        trk.push_attitude(
            AttitudeSample(
                host_time_ns=t_ns + 10_000_000, q_body_to_ned=tuple(q_at(t_ns / NS + 0.01))
            )
        )
        body = quaternion_to_matrix(q_at(t_ns / NS)).T @ target_ned
        sol = solutions(body[None, :], rng, angle_std_rad=0.01)
        last = trk.update([3], [t_ns], sol)[0]
        naive.update([3], [t_ns], sol)
    assert last is not None
    assert _angle(last.position_ned_m, target_ned) < math.radians(1.0)
    body_now = quaternion_to_matrix(q_at(last.host_time_ns / NS)).T @ target_ned
    assert _angle(last.position_body_m, body_now) < math.radians(1.0)
    smeared = naive.counters()["gated"] + naive.counters()["reinitialised"]
    assert smeared > 0 or _angle(naive.tracks(29 * DT_NS)[0].position_ned_m, target_ned) > 0.3


def test_attitude_is_slerped_at_the_packet_time() -> None:
    trk = Tracker(TrackerConfig())
    q0 = euler_to_quaternion(0.0, 0.0, 0.0)
    q1 = euler_to_quaternion(0.0, 0.0, math.radians(90.0))
    trk.push_attitude(AttitudeSample(host_time_ns=0, q_body_to_ned=tuple(q0)))
    trk.push_attitude(AttitudeSample(host_time_ns=DT_NS, q_body_to_ned=tuple(q1)))
    rng = np.random.default_rng(5)
    # at 50 ms we have yawed 45°: a target straight ahead in body is north-east in NED
    t = trk.update(
        [1], [DT_NS // 2], solutions(np.array([[5.0, 0.0, 0.0]]), rng, angle_std_rad=1e-4)
    )
    ne = np.array([1.0, 1.0, 0.0])
    assert _angle(t[0].position_ned_m, ne) < 1e-3
    # ... and the body output is rotated back with the attitude at the output time
    assert _angle(t[0].position_body_m, np.array([1.0, 0.0, 0.0])) < 1e-3
    (later,) = trk.tracks(DT_NS)
    assert _angle(later.position_body_m, np.array([1.0, -1.0, 0.0])) < 1e-3


def test_valid_ranges_are_fused_with_their_uncertainty() -> None:
    rng = np.random.default_rng(6)
    trk = Tracker(TrackerConfig())
    target = np.array([2.0, -1.0, 0.5])
    out = _run_static(trk, target, rng, 30, angle_std_rad=0.02, range_std_m=0.3, range_valid=True)
    t = out[-1]
    r = float(np.linalg.norm(target))
    assert t.range_valid
    assert abs(t.range_m - r) < 4 * t.range_std_m
    assert t.range_std_m < 0.3 / 2
    assert trk.counters()["fused_position"] == 29


def test_a_spurious_short_range_counts_as_direction_only() -> None:
    rng = np.random.default_rng(7)
    trk = Tracker(TrackerConfig())
    sol = solutions(np.array([[0.2, 0.0, 0.0]]), rng, range_std_m=0.01, range_valid=True)
    (t,) = trk.update([1], [0], sol)
    assert trk.counters()["range_too_short"] == 1
    assert not t.range_valid


def _parallax_run(lateral_m: float, seed: int) -> Track:
    rng = np.random.default_rng(seed)
    trk = Tracker(TrackerConfig())
    target = np.array([8.0, 0.0, 0.0])
    out: list[Track] = []
    for k in range(51):
        t_ns = k * DT_NS
        own = np.array([0.0, 0.5 * lateral_m * math.sin(2 * math.pi * k / 25), 0.0])
        trk.push_position(_own(t_ns, own))
        out += trk.update([1], [t_ns], solutions((target - own)[None, :], rng, angle_std_rad=0.01))
    return out[-1]


def test_own_motion_makes_range_observable() -> None:
    still = [_parallax_run(0.0, s) for s in range(6)]
    moving = [_parallax_run(1.0, s) for s in range(6)]
    assert not any(t.range_valid for t in still)
    assert all(t.range_valid for t in moving)
    err = [abs(t.range_m - 8.0) / 8.0 for t in moving]
    # the neighbour's motion model (accel_noise_m_s2) competes with the 1 m baseline
    assert max(err) < 0.4
    assert float(np.mean(err)) < 0.2
    assert all(abs(t.range_m - 8.0) < 3 * t.range_std_m for t in moving)
    assert np.mean([t.range_std_m for t in moving]) < 0.3 * np.mean([t.range_std_m for t in still])


def test_known_altitude_difference_makes_range_observable() -> None:
    rng = np.random.default_rng(8)
    cfg = TrackerConfig(use_altitude=True, altitude_std_m=0.2)
    trk = Tracker(cfg, neighbour_altitude_m={1: 13.0})
    target = np.array([6.0, 0.0, -3.0])  # 3 m above us
    out: list[Track] = []
    for k in range(31):
        t_ns = k * DT_NS
        trk.push_altitude(AltitudeSample(host_time_ns=t_ns, altitude_m=10.0 + rng.normal(0, 0.05)))
        out = trk.update([1], [t_ns], solutions(target[None, :], rng, angle_std_rad=0.02))
    t = out[-1]
    r = float(np.linalg.norm(target))
    assert t.range_valid
    assert abs(t.range_m - r) < 3 * t.range_std_m
    assert t.range_std_m < 0.2 * r
    assert trk.counters()["fused_altitude"] == 31


def test_altitude_is_used_only_when_enabled_and_known() -> None:
    rng = np.random.default_rng(9)
    for cfg, alts in (
        (TrackerConfig(use_altitude=False), {1: 13.0}),
        (TrackerConfig(use_altitude=True), {2: 13.0}),
    ):
        trk = Tracker(cfg, neighbour_altitude_m=alts)
        trk.push_altitude(AltitudeSample(host_time_ns=0, altitude_m=10.0))
        trk.update([1], [0], solutions(np.array([[6.0, 0.0, -3.0]]), rng))
        assert trk.counters()["fused_altitude"] == 0


def test_neighbour_altitudes_from_config_and_argument_merge() -> None:
    cfg = parse_config({"tracker": {"use_altitude": True, "neighbour_altitude_m": {"1": 5.0}}})
    trk = Tracker(cfg.tracker, neighbour_altitude_m={2: 7.0})
    assert trk._neighbour_alt == {1: 5.0, 2: 7.0}
    with pytest.raises(ValueError, match="finite"):
        Tracker(cfg.tracker, neighbour_altitude_m={3: math.nan})


def test_outliers_are_gated_then_a_jump_restarts_the_track() -> None:
    rng = np.random.default_rng(10)
    cfg = TrackerConfig(reinit_after_gated=3)
    trk = Tracker(cfg)
    a = np.array([5.0, 0.0, 0.0])
    _run_static(trk, a, rng, 20, angle_std_rad=0.01)
    before = trk.tracks(19 * DT_NS)[0]
    b = np.array([0.0, 5.0, 0.0])  # 90° away
    assert trk.update([7], [20 * DT_NS], solutions(b[None, :], rng, angle_std_rad=0.01)) == []
    assert trk.counters()["gated"] == 1
    after = trk.tracks(20 * DT_NS)[0]
    assert after.packets_fused == before.packets_fused
    assert _angle(after.position_ned_m, a) < 0.05
    trk.update([7], [21 * DT_NS], solutions(b[None, :], rng, angle_std_rad=0.01))
    (t,) = trk.update([7], [22 * DT_NS], solutions(b[None, :], rng, angle_std_rad=0.01))
    assert trk.counters()["reinitialised"] == 1
    assert t.packets_fused == 1
    assert _angle(t.position_ned_m, b) < 0.05


def test_coasting_growing_uncertainty_and_timeout() -> None:
    rng = np.random.default_rng(11)
    cfg = TrackerConfig(coast_after_s=0.5, timeout_s=2.0)
    trk = Tracker(cfg)
    _run_static(trk, np.array([3.0, 1.0, 0.0]), rng, 10, angle_std_rad=0.02)
    last_ns = 9 * DT_NS
    seq = [trk.tracks(last_ns + int(dt * NS))[0] for dt in (0.0, 0.3, 0.6, 1.0, 1.9)]
    assert [t.coasting for t in seq] == [False, False, True, True, True]
    # the direction's uncertainty and the covariance's volume grow while coasting (the range
    # spread of an unobserved range stays at its prior)
    assert all(b.angle_std_rad > a.angle_std_rad for a, b in itertools.pairwise(seq))
    dets = [float(np.linalg.det(t.covariance_ned_m2)) for t in seq]
    assert all(b > a for a, b in itertools.pairwise(dets))
    assert all(t.last_update_ns == last_ns for t in seq)
    assert trk.tracks(last_ns + int(2.1 * NS)) == []
    assert trk.counters()["dropped"] == 1
    # a packet after the timeout starts a new track
    (t,) = trk.update([7], [last_ns + 3 * NS], solutions(np.array([[3.0, 1.0, 0.0]]), rng))
    assert t.packets_fused == 1
    assert trk.counters()["created"] == 2


def test_a_silent_track_is_dropped_by_update_too() -> None:
    rng = np.random.default_rng(12)
    trk = Tracker(TrackerConfig(timeout_s=1.0))
    _run_static(trk, np.array([3.0, 0.0, 0.0]), rng, 3)
    (t,) = trk.update([7], [5 * NS], solutions(np.array([[3.0, 0.0, 0.0]]), rng))
    assert t.packets_fused == 1
    assert trk.counters()["dropped"] == 1


def test_out_of_order_packets() -> None:
    rng = np.random.default_rng(13)
    trk = Tracker(TrackerConfig())
    _run_static(trk, np.array([3.0, 0.0, 0.0]), rng, 10)
    # 50 ms late: fused at the state's time; 500 ms late: refused
    assert trk.update([7], [9 * DT_NS - 50_000_000], solutions(np.array([[3.0, 0, 0]]), rng))
    assert trk.update([7], [4 * DT_NS], solutions(np.array([[3.0, 0, 0]]), rng)) == []
    assert trk.counters()["out_of_order"] == 1
    # a batch out of time order is sorted
    s = concat([solutions(np.array([[3.0, 0, 0]]), rng) for _ in range(3)])
    out = trk.update([7, 7, 7], [12 * DT_NS, 10 * DT_NS, 11 * DT_NS], s)
    assert out[0].host_time_ns == 12 * DT_NS
    assert trk.counters()["out_of_order"] == 1


def test_several_neighbours_in_one_batch() -> None:
    rng = np.random.default_rng(14)
    trk = Tracker(TrackerConfig())
    pts = np.array([[3.0, 0, 0], [0, 4.0, 0], [0, 0, 5.0]])
    out: list[Track] = []
    for k in range(5):
        out = trk.update([30, 10, 20], [k * DT_NS] * 3, solutions(pts, rng, angle_std_rad=0.01))
    assert [t.emitter_id for t in out] == [10, 20, 30]
    by_id = {t.emitter_id: t for t in trk.tracks(5 * DT_NS)}
    assert _angle(by_id[30].position_ned_m, pts[0]) < 0.05
    assert _angle(by_id[10].position_ned_m, pts[1]) < 0.05
    assert _angle(by_id[20].position_ned_m, pts[2]) < 0.05


def test_bad_own_samples_are_refused_and_counted() -> None:
    trk = Tracker(TrackerConfig())
    trk.push_attitude(AttitudeSample(host_time_ns=0, q_body_to_ned=(0.0, 0.0, 0.0, 0.0)))
    trk.push_attitude(AttitudeSample(host_time_ns=0, q_body_to_ned=(math.nan, 0.0, 0.0, 1.0)))
    trk.push_position(
        OwnPositionSample(
            host_time_ns=0, position_ned_m=(math.inf, 0, 0), velocity_ned_m_s=(0, 0, 0)
        )
    )
    trk.push_altitude(AltitudeSample(host_time_ns=0, altitude_m=math.nan))
    c = trk.counters()
    assert (c["bad_attitude"], c["bad_position"], c["bad_altitude"]) == (2, 1, 1)
    # identity attitude is assumed: body == NED
    (t,) = trk.update([1], [0], solutions(np.array([[0.0, 3.0, 0.0]]), np.random.default_rng(0)))
    assert _angle(t.position_ned_m, t.position_body_m) < 1e-9


def test_full_direction_noise_option_uses_the_solver_covariance() -> None:
    rng = np.random.default_rng(15)
    trk = Tracker(TrackerConfig(direction_noise="full", angle_noise_floor_rad=0.0))
    sol = solutions(np.array([[4.0, 0.0, 0.0]]), rng, angle_std_rad=0.05)
    # make the covariance anisotropic: the tracker must take it, not the isotropic std
    e = tangent_basis(sol.direction[0])
    c = 16.0 * (0.01**2 * np.outer(e[:, 0], e[:, 0]) + 0.1**2 * np.outer(e[:, 1], e[:, 1]))
    c += 25.0 * np.outer(sol.direction[0], sol.direction[0])
    sol = dataclasses.replace(sol, covariance_m2=c[None, :, :])
    (t,) = trk.update([1], [0], sol)
    assert t.angle_std_rad == pytest.approx(0.1, rel=0.05)


def test_a_moving_neighbour_is_followed() -> None:
    """1 m/s across the line of sight at 5 m (≈ 11°/s) with 3° bearings: tracked, not restarted."""
    rng = np.random.default_rng(16)
    trk = Tracker(TrackerConfig())
    errs: list[float] = []
    for k in range(51):
        t_s = k * 0.1
        p = np.array([5.0, -2.5 + 1.0 * t_s, 0.0])
        (t,) = trk.update([1], [k * DT_NS], solutions(p[None, :], rng, angle_std_rad=0.05))
        if k >= 20:
            errs.append(_angle(t.position_ned_m, p))
    assert trk.counters()["reinitialised"] == 0
    assert trk.counters()["gated"] <= 2
    assert math.degrees(math.sqrt(float(np.mean(np.square(errs))))) < 4.0
