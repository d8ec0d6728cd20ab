"""Swarm capacity (the paper's §2.1-2.2 and Table 1) and the DW1000 frame time. Pure.

Swarm size limit (paper §2.2):  ``S ≤ frame_rate / (transmissions · control_frequency)``.

- ``frame_rate`` = 1 / τ_frame at best (back-to-back frames, the "Max" column), or that times
  1/(2e) for pure (non-slotted) ALOHA, whose throughput peaks at 1/(2e) ≈ 18.4 % of the channel
  (the "ALOHA" column). The paper's τ_frame = 137.4 µs gives 7278 and 1338 frames/s.
- Sizes are whole UAVs: rounded down.
- ``transmissions`` per position fix: SDS-TWR 4 per anchor (×4 anchors = 16); SS-TWR with one
  broadcast initial packet = 1 + anchors (5 for 4 anchors, 4 with an altimeter and 3 anchors);
  TDoA and ToA: 1 (the same packet serves every receiver).

Frame time (DW1000 User Manual §9.2, as in ``../shared/notes/findings.md``)::

    T = (PLEN + SFD) · T_pre + 21 · T_phr_sym + (8 L + 48 ⌈8 L / 330⌉) · T_data

with ``T_pre`` = 993.59 ns (PRF 16 MHz) or 1017.63 ns (PRF 64 MHz), the PHR of 21 symbols at
1025.64 ns (its 110 kb/s-like rate at 850 kb/s and 6.8 Mb/s; 8205.13 ns at 110 kb/s), the data
bits at ``T_data`` per bit (128.21 ns at 6.8 Mb/s, 1025.64 ns at 850 kb/s, 8205.13 ns at
110 kb/s), and 48 Reed-Solomon parity bits per block of up to 330 data bits. The SFD length is
8 symbols at 6.8 Mb/s and 850 kb/s, 64 at 110 kb/s (the standard SFDs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

__all__ = [
    "ALOHA_EFFICIENCY",
    "DATA_RATES_KBPS",
    "PAPER_FRAME_S",
    "PREAMBLE_LENGTHS",
    "PRFS_MHZ",
    "CapacityRow",
    "frame_time_s",
    "swarm_size",
    "table1",
]

PAPER_FRAME_S: Final = 137.4e-6
"""τ_frame of the paper (§2.1): 20-byte payload with security, a ranging-friendly setting."""
ALOHA_EFFICIENCY: Final = 1.0 / (2.0 * math.e)
"""Peak throughput of pure ALOHA, as a fraction of the channel's frame rate."""

PRFS_MHZ: Final = (16, 64)
DATA_RATES_KBPS: Final = (110, 850, 6800)
PREAMBLE_LENGTHS: Final = (64, 128, 256, 512, 1024, 1536, 2048, 4096)

_T_PRE_NS: Final = {16: 993.59, 64: 1017.63}
_T_DATA_NS: Final = {110: 8205.13, 850: 1025.64, 6800: 128.21}
_T_PHR_NS: Final = {110: 8205.13, 850: 1025.64, 6800: 1025.64}
_SFD_SYMBOLS: Final = {110: 64, 850: 8, 6800: 8}
_PHR_SYMBOLS: Final = 21
_RS_BLOCK_BITS: Final = 330
_RS_PARITY_BITS: Final = 48


def frame_time_s(
    *,
    payload_bytes: int,
    prf_mhz: int = 64,
    preamble_length: int = 128,
    data_rate_kbps: int = 6800,
) -> float:
    """Air time of one DW1000 frame, seconds.

    ``payload_bytes`` is the whole MAC frame (header, payload, FCS), ≥ 1.
    """
    if prf_mhz not in _T_PRE_NS:
        raise ValueError(f"prf_mhz must be one of {PRFS_MHZ}, got {prf_mhz!r}")
    if data_rate_kbps not in _T_DATA_NS:
        raise ValueError(f"data_rate_kbps must be one of {DATA_RATES_KBPS}, got {data_rate_kbps!r}")
    if preamble_length not in PREAMBLE_LENGTHS:
        raise ValueError(
            f"preamble_length must be one of {PREAMBLE_LENGTHS}, got {preamble_length!r}"
        )
    if not 1 <= payload_bytes <= 1023:
        raise ValueError(f"payload_bytes must be in 1..1023, got {payload_bytes!r}")
    bits = 8 * payload_bytes
    data_bits = bits + _RS_PARITY_BITS * math.ceil(bits / _RS_BLOCK_BITS)
    t_ns = (
        (preamble_length + _SFD_SYMBOLS[data_rate_kbps]) * _T_PRE_NS[prf_mhz]
        + _PHR_SYMBOLS * _T_PHR_NS[data_rate_kbps]
        + data_bits * _T_DATA_NS[data_rate_kbps]
    )
    return t_ns * 1e-9


def swarm_size(
    frame_s: float, transmissions: int, control_frequency_hz: float, *, aloha: bool
) -> int:
    """``floor(frame_rate / (transmissions · control_frequency))`` (paper §2.2)."""
    if not frame_s > 0:
        raise ValueError(f"frame_s must be > 0, got {frame_s!r}")
    if transmissions < 1:
        raise ValueError(f"transmissions must be >= 1, got {transmissions!r}")
    if not control_frequency_hz > 0:
        raise ValueError(f"control_frequency_hz must be > 0, got {control_frequency_hz!r}")
    rate = (1.0 / frame_s) * (ALOHA_EFFICIENCY if aloha else 1.0)
    # a hair of tolerance so an exact integer quotient is not lost to rounding
    return math.floor(rate / (transmissions * control_frequency_hz) + 1e-9)


@dataclass(frozen=True, slots=True, kw_only=True)
class CapacityRow:
    """One line of Table 1."""

    method: str
    anchors: int
    transmissions: int
    aloha: int
    max: int


# (method, anchors, transmissions per position)
_METHODS: Final = (
    ("SDS-TWR", 4, 16),
    ("SS-TWR with initial packet broadcasted", 4, 5),
    ("SS-TWR with initial packet broadcasted and with altimeter", 3, 4),
    ("TDoA", 5, 1),
    ("ToA", 4, 1),
)


def table1(frame_s: float = PAPER_FRAME_S, control_frequency_hz: float = 10.0) -> list[CapacityRow]:
    """The paper's Table 1 for a frame time and control frequency (defaults: the paper's)."""
    return [
        CapacityRow(
            method=name,
            anchors=anchors,
            transmissions=tx,
            aloha=swarm_size(frame_s, tx, control_frequency_hz, aloha=True),
            max=swarm_size(frame_s, tx, control_frequency_hz, aloha=False),
        )
        for name, anchors, tx in _METHODS
    ]
