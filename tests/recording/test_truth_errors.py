"""``truth_errors``: matching by emitter, seq and nearest time; direction and range errors."""

from __future__ import annotations

import math
from typing import Any

import pytest

from uwb_companion.replay import truth_errors


def _sol(e: int, seq: int, t: int, d: list[float], *, ok: bool = True, r: float | None = None,
         valid: bool = False) -> dict[str, Any]:  # fmt: skip
    return {"emitter_id": e, "seq": seq, "host_time_ns": t, "ok": ok, "direction": d,
            "range_m": r, "range_valid": valid}  # fmt: skip


def _truth(e: int, seq: int, t: int, p: list[float]) -> dict[str, Any]:
    return {"emitter_id": e, "seq": seq, "time_ns": t, "position_body_m": p}


def test_matches_and_errors() -> None:
    s = math.sqrt(0.5)
    sols = [
        _sol(1, 5, 1_000, [1.0, 0.0, 0.0], r=11.0, valid=True),  # 0 deg, range +1 m
        _sol(1, 6, 2_000, [s, s, 0.0]),  # 45 deg
        _sol(2, 5, 1_000, [1.0, 0.0, 0.0]),  # no truth for emitter 2
        _sol(1, 7, 3_000, [1.0, 0.0, 0.0], ok=False),  # not ok: not counted
        _sol(1, 8, 4_000, [0.0, 0.0, 0.0]),  # zero direction: not matched
        _sol(1, 9, 5_000_000_000, [1.0, 0.0, 0.0]),  # truth 5 s away: not matched
    ]
    truths = [
        _truth(1, 5, 1_000, [10.0, 0.0, 0.0]),
        _truth(1, 5, 900_000_000, [0.0, 10.0, 0.0]),  # same emitter/seq, farther in time
        _truth(1, 6, 2_000, [10.0, 0.0, 0.0]),
        _truth(1, 8, 4_000, [10.0, 0.0, 0.0]),
        _truth(1, 9, 0, [10.0, 0.0, 0.0]),
    ]
    e = truth_errors(sols, truths)
    assert e is not None
    assert e.solutions == 5
    assert e.matched == 2
    assert e.direction_rms_deg == pytest.approx(math.sqrt((0.0 + 45.0**2) / 2))
    assert e.direction_median_deg == pytest.approx(22.5)
    assert e.range_valid == 1
    assert e.range_rms_m == pytest.approx(1.0)
    assert truth_errors(sols, []) is None
