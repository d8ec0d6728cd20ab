"""``/uwb/tracks``: the fused estimate of one neighbour (ros1 encoding).

Stage: pure codec. :func:`track_records` builds whole MCAP Message records (float64 arrays
copied through the buffer protocol), :func:`encode_track` is the per-track reference;
:func:`track_to_dict` is the message as JSON (format-1 recordings, export).
"""

from __future__ import annotations

import operator
import struct
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Any, Final

import numpy as np

from uwb_companion.io.mcap_wire import MESSAGE_BODY as _MSG_BODY
from uwb_companion.io.mcap_wire import MESSAGE_HEAD
from uwb_companion.io.mcap_wire import OP_MESSAGE as _OP_MESSAGE
from uwb_companion.io.ros1_topics import Ros1Codec, Ros1Field, Ros1Spec
from uwb_companion.io.topics import TOPIC_TRACKS
from uwb_companion.io.topics._rows import payloads as _payloads
from uwb_companion.io.topics._rows import publish_times as _publish_times
from uwb_companion.model import Track

__all__ = [
    "TRACKS_CODEC",
    "decode_track",
    "encode_track",
    "encode_tracks",
    "track_records",
    "track_to_dict",
]

_F = Ros1Field

_LITTLE: Final = sys.byteorder == "little"  # ndarray.tobytes() is little-endian here

TRACKS_CODEC: Final = Ros1Codec(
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
_track_fields: Final = operator.attrgetter(*TRACKS_CODEC.params)  # a Track's fields, in wire order
_TRACK_RECORD_HEAD: Final = TRACKS_CODEC.record_head()  # the scalars before position_body_m
_TRACK_PAYLOAD: Final = TRACKS_CODEC.head
_encode_track: Final = TRACKS_CODEC.encode
_TRACK_ARRAYS: Final = struct.Struct("<24d")  # the 4 arrays, when not float64 ndarrays
_F64: Final = np.dtype(np.float64)
if _TRACK_PAYLOAD.size != _TRACK_RECORD_HEAD.size - MESSAGE_HEAD.size + _TRACK_ARRAYS.size:
    raise ImportError("io/topics/tracks: /uwb/tracks' arrays are not the spec's")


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
    :func:`encode_track`. ``publish_time_ns``: one for all, or one per track.

    Native float64 arrays (on a little-endian machine; the four of a track of one ``dtype``
    object) of the right sizes are copied by ``bytes.join`` through the buffer protocol
    (C-contiguous ones: C order, as ``tolist``; the record length checks the last one);
    anything else (another dtype, a strided view, a tuple) goes through the reference
    conversion."""
    pack = _TRACK_RECORD_HEAD.pack
    size = MESSAGE_HEAD.size + _TRACK_PAYLOAD.size
    length = _MSG_BODY + _TRACK_PAYLOAD.size
    f64 = _F64
    known: Any = f64 if _LITTLE else None  # a dtype object seen equal to float64 (big-endian:
    # none, always the reference conversion); arrays made by a numba kernel carry their own
    join: Callable[[Iterable[Any]], bytes] = b"".join  # ndarrays too (the buffer protocol)
    out: list[bytes] = []
    append = out.append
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
            d = pb.dtype
            if d is not known and _LITTLE and d == f64:
                known = d
            if (
                d is known
                and cb.dtype is d
                and pn.dtype is d
                and cn.dtype is d
                and pb.size == 3
                and pn.size == 3
                and cb.size == 9
            ):
                rec = join((head, pb, cb, pn, cn))  # TypeError if not C-contiguous
        except (AttributeError, BufferError, TypeError, ValueError):  # not a plain ndarray
            pass
        if len(rec) != size:
            rec = head + _TRACK_ARRAYS.pack(*_track_arrays(t))
        append(rec)
        sequence += 1
    return out


def encode_tracks(tracks: Sequence[Track]) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_track(t))`` of each track."""
    return _payloads(tracks, track_records(tracks, 0, 0, 0))


def decode_track(data: bytes) -> dict[str, Any]:
    """A ``/uwb/tracks`` payload -> the message as a dict (keys as :func:`track_to_dict`,
    non-finite values ``None``); raises ``DecodeError`` if malformed."""
    return TRACKS_CODEC.decode(data)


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
