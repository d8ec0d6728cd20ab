"""MCAP topics, their embedded schemas, and the pure encoders/decoders of our records.

Stage: pure helper of the recorder and the recording reader (no I/O, clocks or threads; the
recorder's writer thread calls these, and tests call them directly).

Topics are fixed (outside tools rely on them) and documented in ``docs/recording.md``:

* ``/uwb/can`` and ``/mavlink/rx|tx`` carry bytes, so they use the compact ``ros1`` binary
  encoding (little-endian, a ``ros1msg`` text schema Foxglove decodes): a CAN frame costs
  9 bytes plus its payload. ``log_time`` is the frame's ``host_time_ns``; for ``/uwb/can``
  ``publish_time`` is the ``now_ns`` of the pipeline step that consumed the frame, so replay
  reproduces the live step boundaries exactly.
* Every other topic is JSON with an embedded JSON Schema. Non-finite floats are written as
  ``null`` (strict JSON); ``log_time`` is the record's own host time (the packet's arrival for
  arrivals and solutions), so a replay with the same config writes byte-identical messages.
* ``/viz/scene`` is a ``foxglove.SceneUpdate`` (JSON encoding of the well-known schema): our
  receivers, and each neighbour as an ellipsoid of its 1-sigma uncertainty with a label.

Units: times are host monotonic integer nanoseconds, positions metres in body FRD unless the
name says ``_ned``.
"""

from __future__ import annotations

import dataclasses
import enum
import json
import math
import struct
from collections.abc import Mapping, Sequence
from typing import Any, Final, Protocol

import numpy as np
import orjson

from uwb_companion.errors import DecodeError
from uwb_companion.model import ArrivalSet, Float64Array, RawCanFrame, Solutions, Track

__all__ = [
    "ALL_TOPICS",
    "CHANNELS",
    "TOPIC_ARRIVALS",
    "TOPIC_BOARD",
    "TOPIC_CAN",
    "TOPIC_DIAGNOSTICS",
    "TOPIC_MAVLINK_RX",
    "TOPIC_MAVLINK_TX",
    "TOPIC_SCENE",
    "TOPIC_SOLUTIONS",
    "TOPIC_TRACKS",
    "TOPIC_TRUTH",
    "ChannelSpec",
    "StepLike",
    "arrival_to_dict",
    "board_event_to_dict",
    "decode_can",
    "decode_mavlink",
    "decode_message",
    "encode_arrivals",
    "encode_can",
    "encode_can_frames",
    "encode_json",
    "encode_mavlink",
    "encode_solutions",
    "encode_tracks",
    "plain",
    "scene_update",
    "solution_rows",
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
)

# CAN flag bits of the /uwb/can record.
FLAG_FD: Final = 0x01
FLAG_EXTENDED: Final = 0x02
FLAG_ERROR: Final = 0x04
FLAG_REMOTE: Final = 0x08
FLAG_BRS: Final = 0x10

_CAN_HEAD = struct.Struct("<IBI")  # arbitration_id, flags, len(data); then data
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

_CAN_MSG: Final = """\
# uwb_companion/CanFrame: one CAN frame as received (log_time = host monotonic ns).
# flags: 1 = CAN FD, 2 = extended id, 4 = error frame, 8 = remote frame, 16 = bit-rate switch
uint32 arbitration_id
uint8 flags
uint8[] data
"""

_MAVLINK_MSG: Final = """\
# uwb_companion/MavlinkRaw: one MAVLink packet as sent or received, with its message name.
string name
uint8[] data
"""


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


