"""MCAP topics, their embedded schemas, and the pure encoders/decoders of our records.

Stage: pure helper of the recorder and the recording reader (no I/O, clocks or threads; the
recorder's writer thread calls these, and tests call them directly).

Topics are fixed (outside tools rely on them) and documented in ``docs/recording.md``:

* The per-packet topics ``/uwb/can``, ``/uwb/arrivals``, ``/uwb/solutions``, ``/uwb/tracks``
  and the byte topics ``/mavlink/rx|tx`` use the compact ``ros1`` binary encoding
  (little-endian, a ``ros1msg`` text schema Foxglove decodes): one ``struct`` call per message
  instead of a dict and JSON float formatting, and half the bytes to compress. ``log_time`` is
  the record's own host time (the frame's receive time, the packet's arrival for arrivals and
  solutions, the track time); ``publish_time`` is the ``now_ns`` of the pipeline step that
  produced (for ``/uwb/can``: consumed) the message, so replay reproduces the live step
  boundaries and, with the same config, byte-identical messages.
* Recordings made before (format 1) carry ``/uwb/arrivals``, ``/uwb/solutions`` and
  ``/uwb/tracks`` as JSON; ``decode_message`` reads both and returns the same dicts (non-finite
  floats as ``None``, as JSON's ``null``), so replay, inspect and export take either.
* Every other topic is JSON with an embedded JSON Schema. Non-finite floats are written as
  ``null`` (strict JSON).
* ``/viz/scene`` is a ``foxglove.SceneUpdate`` (JSON encoding of the well-known schema): our
  receivers, and each neighbour as an ellipsoid of its 1-sigma uncertainty with a label; built
  in ``io/scene.py``.

The record encoders (``can_records``, ``arrival_records``, ``solution_records``,
``track_records``) build whole MCAP Message records (head + payload, one ``struct`` call per
message) for ``McapChunkWriter.add_records``; ``encode_arrival`` and friends are the per-row
reference encoders they must match byte for byte (property-tested).

Units: times are host monotonic integer nanoseconds, positions metres in body FRD unless the
name says ``_ned``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import operator
import struct
import sys
from collections.abc import Callable, Iterable, Mapping, Sequence
from itertools import repeat
from typing import Any, Final, Protocol

import numpy as np
import orjson

from uwb_companion.errors import DecodeError
from uwb_companion.io.mcap_wire import MESSAGE_BODY as _MSG_BODY
from uwb_companion.io.mcap_wire import MESSAGE_HEAD
from uwb_companion.io.mcap_wire import OP_MESSAGE as _OP_MESSAGE
from uwb_companion.io.ros1_topics import Ros1Codec, Ros1Field, Ros1Spec
from uwb_companion.io.scene import SCENE_SCHEMA
from uwb_companion.model import (
    ArrivalSet,
    RawCanFrame,
    Solutions,
    Track,
)

__all__ = [
    "ALL_TOPICS",
    "CHANNELS",
    "MESSAGE_HEAD",
    "TOPIC_ARRIVALS",
    "TOPIC_BOARD",
    "TOPIC_CAN",
    "TOPIC_DIAGNOSTICS",
    "TOPIC_MAVLINK_RX",
    "TOPIC_MAVLINK_TX",
    "TOPIC_SCENE",
    "TOPIC_SOLUTIONS",
    "TOPIC_STEPS",
    "TOPIC_TRACKS",
    "TOPIC_TRUTH",
    "ChannelSpec",
    "StepLike",
    "arrival_records",
    "arrival_to_dict",
    "board_event_to_dict",
    "can_records",
    "decode_arrival",
    "decode_can",
    "decode_mavlink",
    "decode_message",
    "decode_solution",
    "decode_step",
    "decode_track",
    "encode_arrival",
    "encode_arrivals",
    "encode_can",
    "encode_can_frames",
    "encode_json",
    "encode_mavlink",
    "encode_solution",
    "encode_solutions",
    "encode_step",
    "encode_track",
    "encode_tracks",
    "mavlink_record",
    "plain",
    "solution_records",
    "solution_rows",
    "track_records",
    "track_to_dict",
    "truth_to_dict",
]

TOPIC_CAN: Final = "/uwb/can"
TOPIC_BOARD: Final = "/uwb/board"
TOPIC_ARRIVALS: Final = "/uwb/arrivals"
TOPIC_SOLUTIONS: Final = "/uwb/solutions"
TOPIC_TRACKS: Final = "/uwb/tracks"
TOPIC_MAVLINK_RX: Final = "/mavlink/rx"
TOPIC_MAVLINK_TX: Final = "/mavlink/tx"
TOPIC_DIAGNOSTICS: Final = "/diagnostics"
TOPIC_SCENE: Final = "/viz/scene"
TOPIC_TRUTH: Final = "/sim/truth"
TOPIC_STEPS: Final = "/uwb/steps"
"""A pipeline step that consumed no CAN frame but released sets (protocol 2: a set that waited
for its payload): replay runs an empty step at each (``publish_time``), so it stays exact."""

ALL_TOPICS: Final = (
    TOPIC_CAN,
    TOPIC_BOARD,
    TOPIC_ARRIVALS,
    TOPIC_SOLUTIONS,
    TOPIC_TRACKS,
    TOPIC_MAVLINK_RX,
    TOPIC_MAVLINK_TX,
    TOPIC_DIAGNOSTICS,
    TOPIC_SCENE,
    TOPIC_TRUTH,
    TOPIC_STEPS,
)

# CAN flag bits of the /uwb/can record.
FLAG_FD: Final = 0x01
FLAG_EXTENDED: Final = 0x02
FLAG_ERROR: Final = 0x04
FLAG_REMOTE: Final = 0x08
FLAG_BRS: Final = 0x10

_U32 = struct.Struct("<I")


class StepLike(Protocol):
    """What the recorder reads of ``uwb_companion.pipeline.StepOutputs``."""

    @property
    def frames(self) -> Sequence[RawCanFrame]: ...
    @property
    def board_events(self) -> Sequence[Any]: ...
    @property
    def arrival_sets(self) -> Sequence[ArrivalSet]: ...
    @property
    def solved_sets(self) -> Sequence[ArrivalSet]: ...
    @property
    def solutions(self) -> Solutions | None: ...
    @property
    def tracks(self) -> Sequence[Track]: ...


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class ChannelSpec:
    """One MCAP channel: topic, message encoding and its embedded schema."""

    topic: str
    message_encoding: str  # "json" or "ros1"
    schema_name: str
    schema_encoding: str  # "jsonschema" or "ros1msg"
    schema_data: bytes


# --------------------------------------------------------------------------------------------
# Binary topics (ros1 encoding)

_F = Ros1Field

_CAN: Final = Ros1Codec(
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
_CAN_HEAD: Final = struct.Struct("<" + _CAN.spec.prefix_format() + "I")  # then the data

_MAVLINK: Final = Ros1Codec(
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


# --------------------------------------------------------------------------------------------
# JSON topics


def _num(x: float) -> float | None:
    return x if math.isfinite(x) else None


def _floats(a: Any) -> Any:
    """Array-like of floats -> nested lists with ``None`` for non-finite values."""
    arr = np.asarray(a, dtype=np.float64)
    if bool(np.isfinite(arr).all()):
        return arr.tolist()
    obj = arr.astype(object)
    obj[~np.isfinite(arr)] = None
    return obj.tolist()


def plain(value: Any) -> Any:
    """Any record value -> JSON-compatible data (dataclasses, arrays, enums, tuples, NaN)."""
    if value is None or isinstance(value, bool | int | str):
        return value
    if isinstance(value, float):
        return _num(value)
    if isinstance(value, enum.Enum):
        return value.name
    if isinstance(value, np.ndarray):
        if value.dtype.kind == "f":
            return _floats(value)
        return value.tolist()
    if isinstance(value, np.generic):
        return plain(value.item())
    if isinstance(value, bytes | bytearray | memoryview):
        return bytes(value).hex()
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, Mapping):
        return {str(k): plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple | set | frozenset):
        return [plain(v) for v in value]
    return str(value)


_JSON_OPTIONS: Final = orjson.OPT_SERIALIZE_NUMPY


def encode_json(message: Mapping[str, Any]) -> bytes:
    """Compact strict JSON; numpy arrays and scalars allowed, NaN/inf become ``null``.

    orjson (10x the standard library here): the float formatting is the shortest round-trip
    form, deterministic, so a replay writes byte-identical messages.
    """
    return orjson.dumps(message, option=_JSON_OPTIONS)


def arrival_to_dict(a: ArrivalSet) -> dict[str, Any]:
    """``/uwb/arrivals`` message."""
    return {
        "emitter_id": a.emitter_id,
        "seq": a.seq,
        "host_time_ns": a.host_time_ns,
        "rx_mask": a.rx_mask,
        "unhealthy_mask": a.unhealthy_mask,
        "ticks": a.ticks,
        "rx_power_dbm": a.rx_power_dbm,
        "fp_power_dbm": a.fp_power_dbm,
        "board_seq": a.board_seq,
        "payload": None if a.payload is None else a.payload.hex(),
    }


def solution_rows(sets: Sequence[ArrivalSet], sol: Solutions) -> list[dict[str, Any]]:
    """``/uwb/solutions`` messages, one per solved packet (row i of ``sol`` answers ``sets[i]``).

    Values are numpy rows and scalars (``encode_json`` writes them; NaN -> null)."""
    n = min(len(sets), len(sol))
    pos = np.ascontiguousarray(sol.position_m[:n], dtype=np.float64)
    cov = np.ascontiguousarray(sol.covariance_m2[:n], dtype=np.float64)
    direction = np.ascontiguousarray(sol.direction[:n], dtype=np.float64)
    rng = sol.range_m[:n].tolist()
    rstd = sol.range_std_m[:n].tolist()
    astd = sol.angle_std_rad[:n].tolist()
    resid = sol.residual_s[:n].tolist()
    rvalid = sol.range_valid[:n].tolist()
    ok = sol.ok[:n].tolist()
    used = sol.receivers_used[:n].tolist()
    return [
        {
            "emitter_id": sets[i].emitter_id,
            "seq": sets[i].seq,
            "host_time_ns": sets[i].host_time_ns,
            "ok": ok[i],
            "position_m": pos[i],
            "direction": direction[i],
            "range_m": rng[i],
            "range_std_m": rstd[i],
            "range_valid": rvalid[i],
            "angle_std_rad": astd[i],
            "residual_s": resid[i],
            "receivers_used": used[i],
            "covariance_m2": cov[i],
        }
        for i in range(n)
    ]


def _payloads(rows: Sequence[Any], records: Sequence[bytes]) -> list[tuple[int, bytes]]:
    """``(row.host_time_ns, payload)`` of each record (its Message head cut off); rows beyond
    the records (sets without a solution row) are left out."""
    head = MESSAGE_HEAD.size
    return [(x.host_time_ns, r[head:]) for x, r in zip(rows, records, strict=False)]


def encode_can_frames(frames: Sequence[RawCanFrame]) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_can(frame))`` of each frame (the same bytes, less overhead)."""
    return _payloads(frames, can_records(frames, 0, 0, 0))


