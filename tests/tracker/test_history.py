"""The own-state histories' sample buffers (``history._Series``): arrays equal to the samples
stacked in time order through appends, replacements, out-of-order inserts and trims, and an
array handed out never changed by a later sample."""

from __future__ import annotations

import math

import numpy as np

from uwb_companion.model import AttitudeSample, OwnPositionSample
from uwb_companion.tracker.history import AttitudeHistory, PositionHistory


def test_series_arrays_follow_every_kind_of_insert_and_keep_handed_out_views() -> None:
    rng = np.random.default_rng(3)
    history_ns = 400_000_000
    hist = PositionHistory(history_ns)
    samples: dict[int, tuple[float, ...]] = {}
    handed: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = []
    t = 0
    for k in range(1500):  # > the first buffer's rows, so it moves several times
        kind = rng.integers(0, 10)
        if kind == 0 and samples:  # replace an existing time
            tk = int(rng.choice(sorted(samples)[-5:]))
        elif kind == 1 and samples:  # out of order, between two samples
            tk = t - int(rng.integers(1, 60_000_000))
        else:
            t += int(rng.integers(1, 30_000_000))
            tk = t
        x, y, z = (float(v) for v in rng.normal(0.0, 10.0, 3))
        p = (x, y, z)
        vel = (float(rng.normal()), math.nan, 2e4)  # the last two refused: taken as zero
        assert hist.push(OwnPositionSample(host_time_ns=tk, position_ned_m=p, velocity_ned_m_s=vel))
        replaced = tk in samples
        samples[tk] = (*p, vel[0], 0.0, 0.0)
        keep = sorted(samples)
        if not replaced:  # the trim: samples older than the horizon, but the one before it
            horizon = keep[-1] - history_ns
            drop = 0
            while drop < len(keep) - 2 and keep[drop + 1] < horizon:
                drop += 1
            keep = keep[drop:]
        samples = {tt: samples[tt] for tt in keep}
        expect = keep
        times, values = hist.arrays()
        assert times.tolist() == expect
        assert values.tolist() == [list(samples[tt]) for tt in expect]
        if k % 50 == 0:
            handed.append((times, values, times.copy(), values.copy()))
    for times, values, t_copy, v_copy in handed:
        assert np.array_equal(times, t_copy)
        assert np.array_equal(values, v_copy)


def test_attitude_push_normalises_like_numpy() -> None:
    rng = np.random.default_rng(5)
    hist = AttitudeHistory(10**12)
    qs = rng.normal(size=(2000, 4)) * rng.choice([1e-3, 1.0, 1e3], size=(2000, 1))
    for k, q in enumerate(qs):
        assert hist.push(AttitudeSample(host_time_ns=k, q_body_to_ned=tuple(q.tolist())))
    _, values = hist.arrays()
    scaled = qs / np.max(np.abs(qs), axis=1, keepdims=True)
    expect = np.array([a / float(np.linalg.norm(a)) for a in scaled])
    assert np.array_equal(values, expect)
    # refused, not raised (fe13dc7 raised numpy's ValueError on the ragged one)
    bad = ((math.nan, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0), ((1.0,), 0, 0, 0))
    for q in bad:
        assert not hist.push(AttitudeSample(host_time_ns=0, q_body_to_ned=q))  # type: ignore[arg-type]


def test_tracker_counts_a_malformed_position_sample_instead_of_raising() -> None:
    from uwb_companion.config import TrackerConfig
    from uwb_companion.tracker import Tracker

    trk = Tracker(TrackerConfig())
    bad = (
        ((1.0, 2.0), (0.0, 0.0, 0.0)),  # five values
        ((1.0, (2.0,), 3.0), (0.0, 0.0, 0.0)),  # ragged (fe13dc7: numpy's ValueError)
        ((math.inf, 0.0, 0.0), (0.0, 0.0, 0.0)),
        ((2e7, 0.0, 0.0), (0.0, 0.0, 0.0)),
    )
    for k, (p, v) in enumerate(bad):
        trk.push_position(OwnPositionSample(host_time_ns=k, position_ned_m=p, velocity_ned_m_s=v))  # type: ignore[arg-type]
    assert trk.counters()["bad_position"] == len(bad)
    trk.push_position(
        OwnPositionSample(
            host_time_ns=9, position_ned_m=(1.0, 2.0, 3.0), velocity_ned_m_s=(math.nan, 2e4, 1.0)
        )
    )
    assert trk.counters()["bad_position"] == len(bad)
