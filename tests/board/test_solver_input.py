"""to_solver_input: offsets removed, wrap-aware integer differences, NaN where unusable."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.board.strategies import arrival_sets
from uwb_companion.board import to_solver_input
from uwb_companion.model import ArrivalSet
from uwb_companion.timebase import TICK_S, WRAP_TICKS


def _set(ticks: list[int], mask: int, unhealthy: int = 0) -> ArrivalSet:
    return ArrivalSet(
        emitter_id=1,
        seq=0,
        host_time_ns=0,
        rx_mask=mask,
        ticks=tuple(ticks + [0] * (8 - len(ticks))),
        unhealthy_mask=unhealthy,
    )


def test_offsets_are_subtracted_relative_to_the_reference() -> None:
    s = _set([1000, 1010, 990, 1500], 0b1111)
    off = np.array([5.0, 2.0, -1.0, 0.5])
    got = to_solver_input([s], off)
    # value_i = (t_i - t_0) - (off_i - off_0)
    want = np.array([[0.0, 10 - (2 - 5), -10 - (-1 - 5), 500 - (0.5 - 5)]]) * TICK_S
    np.testing.assert_allclose(got, want, rtol=1e-12)


def test_missing_and_unhealthy_are_nan_and_the_reference_moves() -> None:
    s = _set([0, 2000, 2100, 2300, 2400], 0b11110, unhealthy=0b00100)
    got = to_solver_input([s], np.zeros(5))
    assert np.isnan(got[0, 0])  # missing
    assert np.isnan(got[0, 2])  # unhealthy
    np.testing.assert_allclose(got[0, [1, 3, 4]], np.array([0, 300, 400]) * TICK_S)


def test_rows_without_a_usable_receiver_are_all_nan() -> None:
    s = _set([5, 6], 0b11, unhealthy=0b11)
    high = _set([0] * 6 + [7, 8], 0b1100_0000)  # only slots beyond the configured receivers
    got = to_solver_input([s, high], np.zeros(5))
    assert got.shape == (2, 5)
    assert np.isnan(got).all()


def test_empty_input_and_bad_offsets() -> None:
    assert to_solver_input([], np.zeros(4)).shape == (0, 4)
    with pytest.raises(ValueError, match="offsets_ticks"):
        to_solver_input([], np.zeros(9))


def test_a_set_straddling_the_wrap_is_exact() -> None:
    top = WRAP_TICKS - 2
    s = _set([top, 3, top - 7, 1], 0b1111)
    got = to_solver_input([s], [0.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(got[0], np.array([0, 5, -7, 3]) * TICK_S)


@given(arrival_sets(near_wrap=True), st.lists(st.floats(-500, 500), min_size=8, max_size=8))
def test_matches_a_scalar_reference(s: ArrivalSet, offsets: list[float]) -> None:
    got = to_solver_input([s, s], np.array(offsets))
    usable = [i for i in range(8) if s.usable_mask >> i & 1]
    r = usable[0]
    for i in range(8):
        if i in usable:
            d = (s.ticks[i] - s.ticks[r] + WRAP_TICKS // 2) % WRAP_TICKS - WRAP_TICKS // 2
            assert got[0, i] == pytest.approx((d - (offsets[i] - offsets[r])) * TICK_S, abs=1e-18)
        else:
            assert np.isnan(got[0, i])
    np.testing.assert_array_equal(got[0], got[1])


def _reference_row(s: ArrivalSet, offsets: list[float]) -> list[float]:
    """One row by the module docstring's formula, Python ints and floats."""
    n = len(offsets)
    usable = [i for i in range(n) if s.usable_mask >> i & 1]
    if not usable:
        return [float("nan")] * n
    r = usable[0]
    row = []
    for i in range(n):
        d = (s.ticks[i] - s.ticks[r] + WRAP_TICKS // 2) % WRAP_TICKS - WRAP_TICKS // 2
        row.append((d - (offsets[i] - offsets[r])) * TICK_S if i in usable else float("nan"))
    return row


@given(
    st.lists(arrival_sets(near_wrap=True), min_size=1, max_size=30),
    st.lists(st.floats(-500, 500), min_size=1, max_size=8),
)
def test_small_and_large_batches_give_the_reference_bits(
    sets: list[ArrivalSet], offsets: list[float]
) -> None:
    # batches of up to 12 rows take the per-row loop, larger ones numpy: both must give the
    # reference's values exactly (the same float64 operations), whatever the batch
    want = np.array([_reference_row(s, offsets) for s in sets])
    for batch in (sets, sets * (13 // len(sets) + 1)):
        got = to_solver_input(batch, np.array(offsets))
        assert got.shape == (len(batch), len(offsets))
        np.testing.assert_array_equal(got[: len(sets)], want)