# --------------------------------------------------------------------------------------------
# MCAP Message records (head + payload), for McapChunkWriter.add_records

_CAN_RECORD: Final = struct.Struct(MESSAGE_HEAD.format + _CAN_HEAD.format[1:])  # then data
_LITTLE: Final = sys.byteorder == "little"  # ndarray.tobytes() is little-endian here


def can_records(
    frames: Sequence[RawCanFrame], channel_id: int, sequence: int, publish_time_ns: int
) -> list[bytes]:
    """The MCAP Message records of ``/uwb/can`` frames, sequences from
    ``sequence``; the payload is exactly :func:`encode_can`."""
    pack = _CAN_RECORD.pack
    out: list[bytes] = []
    for fr in frames:
        data = fr.data
        n = len(data)
        t = fr.host_time_ns
        out.append(
            pack(
                _OP_MESSAGE,
                _MSG_BODY + 9 + n,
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
            )
            + data
        )
        sequence += 1
    return out


_CACHE_LIMIT: Final = 1024  # entries of each encoder cache below (then: computed each time)
_MAVLINK_NAMES: dict[str, tuple[bytes, int]] = {}
# A cache of each message name's encoded prefix (u32 length + UTF-8) and its record length
# before the packet: filled once per name (a few dozen). Not state: the same for every caller.


