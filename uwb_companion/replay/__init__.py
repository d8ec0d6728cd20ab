"""Replay as a library: recordings through the same ``Pipeline`` as the daemon, exactly.

Used by ``uwb-companion replay`` (``commands/replay.py``: arguments and printing only),
``inspect``, ``calibrate``, the golden tests and the benchmarks.

- :mod:`.replayer`: :class:`Replayer` (``read(path)`` per input, ``finish()``), ``replay()``,
  ``resolve_config()``, the cadences (``SCENE_INTERVAL_NS``, the daemon's too);
- :mod:`.autopilot`: :class:`RecordedAutopilot`, the recorded MAVLink decoded with the link's
  own pure decoder (:mod:`uwb_companion.autopilot_inbound`);
- :mod:`.outputs`: :class:`OutputsReplay`, the track outputs the link would have sent;
- :mod:`.truth`: errors against ``/sim/truth``;
- :mod:`.summary`: :class:`ReplaySummary`, :func:`is_fault_counter`.
"""

from __future__ import annotations

from uwb_companion.replay.autopilot import RecordedAutopilot
from uwb_companion.replay.outputs import OutputsReplay
from uwb_companion.replay.replayer import (
    DIAG_INTERVAL_NS,
    SCENE_INTERVAL_NS,
    WINDOW_SETS,
    AssembledStep,
    AutopilotSamples,
    Replayer,
    replay,
    resolve_config,
)
from uwb_companion.replay.summary import ReplaySummary, is_fault_counter
from uwb_companion.replay.truth import SolutionLog, TruthError, truth_errors

__all__ = [
    "DIAG_INTERVAL_NS",
    "SCENE_INTERVAL_NS",
    "WINDOW_SETS",
    "AssembledStep",
    "AutopilotSamples",
    "OutputsReplay",
    "RecordedAutopilot",
    "ReplaySummary",
    "Replayer",
    "SolutionLog",
    "TruthError",
    "is_fault_counter",
    "replay",
    "resolve_config",
    "truth_errors",
]
