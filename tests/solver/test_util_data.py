"""benchmarks/util_data.py: UTIL TDoA2 rows chained into arrival sets, ground truth, scoring.

The set building is checked on small synthetic tables (no shared data needed); the real-data
check skips with a reason where ``../shared/data/util`` is absent."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import numpy.typing as npt
import pytest

from benchmarks.util_data import (
    ANCHORS,
    FLIGHTS,
    SIGMA_S,
    TAG_ANTENNA_BODY_M,
    UtilDataAbsentError,
    UtilSets,
    absent_reason,
    chain_sets,
    evaluate,
    load_flight,
    truth_at,
)
from uwb_companion.model import Float64Array, Solutions
from uwb_companion.solver.reference import solve_scan_lm
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

C = SPEED_OF_LIGHT_M_S
ROOM_M: Float64Array = np.array(
    [
        [-3.1, -4.0, 0.18],
        [-3.2, 3.8, 2.95],
        [3.7, 3.65, 0.19],
        [4.0, -4.35, 3.18],
        [-3.1, -4.4, 3.02],
        [3.86, -3.85, 0.18],
        [4.1, 3.78, 3.15],
        [-3.13, 3.39, 0.18],
    ]
)
"""Eight anchors placed like UTIL's const3 survey (rounded)."""


def _table(
    pairs: list[tuple[float, int, int]], tag_m: Float64Array
) -> tuple[Float64Array, npt.NDArray[np.int64], npt.NDArray[np.int64], Float64Array]:
    """A tdoa.csv table for rows (t_ms, idA, idB) of a tag at ``tag_m`` (noise-free)."""
    t = np.array([p[0] for p in pairs], dtype=np.float64)
    a = np.array([p[1] for p in pairs], dtype=np.int64)
    b = np.array([p[2] for p in pairs], dtype=np.int64)
    dist = np.linalg.norm(ROOM_M - tag_m[None, :], axis=1)
    d: Float64Array = dist[b] - dist[a]
    return t, a, b, d


def _run(
    start: int, n_pairs: int, t0_ms: float, dt_ms: float = 2.0
) -> list[tuple[float, int, int]]:
    """``n_pairs`` consecutive pairs from anchor ``start``, ``dt_ms`` apart."""
    return [(t0_ms + k * dt_ms, (start + k) % 8, (start + k + 1) % 8) for k in range(n_pairs)]


def test_a_full_run_gives_the_arrivals_of_all_eight_anchors() -> None:
    tag = np.array([0.5, -1.0, 1.2])
    arrivals, time_ms, n = chain_sets(*_table(_run(2, 7, 100.0), tag))
    assert arrivals.shape == (1, 8)
    assert n.tolist() == [8]
    assert time_ms.tolist() == [106.0]
    dist = np.linalg.norm(ROOM_M - tag[None, :], axis=1)
    np.testing.assert_allclose(arrivals[0], (dist - dist[2]) / C, rtol=0.0, atol=1e-15)
    sol = solve_scan_lm(arrivals, ROOM_M, sigma_s=SIGMA_S)
    np.testing.assert_allclose(sol.position_m[0], tag, atol=1e-6)


def test_runs_end_at_a_gap_a_jump_a_foreign_pair_and_seven_pairs() -> None:
    tag = np.array([1.0, 1.0, 1.0])
    rows = (
        _run(0, 4, 0.0)  # 0..4: 5 anchors, kept
        + _run(4, 3, 14.0)  # 8 ms after the last pair: a new run
        + [(21.0, 7, 1)]  # a foreign pair: ends the run (4..7: 4 anchors, dropped)
        + _run(1, 9, 30.0)  # 9 pairs: the first 7 (1..0, 8 anchors), then 2 pairs (dropped)
        + _run(3, 2, 60.0)
        + _run(6, 4, 63.0)  # starts at 6, not 5: a jump ends the 3..5 run (dropped)
    )
    arrivals, time_ms, n = chain_sets(*_table(rows, tag))
    assert n.tolist() == [5, 8, 5]
    assert np.isfinite(arrivals).sum(axis=1).tolist() == [5, 8, 5]
    assert np.isnan(arrivals[0, 5:]).all()
    assert arrivals[2, 6] == 0.0  # the run's first anchor
    assert time_ms[1] == pytest.approx(30.0 + 6.0)
    dist = np.linalg.norm(ROOM_M - tag[None, :], axis=1)
    np.testing.assert_allclose(arrivals[1], (dist - dist[1]) / C, atol=1e-15)


def test_the_gap_limit_is_six_milliseconds() -> None:
    tag = np.array([0.0, 0.0, 1.0])
    on_limit = [(0.0, 0, 1), (6.0, 1, 2), (12.0, 2, 3), (18.0, 3, 4)]
    beyond = [(0.0, 0, 1), (6.0, 1, 2), (12.001, 2, 3), (18.0, 3, 4)]
    assert chain_sets(*_table(on_limit, tag))[2].tolist() == [5]
    assert chain_sets(*_table(beyond, tag))[2].tolist() == []