def mavlink_record(
    name: str, data: bytes, channel_id: int, sequence: int, log_time_ns: int, publish_time_ns: int
) -> bytes:
    """One ``/mavlink/rx|tx`` MCAP Message record (payload: :func:`encode_mavlink`)."""
    known = _MAVLINK_NAMES.get(name)
    if known is None:
        raw = name.encode("utf-8")
        known = (_U32.pack(len(raw)) + raw, _MSG_BODY + 8 + len(raw))
        if len(_MAVLINK_NAMES) < _CACHE_LIMIT:
            _MAVLINK_NAMES[name] = known
    prefix, length = known
    n = len(data)
    return b"".join(
        (
            MESSAGE_HEAD.pack(
                _OP_MESSAGE, length + n, channel_id, sequence, log_time_ns, publish_time_ns
            ),
            prefix,
            _U32.pack(n),
            data,
        )
    )


# ---- /uwb/arrivals

_ARRIVALS: Final = Ros1Codec(
    Ros1Spec(
        topic=TOPIC_ARRIVALS,
        schema_name="uwb_companion/ArrivalSet",
        comment=(
            "uwb_companion/ArrivalSet: the receive timestamps of one UWB packet (log_time ="
            " host_time_ns).",
            "ticks: raw 40-bit RX timestamps per receiver, 0 = none. Powers in dBm, NaN = unknown.",
            "present: bit 0 rx_power_dbm, bit 1 fp_power_dbm, bit 2 board_seq, bit 3 payload"
            " carried",
            "(else null). payload: the UWB packet's payload (protocol 2's ARRIVAL_PAYLOAD), raw"
            " bytes.",
        ),
        fields=(
            _F(name="emitter_id", type="uint16"),
            _F(name="seq", type="uint8"),
            _F(name="host_time_ns", type="int64"),
            _F(name="rx_mask", type="uint8"),
            _F(name="unhealthy_mask", type="uint8"),
            _F(name="present", type="uint8"),
            _F(name="board_seq", type="uint32", present_bit=2),
            _F(name="ticks", type="uint64", shape=(8,)),
            _F(name="rx_power_dbm", type="float64", variable=True, present_bit=0),
            _F(name="fp_power_dbm", type="float64", variable=True, present_bit=1),
            # format 3 (protocol 2): the records of format 2 end after fp_power_dbm
            _F(name="payload", type="uint8", variable=True, present_bit=3, since_format=3),
        ),
        keys=(
            "emitter_id",
            "seq",
            "host_time_ns",
            "rx_mask",
            "unhealthy_mask",
            "ticks",
            "rx_power_dbm",
            "fp_power_dbm",
            "board_seq",
            "payload",
        ),
    )
)
_arrival_structs: Final = _ARRIVALS.structs
_encode_arrival: Final = _ARRIVALS.encode
"""``(record, payload)`` structs per (len(rx_power_dbm), len(fp_power_dbm), len(payload)); in
practice a few shapes: 8 and 8 powers or none, no payload or 16 / 18 bytes."""


