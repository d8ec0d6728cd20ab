"""``/mavlink/rx`` and ``/mavlink/tx``: one MAVLink packet as sent or received, with its name.

Stage: pure codec (ros1 encoding: ``string name`` then ``uint8[] data``).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from typing import Final

from uwb_companion.errors import DecodeError
from uwb_companion.io.mcap_wire import MESSAGE_BODY as _MSG_BODY
from uwb_companion.io.mcap_wire import MESSAGE_HEAD
from uwb_companion.io.mcap_wire import OP_MESSAGE as _OP_MESSAGE
from uwb_companion.io.ros1_topics import Ros1Codec, Ros1Field, Ros1Spec
from uwb_companion.io.topics import TOPIC_MAVLINK_TX

__all__ = [
    "MAVLINK_CODEC",
    "decode_mavlink",
    "encode_mavlink",
    "mavlink_record",
    "mavlink_records",
]

_F = Ros1Field

_U32: Final = struct.Struct("<I")

MAVLINK_CODEC: Final = Ros1Codec(
    Ros1Spec(
        topic=TOPIC_MAVLINK_TX,  # and /mavlink/rx
        schema_name="uwb_companion/MavlinkRaw",
        comment=(
            "uwb_companion/MavlinkRaw: one MAVLink packet as sent or received, with its message"
            " name.",
        ),
        fields=(_F(name="name", type="string"), _F(name="data", type="uint8", variable=True)),
    )
)


def encode_mavlink(name: str, data: bytes) -> bytes:
    """``/mavlink/rx|tx`` record: ros1 ``string name`` then ``uint8[] data``."""
    raw = name.encode("utf-8")
    return _U32.pack(len(raw)) + raw + _U32.pack(len(data)) + data


def decode_mavlink(data: bytes) -> tuple[str, bytes]:
    """Inverse of :func:`encode_mavlink`: ``(name, packet bytes)``."""
    try:
        (n,) = _U32.unpack_from(data, 0)
        name = bytes(data[4 : 4 + n]).decode("utf-8")
        (m,) = _U32.unpack_from(data, 4 + n)
    except (struct.error, UnicodeDecodeError) as exc:
        raise DecodeError(f"/mavlink record of {len(data)} bytes is malformed: {exc}") from exc
    body = bytes(data[8 + n : 8 + n + m])
    if len(body) != m:
        raise DecodeError(f"/mavlink record says {m} data bytes but carries {len(body)}")
    return name, body


_CACHE_LIMIT: Final = 1024  # entries of each encoder cache below (then: computed each time)
_MavlinkName = tuple[bytes, int, Callable[..., bytes]]
_MAVLINK_NAMES: dict[str, _MavlinkName] = {}
# A cache of each message name's encoded prefix (u32 length + UTF-8), its record length before
# the packet, and the ``pack`` of the record up to the packet (the Message head, the prefix,
# the packet's u32 length): filled once per name (a few dozen). Not state: the same for every
# caller.


def _mavlink_name(name: str) -> _MavlinkName:
    known = _MAVLINK_NAMES.get(name)
    if known is None:
        raw = name.encode("utf-8")
        prefix = _U32.pack(len(raw)) + raw
        head = struct.Struct(f"{MESSAGE_HEAD.format}{len(prefix)}sI")
        known = (prefix, _MSG_BODY + 8 + len(raw), head.pack)
        if len(_MAVLINK_NAMES) < _CACHE_LIMIT:
            _MAVLINK_NAMES[name] = known
    return known


def mavlink_record(
    name: str, data: bytes, channel_id: int, sequence: int, log_time_ns: int, publish_time_ns: int
) -> bytes:
    """One ``/mavlink/rx|tx`` MCAP Message record (payload: :func:`encode_mavlink`)."""
    prefix, length, pack = _mavlink_name(name)
    n = len(data)
    return (
        pack(_OP_MESSAGE, length + n, channel_id, sequence, log_time_ns, publish_time_ns, prefix, n)
        + data
    )


def mavlink_records(
    packets: Sequence[tuple[str, bytes, str, int]],
    rx_channel_id: int,
    tx_channel_id: int,
    rx_sequence: int,
    tx_sequence: int,
) -> tuple[list[bytes], int, int]:
    """The records of MAVLink packets ``(direction, data, name, host_time_ns)`` in order
    (``rx`` on ``rx_channel_id``, anything else on ``tx_channel_id``; log and publish time
    ``host_time_ns``): those of :func:`mavlink_record` one by one. Returns the records and
    the next rx and tx sequences."""
    records: list[bytes] = []
    append = records.append
    names = _MAVLINK_NAMES
    op = _OP_MESSAGE
    for direction, data, name, t in packets:
        known = names.get(name)
        if known is None:
            known = _mavlink_name(name)
        prefix, length, pack = known
        n = len(data)
        if direction == "rx":
            append(pack(op, length + n, rx_channel_id, rx_sequence, t, t, prefix, n) + data)
            rx_sequence += 1
        else:
            append(pack(op, length + n, tx_channel_id, tx_sequence, t, t, prefix, n) + data)
            tx_sequence += 1
    return records, rx_sequence, tx_sequence
