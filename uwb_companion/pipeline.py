"""The synchronous pipeline: CAN frames -> arrival sets -> solutions -> tracks.

Stage: pure core driver (no clocks, threads or asyncio: time comes in as ``now_ns``). The daemon,
``replay``, ``calibrate`` and the tests all drive this one class, so a recording replayed through
it reproduces what the daemon computed.

``step(frames, now_ns)`` pushes frames through the assembler, expires incomplete classic sets at
``now_ns``, solves the complete sets as one batch (chunks of ``[solver].max_batch``) and updates
the tracker. Everything a stage produced is returned in ``StepOutputs`` for the recorder; drops
are counted in ``counters()``, never raised.

Invariants:
- a set's row in ``solutions`` depends only on that set (the solver is row-independent), so the
  batching of a replay does not change the solutions;
- sets with fewer than 4 usable receivers are still solved (they come back ``ok=False``) so the
  recording shows them; the tracker skips rows that are not ``ok``;
- a set's payload (protocol 2) is decoded here into the neighbour's state (payload format 1;
  a step's payloads at once, as ``NeighbourStates`` columns) and handed to the tracker with its
  row; a payload of another format, or one that does not decode, is counted
  (``pipeline.payload_unknown_format``, ``pipeline.payload_invalid``) and the row is still fused
  from its timestamps;
- our altitude reaches the tracker in ``[beacon].altitude_reference``, the swarm's common
  reference in which the neighbours' payloads give theirs.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uwb_companion import solver as _solver
from uwb_companion import tracker as _tracker
from uwb_companion.board import Assembler, BoardEvent, BoardReport, to_solver_input
from uwb_companion.board.payload import decode_neighbour_states
from uwb_companion.config import Config
from uwb_companion.geometry import offsets_from_config, receivers_from_config
from uwb_companion.model import (
    AltitudeSample,
    ArrivalSet,
    AttitudeSample,
    Float64Array,
    NeighbourStates,
    OwnPositionSample,
    RawCanFrame,
    Solutions,
    Track,
    concat_solutions,
    take_rows,
)
from uwb_companion.solver import solve
from uwb_companion.timebase import TICK_S
from uwb_companion.tracker import Tracker

__all__ = ["BoardReport", "Pipeline", "StepOutputs", "concat_solutions", "take_rows"]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class StepOutputs:
    """Every stage's products of one ``Pipeline.step`` (what the recorder taps)."""

    frames: Sequence[RawCanFrame] = ()
    board_events: Sequence[BoardReport] = ()
    arrival_sets: Sequence[ArrivalSet] = ()
    solved_sets: Sequence[ArrivalSet] = ()
    solutions: Solutions | None = None
    tracks: Sequence[Track] = ()


