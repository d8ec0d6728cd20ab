"""``/uwb/steps``: a pipeline step that read no CAN frame but released arrival sets.

Stage: pure codec (ros1). Protocol 2: a set that waited for its payload is released by a
later step; replay runs an empty step at each message's ``publish_time``, so it stays exact.
"""

from __future__ import annotations

from typing import Any, Final

from uwb_companion.io.ros1_topics import Ros1Codec, Ros1Field, Ros1Spec
from uwb_companion.io.topics import TOPIC_STEPS

__all__ = ["STEPS_CODEC", "decode_step", "encode_step"]

_F = Ros1Field

STEPS_CODEC: Final = Ros1Codec(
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
    return STEPS_CODEC.encode(arrival_sets)


def decode_step(data: bytes) -> dict[str, Any]:
    """A ``/uwb/steps`` message -> dict; raises ``DecodeError`` if malformed."""
    return STEPS_CODEC.decode(data)
