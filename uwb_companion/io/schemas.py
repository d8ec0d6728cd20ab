"""The recording's channels: each MCAP topic's message encoding and embedded schema.

Stage: pure helper of the recorder and the recording reader (no I/O, clocks or threads; the
recorder's writer thread calls these, and tests call them directly).

Topics are fixed (outside tools rely on them) and documented in ``docs/recording.md``; their
names are in :mod:`uwb_companion.io.topics`, and each topic's codec is a module of that package:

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
* Every other topic is JSON with an embedded JSON Schema (``io/topics/json_messages.py``).
  Non-finite floats are written as ``null`` (strict JSON).
* ``/viz/scene`` is a ``foxglove.SceneUpdate`` (JSON encoding of the well-known schema): our
  receivers, and each neighbour as an ellipsoid of its 1-sigma uncertainty with a label; built
  in ``io/scene.py``.

This module holds the channel table :data:`CHANNELS`, :func:`decode_message` (any recorded
message -> plain data) and re-exports the topics' encoders and decoders under the names the
recorder, the reader, the commands and the tests use (``schemas.encode_arrival``, ...).

Units: times are host monotonic integer nanoseconds, positions metres in body FRD unless the
name says ``_ned``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Final, Protocol

import orjson

from uwb_companion.errors import DecodeError
from uwb_companion.io.mcap_wire import MESSAGE_HEAD
from uwb_companion.io.ros1_topics import Ros1Codec
from uwb_companion.io.scene import SCENE_SCHEMA
from uwb_companion.io.topics import (
    ALL_TOPICS,
    TOPIC_ARRIVALS,
    TOPIC_BOARD,
    TOPIC_CAN,
    TOPIC_DIAGNOSTICS,
    TOPIC_MAVLINK_RX,
    TOPIC_MAVLINK_TX,
    TOPIC_SCENE,
    TOPIC_SOLUTIONS,
    TOPIC_STEPS,
    TOPIC_TRACKS,
    TOPIC_TRUTH,
)
from uwb_companion.io.topics.arrivals import ARRIVALS_CODEC as _ARRIVALS
from uwb_companion.io.topics.arrivals import (
    arrival_records,
    arrival_to_dict,
    decode_arrival,
    encode_arrival,
    encode_arrivals,
)
from uwb_companion.io.topics.can_frames import CAN_CODEC as _CAN
from uwb_companion.io.topics.can_frames import (
    can_records,
    decode_can,
    encode_can,
    encode_can_frames,
)
from uwb_companion.io.topics.json_messages import (
    BOARD_SCHEMA,
    DIAGNOSTICS_SCHEMA,
    TRUTH_SCHEMA,
    board_event_to_dict,
    encode_json,
    plain,
    truth_to_dict,
)
from uwb_companion.io.topics.mavlink_packets import MAVLINK_CODEC as _MAVLINK
from uwb_companion.io.topics.mavlink_packets import (
    decode_mavlink,
    encode_mavlink,
    mavlink_record,
    mavlink_records,
)
from uwb_companion.io.topics.solutions import SOLUTIONS_CODEC as _SOLUTIONS
from uwb_companion.io.topics.solutions import (
    decode_solution,
    encode_solution,
    encode_solutions,
    solution_records,
    solution_rows,
    step_solution_records,
)
from uwb_companion.io.topics.steps import STEPS_CODEC as _STEPS
from uwb_companion.io.topics.steps import decode_step, encode_step
from uwb_companion.io.topics.tracks import TRACKS_CODEC as _TRACKS
from uwb_companion.io.topics.tracks import (
    decode_track,
    encode_track,
    encode_tracks,
    track_records,
    track_to_dict,
)
from uwb_companion.model import ArrivalSet, RawCanFrame, Solutions, Track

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
    "mavlink_records",
    "plain",
    "solution_records",
    "solution_rows",
    "step_solution_records",
    "track_records",
    "track_to_dict",
    "truth_to_dict",
]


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


CHANNELS: Final[Mapping[str, ChannelSpec]] = {
    TOPIC_CAN: _ros1_channel(TOPIC_CAN, _CAN),
    TOPIC_BOARD: _json_channel(TOPIC_BOARD, "uwb_companion.BoardEvent", BOARD_SCHEMA),
    TOPIC_ARRIVALS: _ros1_channel(TOPIC_ARRIVALS, _ARRIVALS),
    TOPIC_SOLUTIONS: _ros1_channel(TOPIC_SOLUTIONS, _SOLUTIONS),
    TOPIC_TRACKS: _ros1_channel(TOPIC_TRACKS, _TRACKS),
    TOPIC_MAVLINK_RX: _ros1_channel(TOPIC_MAVLINK_RX, _MAVLINK),
    TOPIC_MAVLINK_TX: _ros1_channel(TOPIC_MAVLINK_TX, _MAVLINK),
    TOPIC_DIAGNOSTICS: _json_channel(
        TOPIC_DIAGNOSTICS, "uwb_companion.Diagnostics", DIAGNOSTICS_SCHEMA
    ),
    TOPIC_SCENE: _json_channel(TOPIC_SCENE, "foxglove.SceneUpdate", SCENE_SCHEMA),
    TOPIC_TRUTH: _json_channel(TOPIC_TRUTH, "uwb_companion.SimTruth", TRUTH_SCHEMA),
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