def test_bad_rows_end_a_run_and_never_raise() -> None:
    t = np.array([0.0, 2.0, math.nan, 4.0, 6.0, 8.0, 10.0, 12.0])
    a = np.array([0, 1, 2, 99, -1, 3, 4, 5], dtype=np.int64)
    b = np.array([1, 2, 3, 100, 0, 4, 5, 6], dtype=np.int64)
    d = np.array([0.1, 0.2, 0.3, 0.4, 0.5, math.inf, 0.7, 0.8])
    arrivals, _, n = chain_sets(t, a, b, d)
    assert arrivals.shape == (0, ANCHORS)
    assert n.size == 0


def test_truth_is_the_antenna_rotated_by_the_attitude() -> None:
    pose_t = np.array([0.0, 10.0])
    xyz = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]])
    s = math.sqrt(0.5)
    q_xyzw = np.array([[0.0, 0.0, 0.0, 1.0], [0.0, 0.0, s, s]])  # identity, then yaw +90°
    ant = np.asarray(TAG_ANTENNA_BODY_M)
    got = truth_at(pose_t, xyz, q_xyzw, np.array([0.0, 10.0, 5.0, -1.0]))
    np.testing.assert_allclose(got[0], xyz[0] + ant, atol=1e-12)
    np.testing.assert_allclose(got[1], xyz[1] + [-ant[1], ant[0], ant[2]], atol=1e-12)
    yaw45 = np.array([[s, -s, 0.0], [s, s, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(got[2], [0.5, 0.0, 1.0] + yaw45 @ ant, atol=1e-12)
    assert np.isnan(got[3]).all()  # before the pose log


def _solutions(position_m: Float64Array, ok: npt.NDArray[np.bool_]) -> Solutions:
    n = position_m.shape[0]
    nan = np.full(n, np.nan)
    return Solutions(
        position_m=position_m,
        covariance_m2=np.tile(np.eye(3), (n, 1, 1)),
        direction=position_m,
        range_m=nan,
        range_std_m=nan,
        angle_std_rad=nan,
        range_valid=np.zeros(n, dtype=bool),
        ok=ok,
        residual_s=nan,
        receivers_used=np.full(n, 8, dtype=np.int64),
    )


def test_evaluate_counts_a_failure_as_an_infinite_error() -> None:
    truth = np.zeros((10, 3))
    sets = UtilSets(
        name="synthetic",
        arrivals_s=np.zeros((10, 8)),
        receivers_m=ROOM_M,
        truth_m=truth,
        n_anchors=np.array([8] * 6 + [5] * 4, dtype=np.int64),
        time_ms=np.arange(10.0),
    )
    offsets = np.arange(10.0)  # set k is k metres off
    ok = np.ones(10, dtype=bool)
    ok[0] = False  # the best one fails

    def fake(arrivals_s: Float64Array, receivers_m: Float64Array, sigma_s: float) -> Solutions:
        assert receivers_m is ROOM_M
        assert sigma_s == SIGMA_S
        pos = np.zeros((arrivals_s.shape[0], 3))
        pos[:, 0] = offsets
        return _solutions(pos, ok)

    r = evaluate(fake, sets)
    assert r["n_all8"] == 6
    assert r["n_ge5"] == 10
    assert r["median_all8_m"] == 3.0  # 1, 2, 3, 4, 5, inf
    assert r["p90_all8_m"] == math.inf
    assert r["median_ge5_m"] == 5.0  # 1..9, inf
    assert r["p90_ge5_m"] == 9.0
    assert r["ok_fraction"] == pytest.approx(0.9)


def test_absent_data_is_a_reason_not_a_crash(tmp_path: Path) -> None:
    reason = absent_reason(tmp_path / "nowhere")
    assert reason is not None
    assert reason.startswith("skipped:")
    with pytest.raises(UtilDataAbsentError, match="skipped:"):
        load_flight(FLIGHTS[0].name, tmp_path / "nowhere")
    with pytest.raises(ValueError, match="unknown UTIL flight"):
        load_flight("no-such-flight", tmp_path)


def test_const3_sets_and_the_reference_median() -> None:
    """On const3 obstacle log 1 the scan + LM reference gets issue 15's figure (0.21 m median on
    the all-8 sets) on a subsample of 240 of them."""
    reason = absent_reason()
    if reason is not None:
        pytest.skip(reason)
    sets = load_flight("const3-obs-log1")
    assert len(sets) > 3000
    assert (sets.n_anchors >= 5).all()
    assert (np.isfinite(sets.arrivals_s).sum(axis=1) == sets.n_anchors).all()
    all8 = np.flatnonzero(sets.n_anchors == 8)
    assert all8.size > 0.7 * len(sets)
    sample = sets.take(all8[:: max(all8.size // 240, 1)][:240])
    r = evaluate(lambda a, rec, s: solve_scan_lm(a, rec, sigma_s=s), sample)
    assert r["ok_fraction"] == 1.0
    assert r["median_all8_m"] <= 0.3
