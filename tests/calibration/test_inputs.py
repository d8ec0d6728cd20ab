"""Survey CSV parsing and matching, simulator-truth matching, arrival arrays."""

from __future__ import annotations

import numpy as np
import pytest

from uwb_companion.calibration.inputs import (
    ArrivalArrays,
    SurveyError,
    arrival_arrays,
    match_sim_truth,
    parse_survey_csv,
    survey_positions,
)
from uwb_companion.model import ArrivalSet
from uwb_companion.timebase import WRAP_TICKS


def test_arrival_arrays_are_wrap_aware_and_keep_raw_ticks() -> None:
    a = ArrivalSet(
        emitter_id=7,
        seq=3,
        host_time_ns=123,
        rx_mask=0b10111,
        ticks=(WRAP_TICKS - 10, 5, 20, 0, 40, 0, 0, 0),
    )
    out = arrival_arrays([a], 5)
    np.testing.assert_array_equal(out.ticks[0, [0, 1, 2, 4]], [0.0, 15.0, 30.0, 50.0])
    assert np.isnan(out.ticks[0, 3])
    assert out.emitter_ids.tolist() == [7]
    assert out.seqs.tolist() == [3]
    assert len(arrival_arrays([], 5)) == 0


def test_survey_csv_relative_time_interpolates_and_respects_gaps() -> None:
    text = "# survey\ntime_s,x_m,y_m,z_m\n0,1,0,0\n1,2,0,0\n\n5,2,2,0\n"
    sv = parse_survey_csv(text, "s.csv")
    assert not sv.absolute
    ids = np.zeros(4, dtype=np.int64)
    start = 10_000_000_000
    t = start + np.array([0, 500_000_000, 3_000_000_000, 6_000_000_000], dtype=np.int64)
    p = survey_positions(sv, ids, t, start_ns=start, max_gap_s=2.0)
    np.testing.assert_allclose(p[0], [1, 0, 0])
    np.testing.assert_allclose(p[1], [1.5, 0, 0])
    assert np.all(np.isnan(p[2]))  # inside a 4 s gap
    assert np.all(np.isnan(p[3]))  # after the last row


def test_survey_csv_short_names_host_time_and_emitter_ids() -> None:
    sv = parse_survey_csv("host_time_ns,x,y,z,emitter_id\n100,1,2,3,5\n100,4,5,6,6\n")
    assert sv.absolute
    p = survey_positions(
        sv, np.array([5, 6, 7]), np.array([999, 999, 999], dtype=np.int64), start_ns=0
    )
    np.testing.assert_allclose(p[0], [1, 2, 3])  # single row = static
    np.testing.assert_allclose(p[1], [4, 5, 6])
    assert np.all(np.isnan(p[2]))  # emitter 7 not surveyed


def test_survey_without_emitter_column_needs_one_emitter() -> None:
    sv = parse_survey_csv("time,x,y,z\n0,1,0,0\n")
    with pytest.raises(SurveyError, match="2 emitters"):
        survey_positions(sv, np.array([1, 2]), np.array([0, 0], dtype=np.int64), start_ns=0)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty survey"),
        ("t,x_m,y_m,z_m\n0,1,2,3\n", "lacks time_s"),
        ("time_s,x_m,y_m,z_m,colour\n0,1,2,3,red\n", "unknown column"),
        ("time_s,x_m,y_m,z_m\n0,1,2\n", "data line 2: 3 fields"),
        ("time_s,x_m,y_m,z_m\n0,1,two,3\n", "data line 2"),
        ("time_s,x_m,y_m,z_m\n0,1,nan,3\n", "finite"),
        ("time_s,x_m,y_m,z_m\n", "no data rows"),
    ],
)
def test_survey_csv_errors_are_clear(text: str, match: str) -> None:
    with pytest.raises(SurveyError, match=match):
        parse_survey_csv(text, "bad.csv")


def _arrays(ids: list[int], seqs: list[int], times: list[int]) -> ArrivalArrays:
    n = len(ids)
    return ArrivalArrays(
        ticks=np.zeros((n, 5)),
        emitter_ids=np.array(ids, dtype=np.int64),
        seqs=np.array(seqs, dtype=np.int64),
        host_time_ns=np.array(times, dtype=np.int64),
    )


def test_sim_truth_matching_finds_the_clock_offset_and_skips_lost() -> None:
    # seq wraps at 256: seq 5 appears twice; the truth clock is 7 s behind the host clock
    period = 25_600_000_000
    truth = [
        {"emitter_id": 1, "seq": 5, "time_ns": 1_000_000_000, "position_body_m": [1, 0, 0]},
        {
            "emitter_id": 1,
            "seq": 5,
            "time_ns": 1_000_000_000 + period,
            "position_body_m": [2, 0, 0],
        },
        {"emitter_id": 1, "seq": 6, "time_ns": 1_100_000_000, "position_body_m": [3, 0, 0]},
        {
            "emitter_id": 2,
            "seq": 6,
            "time_ns": 1_100_000_000,
            "position_body_m": [9, 9, 9],
            "lost": True,
        },
    ]
    arrays = _arrays(
        [1, 1, 1, 2],
        [5, 5, 6, 6],
        [8_001_000_000, 8_001_000_000 + period, 8_101_000_000, 8_101_000_000],
    )
    p = match_sim_truth(truth, arrays)
    np.testing.assert_allclose(p[:3, 0], [1, 2, 3])
    assert np.all(np.isnan(p[3]))