def encode_arrival(a: ArrivalSet) -> bytes:
    """The ``/uwb/arrivals`` payload of one arrival set (the per-row reference encoder)."""
    return _encode_arrival(
        a.emitter_id,
        a.seq,
        a.host_time_ns,
        a.rx_mask,
        a.unhealthy_mask,
        a.board_seq,
        a.ticks,
        a.rx_power_dbm,
        a.fp_power_dbm,
        a.payload,
    )


def _publish_times(publish_time_ns: int | Sequence[int]) -> Iterable[int]:
    """One publish time for every row (an endless repeat), or one per row."""
    if isinstance(publish_time_ns, int | np.integer):
        return repeat(int(publish_time_ns))
    return publish_time_ns


def arrival_records(
    sets: Sequence[ArrivalSet],
    channel_id: int,
    sequence: int,
    publish_time_ns: int | Sequence[int],
) -> list[bytes]:
    """The MCAP Message records of arrival sets; payloads as
    :func:`encode_arrival`. ``publish_time_ns``: one for all, or one per set."""
    out: list[bytes] = []
    structs = _arrival_structs
    full = structs(8, 8, 0)[0]  # the FD board's: every power carried
    for a, pub in zip(sets, _publish_times(publish_time_ns), strict=False):
        rx = a.rx_power_dbm
        fp = a.fp_power_dbm
        bs = a.board_seq
        present = 0 if bs is None else 4
        if rx is None:
            rx = ()
        else:
            present |= 1
        if fp is None:
            fp = ()
        else:
            present |= 2
        pay = a.payload
        if pay is None:
            pay = b""
        else:
            present |= 8
        nrx = len(rx)
        nfp = len(fp)
        npay = len(pay)
        rec_struct = full if nrx == 8 and nfp == 8 and not npay else structs(nrx, nfp, npay)[0]
        t = a.host_time_ns
        out.append(
            rec_struct.pack(
                _OP_MESSAGE,
                rec_struct.size - 9,
                channel_id,
                sequence,
                t,
                pub,
                a.emitter_id,
                a.seq,
                t,
                a.rx_mask,
                a.unhealthy_mask,
                present,
                0 if bs is None else bs,
                *a.ticks,
                nrx,
                *rx,
                nfp,
                *fp,
                npay,
                pay,
            )
        )
        sequence += 1
    return out


