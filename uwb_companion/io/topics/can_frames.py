"""``/uwb/can``: one CAN frame as received (ros1 encoding: u32 id, u8 flags, u32 length, data).

Stage: pure codec of the recorder and the recording reader. ``log_time`` is the frame's host
receive time; :func:`can_records` builds whole MCAP Message records, :func:`encode_can` is the
per-frame reference they match byte for byte.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from typing import Final

from uwb_companion.errors import DecodeError
from uwb_companion.io.mcap_wire import MESSAGE_BODY as _MSG_BODY
from uwb_companion.io.mcap_wire import MESSAGE_HEAD
from uwb_companion.io.mcap_wire import OP_MESSAGE as _OP_MESSAGE
from uwb_companion.io.ros1_topics import Ros1Codec, Ros1Field, Ros1Spec
from uwb_companion.io.topics import TOPIC_CAN
from uwb_companion.io.topics._rows import payloads as _payloads
from uwb_companion.model import RawCanFrame

__all__ = [
    "CAN_CODEC",
    "FLAG_BRS",
    "FLAG_ERROR",
    "FLAG_EXTENDED",
    "FLAG_FD",
    "FLAG_REMOTE",
    "can_records",
    "decode_can",
    "encode_can",
    "encode_can_frames",
]

_F = Ros1Field

# CAN flag bits of the /uwb/can record.
FLAG_FD: Final = 0x01
FLAG_EXTENDED: Final = 0x02
FLAG_ERROR: Final = 0x04
FLAG_REMOTE: Final = 0x08
FLAG_BRS: Final = 0x10

CAN_CODEC: Final = Ros1Codec(
    Ros1Spec(
        topic=TOPIC_CAN,
        schema_name="uwb_companion/CanFrame",
        comment=(
            "uwb_companion/CanFrame: one CAN frame as received (log_time = host monotonic ns).",
            "flags: 1 = CAN FD, 2 = extended id, 4 = error frame, 8 = remote frame, 16 = bit-rate"
            " switch",
        ),
        fields=(
            _F(name="arbitration_id", type="uint32"),
            _F(name="flags", type="uint8"),
            _F(name="data", type="uint8", variable=True),
        ),
    )
)
_CAN_HEAD: Final = struct.Struct("<" + CAN_CODEC.spec.prefix_format() + "I")  # then the data
_MAX_DATA: Final = 64  # bytes of a CAN FD frame (RawCanFrame checks it)


def encode_can(frame: RawCanFrame) -> bytes:
    """The compact ``/uwb/can`` record: u32 id, u8 flags, u32 length, data (ros1 layout)."""
    flags = (
        (FLAG_FD if frame.is_fd else 0)
        | (FLAG_EXTENDED if frame.is_extended_id else 0)
        | (FLAG_ERROR if frame.is_error_frame else 0)
        | (FLAG_REMOTE if frame.is_remote_frame else 0)
        | (FLAG_BRS if frame.bitrate_switch else 0)
    )
    return _CAN_HEAD.pack(frame.arbitration_id, flags, len(frame.data)) + frame.data


_FLAG_KWARGS: Final = tuple(
    {
        name: True
        for name, bit in (
            ("is_fd", FLAG_FD),
            ("is_extended_id", FLAG_EXTENDED),
            ("is_error_frame", FLAG_ERROR),
            ("is_remote_frame", FLAG_REMOTE),
            ("bitrate_switch", FLAG_BRS),
        )
        if flags & bit
    }
    for flags in range(32)
)
"""The ``RawCanFrame`` flag arguments of each ``/uwb/can`` flags value (bits 0-4)."""


def decode_can(data: bytes, host_time_ns: int) -> RawCanFrame:
    """Inverse of :func:`encode_can`; raises ``DecodeError`` on a malformed record."""
    if len(data) < 9:
        raise DecodeError(f"/uwb/can record of {len(data)} bytes, expected at least 9")
    arb, flags, n = _CAN_HEAD.unpack_from(data)
    if len(data) != 9 + n:
        raise DecodeError(f"/uwb/can record says {n} data bytes but carries {len(data) - 9}")
    payload = data[9:]
    if type(payload) is not bytes:
        payload = bytes(payload)
    try:
        return RawCanFrame(
            arbitration_id=arb,
            data=payload,
            host_time_ns=host_time_ns,
            **_FLAG_KWARGS[flags & 0x1F],
        )
    except ValueError as exc:
        raise DecodeError(f"/uwb/can record: {exc}") from exc


def encode_can_frames(frames: Sequence[RawCanFrame]) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_can(frame))`` of each frame (the same bytes, less overhead)."""
    return _payloads(frames, can_records(frames, 0, 0, 0))


_CAN_RECORD: Final = struct.Struct(MESSAGE_HEAD.format + _CAN_HEAD.format[1:])  # then data
_CAN_PACKS: Final = tuple(
    struct.Struct(f"{_CAN_RECORD.format}{n}s").pack for n in range(_MAX_DATA + 1)
)
"""The whole record's ``pack`` by data length (a CAN FD frame carries at most 64 bytes)."""


def can_records(
    frames: Sequence[RawCanFrame], channel_id: int, sequence: int, publish_time_ns: int
) -> list[bytes]:
    """The MCAP Message records of ``/uwb/can`` frames, sequences from
    ``sequence``; the payload is exactly :func:`encode_can`. One ``struct`` call a frame
    (the data's length picks the format); data that is not ``bytes`` raises (the per-row
    path takes any buffer)."""
    packs = _CAN_PACKS
    op = _OP_MESSAGE
    length = _MSG_BODY + 9
    out: list[bytes] = []
    append = out.append
    for fr in frames:
        data = fr.data
        n = len(data)
        t = fr.host_time_ns
        append(
            packs[n](
                op,
                length + n,
                channel_id,
                sequence,
                t,
                publish_time_ns,
                fr.arbitration_id,
                (FLAG_FD if fr.is_fd else 0)
                | (FLAG_EXTENDED if fr.is_extended_id else 0)
                | (FLAG_ERROR if fr.is_error_frame else 0)
                | (FLAG_REMOTE if fr.is_remote_frame else 0)
                | (FLAG_BRS if fr.bitrate_switch else 0),
                n,
                data,
            )
        )
        sequence += 1
    return out