class Pipeline:
    """Decode -> assemble -> solve -> track, synchronously.

    Parameters
    ----------
    cfg : Config
        The configuration in effect (``[can].base_id``, ``[board]``, ``[receivers]``,
        ``[solver]``, ``[tracker]``).
    solver_method : str, optional
        Overrides ``[solver].method`` (``replay --solver``).
    """

    def __init__(self, cfg: Config, *, solver_method: str | None = None) -> None:
        self._cfg = cfg
        self._receivers_m: Float64Array = receivers_from_config(cfg.receivers)
        self._offsets_ticks: Float64Array = offsets_from_config(cfg.receivers)
        self._sigma_s = cfg.receivers.sigma_ticks * TICK_S
        self._method = solver_method or cfg.solver.method
        self._max_range_m = cfg.solver.max_range_m
        self._max_batch = cfg.solver.max_batch
        self._configured_mask = (1 << len(self._receivers_m)) - 1
        self._assembler = Assembler.from_config(cfg.can, cfg.board)
        self._tracker: Tracker | None = Tracker(cfg.tracker) if cfg.tracker.enabled else None
        self._counters: Counter[str] = Counter()

    @staticmethod
    def warm_up() -> None:
        """Compile (first run after an install) or load the solver's and tracker's kernels, so
        no packet waits on the compiler; the daemon calls it before it reports READY."""
        _solver.warm_up()
        _tracker.warm_up()

    @property
    def receivers_m(self) -> Float64Array:
        """Receiver positions in body FRD, metres (s, 3)."""
        return self._receivers_m

    @property
    def holding(self) -> bool:
        """A complete set waits for its payload (protocol 2): the caller should step again
        within ``[board].payload_wait_ms`` (an empty step releases it when the wait is over)."""
        return self._assembler.held is not None

    @property
    def tracker(self) -> Tracker | None:
        """The tracker, or None when ``[tracker].enabled`` is false."""
        return self._tracker

    def step(self, frames: Sequence[RawCanFrame], now_ns: int) -> StepOutputs:
        """Push ``frames``, expire stale partial sets at ``now_ns``, solve and track."""
        sets, board = self.assemble(frames, now_ns)
        return self.finish(frames, sets, board, self.solve(sets) if sets else None)

    def assemble(
        self, frames: Sequence[RawCanFrame], now_ns: int
    ) -> tuple[list[ArrivalSet], list[BoardReport]]:
        """The first half of :meth:`step`: frames -> complete sets and board events.

        ``replay`` assembles a window of steps, solves all their sets as one large batch
        (rows do not depend on the batch), then calls :meth:`finish` step by step.
        """
        events: list[BoardEvent] = self._assembler.push_many(frames)
        events.extend(self._assembler.flush(now_ns))
        sets: list[ArrivalSet] = []
        board: list[BoardReport] = []
        for ev in events:
            if isinstance(ev, ArrivalSet):
                sets.append(ev)
            else:
                board.append(ev)
        return sets, board

    def finish(
        self,
        frames: Sequence[RawCanFrame],
        sets: Sequence[ArrivalSet],
        board: Sequence[BoardReport],
        solutions: Solutions | None,
    ) -> StepOutputs:
        """The second half of :meth:`step`: count, then track ``solutions`` (rows of ``sets``)."""
        self._counters["frames"] += len(frames)
        self._counters["arrival_sets"] += len(sets)
        if not sets or solutions is None:
            return StepOutputs(frames=frames, board_events=board)
        for s in sets:
            if s.rx_mask & ~self._configured_mask:
                # The board reports receivers the config does not place: they are ignored.
                self._counters["sets_with_unconfigured_receivers"] += 1
        self._counters["solved"] += len(sets)
        n_ok = int(np.count_nonzero(solutions.ok))
        self._counters["solve_failed"] += len(sets) - n_ok
        tracks: list[Track] = []
        if self._tracker is not None:
            states = self.neighbour_states(sets)
            ids = [s.emitter_id for s in sets]
            times = [s.host_time_ns for s in sets]
            if states is None:
                tracks = self._tracker.update(ids, times, solutions)
            else:
                tracks = self._tracker.update(ids, times, solutions, states=states)
        return StepOutputs(
            frames=frames,
            board_events=board,
            arrival_sets=sets,
            solved_sets=sets,
            solutions=solutions,
            tracks=tracks,
        )

    def neighbour_states(self, sets: Sequence[ArrivalSet]) -> NeighbourStates | None:
        """Each set's payload as a neighbour state, as columns (absent where it has none or it
        does not decode: counted); ``None`` for a batch without any payload (protocol 1)."""
        got = decode_neighbour_states([s.payload for s in sets])
        if got.payloads:
            c = self._counters
            c["payloads"] += got.payloads
            if got.unknown_format:
                c["payload_unknown_format"] += got.unknown_format
            if got.invalid:
                c["payload_invalid"] += got.invalid
        return got.states

    def solve(self, sets: Sequence[ArrivalSet]) -> Solutions:
        """Solve complete sets as one batch (chunks of ``max_batch``), rows in order."""
        arrivals_s = to_solver_input(sets, self._offsets_ticks)
        parts = [
            solve(
                arrivals_s[i : i + self._max_batch],
                self._receivers_m,
                sigma_s=self._sigma_s,
                method=self._method,  # type: ignore[arg-type]
                max_range_m=self._max_range_m,
                range_valid_max_rel_std=self._cfg.solver.range_valid_max_rel_std,
                reject_outliers=self._cfg.solver.reject_outliers,
            )
            for i in range(0, len(sets), self._max_batch)
        ]
        return concat_solutions(parts)

    def push_attitude(self, sample: AttitudeSample) -> None:
        """Our attitude, for the tracker's local frame."""
        if self._tracker is not None:
            self._tracker.push_attitude(sample)

    def push_position(self, sample: OwnPositionSample) -> None:
        """Our LOCAL_POSITION_NED, for bearing parallax."""
        if self._tracker is not None:
            self._tracker.push_position(sample)

    def push_altitude(self, sample: AltitudeSample) -> None:
        """Our altitude, for the altitude-difference constraint, in the swarm's reference
        (``[beacon].altitude_reference``; a sample without it is counted and dropped)."""
        if self._tracker is None:
            return
        alt = sample.reference_m(self._cfg.beacon.altitude_reference)
        if not math.isfinite(alt):
            self._counters["altitude_reference_missing"] += 1
            return
        if alt != sample.altitude_m:
            sample = AltitudeSample(host_time_ns=sample.host_time_ns, altitude_m=alt)
        self._tracker.push_altitude(sample)

    def tracks(self, now_ns: int) -> list[Track]:
        """The tracks predicted to ``now_ns`` (empty when the tracker is disabled)."""
        return [] if self._tracker is None else self._tracker.tracks(now_ns)

    def counters(self) -> dict[str, int]:
        """Pipeline, assembler and tracker counters, prefixed by stage."""
        out = {f"pipeline.{k}": v for k, v in self._counters.items()}
        out.update({f"board.{k}": v for k, v in self._assembler.counters().items()})
        if self._tracker is not None:
            out.update({f"tracker.{k}": v for k, v in self._tracker.counters().items()})
        return out