def decode_can(data: bytes, host_time_ns: int) -> RawCanFrame:
    """Inverse of :func:`encode_can`; raises ``DecodeError`` on a malformed record."""
    if len(data) < _CAN_HEAD.size:
        raise DecodeError(f"/uwb/can record of {len(data)} bytes, expected at least 9")
    arb, flags, n = _CAN_HEAD.unpack_from(data)
    if len(data) != _CAN_HEAD.size + n:
        raise DecodeError(f"/uwb/can record says {n} data bytes but carries {len(data) - 9}")
    try:
        return RawCanFrame(
            arbitration_id=arb,
            data=bytes(data[_CAN_HEAD.size :]),
            host_time_ns=host_time_ns,
            is_fd=bool(flags & FLAG_FD),
            is_extended_id=bool(flags & FLAG_EXTENDED),
            is_error_frame=bool(flags & FLAG_ERROR),
            is_remote_frame=bool(flags & FLAG_REMOTE),
            bitrate_switch=bool(flags & FLAG_BRS),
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


def encode_can_frames(frames: Sequence[RawCanFrame]) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_can(frame))`` of each frame (the same bytes, less overhead)."""
    pack = _CAN_HEAD.pack
    return [
        (
            fr.host_time_ns,
            pack(
                fr.arbitration_id,
                (FLAG_FD if fr.is_fd else 0)
                | (FLAG_EXTENDED if fr.is_extended_id else 0)
                | (FLAG_ERROR if fr.is_error_frame else 0)
                | (FLAG_REMOTE if fr.is_remote_frame else 0)
                | (FLAG_BRS if fr.bitrate_switch else 0),
                len(fr.data),
            )
            + fr.data,
        )
        for fr in frames
    ]


def encode_arrivals(sets: Sequence[ArrivalSet]) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_json(arrival_to_dict(a)))`` of each arrival set."""
    dumps = orjson.dumps
    opt = _JSON_OPTIONS
    return [
        (
            a.host_time_ns,
            dumps(
                {
                    "emitter_id": a.emitter_id,
                    "seq": a.seq,
                    "host_time_ns": a.host_time_ns,
                    "rx_mask": a.rx_mask,
                    "unhealthy_mask": a.unhealthy_mask,
                    "ticks": a.ticks,
                    "rx_power_dbm": a.rx_power_dbm,
                    "fp_power_dbm": a.fp_power_dbm,
                    "board_seq": a.board_seq,
                },
                option=opt,
            ),
        )
        for a in sets
    ]


def encode_solutions(sets: Sequence[ArrivalSet], sol: Solutions) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_json(row))`` of each row of :func:`solution_rows`.

    Byte-identical to encoding those rows: each field is converted to Python lists and scalars
    once per batch (``tolist``), and orjson writes a Python float exactly as it writes the
    same numpy float64 (shortest round-trip form, non-finite -> ``null``)."""
    n = min(len(sets), len(sol))
    if n == 0:
        return []
    f64 = np.float64
    pos = np.asarray(sol.position_m[:n], dtype=f64).tolist()
    cov = np.asarray(sol.covariance_m2[:n], dtype=f64).tolist()
    direction = np.asarray(sol.direction[:n], dtype=f64).tolist()
    rng = sol.range_m[:n].tolist()
    rstd = sol.range_std_m[:n].tolist()
    astd = sol.angle_std_rad[:n].tolist()
    resid = sol.residual_s[:n].tolist()
    rvalid = sol.range_valid[:n].tolist()
    ok = sol.ok[:n].tolist()
    used = sol.receivers_used[:n].tolist()
    dumps = orjson.dumps
    opt = _JSON_OPTIONS
    out = []
    for i in range(n):
        a = sets[i]
        t = a.host_time_ns
        out.append(
            (
                t,
                dumps(
                    {
                        "emitter_id": a.emitter_id,
                        "seq": a.seq,
                        "host_time_ns": t,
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
                    },
                    option=opt,
                ),
            )
        )
    return out


def _lst(a: Any) -> Any:
    """Array-like of floats -> (nested) lists of Python floats (``tolist``)."""
    if type(a) is np.ndarray and a.dtype.char == "d":  # float64, any byte order
        return a.tolist()
    return np.asarray(a, dtype=np.float64).tolist()


def encode_tracks(tracks: Sequence[Track]) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_json(track_to_dict(t)))`` of each track (arrays as lists)."""
    dumps = orjson.dumps
    opt = _JSON_OPTIONS
    return [
        (
            t.host_time_ns,
            dumps(
                {
                    "emitter_id": t.emitter_id,
                    "host_time_ns": t.host_time_ns,
                    "position_body_m": _lst(t.position_body_m),
                    "covariance_body_m2": _lst(t.covariance_body_m2),
                    "position_ned_m": _lst(t.position_ned_m),
                    "covariance_ned_m2": _lst(t.covariance_ned_m2),
                    "range_m": float(t.range_m),
                    "range_std_m": float(t.range_std_m),
                    "angle_std_rad": float(t.angle_std_rad),
                    "range_valid": bool(t.range_valid),
                    "coasting": bool(t.coasting),
                    "packets_fused": int(t.packets_fused),
                    "receivers_used": int(t.receivers_used),
                    "last_update_ns": int(t.last_update_ns),
                },
                option=opt,
            ),
        )
        for t in tracks
    ]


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
# /viz/scene: foxglove.SceneUpdate (JSON)

SCENE_FRAME_ID: Final = "uwb_body_frd"


