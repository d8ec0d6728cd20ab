"""The tracker's vectorised paths (``bank``, batched ``update``, cached ``tracks``) against the
reference maths of ``mixture`` and against one packet per call."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from uwb_companion.config import TrackerConfig
from uwb_companion.geometry import euler_to_quaternion, quaternion_to_matrix
from uwb_companion.model import AttitudeSample, OwnPositionSample, Solutions, Track
from uwb_companion.tracker import Tracker, bank
from uwb_companion.tracker import mixture as mx

from .synth import concat, solutions

_FIELDS = (
    "position_m",
    "covariance_m2",
    "direction",
    "range_m",
    "range_std_m",
    "angle_std_rad",
    "range_valid",
    "ok",
    "residual_s",
    "receivers_used",
)


def _row(sol: Solutions, i: int) -> Solutions:
    return Solutions(**{k: getattr(sol, k)[i : i + 1] for k in _FIELDS})


def _random_mixture(rng: np.random.Generator, k: int) -> mx.Mixture:
    u = rng.normal(size=3)
    u /= np.linalg.norm(u)
    m = mx.init_from_bearing(
        rng.normal(size=3),
        u,
        mx.tangent_basis(u),
        np.eye(2) * 0.01,
        range_min_m=0.5,
        range_max_m=50.0,
        components=k,
        speed_std_m_s=0.5,
        bias_std_m=0.3,
    )
    m.log_w = m.log_w + rng.normal(0.0, 1.0, size=k)
    m.log_w -= np.log(np.sum(np.exp(m.log_w)))
    return m


@pytest.mark.parametrize("seed", range(5))
def test_bank_predict_and_bearing_update_match_mixture(seed: int) -> None:
    rng = np.random.default_rng(seed)
    mixes = [_random_mixture(rng, k) for k in (8, 1, 5)]
    dts = [0.1, 0.0, 0.37]
    owns, us = [], []
    for m in mixes:
        own = rng.normal(size=3)
        mean = np.mean(m.x[:, :3], axis=0) - own
        u = mean / np.linalg.norm(mean) + rng.normal(0.0, 0.05, size=3)
        owns.append(own)
        us.append(u / np.linalg.norm(u))
    R = np.eye(2) * 0.01**2
    # reference: one mixture at a time
    ref = []
    for m, dt, own, u in zip(mixes, dts, owns, us, strict=True):
        r = m.copy()
        mx.predict(r, dt, 0.3, 0.3, 10.0)
        y, H, valid = mx.bearing_model(r, own, u, mx.tangent_basis(u))
        ok, _ = mx.update(r, y, H, R, 13.8, valid)
        ref.append((ok, r))
    counts = np.array([m.x.shape[0] for m in mixes])
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    seg = np.repeat(np.arange(3), counts)
    X, P = bank.predict(
        np.concatenate([m.x for m in mixes]),
        np.concatenate([m.P for m in mixes]),
        np.repeat(dts, counts),
        0.3,
        0.3,
        10.0,
    )
    acc, Xn, Pn, LWn, keep = bank.bearing_update(
        X,
        P,
        np.concatenate([m.log_w for m in mixes]),
        starts,
        seg,
        np.repeat(owns, counts, axis=0),
        np.repeat(us, counts, axis=0),
        np.repeat([mx.tangent_basis(u) for u in us], counts, axis=0),
        np.repeat([R], counts.sum(), axis=0),
        13.8,
    )
    for t, (ok, r) in enumerate(ref):
        a, b = starts[t], starts[t] + counts[t]
        assert bool(acc[t]) == ok
        if ok:
            kp = keep[a:b]
            np.testing.assert_allclose(Xn[a:b][kp], r.x, rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(Pn[a:b][kp], r.P, rtol=1e-7, atol=1e-12)
            lw = LWn[a:b][kp] if np.all(kp) else bank.renormalise(LWn[a:b][kp])
            np.testing.assert_allclose(lw, r.log_w, rtol=1e-9, atol=1e-9)
        else:
            np.testing.assert_allclose(X[a:b], r.x, rtol=1e-12, atol=1e-12)


def test_bank_moments_match_mixture() -> None:
    rng = np.random.default_rng(3)
    mixes = [_random_mixture(rng, k) for k in (8, 3, 1)]
    own = rng.normal(size=(3, 3))
    mo = bank.moments([m.x for m in mixes], [m.P for m in mixes], [m.log_w for m in mixes], own)
    for t, m in enumerate(mixes):
        mean, cov = mx.moments(m)
        rel = mean[:3] - own[t]
        np.testing.assert_allclose(mo.rel[t], rel, rtol=1e-12)
        np.testing.assert_allclose(mo.cov[t], cov[:3, :3], rtol=1e-9, atol=1e-12)
        u = rel / np.linalg.norm(rel)
        np.testing.assert_allclose(mo.u[t], u, rtol=1e-12)
        ang = mx.angle_moments(m, own[t], u)
        np.testing.assert_allclose(mo.ang[t], ang, rtol=1e-9, atol=1e-15)
        ang_std = math.sqrt(max(float(np.linalg.eigvalsh(ang)[-1]), 0.0))
        assert mo.ang_std[t] == pytest.approx(ang_std, rel=1e-9)
        rng_m = float(np.linalg.norm(rel))
        assert mo.rng_std[t] == pytest.approx(mx.range_moments(m, own[t], rng_m), rel=1e-9)


def _scenario(
    seed: int, neighbours: int, packets: int
) -> tuple[list[int], list[int], Solutions, list[AttitudeSample], list[OwnPositionSample]]:
    rng = np.random.default_rng(seed)
    p_ned = [rng.uniform(-12.0, 12.0, size=3) for _ in range(neighbours)]
    ids = [int(i) for i in rng.integers(0, neighbours, size=packets)]
    times = sorted(int(t) for t in rng.integers(0, 4_000_000_000, size=packets))

    def q(t_ns: int) -> np.ndarray:
        t = t_ns * 1e-9
        return euler_to_quaternion(0.05 * math.sin(2 * t), 0.04 * math.cos(3 * t), 0.4 * t)

    def own(t_ns: int) -> np.ndarray:
        return np.array([0.0, 0.5 * math.sin(t_ns * 1e-9 * 2.5), 0.0])

    body = np.array(
        [
            quaternion_to_matrix(q(t)).T @ (p_ned[e] - own(t))
            for e, t in zip(ids, times, strict=True)
        ]
    )
    parts = [
        solutions(body[i : i + 1], rng, angle_std_rad=0.08, range_valid=bool(rng.random() < 0.1))
        for i in range(packets)
    ]
    atts = [
        AttitudeSample(host_time_ns=t, q_body_to_ned=tuple(float(v) for v in q(t)))  # type: ignore[arg-type]
        for t in range(0, 4_100_000_000, 20_000_000)
    ]
    poss = [
        OwnPositionSample(
            host_time_ns=t,
            position_ned_m=(0.0, float(own(t)[1]), 0.0),
            velocity_ned_m_s=(0.0, 0.0, 0.0),
        )
        for t in range(0, 4_100_000_000, 100_000_000)
    ]
    return ids, times, concat(parts), atts, poss


def _same(a: Track, b: Track) -> None:
    assert a.emitter_id == b.emitter_id
    assert a.host_time_ns == b.host_time_ns
    assert a.packets_fused == b.packets_fused
    assert a.range_valid == b.range_valid
    assert a.coasting == b.coasting
    for f in ("position_body_m", "covariance_body_m2", "position_ned_m", "covariance_ned_m2"):
        np.testing.assert_allclose(getattr(a, f), getattr(b, f), rtol=1e-6, atol=1e-9)
    assert a.range_std_m == pytest.approx(b.range_std_m, rel=1e-6)
    assert a.angle_std_rad == pytest.approx(b.angle_std_rad, rel=1e-6)


@pytest.mark.parametrize("use_altitude", [False, True])
def test_one_batch_equals_one_packet_per_call(use_altitude: bool) -> None:
    ids, times, sol, atts, poss = _scenario(5, neighbours=6, packets=240)
    cfg = TrackerConfig(use_altitude=use_altitude)
    alts = {i: 1.0 + i for i in range(6)}
    one, batched = Tracker(cfg, neighbour_altitude_m=alts), Tracker(cfg, neighbour_altitude_m=alts)
    for trk in (one, batched):
        for s in atts:
            trk.push_attitude(s)
        for p in poss:
            trk.push_position(p)
    for i in range(len(ids)):
        one.update([ids[i]], [times[i]], _row(sol, i))
    # the batch in reverse order: update sorts by time
    rev = list(range(len(ids)))[::-1]
    back = Solutions(**{k: getattr(sol, k)[rev] for k in _FIELDS})
    changed = batched.update([ids[i] for i in rev], [times[i] for i in rev], back)
    assert [t.emitter_id for t in changed] == sorted(set(ids))
    assert one.counters() == batched.counters()
    now = times[-1] + 200_000_000
    for a, b in zip(one.tracks(now), batched.tracks(now), strict=True):
        _same(a, b)


def test_tracks_are_cached_per_now_and_recomputed_after_changes() -> None:
    ids, times, sol, atts, _ = _scenario(2, neighbours=3, packets=60)
    trk = Tracker(TrackerConfig())
    for s in atts[:100]:
        trk.push_attitude(s)
    trk.update(ids, times, sol)
    now = times[-1] + 50_000_000
    first = trk.tracks(now)
    again = trk.tracks(now)
    assert all(a is b for a, b in zip(first, again, strict=True))
    later = trk.tracks(now + 1_000_000)
    assert all(a is not b for a, b in zip(first, later, strict=True))
    # a new own-state sample changes the output at the same time
    trk.push_attitude(
        AttitudeSample(host_time_ns=now, q_body_to_ned=(0.0, 0.0, 0.0, 1.0))  # 180° yaw
    )
    rotated = trk.tracks(now)
    for a, b in zip(first, rotated, strict=True):
        assert a is not b
        np.testing.assert_allclose(a.position_ned_m, b.position_ned_m)
        assert not np.allclose(a.position_body_m, b.position_body_m)
    # a new packet changes that track only
    before = trk.tracks(now)
    e = ids[-1]
    trk.update([e], [now], _row(sol, len(ids) - 1))
    after = trk.tracks(now)
    for a, b in zip(before, after, strict=True):
        assert (a is b) == (a.emitter_id != e)


def test_batched_update_returns_tracks_like_single_calls_full_noise() -> None:
    cfg = dataclasses.replace(TrackerConfig(), direction_noise="full")
    ids, times, sol, _, _ = _scenario(7, neighbours=3, packets=50)
    one, batched = Tracker(cfg), Tracker(cfg)
    for i in range(len(ids)):
        one.update([ids[i]], [times[i]], _row(sol, i))
    batched.update(ids, times, sol)
    assert one.counters() == batched.counters()
    now = times[-1]
    for a, b in zip(one.tracks(now), batched.tracks(now), strict=True):
        _same(a, b)


def test_history_lookups_match_scalar_ones_and_follow_new_samples() -> None:
    from uwb_companion.tracker.history import AttitudeHistory, PositionHistory

    rng = np.random.default_rng(4)
    att, pos = AttitudeHistory(2_000_000_000), PositionHistory(2_000_000_000)
    for k in range(40):
        q = euler_to_quaternion(*(float(v) for v in rng.normal(0.0, 1.0, 3)))
        att.push(AttitudeSample(host_time_ns=k * 20_000_000, q_body_to_ned=tuple(q)))
        p = rng.normal(0.0, 1.0, 3)
        pos.push(
            OwnPositionSample(
                host_time_ns=k * 20_000_000,
                position_ned_m=(float(p[0]), float(p[1]), float(p[2])),
                velocity_ned_m_s=(1.0, 0.0, 0.0),
            )
        )
    # some beyond the newest sample (held / extrapolated), which a newer sample changes
    ts = np.sort(rng.integers(-50_000_000, 1_000_000_000, 30))
    before = att.matrices(ts), pos.positions(ts)
    att.push(AttitudeSample(host_time_ns=900_000_000, q_body_to_ned=(0.0, 1.0, 0.0, 0.0)))
    pos.push(
        OwnPositionSample(
            host_time_ns=900_000_000,
            position_ned_m=(50.0, 0.0, 0.0),
            velocity_ned_m_s=(0.0, 0.0, 0.0),
        )
    )
    m, o = att.matrices(ts), pos.positions(ts)
    assert o is not None
    assert before[1] is not None
    late = ts > 780_000_000
    assert np.any(late)
    assert not np.allclose(m[late], before[0][late])
    assert not np.allclose(o[late], before[1][late])
    np.testing.assert_allclose(m[~late], before[0][~late], atol=1e-12)
    for i, t in enumerate(ts.tolist()):
        np.testing.assert_allclose(m[i], quaternion_to_matrix(att.quaternion(t)), atol=1e-12)
        p1 = pos.position(t)
        assert p1 is not None
        np.testing.assert_allclose(o[i], p1, atol=1e-12)
