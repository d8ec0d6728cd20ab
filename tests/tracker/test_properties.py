"""Hypothesis properties of the tracker: P symmetric PSD, uncertainty grows without updates,
no exception on odd input."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import example, given, settings
from hypothesis import strategies as st

from uwb_companion.config import TrackerConfig
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    Float64Array,
    OwnPositionSample,
    Solutions,
    Track,
)
from uwb_companion.tracker import Tracker

from .synth import solutions

_finite = st.floats(-1e3, 1e3, allow_nan=False)
_odd = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1e300, math.nan, math.inf, -math.inf]),
)


def _check_track(t: Track) -> None:
    for c in (t.covariance_ned_m2, t.covariance_body_m2):
        assert np.all(np.isfinite(c))
        assert np.allclose(c, c.T, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(c).max())))
        ev = np.linalg.eigvalsh(c)
        assert ev.min() >= -1e-9 * max(1.0, float(ev.max()))
    assert np.all(np.isfinite(t.position_ned_m))
    assert np.all(np.isfinite(t.position_body_m))
    assert math.isfinite(t.range_m)
    assert math.isfinite(t.range_std_m)
    assert t.range_std_m >= 0
    assert 0 <= t.angle_std_rad <= math.pi


def _check_state(trk: Tracker) -> None:
    for eid in range(4):  # the emitters of _packet
        mix = trk.mixture(eid)
        if mix is None:
            continue
        P = mix.P
        assert np.all(np.isfinite(P))
        assert np.allclose(P, np.swapaxes(P, 1, 2))
        for p in P:
            ev = np.linalg.eigvalsh(p)
            assert ev.min() >= -1e-9 * max(1.0, float(ev.max()))
        assert math.isclose(float(np.sum(np.exp(mix.log_w))), 1.0, rel_tol=1e-9)


_packet = st.tuples(
    st.integers(0, 3),  # emitter
    st.integers(0, 700_000_000),  # dt ns
    st.tuples(_finite, _finite, _finite),  # position body
    st.floats(1e-4, 1.0),  # angle std
    st.floats(0.01, 30.0),  # range std
    st.booleans(),  # range valid
    st.booleans(),  # ok
    st.tuples(_finite, _finite, _finite),  # own position
    st.tuples(_finite, _finite, _finite, _finite),  # attitude quaternion
)


@settings(max_examples=60)
@given(st.lists(_packet, min_size=1, max_size=40), st.integers(0, 2**32 - 1))
def test_covariances_stay_symmetric_psd(packets: list[tuple], seed: int) -> None:  # type: ignore[type-arg]
    rng = np.random.default_rng(seed)
    trk = Tracker(TrackerConfig(use_altitude=True), neighbour_altitude_m={0: 3.0, 2: -1.0})
    t = 0
    for eid, dt, pos, ang, rstd, valid, ok, own, q in packets:
        t += dt
        trk.push_attitude(AttitudeSample(host_time_ns=t, q_body_to_ned=q))
        trk.push_position(
            OwnPositionSample(host_time_ns=t, position_ned_m=own, velocity_ned_m_s=(0.0, 0, 0))
        )
        trk.push_altitude(AltitudeSample(host_time_ns=t, altitude_m=-own[2]))
        p = np.asarray(pos, dtype=np.float64)
        if np.linalg.norm(p) < 1e-3:
            p = np.array([1.0, 0.0, 0.0])
        sol = solutions(p[None, :], rng, angle_std_rad=ang, range_std_m=rstd, range_valid=valid)
        if not ok:
            sol = _not_ok(sol)
        for tr in trk.update([eid], [t], sol):
            _check_track(tr)
        _check_state(trk)
    for tr in trk.tracks(t + 100_000_000):
        _check_track(tr)


def _not_ok(sol: Solutions) -> Solutions:
    nan3 = np.full((1, 3), np.nan)
    return Solutions(
        position_m=nan3,
        covariance_m2=np.full((1, 3, 3), np.nan),
        direction=nan3,
        range_m=np.full(1, np.nan),
        range_std_m=np.full(1, np.nan),
        angle_std_rad=np.full(1, np.nan),
        range_valid=np.zeros(1, dtype=bool),
        ok=np.zeros(1, dtype=bool),
        residual_s=np.full(1, np.nan),
        receivers_used=np.zeros(1, dtype=np.int64),
    )


@settings(max_examples=60)
@given(
    st.lists(st.tuples(_finite, _finite, _finite), min_size=1, max_size=15),
    st.floats(1e-3, 0.5),
    st.booleans(),
    st.lists(st.integers(1, 400_000_000), min_size=2, max_size=6),
    st.integers(0, 2**32 - 1),
)
# found by hypothesis in a review run: the angular std shrank by 1.3e-6 (relative) over 322 ns
@example(
    points=[(0.0, 97.0, 0.0)] + [(0.0, 0.0, 0.0)] * 4,
    ang=0.03125,
    valid=True,
    gaps_ns=[1, 322],
    seed=0,
)
# found by hypothesis: tracks closing to 1.4 mm / 1.1 mm, inside range_prior_min_m, where
# angle x range shrank by 2.6e-6 and the angle itself by 3.8e-6 (relative) over 1 ns
@example(
    points=[(0.0, 0.0, 97.0)] + [(0.0, 0.0, 0.0)] * 3,
    ang=0.00390625,
    valid=True,
    gaps_ns=[1, 1],
    seed=0,
)
@example(
    points=[(0.0, 0.0, 97.0)] + [(0.0, 0.0, 0.0)] * 3,
    ang=0.001953125,
    valid=True,
    gaps_ns=[1, 1],
    seed=0,
)
def test_uncertainty_grows_without_updates(
    points: list[tuple[float, float, float]],
    ang: float,
    valid: bool,
    gaps_ns: list[int],
    seed: int,
) -> None:
    rng = np.random.default_rng(seed)
    trk = Tracker(TrackerConfig(timeout_s=10.0))
    t = 0
    for pt in points:
        p = np.asarray(pt, dtype=np.float64)
        if np.linalg.norm(p) < 1.0:
            p = p + np.array([2.0, 0.0, 0.0])
        trk.update([5], [t], solutions(p[None, :], rng, angle_std_rad=ang, range_valid=valid))
        t += 100_000_000
    last = t - 100_000_000
    prev: Track | None = None
    for g in np.cumsum(gaps_ns):
        (tr,) = trk.tracks(last + int(g))
        if prev is not None:
            # a prediction only adds uncertainty (F P Fᵀ + Q, det F = 1): the position
            # covariance's volume and the angular std grow. (Its largest axis need not: the
            # spread between range components can shrink a little as their velocities move
            # them together.)
            assert _logdet(tr.covariance_ned_m2) >= _logdet(prev.covariance_ned_m2) - 1e-6
            # The angular std is a cross-range std over the range: when the predicted range
            # grows (a component's velocity carries it outward) the angle may shrink while the
            # cross-range std in metres does not (hypothesis found one such case, pinned above).
            # Only for tracks within the model: a track predicted inside range_prior_min_m
            # (hypothesis: closing to 1.1-1.4 mm, the second example) has a direction that turns
            # by microradians a nanosecond, and the cross-range axes turn with it, so neither
            # the angle (floored range: _MIN_RANGE_M) nor the product need grow there.
            floor = TrackerConfig().range_prior_min_m
            if min(tr.range_m, prev.range_m) >= floor:
                assert tr.angle_std_rad * tr.range_m >= (
                    prev.angle_std_rad * prev.range_m * (1 - 1e-6)
                )
        prev = tr


def _logdet(c: Float64Array) -> float:
    sign, ld = np.linalg.slogdet(c)
    return float(ld) if sign > 0 else -math.inf


_arrays3 = st.lists(_odd, min_size=3, max_size=3)


@settings(max_examples=150)
@given(
    st.lists(
        st.tuples(
            st.integers(0, 0xFFFF),
            st.integers(-(2**62), 2**62),
            _arrays3,
            st.lists(_odd, min_size=9, max_size=9),
            _arrays3,
            _odd,
            _odd,
            _odd,
            st.booleans(),
            st.booleans(),
        ),
        min_size=1,
        max_size=12,
    ),
    st.lists(st.tuples(st.integers(-(2**62), 2**62), st.lists(_odd, min_size=4, max_size=4))),
    st.lists(st.tuples(st.integers(-(2**62), 2**62), _arrays3, _arrays3, _odd)),
)
def test_no_exception_on_odd_input(
    rows: list[tuple],  # type: ignore[type-arg]
    attitudes: list[tuple[int, list[float]]],
    positions: list[tuple[int, list[float], list[float], float]],
) -> None:
    trk = Tracker(TrackerConfig(use_altitude=True), neighbour_altitude_m={1: 2.0})
    for t, q in attitudes:
        trk.push_attitude(AttitudeSample(host_time_ns=t, q_body_to_ned=(q[0], q[1], q[2], q[3])))
    for t, p, v, a in positions:
        trk.push_position(
            OwnPositionSample(
                host_time_ns=t,
                position_ned_m=(p[0], p[1], p[2]),
                velocity_ned_m_s=(v[0], v[1], v[2]),
            )
        )
        trk.push_altitude(AltitudeSample(host_time_ns=t, altitude_m=a))
    n = len(rows)
    sol = Solutions(
        position_m=np.array([r[2] for r in rows], dtype=np.float64),
        covariance_m2=np.array([r[3] for r in rows], dtype=np.float64).reshape(n, 3, 3),
        direction=np.array([r[4] for r in rows], dtype=np.float64),
        range_m=np.array([r[5] for r in rows], dtype=np.float64),
        range_std_m=np.array([r[6] for r in rows], dtype=np.float64),
        angle_std_rad=np.array([r[7] for r in rows], dtype=np.float64),
        range_valid=np.array([r[8] for r in rows], dtype=bool),
        ok=np.array([r[9] for r in rows], dtype=bool),
        residual_s=np.zeros(n),
        receivers_used=np.full(n, 5, dtype=np.int64),
    )
    out = trk.update([r[0] for r in rows], [r[1] for r in rows], sol)
    for tr in out:
        _check_track(tr)
    for tr in trk.tracks(max(r[1] for r in rows)):
        _check_track(tr)
    c = trk.counters()
    assert c["packets"] == n
