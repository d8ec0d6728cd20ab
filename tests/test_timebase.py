from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from uwb_companion import timebase as tb

u40 = st.integers(min_value=0, max_value=(1 << 40) - 1)
half = st.integers(min_value=-(1 << 39), max_value=(1 << 39) - 1)


def test_tick_constants() -> None:
    assert abs(tb.TICK_S - 15.650040064e-12) < 1e-21
    assert abs(tb.TICK_M - 4.6918e-3) < 1e-6
    assert abs(tb.WRAP_PERIOD_S - 17.2074) < 1e-3


@given(u40, half)
def test_wrap_diff_recovers_any_half_range_difference(a: int, d: int) -> None:
    b = tb.wrap_ticks(a + d)
    assert tb.wrap_diff_ticks(b, a) == d
    assert tb.wrap_diff_ticks(a, b) == (-d if d != -(1 << 39) else -(1 << 39))


def test_wrap_diff_straddling_the_wrap() -> None:
    before = (1 << 40) - 100
    after = 50
    assert tb.wrap_diff_ticks(after, before) == 150
    assert tb.wrap_diff_ticks(before, after) == -150


@given(st.lists(u40, min_size=1, max_size=20), u40)
def test_array_matches_scalar(a: list[int], b: int) -> None:
    arr = tb.wrap_diff_ticks_array(np.array(a, dtype=np.int64), b)
    assert arr.tolist() == [tb.wrap_diff_ticks(x, b) for x in a]


@given(st.floats(min_value=-1e3, max_value=1e3, allow_nan=False))
def test_round_trips(x: float) -> None:
    assert abs(tb.ticks_to_s(tb.s_to_ticks(x)) - x) <= 1e-12 * max(1.0, abs(x))
    assert abs(tb.ticks_to_m(tb.m_to_ticks(x)) - x) <= 1e-12 * max(1.0, abs(x))