def encode_arrivals(sets: Sequence[ArrivalSet]) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_arrival(a))`` of each arrival set."""
    return _payloads(sets, arrival_records(sets, 0, 0, 0))


def decode_arrival(data: bytes) -> dict[str, Any]:
    """A ``/uwb/arrivals`` payload -> the message as a dict (keys as :func:`arrival_to_dict`,
    non-finite powers ``None``, the payload in hex or ``None``); raises ``DecodeError`` if
    malformed. Records of recordings before protocol 2 end after ``fp_power_dbm`` (no payload
    field): they decode with ``payload`` ``None``."""
    return _ARRIVALS.decode(data)


# ---- /uwb/solutions

_SOLUTIONS: Final = Ros1Codec(
    Ros1Spec(
        topic=TOPIC_SOLUTIONS,
        schema_name="uwb_companion/Solution",
        comment=(
            "uwb_companion/Solution: the solver's answer for one packet (log_time = host_time_ns).",
            "Body FRD, metres; NaN where undefined. covariance_m2: 3x3, row-major.",
        ),
        fields=(
            _F(name="emitter_id", type="uint16"),
            _F(name="seq", type="uint8"),
            _F(name="host_time_ns", type="int64"),
            _F(name="ok", type="bool"),
            _F(name="range_valid", type="bool"),
            _F(name="receivers_used", type="int32"),
            _F(name="position_m", type="float64", shape=(3,)),
            _F(name="direction", type="float64", shape=(3,)),
            _F(name="range_m", type="float64"),
            _F(name="range_std_m", type="float64"),
            _F(name="angle_std_rad", type="float64"),
            _F(name="residual_s", type="float64"),
            _F(name="covariance_m2", type="float64", shape=(3, 3)),
        ),
        keys=(
            "emitter_id",
            "seq",
            "host_time_ns",
            "ok",
            "position_m",
            "direction",
            "range_m",
            "range_std_m",
            "range_valid",
            "angle_std_rad",
            "residual_s",
            "receivers_used",
            "covariance_m2",
        ),
    )
)
_SOLUTION_RECORD_HEAD: Final = _SOLUTIONS.record_head()  # the scalars before position_m
_SOLUTION_FLOATS: Final = 19  # position_m .. covariance_m2: one float64 block per row
_SOLUTION_PAYLOAD: Final = _SOLUTIONS.head
_encode_solution: Final = _SOLUTIONS.encode
_F64_LE: Final = np.dtype("<f8")
if _SOLUTION_PAYLOAD.size != _SOLUTION_RECORD_HEAD.size - MESSAGE_HEAD.size + 8 * _SOLUTION_FLOATS:
    raise ImportError("schemas: /uwb/solutions' float block is not the spec's")


def encode_solution(a: ArrivalSet, sol: Solutions, i: int) -> bytes:
    """The ``/uwb/solutions`` payload of row ``i`` of ``sol`` (answering ``a``): the per-row
    reference encoder."""
    return _encode_solution(
        a.emitter_id,
        a.seq,
        a.host_time_ns,
        sol.ok[i],
        sol.range_valid[i],
        int(sol.receivers_used[i]),
        sol.position_m[i],
        sol.direction[i],
        sol.range_m[i],
        sol.range_std_m[i],
        sol.angle_std_rad[i],
        sol.residual_s[i],
        sol.covariance_m2[i],
    )


def solution_records(
    sets: Sequence[ArrivalSet],
    sol: Solutions,
    channel_id: int,
    sequence: int,
    publish_time_ns: int | Sequence[int],
) -> list[bytes]:
    """The MCAP Message records of the solved packets (row i of ``sol`` answers
    ``sets[i]``); payloads as :func:`encode_solution`. ``publish_time_ns``: one for all, or
    one per row. The floats of all rows are laid out by one numpy call; each record is one
    ``struct`` call plus its row of floats."""
    n = min(len(sets), len(sol))
    if n == 0:
        return []
    floats = np.concatenate(
        (
            sol.position_m[:n],
            sol.direction[:n],
            sol.range_m[:n, None],
            sol.range_std_m[:n, None],
            sol.angle_std_rad[:n, None],
            sol.residual_s[:n, None],
            sol.covariance_m2[:n].reshape(n, 9),
        ),
        axis=1,
        dtype=_F64_LE,
    )
    if floats.shape != (n, _SOLUTION_FLOATS):
        raise ValueError(f"solution rows of {floats.shape[1]} floats, expected {_SOLUTION_FLOATS}")
    block = floats.tobytes()
    pack = _SOLUTION_RECORD_HEAD.pack
    length = _MSG_BODY + _SOLUTION_PAYLOAD.size
    width = 8 * _SOLUTION_FLOATS
    out: list[bytes] = []
    o = 0
    for a, ok, valid, used, pub in zip(
        sets[:n] if len(sets) != n else sets,
        sol.ok[:n].tolist(),
        sol.range_valid[:n].tolist(),
        sol.receivers_used[:n].tolist(),
        _publish_times(publish_time_ns),
        strict=False,  # the publish times may be an endless repeat
    ):
        t = a.host_time_ns
        out.append(
            pack(
                _OP_MESSAGE,
                length,
                channel_id,
                sequence,
                t,
                pub,
                a.emitter_id,
                a.seq,
                t,
                ok,
                valid,
                used,
            )
            + block[o : o + width]
        )
        o += width
        sequence += 1
    return out


def encode_solutions(sets: Sequence[ArrivalSet], sol: Solutions) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_solution(sets[i], sol, i))`` of each solved packet."""
    return _payloads(sets, solution_records(sets, sol, 0, 0, 0))