def _stamp(t_ns: int) -> dict[str, int]:
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def _rotation_to_quaternion(R: Float64Array) -> dict[str, float]:
    """Proper rotation matrix (3, 3) -> ``{"x","y","z","w"}`` (Shepperd's method)."""
    tr = float(R[0, 0] + R[1, 1] + R[2, 2])
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2.0
        w, x = 0.25 * s, (R[2, 1] - R[1, 2]) / s
        y, z = (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2]) * 2.0
        w, x = (R[2, 1] - R[1, 2]) / s, 0.25 * s
        y, z = (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif R[1, 1] > R[2, 2]:
        s = math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2]) * 2.0
        w, x = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s
        y, z = 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1]) * 2.0
        w, x = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s
        y, z = (R[1, 2] + R[2, 1]) / s, 0.25 * s
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _vec(v: Any) -> dict[str, float]:
    return {"x": float(v[0]), "y": float(v[1]), "z": float(v[2])}


def _entity(t_ns: int, entity_id: str) -> dict[str, Any]:
    return {
        "timestamp": _stamp(t_ns),
        "frame_id": SCENE_FRAME_ID,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": True,
        "metadata": [],
        "arrows": [],
        "cubes": [],
        "spheres": [],
        "cylinders": [],
        "lines": [],
        "triangles": [],
        "texts": [],
        "models": [],
    }


_IDENTITY_Q: Final = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def scene_update(
    tracks: Sequence[Track], receivers_m: Float64Array, now_ns: int, *, max_size_m: float = 100.0
) -> dict[str, Any]:
    """A ``foxglove.SceneUpdate``: receivers as small spheres, each neighbour as its 1-sigma
    uncertainty ellipsoid (axes = 2·sqrt of the covariance eigenvalues, capped at
    ``max_size_m``) with a text label. Every update first deletes all earlier entities."""
    rx = _entity(now_ns, "receivers")
    for i, p in enumerate(np.asarray(receivers_m, dtype=np.float64)):
        rx["spheres"].append(
            {
                "pose": {"position": _vec(p), "orientation": _IDENTITY_Q},
                "size": {"x": 0.05, "y": 0.05, "z": 0.05},
                "color": {"r": 0.1, "g": 0.4, "b": 1.0, "a": 1.0},
            }
        )
        rx["texts"].append(
            {
                "pose": {"position": _vec(p), "orientation": _IDENTITY_Q},
                "billboard": True,
                "font_size": 12.0,
                "scale_invariant": True,
                "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                "text": f"rx{i}",
            }
        )
    entities = [rx]
    for t in tracks:
        pos = np.asarray(t.position_body_m, dtype=np.float64)
        cov = np.asarray(t.covariance_body_m2, dtype=np.float64)
        if not (np.isfinite(pos).all() and np.isfinite(cov).all()):
            continue
        e = _entity(now_ns, f"neighbour/{t.emitter_id}")
        sym = 0.5 * (cov + cov.T)
        evals, evecs = np.linalg.eigh(sym)
        if np.linalg.det(evecs) < 0:
            evecs[:, 2] = -evecs[:, 2]
        size = np.minimum(2.0 * np.sqrt(np.maximum(evals, 0.0)), max_size_m)
        colour = (
            {"r": 1.0, "g": 0.6, "b": 0.0, "a": 0.35}
            if t.coasting
            else {"r": 0.0, "g": 0.9, "b": 0.3, "a": 0.35}
        )
        e["spheres"].append(
            {
                "pose": {"position": _vec(pos), "orientation": _rotation_to_quaternion(evecs)},
                "size": _vec(size),
                "color": colour,
            }
        )
        e["lines"].append(
            {
                "type": 0,
                "pose": {"position": _vec((0.0, 0.0, 0.0)), "orientation": _IDENTITY_Q},
                "thickness": 0.01,
                "scale_invariant": False,
                "points": [_vec((0.0, 0.0, 0.0)), _vec(pos)],
                "color": {"r": colour["r"], "g": colour["g"], "b": colour["b"], "a": 0.8},
                "colors": [],
                "indices": [],
            }
        )
        rng = "" if t.range_valid else " (range unobservable)"
        e["texts"].append(
            {
                "pose": {"position": _vec(pos), "orientation": _IDENTITY_Q},
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": {"r": 1.0, "g": 1.0, "b": 1.0, "a": 1.0},
                "text": f"{t.emitter_id:#06x} {t.range_m:.2f}±{t.range_std_m:.2f} m{rng}",
            }
        )
        e["metadata"] = [
            {"key": "emitter_id", "value": str(t.emitter_id)},
            {"key": "coasting", "value": str(bool(t.coasting)).lower()},
        ]
        entities.append(e)
    return {"deletions": [{"timestamp": _stamp(now_ns), "type": 1, "id": ""}], "entities": entities}


