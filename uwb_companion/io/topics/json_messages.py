"""The JSON topics' values: ``plain`` data from any record, strict JSON, and their JSON Schemas.

Stage: pure helper. Non-finite floats are written as ``null`` (strict JSON); the schemas
(draft 2020-12) are those of ``/uwb/board``, ``/diagnostics`` and ``/sim/truth`` (the
Foxglove scene's is in ``io/scene.py``).
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from typing import Any, Final, get_args

import numpy as np
import orjson

from uwb_companion.board import BoardEvent
from uwb_companion.model import ArrivalSet

__all__ = [
    "BOARD_SCHEMA",
    "DIAGNOSTICS_SCHEMA",
    "TRUTH_SCHEMA",
    "board_event_to_dict",
    "encode_json",
    "plain",
    "truth_to_dict",
]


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


def board_event_to_dict(event: Any) -> dict[str, Any]:
    """``/uwb/board`` message: ``{"type": "BoardStatus"|"BoardInfo", ...its fields}``."""
    names = _REPORT_FIELDS.get(type(event))
    if names is not None:  # a board report: ``plain`` of each field, as below, its names known
        report: dict[str, Any] = {"type": type(event).__name__}
        for name in names:
            v = getattr(event, name)
            report[name] = v if type(v) is int else plain(v)
        return report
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


_BOARD_TYPES: Final = [t.__name__ for t in get_args(BoardEvent) if t is not ArrivalSet]
"""The board's reports of itself (``BoardStatus``, ``BoardInfo``): from the assembler's own
list, so a new report type needs no edit here."""
_REPORT_FIELDS: Final = {
    t: tuple(f.name for f in dataclasses.fields(t))
    for t in get_args(BoardEvent)
    if t is not ArrivalSet and dataclasses.is_dataclass(t)
}
"""The field names of each board report type (``board_event_to_dict``'s fast path)."""

BOARD_SCHEMA: Final = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "uwb_companion.BoardEvent",
    "description": "BOARD_STATUS or BOARD_INFO as decoded (fields as in the CAN protocol spec)",
    "type": "object",
    "properties": {"type": {"enum": _BOARD_TYPES}, "host_time_ns": _INT},
    "required": ["type"],
    "additionalProperties": True,
}

DIAGNOSTICS_SCHEMA: Final = {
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

TRUTH_SCHEMA: Final = {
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