def decode_solution(data: bytes) -> dict[str, Any]:
    """A ``/uwb/solutions`` payload -> the message as a dict (keys as :func:`solution_rows`,
    non-finite values ``None``); raises ``DecodeError`` if malformed."""
    return _SOLUTIONS.decode(data)


# ---- /uwb/tracks

_TRACKS: Final = Ros1Codec(
    Ros1Spec(
        topic=TOPIC_TRACKS,
        schema_name="uwb_companion/Track",
        comment=(
            "uwb_companion/Track: the fused estimate of one neighbour (log_time = host_time_ns).",
            "Positions in metres (body FRD, and relative local NED); covariances 3x3, row-major,"
            " m^2.",
            "NaN where undefined.",
        ),
        fields=(
            _F(name="emitter_id", type="uint16"),
            _F(name="host_time_ns", type="int64"),
            _F(name="last_update_ns", type="int64"),
            _F(name="range_valid", type="bool"),
            _F(name="coasting", type="bool"),
            _F(name="packets_fused", type="uint32"),
            _F(name="receivers_used", type="uint32"),
            _F(name="range_m", type="float64"),
            _F(name="range_std_m", type="float64"),
            _F(name="angle_std_rad", type="float64"),
            _F(name="position_body_m", type="float64", shape=(3,)),
            _F(name="covariance_body_m2", type="float64", shape=(3, 3)),
            _F(name="position_ned_m", type="float64", shape=(3,)),
            _F(name="covariance_ned_m2", type="float64", shape=(3, 3)),
        ),
        keys=(
            "emitter_id",
            "host_time_ns",
            "position_body_m",
            "covariance_body_m2",
            "position_ned_m",
            "covariance_ned_m2",
            "range_m",
            "range_std_m",
            "angle_std_rad",
            "range_valid",
            "coasting",
            "packets_fused",
            "receivers_used",
            "last_update_ns",
        ),
    )
)
_track_fields: Final = operator.attrgetter(*_TRACKS.params)  # a Track's fields, in wire order
_TRACK_RECORD_HEAD: Final = _TRACKS.record_head()  # the scalars before position_body_m
_TRACK_PAYLOAD: Final = _TRACKS.head
_encode_track: Final = _TRACKS.encode
_TRACK_ARRAYS: Final = struct.Struct("<24d")  # the 4 arrays, when not float64 ndarrays
_F64: Final = np.dtype(np.float64)
if _TRACK_PAYLOAD.size != _TRACK_RECORD_HEAD.size - MESSAGE_HEAD.size + _TRACK_ARRAYS.size:
    raise ImportError("schemas: /uwb/tracks' arrays are not the spec's")


def _track_arrays(t: Track) -> list[float]:
    f64 = np.float64
    return [
        *np.asarray(t.position_body_m, dtype=f64).reshape(3).tolist(),
        *np.asarray(t.covariance_body_m2, dtype=f64).reshape(9).tolist(),
        *np.asarray(t.position_ned_m, dtype=f64).reshape(3).tolist(),
        *np.asarray(t.covariance_ned_m2, dtype=f64).reshape(9).tolist(),
    ]


def encode_track(t: Track) -> bytes:
    """The ``/uwb/tracks`` payload of one track (the per-row reference encoder)."""
    return _encode_track(*_track_fields(t))


def track_records(
    tracks: Sequence[Track],
    channel_id: int,
    sequence: int,
    publish_time_ns: int | Sequence[int],
) -> list[bytes]:
    """The MCAP Message records of track updates; payloads as
    :func:`encode_track`. float64 arrays of the right sizes are copied with ``tobytes`` (C
    order, as ``tolist``; the record length checks the last one); anything else goes through
    the reference conversion. ``publish_time_ns``: one for all, or one per track."""
    pack = _TRACK_RECORD_HEAD.pack
    size = MESSAGE_HEAD.size + _TRACK_PAYLOAD.size
    length = _MSG_BODY + _TRACK_PAYLOAD.size
    f64 = _F64
    out: list[bytes] = []
    for t, pub in zip(tracks, _publish_times(publish_time_ns), strict=False):
        h = t.host_time_ns
        head = pack(
            _OP_MESSAGE,
            length,
            channel_id,
            sequence,
            h,
            pub,
            t.emitter_id,
            h,
            t.last_update_ns,
            t.range_valid,
            t.coasting,
            t.packets_fused,
            t.receivers_used,
            t.range_m,
            t.range_std_m,
            t.angle_std_rad,
        )
        pb = t.position_body_m
        cb = t.covariance_body_m2
        pn = t.position_ned_m
        cn = t.covariance_ned_m2
        rec = b""
        try:
            if (
                _LITTLE
                and pb.dtype == f64
                and cb.dtype == f64
                and pn.dtype == f64
                and cn.dtype == f64
                and pb.size == 3
                and pn.size == 3
                and cb.size == 9
            ):
                rec = b"".join((head, pb.tobytes(), cb.tobytes(), pn.tobytes(), cn.tobytes()))
        except AttributeError:  # not an ndarray
            pass
        if len(rec) != size:
            rec = head + _TRACK_ARRAYS.pack(*_track_arrays(t))
        out.append(rec)
        sequence += 1
    return out


