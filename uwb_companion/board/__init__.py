"""Board link, protocol v1: CAN payloads <-> records, and frames -> arrival sets.

Stage: pure core. ``codec`` turns payload bytes into records and back (the simulator encodes
with it, the daemon decodes with it); ``Assembler`` turns a stream of ``RawCanFrame`` into one
``ArrivalSet`` per UWB packet plus ``BoardStatus`` / ``BoardInfo`` events, counting every fault;
``to_solver_input`` turns sets into the solver's seconds (offsets removed, wrap-aware).
"""

from __future__ import annotations

from uwb_companion.board import codec
from uwb_companion.board.assembler import (
    COUNTER_NAMES,
    Assembler,
    BoardEvent,
    protocol_mismatch_message,
)
from uwb_companion.board.solver_input import to_solver_input
from uwb_companion.model import BoardInfo, BoardStatus, BoardStatusFlag

__all__ = [
    "COUNTER_NAMES",
    "Assembler",
    "BoardEvent",
    "BoardInfo",
    "BoardStatus",
    "BoardStatusFlag",
    "codec",
    "protocol_mismatch_message",
    "to_solver_input",
]