# --------------------------------------------------------------------------------------------
# JSON Schemas (draft 2020-12)

_NUM: Final = {"type": ["number", "null"]}
_INT: Final = {"type": "integer"}
_BOOL: Final = {"type": "boolean"}


def _vec_schema(n: int) -> dict[str, Any]:
    return {"type": "array", "items": _NUM, "minItems": n, "maxItems": n}


def _mat_schema() -> dict[str, Any]:
    return {"type": "array", "items": _vec_schema(3), "minItems": 3, "maxItems": 3}


def _obj(title: str, props: dict[str, Any], extra: bool = False) -> dict[str, Any]:
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": sorted(props),
        "additionalProperties": extra,
    }


_ARRIVAL_SCHEMA: Final = _obj(
    "uwb_companion.ArrivalSet",
    {
        "emitter_id": _INT,
        "seq": _INT,
        "host_time_ns": _INT,
        "rx_mask": _INT,
        "unhealthy_mask": _INT,
        "ticks": {"type": "array", "items": _INT, "description": "raw 40-bit RX ticks, 0 = none"},
        "rx_power_dbm": {"type": ["array", "null"], "items": _NUM},
        "fp_power_dbm": {"type": ["array", "null"], "items": _NUM},
        "board_seq": {"type": ["integer", "null"]},
    },
)

_SOLUTION_SCHEMA: Final = _obj(
    "uwb_companion.Solution",
    {
        "emitter_id": _INT,
        "seq": _INT,
        "host_time_ns": _INT,
        "ok": _BOOL,
        "position_m": _vec_schema(3) | {"description": "body FRD, metres"},
        "direction": _vec_schema(3) | {"description": "unit vector, body FRD"},
        "range_m": _NUM,
        "range_std_m": _NUM,
        "range_valid": _BOOL,
        "angle_std_rad": _NUM,
        "residual_s": _NUM,
        "receivers_used": _INT,
        "covariance_m2": _mat_schema(),
    },
)

_TRACK_SCHEMA: Final = _obj(
    "uwb_companion.Track",
    {
        "emitter_id": _INT,
        "host_time_ns": _INT,
        "position_body_m": _vec_schema(3),
        "covariance_body_m2": _mat_schema(),
        "position_ned_m": _vec_schema(3),
        "covariance_ned_m2": _mat_schema(),
        "range_m": _NUM,
        "range_std_m": _NUM,
        "angle_std_rad": _NUM,
        "range_valid": _BOOL,
        "coasting": _BOOL,
        "packets_fused": _INT,
        "receivers_used": _INT,
        "last_update_ns": _INT,
    },
)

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


def _fg(ref: str) -> dict[str, Any]:
    return {"$ref": f"#/$defs/{ref}"}


_FG_VEC3: Final = {
    "type": "object",
    "properties": {"x": {"type": "number"}, "y": {"type": "number"}, "z": {"type": "number"}},
}
_FG_DEFS: Final[dict[str, Any]] = {
    "Time": {
        "type": "object",
        "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}},
    },
    "Vector3": _FG_VEC3,
    "Point3": _FG_VEC3,
    "Quaternion": {
        "type": "object",
        "properties": {k: {"type": "number"} for k in ("x", "y", "z", "w")},
    },
    "Color": {"type": "object", "properties": {k: {"type": "number"} for k in "rgba"}},
    "Pose": {
        "type": "object",
        "properties": {"position": _fg("Vector3"), "orientation": _fg("Quaternion")},
    },
    "SpherePrimitive": {
        "type": "object",
        "properties": {"pose": _fg("Pose"), "size": _fg("Vector3"), "color": _fg("Color")},
    },
    "TextPrimitive": {
        "type": "object",
        "properties": {
            "pose": _fg("Pose"),
            "billboard": {"type": "boolean"},
            "font_size": {"type": "number"},
            "scale_invariant": {"type": "boolean"},
            "color": _fg("Color"),
            "text": {"type": "string"},
        },
    },
    "LinePrimitive": {
        "type": "object",
        "properties": {
            "type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
            "pose": _fg("Pose"),
            "thickness": {"type": "number"},
            "scale_invariant": {"type": "boolean"},
            "points": {"type": "array", "items": _fg("Point3")},
            "color": _fg("Color"),
            "colors": {"type": "array", "items": _fg("Color")},
            "indices": {"type": "array", "items": {"type": "integer"}},
        },
    },
    "KeyValuePair": {
        "type": "object",
        "properties": {"key": {"type": "string"}, "value": {"type": "string"}},
    },
    "SceneEntityDeletion": {
        "type": "object",
        "properties": {
            "timestamp": _fg("Time"),
            "type": {"type": "integer", "description": "0 MATCHING_ID, 1 ALL"},
            "id": {"type": "string"},
        },
    },
    "SceneEntity": {
        "type": "object",
        "properties": {
            "timestamp": _fg("Time"),
            "frame_id": {"type": "string"},
            "id": {"type": "string"},
            "lifetime": _fg("Time"),
            "frame_locked": {"type": "boolean"},
            "metadata": {"type": "array", "items": _fg("KeyValuePair")},
            "arrows": {"type": "array"},
            "cubes": {"type": "array"},
            "spheres": {"type": "array", "items": _fg("SpherePrimitive")},
            "cylinders": {"type": "array"},
            "lines": {"type": "array", "items": _fg("LinePrimitive")},
            "triangles": {"type": "array"},
            "texts": {"type": "array", "items": _fg("TextPrimitive")},
            "models": {"type": "array"},
        },
    },
}
_SCENE_SCHEMA: Final = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "foxglove.SceneUpdate",
    "description": "An update to the entities displayed in a 3D scene (foxglove well-known schema)",
    "type": "object",
    "properties": {
        "deletions": {"type": "array", "items": _fg("SceneEntityDeletion")},
        "entities": {"type": "array", "items": _fg("SceneEntity")},
    },
    "$defs": _FG_DEFS,
}


