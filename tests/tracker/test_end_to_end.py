"""Tracker on simulated flights: real arrival noise, the real solver, honest uncertainty (NEES).

NEES (normalised estimation error squared) of a consistent estimator has the mean of its
degrees of freedom: 2 for the direction (angular, in the plane across the line of sight), 3 for
the relative position. The tracker may be a little conservative (mean below), never
overconfident (mean above, or a heavy tail beyond the χ² 99 % quantile).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import chi2

from uwb_companion.config import ReceiversConfig, SimConfig, TrackerConfig
from uwb_companion.geometry import offsets_from_config, receivers_from_config
from uwb_companion.model import Track
from uwb_companion.timebase import TICK_S
from uwb_companion.tracker import Tracker
from uwb_companion.tracker.mixture import tangent_basis

from .flights import Flight, Sample, angle_between_rad, at_time, fly


def _nees_direction(s: Sample) -> float:
    tr = s.track
    assert tr is not None
    e = tangent_basis(tr.position_ned_m / tr.range_m)
    a = e.T @ tr.covariance_ned_m2 @ e / tr.range_m**2
    y = e.T @ (s.truth_ned_m / np.linalg.norm(s.truth_ned_m))
    return float(y @ np.linalg.solve(a, y))


def _nees_position(s: Sample) -> float:
    tr = s.track
    assert tr is not None
    d = s.truth_ned_m - tr.position_ned_m
    return float(d @ np.linalg.solve(tr.covariance_ned_m2, d))


@pytest.mark.parametrize(
    ("flight", "range_observed"),
    [
        (Flight(p0_ned_m=(6.0, 0.0, 0.0)), False),  # hovering, range unobservable
        (Flight(p0_ned_m=(3.0, 0.0, 0.0), lateral_m=1.0), False),  # too little parallax
        (Flight(p0_ned_m=(5.2, 0.0, -3.0), use_altitude=True), True),  # known altitude
    ],
    ids=["hover-6m", "lateral-3m", "altitude-6m"],
)
def test_nees_is_consistent_on_simulated_flights(flight: Flight, range_observed: bool) -> None:
    """Direction NEES consistent everywhere; position NEES consistent where the range is
    measured, and conservative (the prior's range spread) where it is not."""
    rng = np.random.default_rng(2024)
    nd: list[float] = []
    npos: list[float] = []
    valid: list[bool] = []
    for _ in range(12):
        samples = fly(flight, rng)
        for t in (1.0, 2.0, 5.0):
            s = at_time(samples, t)
            assert s.track is not None
            nd.append(_nees_direction(s))
            npos.append(_nees_position(s))
            valid.append(s.track.range_valid)
    assert 0.5 < float(np.mean(nd)) < 2.6, nd
    assert np.mean(np.array(nd) > chi2.ppf(0.99, 2)) < 0.06
    assert np.mean(np.array(npos) > chi2.ppf(0.99, 3)) < 0.06
    if range_observed:
        assert 0.8 < float(np.mean(npos)) < 3.6, npos
        assert np.mean(valid) > 0.9
    else:
        assert 0.2 < float(np.mean(npos)) < 3.6, npos
        assert np.mean(valid) < 0.1


def test_fused_direction_beats_one_packet() -> None:
    rng = np.random.default_rng(7)
    fused: list[float] = []
    single: list[float] = []
    for _ in range(10):
        samples = fly(Flight(p0_ned_m=(4.0, 3.0, -1.0), duration_s=2.0), rng)
        s = at_time(samples, 2.0)
        assert s.track is not None
        fused.append(angle_between_rad(s.track.direction_body, s.truth_body_m))
        single += [
            angle_between_rad(x.single_direction_body, x.truth_body_m)
            for x in samples
            if x.single_ok
        ]
    rms_f = math.sqrt(float(np.mean(np.square(fused))))
    rms_s = math.sqrt(float(np.mean(np.square(single))))
    assert rms_f < rms_s / 2.0


def test_swarm_packets_through_solver_and_tracker() -> None:
    """The simulator's swarm (its own trajectories, our attitude and position) end to end."""
    from uwb_companion.board import to_solver_input
    from uwb_companion.sim.swarm import Swarm
    from uwb_companion.solver import solve

    rec_cfg = ReceiversConfig()
    rec = receivers_from_config(rec_cfg)
    sim = SimConfig(neighbours=3, motion="hover", own_motion="yaw-sweep", distance_max_m=6.0)
    swarm = Swarm(sim, rec, offsets_ticks=np.zeros(rec.shape[0]), rng=np.random.default_rng(3))
    trk = Tracker(TrackerConfig())
    sigma_s = swarm.noise.sigma_ticks * TICK_S
    errors: list[float] = []
    tracks: list[Track] = []
    for step in range(1, 41):
        now = step * 100_000_000
        for j in range(5):
            t_att = now - 100_000_000 + (j + 1) * 20_000_000
            trk.push_attitude(swarm.own_attitude(t_att))
        trk.push_position(swarm.own_position(now))
        packets = [p for p in swarm.advance(now) if not p.lost]
        if not packets:
            continue
        arr = to_solver_input([p.arrival for p in packets], offsets_from_config(rec_cfg))
        sol = solve(arr, rec, sigma_s=sigma_s)
        trk.update([p.emitter_id for p in packets], [p.time_ns for p in packets], sol)
        if step > 20:
            by_id = {t.emitter_id: t for t in trk.tracks(packets[-1].time_ns)}
            for p in packets:
                tr = by_id.get(p.emitter_id)
                if tr is not None and tr.last_update_ns == p.time_ns:
                    # the track's body direction at the packet's time vs the truth
                    errors.append(angle_between_rad(tr.direction_body, p.position_body_m))
        tracks = trk.tracks(now)
    assert sorted(t.emitter_id for t in tracks) == swarm.neighbour_ids
    assert all(t.packets_fused > 20 for t in tracks)
    rms_deg = math.degrees(math.sqrt(float(np.mean(np.square(errors)))))
    assert rms_deg < 6.0  # measured 2.7°
    assert trk.counters()["reinitialised"] == 0
