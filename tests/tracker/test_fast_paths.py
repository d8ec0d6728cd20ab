"""The tracker's compiled paths (``kernels``, batched ``update``, cached ``tracks``) against the
reference maths of ``mixture`` and against one packet per call."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from uwb_companion.config import TrackerConfig
from uwb_companion.geometry import euler_to_quaternion, quaternion_to_matrix
from uwb_companion.model import AttitudeSample, OwnPositionSample, Solutions, Track
from uwb_companion.tracker import Tracker, warm_up
from uwb_companion.tracker import kernels as kn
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


def _cf(cfg: TrackerConfig | None = None) -> np.ndarray:
    return Tracker(cfg or TrackerConfig())._cf


def _kernel_update(
    m: mx.Mixture, kind: str, own: np.ndarray, z: np.ndarray, R: np.ndarray, gate: float
) -> tuple[int, mx.Mixture]:
    """One kernel update of a copy of ``m``: (component count, 0 if rejected; the mixture)."""
    k = m.x.shape[0]
    x, P, lw = m.x.copy(), m.P.copy(), m.log_w.copy()
    xn, Pn, lwn = np.empty_like(x), np.empty_like(P), np.empty_like(lw)
    keep = np.empty(k, dtype=np.bool_)
    wv, wb, wm = kn._workspace(k)
    if kind == "bearing":
        e = mx.tangent_basis(z)
        nc = kn._bearing_update(x, P, lw, k, own, z, e, R, gate, xn, Pn, lwn, keep, wv, wb, wm)
    else:
        d = 3 if kind == "position" else 1
        nc = kn._linear_update(x, P, lw, k, own, z, R, d, gate, xn, Pn, lwn, keep, wv, wb, wm)
    n = nc if nc > 0 else k
    return nc, mx.Mixture(x=x[:n], P=P[:n], log_w=lw[:n])


def _close(a: mx.Mixture, b: mx.Mixture) -> None:
    np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(a.P, b.P, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(a.log_w, b.log_w, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("seed", range(6))
def test_kernel_predict_and_updates_match_mixture(seed: int) -> None:
    """The compiled per-track maths (equations 1-7) against the reference ``mixture``."""
    rng = np.random.default_rng(seed)
    cfg = TrackerConfig()
    cf = _cf(cfg)
    for k in (8, 1, 5):
        m = _random_mixture(rng, k)
        dt = float(rng.uniform(0.0, 0.5))
        ref = m.copy()
        mx.predict(ref, dt, cfg.accel_noise_m_s2, cfg.altitude_std_m, cfg.altitude_correlation_s)
        got = m.copy()
        if dt > 0:
            kn._predict(got.x, got.P, k, dt, cf, cfg.altitude_std_m)
        _close(got, ref)
        own = rng.normal(size=3)
        mean = np.mean(m.x[:, :3], axis=0) - own
        # bearing: near the mixture's direction (accepted) and far from it (gated)
        for spread in (0.05, 2.0):
            u = mean / np.linalg.norm(mean) + rng.normal(0.0, spread, size=3)
            u /= np.linalg.norm(u)
            R = np.eye(2) * 0.01**2
            r = ref.copy()
            y, H, valid = mx.bearing_model(r, own, u, mx.tangent_basis(u))
            ok, _ = mx.update(r, y, H, R, 13.8, valid)
            nc, g = _kernel_update(ref, "bearing", own, u, R, 13.8)
            assert (nc > 0) == ok
            _close(g, r if ok else ref)
        # position (3-D) and altitude (1-D)
        z3 = mean + rng.normal(0.0, 0.5, size=3)
        c3 = np.diag(rng.uniform(0.1, 2.0, size=3))
        r = ref.copy()
        H = np.zeros((k, 3, mx.STATE_DIM))
        H[:, :, :3] = np.eye(3)
        ok, _ = mx.update(r, z3 - (r.x[:, :3] - own), H, c3, 11.3)
        nc, g = _kernel_update(ref, "position", own, z3, c3, 11.3)
        assert (nc > 0) == ok
        _close(g, r if ok else ref)
        z1 = np.array([mean[2] + rng.normal(0.0, 0.3)])
        r1 = np.array([[0.1**2]])
        r = ref.copy()
        H = np.zeros((k, 1, mx.STATE_DIM))
        H[:, 0, 2] = H[:, 0, 6] = 1.0
        ok, _ = mx.update(r, (z1 - (r.x[:, 2] - own[2] + r.x[:, 6]))[:, None], H, r1, 10.8)
        nc, g = _kernel_update(ref, "altitude", own, z1, r1, 10.8)
        assert (nc > 0) == ok
        _close(g, r if ok else ref)


def test_kernel_moments_match_mixture() -> None:
    rng = np.random.default_rng(3)
    for k in (8, 3, 1):
        m = _random_mixture(rng, k)
        own = rng.normal(size=3)
        rel, cov, u = np.empty(3), np.empty((3, 3)), np.empty(3)
        e, ang, sc = np.empty((3, 2)), np.empty((2, 2)), np.empty(5)
        wv, _, wm = kn._workspace(k)
        kn._moments(
            m.x, m.P, m.log_w, np.full(k, -math.log(k)), k, own, rel, cov, u, e, ang, sc, wv, wm
        )
        mean, full = mx.moments(m)
        np.testing.assert_allclose(rel, mean[:3] - own, rtol=1e-12)
        np.testing.assert_allclose(cov, full[:3, :3], rtol=1e-9, atol=1e-12)
        rng_m = float(np.linalg.norm(rel))
        np.testing.assert_allclose(u, rel / rng_m, rtol=1e-12)
        np.testing.assert_allclose(e, mx.tangent_basis(u), rtol=1e-12)
        ref_ang = mx.angle_moments(m, own, u)
        np.testing.assert_allclose(ang, ref_ang, rtol=1e-9, atol=1e-15)
        ang_std = math.sqrt(max(float(np.linalg.eigvalsh(ref_ang)[-1]), 0.0))
        assert sc[0] == pytest.approx(rng_m, rel=1e-12)
        assert sc[1] == pytest.approx(ang_std, rel=1e-9)
        assert sc[2] == pytest.approx(mx.range_moments(m, own, rng_m), rel=1e-9)
        prior = mx.Mixture(x=m.x, P=m.P, log_w=np.full(k, -math.log(k)))
        prior_rng = float(np.mean(np.linalg.norm(m.x[:, :3] - own, axis=1)))
        assert sc[3] == pytest.approx(prior_rng, rel=1e-12)
        assert sc[4] == pytest.approx(mx.range_moments(prior, own, prior_rng), rel=1e-9)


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


def test_many_neighbours_grow_the_store_and_silent_tracks_free_their_slots() -> None:
    """More neighbours than the store's first size: batched equals one packet per call;
    timed-out tracks are dropped and their slots reused."""
    ids, times, sol, atts, poss = _scenario(11, neighbours=40, packets=400)
    one, batched = Tracker(TrackerConfig()), Tracker(TrackerConfig())
    for trk in (one, batched):
        for s in atts:
            trk.push_attitude(s)
        for p in poss:
            trk.push_position(p)
    for i in range(len(ids)):
        one.update([ids[i]], [times[i]], _row(sol, i))
    batched.update(ids, times, sol)
    assert one.counters() == batched.counters()
    assert batched.counters()["tracks"] == len(set(ids)) > 16
    now = times[-1] + 100_000_000
    for a, b in zip(one.tracks(now), batched.tracks(now), strict=True):
        _same(a, b)
    assert batched.tracks(now + 10_000_000_000) == []
    assert batched.counters()["dropped"] == len(set(ids))
    later = [t + 20_000_000_000 for t in times[:60]]
    changed = batched.update(ids[:60], later, _rows(sol, 0, 60))
    assert [t.emitter_id for t in changed] == sorted(set(ids[:60]))
    assert batched.counters()["tracks"] == len(set(ids[:60]))


def _rows(sol: Solutions, a: int, b: int) -> Solutions:
    return Solutions(**{k: getattr(sol, k)[a:b] for k in _FIELDS})


def test_read_only_and_other_dtypes_give_the_same_tracks() -> None:
    ids, times, sol, _, _ = _scenario(3, neighbours=4, packets=40)
    ref = Tracker(TrackerConfig()).update(ids, times, sol)
    odd = {k: np.array(getattr(sol, k)) for k in _FIELDS}
    odd["receivers_used"] = odd["receivers_used"].astype(np.int32)
    odd["ok"] = odd["ok"].astype(np.int8)
    for arr in odd.values():
        arr.flags.writeable = False
    got = Tracker(TrackerConfig()).update(ids, times, Solutions(**odd))
    assert len(got) == len(ref)
    for a, b in zip(ref, got, strict=True):
        _same(a, b)


def test_a_new_neighbour_whose_rows_are_all_skipped_has_no_track() -> None:
    ids, times, sol, _, _ = _scenario(3, neighbours=2, packets=4)
    bad = dataclasses.replace(sol, ok=np.zeros(len(ids), dtype=bool))
    trk = Tracker(TrackerConfig())
    assert trk.update(ids, times, bad) == []
    assert trk.counters()["tracks"] == 0
    assert trk.counters()["skipped_not_ok"] == len(ids)
    assert trk.tracks(times[-1]) == []
    assert trk.mixture(ids[0]) is None


def test_warm_up_leaves_no_state_and_is_cheap_the_second_time() -> None:
    warm_up()
    warm_up()
    trk = Tracker(TrackerConfig())
    assert trk.counters()["tracks"] == 0


@pytest.mark.parametrize("seed", range(4))
def test_kernel_inverse_range_velocity_and_bound_match_mixture(seed: int) -> None:
    """Equations 8-10 and the lower bound: the kernels against ``mixture``."""
    rng = np.random.default_rng(100 + seed)
    gate = 10.8
    for k in (8, 3, 1):
        m = _random_mixture(rng, k)
        mx.predict(m, 0.3, 0.3, 0.3, 10.0)  # velocity covariance correlated with position
        own = rng.normal(size=3)
        n = np.linalg.norm(m.x[:, :3] - own, axis=1)
        for z in (float(1.0 / np.median(n)) + rng.normal(0.0, 0.2), 40.0):
            r = m.copy()
            y, H = mx.inverse_range_model(r, own, z)
            ok, _ = mx.update(r, y, H, np.array([[1.85**2]]), gate)
            x, P, lw = m.x.copy(), m.P.copy(), m.log_w.copy()
            xn, Pn, lwn = np.empty_like(x), np.empty_like(P), np.empty_like(lw)
            keep = np.empty(k, dtype=np.bool_)
            wv, wb, wm = kn._workspace(k)
            nc = kn._inverse_range_update(
                x, P, lw, k, own, z, 1.85**2, gate, xn, Pn, lwn, keep, wv, wb, wm
            )
            assert (nc > 0) == ok
            got = mx.Mixture(x=x[: nc or k], P=P[: nc or k], log_w=lw[: nc or k])
            _close(got, r if ok else m)
        vel = rng.normal(0.0, 0.3, size=3)
        r = m.copy()
        y, H, R = mx.velocity_model(r, vel, 0.15, math.radians(5.0))
        ok, _ = mx.update(r, y, H, R, 11.3)
        x, P, lw = m.x.copy(), m.P.copy(), m.log_w.copy()
        xn, Pn, lwn = np.empty_like(x), np.empty_like(P), np.empty_like(lw)
        keep = np.empty(k, dtype=np.bool_)
        wv, wb, wm = kn._workspace(k)
        nc = kn._linear_update(x, P, lw, k, own, vel, R, 3, 11.3, xn, Pn, lwn, keep, wv, wb, wm, 3)
        assert (nc > 0) == ok
        _close(mx.Mixture(x=x[: nc or k], P=P[: nc or k], log_w=lw[: nc or k]), r if ok else m)
        # the lower bound of the mixture's ranges
        sd = np.sqrt(
            np.einsum(
                "ki,kij,kj->k",
                (m.x[:, :3] - own) / n[:, None],
                m.P[:, :3, :3],
                (m.x[:, :3] - own) / n[:, None],
            )
        )
        w = np.exp(m.log_w)
        got_b = kn._lower_bound(n, sd, w, k, 0.01, np.empty(k), np.empty(k), 1e9)
        assert got_b == pytest.approx(mx.lower_bound(n, sd, w, 0.01), rel=1e-6)
    # the 1-D inverse-range filter
    rho, var = 1.0, 4.0
    OS = np.zeros((1, kn.O_SIZE))
    IS = np.zeros((1, kn.I_SIZE), dtype=np.int64)
    OS[0, kn.O_RHO], OS[0, kn.O_RHO_VAR] = rho, var
    cf = _cf()
    t = 0
    vz_mean, n_vz = 0.0, 0.0
    prev_rdot = 0.0
    for i in range(30):
        z = 0.2 + float(rng.normal(0.0, 1.85)) if i != 7 else 50.0  # one gross outlier
        vz = float(rng.uniform(1.0, 2.5)) ** 2
        vz_w, vz_mean, n_vz = mx.packet_weight_variance(vz_mean, n_vz, vz, kn.RHO_VZ_MEMORY)
        t += 100_000_000
        # rows 10-19 landed (both drones): a slower walk; row 10's interval still at the flight
        # rate (the larger of the two), row 20's at the flight rate again
        rate = 0.1 if 10 <= i < 20 else float(cf[kn.F_RANGE_RATE])
        speed = float(cf[kn.F_RANGE_RATE]) if i in (10, 20) else rate
        # rows 20-29 carry a known range rate (payloads), closing fast at the end (the drift
        # clamped at the prior's near end); it moves the interval after its packet
        rdot = 0.0 if i < 20 else (float(rng.uniform(-3.0, 3.0)) if i < 27 else -40.0)
        kn._rho_update(OS, IS, 0, t, z, vz, rate, rdot, cf)
        rho, var = mx.rho_filter_update(
            rho,
            var,
            0.1,
            z,
            vz_w,
            speed,
            float(cf[kn.F_GATE1]),
            1.0 / float(cf[kn.F_RMIN]),
            drift_m_s=prev_rdot,
            range_max_m=float(cf[kn.F_RMAX]),
        )
        prev_rdot = rdot
        assert OS[0, kn.O_RHO] == pytest.approx(rho, rel=1e-12)
        assert OS[0, kn.O_RHO_VAR] == pytest.approx(var, rel=1e-12)
        assert kn._rho_bound(OS, IS, 0, t, cf) == pytest.approx(
            mx.rho_lower_bound(
                rho, var, float(cf[kn.F_DIST_Z]), float(cf[kn.F_RMIN]), float(cf[kn.F_RMAX])
            ),
            rel=1e-12,
        )
        # half-way to the next packet: the drift and the walk of that half interval
        r_h, v_h = mx.rho_filter_update(
            rho,
            var,
            0.05,
            1e9,  # gated: the prediction alone
            1.0,
            rate,
            float(cf[kn.F_GATE1]),
            1.0 / float(cf[kn.F_RMIN]),
            drift_m_s=rdot,
            range_max_m=float(cf[kn.F_RMAX]),
        )
        assert kn._rho_bound(OS, IS, 0, t + 50_000_000, cf) == pytest.approx(
            mx.rho_lower_bound(
                r_h, v_h, float(cf[kn.F_DIST_Z]), float(cf[kn.F_RMIN]), float(cf[kn.F_RMAX])
            ),
            rel=1e-12,
        )
    # near and precise (2 ticks at 1 m): the walk's rate at ρ − σ, between the floor and the cap
    OS[0, kn.O_RHO], OS[0, kn.O_RHO_VAR], OS[0, kn.O_RHO_DRIFT] = 1.0, 0.04, 0.0
    rho, var = 1.0, 0.04
    speed = float(cf[kn.F_RANGE_RATE])
    for _ in range(10):
        z = 1.0 + float(rng.normal(0.0, 0.36))
        vz = 0.36**2
        vz_w, vz_mean, n_vz = mx.packet_weight_variance(vz_mean, n_vz, vz, kn.RHO_VZ_MEMORY)
        t += 100_000_000
        kn._rho_update(OS, IS, 0, t, z, vz, speed, 0.0, cf)
        rho, var = mx.rho_filter_update(
            rho, var, 0.1, z, vz_w, speed, float(cf[kn.F_GATE1]), 1.0 / float(cf[kn.F_RMIN])
        )
        assert OS[0, kn.O_RHO] == pytest.approx(rho, rel=1e-12)
        assert OS[0, kn.O_RHO_VAR] == pytest.approx(var, rel=1e-12)
    # the bound of a filter whose ρ ran below 1/range_prior_max_m is not the prior's far end
    OS[0, kn.O_RHO], OS[0, kn.O_RHO_VAR] = -0.3, 0.01
    assert kn._rho_bound(OS, IS, 0, t, cf) < 0.5 * float(cf[kn.F_RMAX])
