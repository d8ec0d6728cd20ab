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
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from uwb_companion.model import MAX_RECEIVERS, ArrivalSet, Float64Array
from uwb_companion.timebase import TICK_S, WRAP_TICKS

__all__ = ["to_solver_input"]

_HALF: int = WRAP_TICKS // 2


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
    if n == 0:
        empty: Float64Array = np.empty((0, s), dtype=np.float64)
        return empty
    ticks = np.array([a.ticks[:s] for a in sets], dtype=np.int64).reshape(n, s)
    usable = np.array([a.usable_mask for a in sets], dtype=np.int64)
    bits = (usable[:, None] >> np.arange(s, dtype=np.int64)[None, :]) & 1
    ok = bits.astype(bool)
    any_ok = ok.any(axis=1)
    ref = np.argmax(ok, axis=1)  # first usable receiver (0 where none: masked below)
    rows = np.arange(n)
    ref_ticks = ticks[rows, ref]
    d_ticks = (ticks - ref_ticks[:, None] + _HALF) % WRAP_TICKS - _HALF  # int64, exact
    d_off = off[None, :] - off[ref][:, None]
    out: Float64Array = (d_ticks.astype(np.float64) - d_off) * TICK_S
    out[~ok] = np.nan
    out[~any_ok, :] = np.nan
    return out
