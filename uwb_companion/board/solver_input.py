"""Arrival sets -> the solver's input: seconds per receiver, offsets removed, NaN = unusable.

Stage: pure. Input: :class:`~uwb_companion.model.ArrivalSet` rows (raw 40-bit ticks) and the
per-receiver offsets (ticks, from ``[receivers].offsets_ticks``: reported = true + offset).
Output: ``(N, s)`` float64 seconds, ``s`` = the number of offsets (receivers in the config).

For each row, the reference is its first usable receiver r (in the mask, not unhealthy, index
< s). Receiver i's value is

    (wrap_diff(t_i, t_r) - (offset_i - offset_r)) · TICK_S

with ``wrap_diff`` modulo 2^40 sign-extended at 2^39, computed on integers before converting,
so a set straddling the 40-bit wrap is exact and no precision is lost to the 2^40 magnitude.
The reference is 0; missing and unhealthy receivers are NaN; a row without a usable receiver is
all NaN. Slots at or beyond ``s`` (receivers the board has but the config does not) are ignored.

Cost: a daemon step brings a few sets at low rates and ~50 at 5,000 packets/s; the numpy form
costs ~25 µs plus ~0.4 µs a row (reading the rows' ticks back from their tuples: one flat
``fromiter``), so batches of at most ``_SMALL_BATCH`` rows take a per-row Python loop (~3 µs a
row) of the same float64 operations, in the same order: the same bits.
"""

from __future__ import annotations

from collections.abc import Sequence
from itertools import chain
from math import nan
from operator import attrgetter
from typing import Final

import numpy as np
import numpy.typing as npt

from uwb_companion.model import MAX_RECEIVERS, ArrivalSet, Float64Array
from uwb_companion.timebase import TICK_S, WRAP_TICKS

__all__ = ["to_solver_input"]

_HALF: Final = WRAP_TICKS // 2
_WRAP_MASK: Final = WRAP_TICKS - 1  # x & _WRAP_MASK is x mod 2^40 (two's complement)
_SMALL_BATCH: Final = 12  # rows up to which the Python loop is cheaper than numpy's calls


def _first_usable() -> npt.NDArray[np.intp]:
    """Index of the lowest set bit of each 8-bit mask (0 for 0: such rows are all NaN)."""
    first = np.array([(m & -m).bit_length() - 1 if m else 0 for m in range(256)], dtype=np.intp)
    first.setflags(write=False)
    return first


def _mask_bits() -> npt.NDArray[np.bool_]:
    """``(256, 8)``: bit i of each 8-bit mask."""
    masks = np.arange(256, dtype=np.intp)[:, None]
    bits: npt.NDArray[np.bool_] = ((masks >> np.arange(MAX_RECEIVERS)[None, :]) & 1).astype(bool)
    bits.setflags(write=False)
    return bits


_FIRST_USABLE: Final = _first_usable()  # read-only tables
_MASK_UNUSED: Final = ~_mask_bits()  # (256, 8): receiver i is not in the mask
_MASK_UNUSED.setflags(write=False)
_TICKS: Final = attrgetter("ticks")


def to_solver_input(sets: Sequence[ArrivalSet], offsets_ticks: npt.ArrayLike) -> Float64Array:
    """``(N, s)`` seconds relative to each row's first usable receiver; NaN where unusable.

    Parameters
    ----------
    sets
        N arrival sets.
    offsets_ticks
        ``(s,)`` per-receiver delays, ticks (may be fractional); ``s`` is 1 to 8.
    """
    off = np.asarray(offsets_ticks, dtype=np.float64).reshape(-1)
    s = int(off.shape[0])
    if not 1 <= s <= MAX_RECEIVERS:
        raise ValueError(f"offsets_ticks must have 1 to {MAX_RECEIVERS} entries, got {s}")
    n = len(sets)
    configured = (1 << s) - 1
    if n <= _SMALL_BATCH:
        return _rows(sets, off.tolist(), s, configured)
    usable = np.fromiter(
        [a.rx_mask & ~a.unhealthy_mask & configured for a in sets], dtype=np.intp, count=n
    )
    # every ticks tuple has MAX_RECEIVERS entries: one flat pass (no per-row sequence checks)
    flat = np.fromiter(
        chain.from_iterable(map(_TICKS, sets)), dtype=np.int64, count=n * MAX_RECEIVERS
    )
    ticks = flat.reshape(n, MAX_RECEIVERS)[:, :s]
    ref = _FIRST_USABLE[usable]  # first usable receiver (0 where none: all NaN below)
    d_ticks = ticks - ticks[np.arange(n), ref][:, None]
    d_ticks += _HALF
    d_ticks &= _WRAP_MASK
    d_ticks -= _HALF  # int64, exact
    # d_off[k, i] = off[i] - off[ref[k]]: a row of the (s, s) table per reference
    out: Float64Array = d_ticks.astype(np.float64)
    out -= (off[None, :] - off[:, None])[ref]
    out *= TICK_S
    out[_MASK_UNUSED[usable, :s]] = np.nan
    return out


def _rows(sets: Sequence[ArrivalSet], off: list[float], s: int, configured: int) -> Float64Array:
    """:func:`to_solver_input` row by row (small batches): the same operations on Python ints
    and floats (IEEE float64, as numpy's), so the same values."""
    values: list[float] = []
    extend = values.extend
    for a in sets:
        usable = a.rx_mask & ~a.unhealthy_mask & configured
        if not usable:
            extend([nan] * s)
            continue
        r = (usable & -usable).bit_length() - 1
        ticks = a.ticks
        t_r = ticks[r]
        off_r = off[r]
        extend(
            [
                ((((ticks[i] - t_r + _HALF) & _WRAP_MASK) - _HALF) - (off[i] - off_r)) * TICK_S
                if usable >> i & 1
                else nan
                for i in range(s)
            ]
        )
    out: Float64Array = np.array(values, dtype=np.float64).reshape(len(sets), s)
    return out
