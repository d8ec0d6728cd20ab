"""CAN bus time of the protocol's frames, and the bus load of a packet rate (pure).

Stage: pure helper (no state). Frame durations count every bit on the wire for an 11-bit
identifier, with bit stuffing bounded from above (``worst``: one stuff bit per 4 bits of the
stuffed fields, the bound; otherwise none, the lower bound) and the 3-bit interframe space:

- classic: SOF, id (11), RTR, IDE, r0, DLC (4), data, CRC (15): 34 + 8n stuffed bits; CRC
  delimiter, ACK, ACK delimiter, EOF (7), IFS (3): 13 bits.
- CAN FD with bit-rate switch: nominal phase SOF, id, RRS, IDE, FDF, res, BRS (17 bits,
  stuffed) and CRC delimiter, ACK, ACK delimiter, EOF, IFS (13 bits); data phase ESI, DLC (4),
  data (stuffed), stuff count (4) and CRC-17 (n <= 16) or CRC-21 with a fixed stuff bit every 4.

:func:`packet_bus_s` is the bus time one UWB packet costs the board (its arrival frames plus,
with protocol 2, its payload frames), and :func:`bus_load` the fraction of the bus a rate
takes. The figures in docs/protocol.md come from ``benchmarks/bench_payload.py``.
"""

from __future__ import annotations

import math

from uwb_companion.board import codec

__all__ = [
    "bus_load",
    "can_classic_frame_s",
    "can_fd_frame_s",
    "packet_bus_s",
    "packet_frames",
]


def can_fd_frame_s(
    payload_bytes: int, bitrate: float = 1e6, data_bitrate: float = 5e6, *, worst: bool = True
) -> float:
    """One CAN FD frame with bit-rate switch carrying ``payload_bytes`` (a valid FD length)."""
    crc = 17 if payload_bytes <= 16 else 21
    nominal = 17 + ((17 - 1) // 4 if worst else 0) + 13
    dyn = 1 + 4 + 8 * payload_bytes
    data = dyn + ((dyn - 1) // 4 if worst else 0) + (4 + crc) + math.ceil((4 + crc) / 4)
    return nominal / bitrate + data / data_bitrate


def can_classic_frame_s(payload_bytes: int, bitrate: float = 1e6, *, worst: bool = True) -> float:
    """One classic CAN frame carrying ``payload_bytes`` (0-8)."""
    stuffed = 34 + 8 * payload_bytes
    return (stuffed + ((stuffed - 1) // 4 if worst else 0) + 13) / bitrate


def packet_frames(receivers: int, payload_bytes: int | None, *, fd: bool) -> list[int]:
    """The payload lengths of the frames one packet heard by ``receivers`` costs: the arrival
    frames, then (``payload_bytes`` not None) its ARRIVAL_PAYLOAD frame(s)."""
    if not 1 <= receivers <= 8:
        raise ValueError(f"receivers must be in [1, 8], got {receivers}")
    if fd:
        out = [codec.ARRIVAL_FD_LENGTH]
        if payload_bytes is not None:
            out.append(codec.fd_length(4 + payload_bytes))
        return out
    out = [codec.CLASSIC_LENGTH] * (1 + codec.classic_parts_needed((1 << receivers) - 1))
    if payload_bytes:
        out += [codec.CLASSIC_LENGTH] * -(-payload_bytes // 6)
    return out


def packet_bus_s(
    receivers: int,
    payload_bytes: int | None,
    *,
    fd: bool,
    bitrate: float = 1e6,
    data_bitrate: float = 5e6,
    worst: bool = True,
) -> float:
    """Bus time of one packet's frames (see :func:`packet_frames`)."""
    lengths = packet_frames(receivers, payload_bytes, fd=fd)
    if fd:
        return sum(can_fd_frame_s(n, bitrate, data_bitrate, worst=worst) for n in lengths)
    return sum(can_classic_frame_s(n, bitrate, worst=worst) for n in lengths)


def bus_load(
    packets_per_s: float,
    receivers: int,
    payload_bytes: int | None,
    *,
    fd: bool,
    bitrate: float = 1e6,
    data_bitrate: float = 5e6,
    worst: bool = True,
) -> float:
    """Fraction of the bus ``packets_per_s`` packets take (> 1: the bus cannot carry them)."""
    return packets_per_s * packet_bus_s(
        receivers,
        payload_bytes,
        fd=fd,
        bitrate=bitrate,
        data_bitrate=data_bitrate,
        worst=worst,
    )
