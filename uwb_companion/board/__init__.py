"""Board link, protocol v1 and v2: CAN payloads <-> records, and frames -> arrival sets.

Stage: pure core. ``codec`` turns payload bytes into records and back (the simulator encodes
with it, the daemon decodes with it) and holds ``FRAMES``, the frame table by offset;
``Assembler`` turns a stream of ``RawCanFrame`` into one ``ArrivalSet`` per UWB packet (with its
payload, protocol 2) plus ``BoardStatus`` / ``BoardInfo`` events, counting every fault;
``payload`` encodes and decodes the neighbour state (payload format 1); ``bustime`` gives the
frames' bus time; ``to_solver_input`` turns sets into the solver's seconds (offsets removed,
wrap-aware).
"""

from __future__ import annotations

from uwb_companion.board import bustime, codec, payload
from uwb_companion.board.assembler import (
    COUNTER_NAMES,
    Assembler,
    BoardEvent,
    BoardReport,
    protocol_mismatch_message,
)
from uwb_companion.board.solver_input import to_solver_input
from uwb_companion.model import BoardInfo, BoardStatus, BoardStatusFlag

__all__ = [
    "COUNTER_NAMES",
    "Assembler",
    "BoardEvent",
    "BoardInfo",
    "BoardReport",
    "BoardStatus",
    "BoardStatusFlag",
    "bustime",
    "codec",
    "payload",
    "protocol_mismatch_message",
    "to_solver_input",
]