def encode_tracks(tracks: Sequence[Track]) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_track(t))`` of each track."""
    return _payloads(tracks, track_records(tracks, 0, 0, 0))


def decode_track(data: bytes) -> dict[str, Any]:
    """A ``/uwb/tracks`` payload -> the message as a dict (keys as :func:`track_to_dict`,
    non-finite values ``None``); raises ``DecodeError`` if malformed."""
    return _TRACKS.decode(data)


def _arr(a: Any) -> Any:
    return np.ascontiguousarray(a, dtype=np.float64)


def track_to_dict(t: Track) -> dict[str, Any]:
    """``/uwb/tracks`` message (numpy values; see ``encode_json``)."""
    return {
        "emitter_id": t.emitter_id,
        "host_time_ns": t.host_time_ns,
        "position_body_m": _arr(t.position_body_m),
        "covariance_body_m2": _arr(t.covariance_body_m2),
        "position_ned_m": _arr(t.position_ned_m),
        "covariance_ned_m2": _arr(t.covariance_ned_m2),
        "range_m": float(t.range_m),
        "range_std_m": float(t.range_std_m),
        "angle_std_rad": float(t.angle_std_rad),
        "range_valid": bool(t.range_valid),
        "coasting": bool(t.coasting),
        "packets_fused": int(t.packets_fused),
        "receivers_used": int(t.receivers_used),
        "last_update_ns": int(t.last_update_ns),
    }


def board_event_to_dict(event: Any) -> dict[str, Any]:
    """``/uwb/board`` message: ``{"type": "BoardStatus"|"BoardInfo", ...its fields}``."""
    body = plain(event)
    out: dict[str, Any] = {"type": type(event).__name__}
    if isinstance(body, dict):
        out.update(body)
    else:
        out["value"] = body
    return out


def truth_to_dict(packet: Any) -> dict[str, Any]:
    """``/sim/truth`` message from a ``SimPacket`` (its arrival set is on /uwb/arrivals)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(packet):
        if f.name == "arrival":
            continue
        out[f.name] = plain(getattr(packet, f.name))
    return out


# --------------------------------------------------------------------------------------------
# JSON Schemas (draft 2020-12)

_NUM: Final = {"type": ["number", "null"]}
_INT: Final = {"type": "integer"}
_BOOL: Final = {"type": "boolean"}


def _vec_schema(n: int) -> dict[str, Any]:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}


_BOARD_SCHEMA: Final = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "uwb_companion.BoardEvent",
    "description": "BOARD_STATUS or BOARD_INFO as decoded (fields as in the CAN protocol spec)",
    "type": "object",
    "properties": {"type": {"enum": ["BoardStatus", "BoardInfo"]}, "host_time_ns": _INT},
    "required": ["type"],
    "additionalProperties": True,
}

_DIAG_SCHEMA: Final = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "uwb_companion.Diagnostics",
    "description": "1 Hz statistics: every counter, drops, queue depths, CPU, recording state",
    "type": "object",
    "properties": {
        "host_time_ns": _INT,
        "stats": {"type": "object", "additionalProperties": True},
        "recording": {"type": "object", "additionalProperties": True},
    },
    "required": ["host_time_ns", "stats", "recording"],
    "additionalProperties": False,
}

_TRUTH_SCHEMA: Final = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "uwb_companion.SimTruth",
    "description": "simulator ground truth of one packet (SimPacket without its arrival set)",
    "type": "object",
    "properties": {
        "emitter_id": _INT,
        "seq": _INT,
        "time_ns": _INT,
        "position_body_m": _vec_schema(3),
        "position_ned_m": _vec_schema(3),
        "own_q_body_to_ned": _vec_schema(4),
        "own_position_ned_m": _vec_schema(3),
        "collided": _BOOL,
        "lost": _BOOL,
    },
    "required": ["emitter_id", "seq", "time_ns", "position_body_m"],
    "additionalProperties": True,
}


def _json_channel(topic: str, name: str, schema: Mapping[str, Any]) -> ChannelSpec:
    return ChannelSpec(
        topic=topic,
        message_encoding="json",
        schema_name=name,
        schema_encoding="jsonschema",
        schema_data=json.dumps(schema, indent=1, sort_keys=True).encode("utf-8"),
    )


