"""DW1000 time: ticks, the 40-bit wrap, and seconds.

Stage: pure helpers used by the board codec, the assembler, the simulator and the solver input.

- One tick is 1 / (128 × 499.2 MHz) = 15.650040064 ps (≈ 4.6918 mm of radio path).
- RX timestamps are 40-bit counters that wrap every 2^40 ticks ≈ 17.2074 s. A difference of two
  timestamps is taken modulo 2^40 and sign-extended at 2^39, so |a - b| < 2^39 ticks (≈ 8.6 s)
  is always recovered, including across the wrap.
- Integers stay integers as long as possible: subtract the reference in ticks, then convert.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

__all__ = [
    "SPEED_OF_LIGHT_M_S",
    "TICKS_PER_S",
    "TICK_M",
    "TICK_S",
    "WRAP_PERIOD_S",
    "WRAP_TICKS",
    "m_to_ticks",
    "s_to_ticks",
    "ticks_to_m",
    "ticks_to_s",
    "wrap_diff_ticks",
    "wrap_diff_ticks_array",
    "wrap_ticks",
]

TICKS_PER_S: Final = 128 * 499.2e6
"""DW1000 timestamp counter rate, ticks per second (63.8976 GHz)."""
TICK_S: Final = 1.0 / TICKS_PER_S
"""One DW1000 tick, seconds (15.650040064 ps)."""
SPEED_OF_LIGHT_M_S: Final = 299_792_458.0
TICK_M: Final = SPEED_OF_LIGHT_M_S * TICK_S
"""Radio path of one tick, metres (≈ 4.6918 mm)."""
WRAP_TICKS: Final = 1 << 40
"""The RX timestamp counter wraps at 2^40 ticks."""
_HALF_WRAP_TICKS: Final = 1 << 39
WRAP_PERIOD_S: Final = WRAP_TICKS * TICK_S
"""≈ 17.2074 s."""


def wrap_ticks(ticks: int) -> int:
    """Reduce an integer tick count to the 40-bit counter range [0, 2^40)."""
    return ticks % WRAP_TICKS


def wrap_diff_ticks(a_ticks: int, b_ticks: int) -> int:
    """``a - b`` for two 40-bit timestamps: modulo 2^40, sign-extended at 2^39.

    The result lies in [-2^39, 2^39).
    """
    return ((a_ticks - b_ticks + _HALF_WRAP_TICKS) % WRAP_TICKS) - _HALF_WRAP_TICKS


def wrap_diff_ticks_array(
    a_ticks: npt.NDArray[np.int64], b_ticks: npt.NDArray[np.int64] | int
) -> npt.NDArray[np.int64]:
    """Vectorised :func:`wrap_diff_ticks` on int64 arrays (broadcasting)."""
    d: npt.NDArray[np.int64] = (
        np.asarray(a_ticks, dtype=np.int64) - np.asarray(b_ticks, dtype=np.int64) + _HALF_WRAP_TICKS
    ) % WRAP_TICKS - _HALF_WRAP_TICKS
    return d


def ticks_to_s(ticks: float) -> float:
    """Ticks to seconds."""
    return ticks * TICK_S


def s_to_ticks(seconds: float) -> float:
    """Seconds to (fractional) ticks."""
    return seconds * TICKS_PER_S


def ticks_to_m(ticks: float) -> float:
    """Ticks to metres of radio path."""
    return ticks * TICK_M


def m_to_ticks(metres: float) -> float:
    """Metres of radio path to (fractional) ticks."""
    return metres / TICK_M
