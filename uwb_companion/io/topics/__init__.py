"""The MCAP topics of a recording, by name (fixed: outside tools rely on them).

Stage: constants. Each topic's codec is a module of this package: ``can_frames`` (/uwb/can),
``mavlink_packets`` (/mavlink/rx|tx), ``arrivals``, ``solutions``, ``tracks``, ``steps`` (the
ros1 binary topics) and ``json_messages`` (the JSON topics' values and schemas). The channel
table (encodings and embedded schemas) is :data:`uwb_companion.io.schemas.CHANNELS`; the
topics are documented in ``docs/recording.md``.
"""

from __future__ import annotations

from typing import Final

__all__ = [
    "ALL_TOPICS",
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