def _ros1_channel(topic: str, codec: Ros1Codec) -> ChannelSpec:
    return ChannelSpec(
        topic=topic,
        message_encoding="ros1",
        schema_name=codec.spec.schema_name,
        schema_encoding="ros1msg",
        schema_data=codec.msg_text.encode("utf-8"),
    )


_STEPS: Final = Ros1Codec(
    Ros1Spec(
        topic=TOPIC_STEPS,
        schema_name="uwb_companion/Step",
        comment=(
            "uwb_companion/Step: a pipeline step that read no CAN frame but released arrival sets"
            " (a set",
            "that waited for its payload, protocol 2). log_time = publish_time = the step's"
            " now_ns.",
        ),
        fields=(_F(name="arrival_sets", type="uint32"),),
    )
)


def encode_step(arrival_sets: int) -> bytes:
    """The ``/uwb/steps`` message of an empty step that released ``arrival_sets`` sets."""
    return _STEPS.encode(arrival_sets)


def decode_step(data: bytes) -> dict[str, Any]:
    """A ``/uwb/steps`` message -> dict; raises ``DecodeError`` if malformed."""
    return _STEPS.decode(data)


CHANNELS: Final[Mapping[str, ChannelSpec]] = {
    TOPIC_CAN: _ros1_channel(TOPIC_CAN, _CAN),
    TOPIC_BOARD: _json_channel(TOPIC_BOARD, "uwb_companion.BoardEvent", _BOARD_SCHEMA),
    TOPIC_ARRIVALS: _ros1_channel(TOPIC_ARRIVALS, _ARRIVALS),
    TOPIC_SOLUTIONS: _ros1_channel(TOPIC_SOLUTIONS, _SOLUTIONS),
    TOPIC_TRACKS: _ros1_channel(TOPIC_TRACKS, _TRACKS),
    TOPIC_MAVLINK_RX: _ros1_channel(TOPIC_MAVLINK_RX, _MAVLINK),
    TOPIC_MAVLINK_TX: _ros1_channel(TOPIC_MAVLINK_TX, _MAVLINK),
    TOPIC_DIAGNOSTICS: _json_channel(TOPIC_DIAGNOSTICS, "uwb_companion.Diagnostics", _DIAG_SCHEMA),
    TOPIC_SCENE: _json_channel(TOPIC_SCENE, "foxglove.SceneUpdate", SCENE_SCHEMA),
    TOPIC_TRUTH: _json_channel(TOPIC_TRUTH, "uwb_companion.SimTruth", _TRUTH_SCHEMA),
    TOPIC_STEPS: _ros1_channel(TOPIC_STEPS, _STEPS),
}


_ROS1_DECODERS: Final[Mapping[str, Callable[[bytes], dict[str, Any]]]] = {
    TOPIC_ARRIVALS: decode_arrival,
    TOPIC_SOLUTIONS: decode_solution,
    TOPIC_TRACKS: decode_track,
    TOPIC_STEPS: decode_step,
}


def decode_message(topic: str, message_encoding: str, data: bytes, log_time_ns: int) -> Any:
    """Any recorded message -> plain data (``dict``); binary topics become readable dicts.

    ``/uwb/arrivals``, ``/uwb/solutions`` and ``/uwb/tracks`` give the same dicts from the
    binary records as from the JSON of format-1 recordings. Raises ``DecodeError`` for a
    malformed message or an encoding we do not know.
    """
    if message_encoding == "json":
        try:
            msg = orjson.loads(data)
        except orjson.JSONDecodeError as exc:
            raise DecodeError(f"{topic}: message is not valid JSON: {exc}") from exc
        if topic == TOPIC_ARRIVALS and isinstance(msg, dict) and "payload" not in msg:
            msg["payload"] = None  # format 1 predates protocol 2's payloads
        return msg
    if message_encoding == "ros1" and topic == TOPIC_CAN:
        f = decode_can(data, log_time_ns)
        return {
            "host_time_ns": f.host_time_ns,
            "arbitration_id": f.arbitration_id,
            "is_fd": f.is_fd,
            "is_extended_id": f.is_extended_id,
            "is_error_frame": f.is_error_frame,
            "is_remote_frame": f.is_remote_frame,
            "bitrate_switch": f.bitrate_switch,
            "dlc": len(f.data),
            "data": f.data.hex(),
        }
    if message_encoding == "ros1" and topic in (TOPIC_MAVLINK_RX, TOPIC_MAVLINK_TX):
        name, body = decode_mavlink(data)
        return {"host_time_ns": log_time_ns, "name": name, "length": len(body), "data": body.hex()}
    if message_encoding == "ros1":
        decoder = _ROS1_DECODERS.get(topic)
        if decoder is not None:
            return decoder(data)
    raise DecodeError(f"{topic}: unknown message encoding {message_encoding!r}")