def _json_channel(topic: str, name: str, schema: Mapping[str, Any]) -> ChannelSpec:
    return ChannelSpec(
        topic=topic,
        message_encoding="json",
        schema_name=name,
        schema_encoding="jsonschema",
        schema_data=json.dumps(schema, indent=1, sort_keys=True).encode("utf-8"),
    )


CHANNELS: Final[Mapping[str, ChannelSpec]] = {
    TOPIC_CAN: ChannelSpec(
        topic=TOPIC_CAN,
        message_encoding="ros1",
        schema_name="uwb_companion/CanFrame",
        schema_encoding="ros1msg",
        schema_data=_CAN_MSG.encode("utf-8"),
    ),
    TOPIC_BOARD: _json_channel(TOPIC_BOARD, "uwb_companion.BoardEvent", _BOARD_SCHEMA),
    TOPIC_ARRIVALS: _json_channel(TOPIC_ARRIVALS, "uwb_companion.ArrivalSet", _ARRIVAL_SCHEMA),
    TOPIC_SOLUTIONS: _json_channel(TOPIC_SOLUTIONS, "uwb_companion.Solution", _SOLUTION_SCHEMA),
    TOPIC_TRACKS: _json_channel(TOPIC_TRACKS, "uwb_companion.Track", _TRACK_SCHEMA),
    TOPIC_MAVLINK_RX: ChannelSpec(
        topic=TOPIC_MAVLINK_RX,
        message_encoding="ros1",
        schema_name="uwb_companion/MavlinkRaw",
        schema_encoding="ros1msg",
        schema_data=_MAVLINK_MSG.encode("utf-8"),
    ),
    TOPIC_MAVLINK_TX: ChannelSpec(
        topic=TOPIC_MAVLINK_TX,
        message_encoding="ros1",
        schema_name="uwb_companion/MavlinkRaw",
        schema_encoding="ros1msg",
        schema_data=_MAVLINK_MSG.encode("utf-8"),
    ),
    TOPIC_DIAGNOSTICS: _json_channel(TOPIC_DIAGNOSTICS, "uwb_companion.Diagnostics", _DIAG_SCHEMA),
    TOPIC_SCENE: _json_channel(TOPIC_SCENE, "foxglove.SceneUpdate", _SCENE_SCHEMA),
    TOPIC_TRUTH: _json_channel(TOPIC_TRUTH, "uwb_companion.SimTruth", _TRUTH_SCHEMA),
}


def decode_message(topic: str, message_encoding: str, data: bytes, log_time_ns: int) -> Any:
    """Any recorded message -> plain data (``dict``); binary topics become readable dicts.

    Raises ``DecodeError`` for a malformed message or an encoding we do not know.
    """
    if message_encoding == "json":
        try:
            return orjson.loads(data)
        except orjson.JSONDecodeError as exc:
            raise DecodeError(f"{topic}: message is not valid JSON: {exc}") from exc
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
    raise DecodeError(f"{topic}: unknown message encoding {message_encoding!r}")
