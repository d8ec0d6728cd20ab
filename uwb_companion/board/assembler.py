"""Frames -> arrival sets: the board protocol's state machine.

Stage: pure core (``push(frame) -> events``, ``push_many(frames) -> events``, ``flush(now_ns) ->
events``; no clock, no I/O).
Input: :class:`~uwb_companion.model.RawCanFrame` in bus order. Output: one
:class:`~uwb_companion.model.ArrivalSet` per UWB packet, and the board's
:class:`~uwb_companion.model.BoardStatus` / :class:`~uwb_companion.model.BoardInfo` frames.

Invariants:

- **Nothing raises.** Bad input is normal: every fault has a named counter (see
  :data:`COUNTER_NAMES`) and the frame, or the incomplete set, is dropped.
- FD (one ARRIVAL_FD) and classic (HEAD + 1-3 DELTA) input of the same packet give the same set
  (emitter, seq, mask, ticks); only FD carries powers and ``board_seq``. A classic set's
  ``host_time_ns`` is its HEAD's.
- Ticks stay raw 40-bit values (a set may straddle the wrap: classic deltas are added modulo
  2^40). Offsets are removed later, by :func:`~uwb_companion.board.to_solver_input`.
- The last BOARD_STATUS rules: while its clock-locked flag is clear, sets are dropped
  (``dropped_clock_unlocked``); receivers it reports unhealthy are marked in
  ``ArrivalSet.unhealthy_mask`` (``unhealthy_receptions``) and left out of solving. Before the
  first status, sets pass as healthy and locked (``sets_without_status``).
- A board reboot (status flag "first after boot", or the board's time not advancing with the
  host's between two statuses) resets the frame-sequence tracking and any pending HEAD.
- While the last BOARD_INFO speaks a protocol version not in ``protocol_versions`` (default 1
  and 2), arrival frames are dropped (``dropped_protocol_mismatch``);
  :func:`protocol_mismatch_message` words the error.
- Protocol 2 (payloads): a set may wait for its ARRIVAL_PAYLOAD (``ArrivalSet.payload``). It
  waits only if its emitter's packets carry payloads (learned per emitter: the last packet had
  one, or, for an emitter not seen yet, the board says protocol 2), and only until the next
  board -> companion frame that is not a payload, or ``payload_wait_ns`` of host time (checked
  on every frame and in :meth:`Assembler.flush`). A payload that matches no waiting set, a
  missing, repeated or out-of-order segment, or a length beyond the frame is a counted fault and
  dropped; the set is still emitted, without payload. Payload bytes are kept raw (classic
  payloads with their zero padding to a multiple of 6): their format is the caller's business.
  Frames are dispatched by offset through :data:`~uwb_companion.board.codec.FRAMES`.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Callable, Collection, Sequence
from typing import Any, Final, cast

from uwb_companion.board import codec
from uwb_companion.config import BoardConfig, CanConfig
from uwb_companion.errors import DecodeError
from uwb_companion.model import MAX_RECEIVERS, ArrivalSet, BoardInfo, BoardStatus, RawCanFrame
from uwb_companion.timebase import TICKS_PER_S, WRAP_TICKS, wrap_diff_ticks

__all__ = ["COUNTER_NAMES", "Assembler", "BoardEvent", "BoardReport", "protocol_mismatch_message"]

_logger = logging.getLogger(__name__)

BoardReport = BoardStatus | BoardInfo
"""A :data:`BoardEvent` other than an ``ArrivalSet``: what the board says of itself (a new
report type joins here, and the pipeline, replay and the ``/uwb/board`` schema follow)."""

BoardEvent = ArrivalSet | BoardReport
"""What :meth:`Assembler.push` and :meth:`Assembler.flush` return."""

COUNTER_NAMES: Final = (
    # totals
    "frames",
    "frames_arrival_fd",
    "frames_arrival_head",
    "frames_arrival_delta",
    "frames_board_status",
    "frames_board_info",
    "frames_beacon_config",
    "frames_arrival_payload",
    "frames_beacon_payload",
    "sets",
    "sets_fd",
    "sets_classic",
    # protocol 2: payloads
    "sets_held",
    "sets_with_payload",
    "sets_no_payload",
    "payload_orphan_dropped",
    "payload_late_dropped",
    "payload_bad_length",
    "payload_bad_segment",
    "payload_segments_lost",
    "payload_segment_duplicates",
    "payload_segment_out_of_order",
    "payload_incomplete",
    "payload_dropped_protocol_1",
    # faults: frames dropped
    "other_id",
    "error_frames",
    "remote_frames",
    "wrong_length",
    "decode_errors",
    "empty_mask",
    "duplicates",
    # faults: classic assembly
    "delta_without_head",
    "delta_seq_mismatch",
    "delta_mask_mismatch",
    "delta_out_of_order",
    "head_incomplete",
    "head_timeout",
    # faults: frame sequence (FD)
    "board_seq_gaps",
    "frames_lost",
    "board_seq_out_of_order",
    # board state
    "board_reboots",
    "board_reboot_flag",
    "board_reboot_time_jump",
    "board_rx_overflows",
    "clock_unlock_events",
    "dropped_clock_unlocked",
    "dropped_protocol_mismatch",
    "protocol_version_mismatch",
    "unhealthy_receptions",
    "sets_with_unhealthy",
    "sets_without_status",
    "board_lost",
)
"""Every counter :meth:`Assembler.counters` reports (all present from the start)."""

_MISSES_BEFORE_NO_WAIT: Final = 3
"""Protocol 2: after this many packets in a row without payload, an emitter's sets no longer
wait for one (until a payload of it turns up again, late: ``payload_late_dropped``)."""
_NAN: Final = float("nan")
_NAN8: Final = (_NAN,) * MAX_RECEIVERS
_U40_MASK: Final = WRAP_TICKS - 1


# A trusted constructor for the batch path: ArrivalSet's generated __init__ (frozen: one
# object.__setattr__ per field, then __post_init__'s range checks) costs ~1.5 µs, as much as
# decoding the frame. The batch path's values are in range by construction (u16 / u8 fields of
# the wire format, 8-slot tuples), so it fills the slots directly: on a plain class of the same
# layout (_ArrivalSlots: ArrivalSet's __slots__, no frozen __setattr__; ten plain attribute
# stores), then made an ArrivalSet (CPython allows __class__ assignment between two classes of
# the same slots: the object is then exactly what the generated __init__ makes), ~0.5 µs a set
# (object.__new__ and the slot descriptors' __set__, mapped column by column, ~0.85 µs). The
# field list is checked here, and one set is made at import by each of _new_arrival_set and
# _new_arrival_sets (its loop inlines the slot stores) and compared with the validated
# constructor's, so a field added to ArrivalSet but missed in one fails at import instead of
# being left unset;
# tests/board/test_assembler.py checks the records equal the validated constructor's.
_ARRIVAL_FIELDS: Final = (
    "emitter_id",
    "seq",
    "host_time_ns",
    "rx_mask",
    "ticks",
    "rx_power_dbm",
    "fp_power_dbm",
    "board_seq",
    "unhealthy_mask",
    "payload",
)
if tuple(f.name for f in dataclasses.fields(ArrivalSet)) != _ARRIVAL_FIELDS:  # pragma: no cover
    raise ImportError("ArrivalSet's fields changed: update assembler._ArrivalSlots")


class _ArrivalSlots:
    """ArrivalSet's slots on a mutable class: filled, then turned into an ArrivalSet."""

    __slots__ = _ARRIVAL_FIELDS
    emitter_id: int
    seq: int
    host_time_ns: int
    rx_mask: int
    ticks: tuple[int, ...]
    rx_power_dbm: tuple[float, ...] | None
    fp_power_dbm: tuple[float, ...] | None
    board_seq: int | None
    unhealthy_mask: int
    payload: bytes | None


_ARRIVAL_SLOTS: Final[Callable[[], Any]] = _ArrivalSlots  # Any: it becomes an ArrivalSet


def _new_arrival_set(
    emitter_id: int,
    seq: int,
    host_time_ns: int,
    rx_mask: int,
    ticks: tuple[int, ...],
    rx_power_dbm: tuple[float, ...] | None,
    fp_power_dbm: tuple[float, ...] | None,
    board_seq: int | None,
    unhealthy_mask: int,
    payload: bytes | None = None,
) -> ArrivalSet:
    """``ArrivalSet(...)`` without the range checks, for values already in range."""
    s = _ARRIVAL_SLOTS()
    s.emitter_id = emitter_id
    s.seq = seq
    s.host_time_ns = host_time_ns
    s.rx_mask = rx_mask
    s.ticks = ticks
    s.rx_power_dbm = rx_power_dbm
    s.fp_power_dbm = fp_power_dbm
    s.board_seq = board_seq
    s.unhealthy_mask = unhealthy_mask
    s.payload = payload
    s.__class__ = ArrivalSet
    out: ArrivalSet = s
    return out


def _new_arrival_sets(*columns: Sequence[Any]) -> list[ArrivalSet]:
    """:func:`_new_arrival_set` of each row of ``columns`` (one sequence per field, in
    :data:`_ARRIVAL_FIELDS` order, all of one length)."""
    sets: list[ArrivalSet] = []
    append = sets.append
    slots, set_class = _ARRIVAL_SLOTS, ArrivalSet
    for emitter_id, seq, t_ns, mask, ticks, rxp, fpp, bseq, unhealthy, payload in zip(
        *columns, strict=True
    ):
        s = slots()
        s.emitter_id = emitter_id
        s.seq = seq
        s.host_time_ns = t_ns
        s.rx_mask = mask
        s.ticks = ticks
        s.rx_power_dbm = rxp
        s.fp_power_dbm = fpp
        s.board_seq = bseq
        s.unhealthy_mask = unhealthy
        s.payload = payload
        s.__class__ = set_class
        append(s)
    return sets


def _check_new_arrival_set() -> None:
    """At import: both trusted constructors (:func:`_new_arrival_set` and its inlined copy in
    :func:`_new_arrival_sets`, the batch path's) make the validated constructor's records."""
    ticks = (1, 2, 0, 0, 0, 0, 0, 0)
    rxp = (-80.0, -81.0, *_NAN8[2:])
    fpp = (-90.0, -91.0, *_NAN8[2:])
    want = ArrivalSet(
        emitter_id=3,
        seq=4,
        host_time_ns=5,
        rx_mask=3,
        ticks=ticks,
        rx_power_dbm=rxp,
        fp_power_dbm=fpp,
        board_seq=6,
        unhealthy_mask=2,
        payload=b"p",
    )
    row = (3, 4, 5, 3, ticks, rxp, fpp, 6, 2, b"p")
    got = [_new_arrival_set(*row), *_new_arrival_sets(*([x] for x in row))]
    try:  # a slot left unset raises AttributeError in __eq__
        ok = len(got) == 2 and all(type(g) is ArrivalSet and g == want for g in got)
    except AttributeError:  # pragma: no cover
        ok = False
    if not ok:  # pragma: no cover
        raise ImportError(
            "assembler._new_arrival_set or _new_arrival_sets does not make ArrivalSet's records"
        )


_check_new_arrival_set()


def protocol_mismatch_message(
    info: BoardInfo, accepted: Collection[int] = codec.PROTOCOL_VERSIONS
) -> str | None:
    """The error to log when a board speaks a version not ``accepted``; ``None`` if accepted."""
    if info.protocol_version in accepted:
        return None
    versions = ", ".join(map(str, sorted(accepted)))
    return (
        f"UWB board speaks CAN protocol version {info.protocol_version} (firmware "
        f"{info.firmware_version}), this companion accepts {versions}: arrival frames are "
        "ignored until the board firmware or [board].protocol_versions matches"
    )


def _key(data: bytes) -> tuple[int, int]:
    """(emitter, seq) from the first 3 bytes of an ARRIVAL_FD or FD ARRIVAL_PAYLOAD."""
    return data[0] | data[1] << 8, data[2]


def _with_payload(s: ArrivalSet, payload: bytes) -> ArrivalSet:
    return _new_arrival_set(
        s.emitter_id,
        s.seq,
        s.host_time_ns,
        s.rx_mask,
        s.ticks,
        s.rx_power_dbm,
        s.fp_power_dbm,
        s.board_seq,
        s.unhealthy_mask,
        payload,
    )


class _PendingHead:
    """A classic packet being assembled: its HEAD and the DELTA parts so far."""

    __slots__ = (
        "deltas",
        "emitter_id",
        "host_time_ns",
        "mask",
        "next_part",
        "parts",
        "seq",
        "ts_ref",
    )

    def __init__(self, head: codec.ArrivalHead, host_time_ns: int) -> None:
        self.emitter_id = head.emitter_id
        self.seq = head.seq
        self.host_time_ns = host_time_ns
        self.ts_ref = head.ts_ref_ticks
        self.mask = -1
        self.parts = 0
        self.next_part = 0
        self.deltas: list[int] = []


class Assembler:
    """Turns the board's CAN frames into arrival sets and status events (protocol v1).

    Parameters
    ----------
    base_id
        The protocol's BASE identifier (11-bit).
    head_timeout_ns
        A classic HEAD whose DELTAs have not all arrived within this is dropped
        (``head_timeout``); checked on every frame and in :meth:`flush`. The board sends a
        packet's frames back to back (< 1 ms), but the times are the host's read times, which
        carry USB batching and scheduling jitter: the default (100 ms) leaves room for that. A
        stale HEAD is also dropped as soon as the next HEAD arrives (``head_incomplete``).
    protocol_versions
        BOARD_INFO ``protocol_version`` values accepted (default 1 and 2).
    payload_wait_ns
        Protocol 2: the longest a set waits (host time) for its ARRIVAL_PAYLOAD; the next board
        frame that is not a payload also ends the wait.
    lost_after_ns
        No frame from the board for this long: :meth:`flush` counts ``board_lost`` once and
        :attr:`board_alive` turns false until the next frame.
    reboot_tolerance_ns
        Between two BOARD_STATUS frames the board's time must advance like the host's within
        this; a larger jump is a reboot.
    duplicate_window_ns
        An identical BOARD_INFO within this is a duplicate (BOARD_INFO repeats unchanged).
    """

    def __init__(
        self,
        base_id: int = 0x300,
        head_timeout_ns: int = 100_000_000,
        *,
        protocol_versions: Collection[int] = codec.PROTOCOL_VERSIONS,
        payload_wait_ns: int = 2_000_000,
        lost_after_ns: int = 3_000_000_000,
        reboot_tolerance_ns: int = 250_000_000,
        duplicate_window_ns: int = 1_000_000_000,
    ) -> None:
        if not 0 <= base_id <= 0x7FF - codec.MAX_OFFSET:
            raise ValueError(
                f"base_id must be an 11-bit id <= {0x7FF - codec.MAX_OFFSET:#x}, got {base_id:#x}"
            )
        if payload_wait_ns <= 0:
            raise ValueError(f"payload_wait_ns must be > 0, got {payload_wait_ns}")
        if head_timeout_ns <= 0:
            raise ValueError(f"head_timeout_ns must be > 0, got {head_timeout_ns}")
        self.base_id = base_id
        self.head_timeout_ns = head_timeout_ns
        self.protocol_versions = frozenset(protocol_versions)
        self.payload_wait_ns = payload_wait_ns
        self.lost_after_ns = lost_after_ns
        self.reboot_tolerance_ns = reboot_tolerance_ns
        self.duplicate_window_ns = duplicate_window_ns
        self._c: dict[str, int] = dict.fromkeys(COUNTER_NAMES, 0)
        self._pending: _PendingHead | None = None
        self._last_head: bytes | None = None
        self._last_parts: dict[int, bytes] = {}
        self._last_board_seq: int | None = None
        self._fd_recent: dict[int, bytes] = {}
        self._status: BoardStatus | None = None
        self._status_data: bytes | None = None
        self._info: BoardInfo | None = None
        self._info_data: bytes | None = None
        self._version_ok = True
        self._last_frame_ns: int | None = None
        self._alive = False
        # protocol 2: the set waiting for its payload, its classic segments so far
        self._payload_board = False  # the last BOARD_INFO says protocol >= 2
        self._unknown_misses = _MISSES_BEFORE_NO_WAIT  # an emitter not seen yet: wait or not
        # emitter -> packets in a row without payload (capped at _MISSES_BEFORE_NO_WAIT)
        self._carrier: dict[int, int] = {}
        self._held: ArrivalSet | None = None
        self._seg_chunks: list[bytes] = []
        self._seg_count = 0
        self._skip_seq: int | None = None  # the rest of a classic payload already counted
        self._last_key: tuple[int, int] | None = None  # (emitter, seq) of the last set out
        self._last_had_payload = False
        handlers: dict[str, Callable[[RawCanFrame], list[BoardEvent]]] = {
            "ARRIVAL_FD": self._arrival_fd,
            "ARRIVAL_HEAD": self._arrival_head,
            "ARRIVAL_DELTA0": lambda f: self._arrival_delta(f, 0),
            "ARRIVAL_DELTA1": lambda f: self._arrival_delta(f, 1),
            "ARRIVAL_DELTA2": lambda f: self._arrival_delta(f, 2),
            "ARRIVAL_PAYLOAD": self._arrival_payload,
            "BOARD_STATUS": self._board_status,
            "BOARD_INFO": self._board_info,
            "BEACON_CONFIG": self._to_board("frames_beacon_config"),
            "BEACON_PAYLOAD": self._to_board("frames_beacon_payload"),
        }
        self._handlers = {off: handlers[spec.name] for off, spec in codec.FRAMES.items()}
        self._to_board_offsets = frozenset(o for o, spec in codec.FRAMES.items() if spec.to_board)
        # the board frames that end a set's wait for its payload: all but the payload itself
        self._releases = frozenset(codec.FRAMES) - self._to_board_offsets
        self._releases -= {codec.ARRIVAL_PAYLOAD_OFFSET}

    @classmethod
    def from_config(cls, can_cfg: CanConfig, board_cfg: BoardConfig) -> Assembler:
        """An assembler for ``[can].base_id`` and the ``[board]`` timeouts and version."""
        return cls(
            base_id=can_cfg.base_id,
            head_timeout_ns=round(board_cfg.head_timeout_ms * 1e6),
            protocol_versions=board_cfg.protocol_versions,
            payload_wait_ns=round(board_cfg.payload_wait_ms * 1e6),
            lost_after_ns=round(board_cfg.lost_after_s * 1e9),
        )

    # ------------------------------------------------------------------------- public API

    def counters(self) -> dict[str, int]:
        """A copy of every counter (:data:`COUNTER_NAMES`)."""
        return dict(self._c)

    @property
    def last_status(self) -> BoardStatus | None:
        """The last BOARD_STATUS accepted."""
        return self._status

    @property
    def last_info(self) -> BoardInfo | None:
        """The last BOARD_INFO accepted."""
        return self._info

    @property
    def board_alive(self) -> bool:
        """A board frame arrived within ``lost_after_ns`` (as of the last push / flush)."""
        return self._alive

    @property
    def held(self) -> ArrivalSet | None:
        """The set waiting for its payload (protocol 2), if any."""
        return self._held

    def flush(self, now_ns: int) -> list[BoardEvent]:
        """Expire a HEAD older than ``head_timeout_ns``, release a set that has waited
        ``payload_wait_ns`` for its payload, and check the board is still heard."""
        out: list[BoardEvent] = []
        h = self._held
        if h is not None and now_ns - h.host_time_ns > self.payload_wait_ns:
            out = self._release()
        p = self._pending
        if p is not None and now_ns - p.host_time_ns > self.head_timeout_ns:
            self._c["head_timeout"] += 1
            self._pending = None
        if (
            self._alive
            and self._last_frame_ns is not None
            and now_ns - self._last_frame_ns > self.lost_after_ns
        ):
            self._alive = False
            self._c["board_lost"] += 1
            _logger.debug("board: no frame for %.1f s", (now_ns - self._last_frame_ns) / 1e9)
        return out

    def push(self, frame: RawCanFrame) -> list[BoardEvent]:
        """Consume one frame; returns the events it completes (often none, at most one)."""
        c = self._c
        c["frames"] += 1
        if frame.is_error_frame:
            c["error_frames"] += 1
            return []
        off = frame.arbitration_id - self.base_id
        handler = self._handlers.get(off)
        if frame.is_extended_id or handler is None:
            c["other_id"] += 1
            return []
        if frame.is_remote_frame:
            c["remote_frames"] += 1
            return []
        if off in self._to_board_offsets:
            # companion -> board (ours echoed, or another companion's): not an input
            return handler(frame)
        t = frame.host_time_ns
        p = self._pending
        if p is not None and t - p.host_time_ns > self.head_timeout_ns:
            c["head_timeout"] += 1
            self._pending = None
        h = self._held
        if h is None:
            out = handler(frame)
        elif off in self._releases or t - h.host_time_ns > self.payload_wait_ns:
            out = self._release()
            out += handler(frame)
        else:
            out = handler(frame)
        self._last_frame_ns = t
        self._alive = True
        return out

    def _to_board(self, counter: str) -> Callable[[RawCanFrame], list[BoardEvent]]:
        def seen(_frame: RawCanFrame) -> list[BoardEvent]:
            self._c[counter] += 1
            return []

        return seen

    def push_many(self, frames: Sequence[RawCanFrame]) -> list[BoardEvent]:
        """Consume frames in order; returns the events they complete, in order.

        Exactly ``[e for f in frames for e in self.push(f)]`` (same events, counters and
        state), but ARRIVAL_FD frames, and the FD ARRIVAL_PAYLOAD right after one, take a batch
        path: the sequence checks run frame by frame on the raw bytes, and the payloads of the
        sets emitted are decoded in one numpy pass
        (:func:`~uwb_companion.board.codec.unpack_arrival_fd_many`). Every other frame goes
        through :meth:`push`.
        """
        c = self._c
        fd_id = self.base_id + codec.ARRIVAL_FD_OFFSET
        pay_id = self.base_id + codec.ARRIVAL_PAYLOAD_OFFSET
        fd_len = codec.ARRIVAL_FD_LENGTH
        max_pay = codec.MAX_ARRIVAL_PAYLOAD_FD
        timeout = self.head_timeout_ns
        wait = self.payload_wait_ns
        recent = self._fd_recent
        carrier = self._carrier
        # events in order; None marks the place of an FD set decoded after the loop
        out: list[BoardEvent | None] = []
        emit_pos: list[int] = []
        emit_data: list[bytes] = []
        emit_time: list[int] = []
        emit_unhealthy: list[int] = []
        emit_payload: list[bytes | None] = []
        n_fast = n_head_timeout = n_dup = n_gaps = n_lost = n_ooo = n_empty = 0
        n_sets = n_without_status = n_unlocked = n_unhealthy_sets = n_unhealthy_rx = 0
        n_pay = n_held = n_no_payload = n_with_payload = 0
        # state the FD path reads and writes, kept in locals between two slow frames
        pending: _PendingHead | None = None
        last: int | None = None
        last_t: int | None = None
        st: BoardStatus | None = None
        fast_ok = locked = False
        unknown = _MISSES_BEFORE_NO_WAIT
        not_healthy = 0
        reload = True
        held = -1  # index (in emit_*) of the FD set waiting for its payload, -1: none
        held_key = b""
        last_src: bytes | None = None  # first bytes: (emitter, seq) of the last set out
        last_had = False
        for f in frames:
            if reload:
                pending = self._pending
                last = self._last_board_seq
                # a set held by the slow path is released by the slow path
                fast_ok = self._version_ok and self._held is None
                unknown = self._unknown_misses
                last_src = None
                last_had = False
                st = self._status
                if st is not None:
                    locked = bool(st.flags & 0x01)
                    not_healthy = ~st.rx_healthy & 0xFF
                last_t = None
                reload = False
            data = f.data
            aid = f.arbitration_id
            if (
                held >= 0
                and aid == pay_id
                and f.is_fd
                and data[:3] == held_key
                and len(data) >= 4
                and data[3] <= max_pay
                and 4 + data[3] <= len(data)
                and f.host_time_ns - emit_time[held] <= wait
                and not (f.is_error_frame or f.is_extended_id or f.is_remote_frame)
            ):
                # the payload of the set just emitted
                n_pay += 1
                t = last_t = f.host_time_ns
                if pending is not None and t - pending.host_time_ns > timeout:
                    n_head_timeout += 1
                    pending = self._pending = None
                emit_payload[held] = data[4 : 4 + data[3]]
                n_with_payload += 1
                carrier[data[0] | data[1] << 8] = 0
                last_src = held_key
                last_had = True
                held = -1
                continue
            if not (
                fast_ok
                and aid == fd_id
                and len(data) == fd_len
                and not (f.is_error_frame or f.is_extended_id or f.is_remote_frame)
            ):
                # any other frame: write the state back, push, read it again
                if held >= 0:
                    self._hold_from_batch(
                        out, emit_pos, emit_data, emit_time, emit_unhealthy, emit_payload
                    )
                    n_sets -= 1  # counted when released
                    held = -1
                self._last_board_seq = last
                if last_src is not None:
                    self._last_key = _key(last_src)
                    self._last_had_payload = last_had
                if last_t is not None:
                    self._last_frame_ns = last_t
                    self._alive = True
                out += self.push(f)
                reload = True
                continue
            n_fast += 1
            t = f.host_time_ns
            last_t = t
            if pending is not None and t - pending.host_time_ns > timeout:
                n_head_timeout += 1
                pending = self._pending = None
            if held >= 0:
                # released by the next board frame, without payload
                n_no_payload += 1
                e = held_key[0] | held_key[1] << 8
                misses = carrier.get(e, 0)
                if misses < _MISSES_BEFORE_NO_WAIT:
                    carrier[e] = misses + 1
                last_src = held_key
                last_had = False
                held = -1
            bseq = data[60]
            if recent.get(bseq) == data:
                n_dup += 1
                continue
            recent[bseq] = data
            if last is None:
                last = bseq
            else:
                step = (bseq - last) & 0xFF
                if step == 1:
                    last = bseq
                elif 1 < step <= 128:
                    n_gaps += 1
                    n_lost += step - 1
                    last = bseq
                elif step == 0:
                    n_gaps += 1
                else:
                    n_ooo += 1
            mask = data[3]
            if mask == 0:
                n_empty += 1
                continue
            if st is None:
                n_without_status += 1
                unhealthy = 0
            elif not locked:
                n_unlocked += 1
                continue
            else:
                unhealthy = not_healthy & mask
                if unhealthy:
                    n_unhealthy_sets += 1
                    n_unhealthy_rx += unhealthy.bit_count()
            n_sets += 1
            emit_pos.append(len(out))
            out.append(None)
            emit_data.append(data)
            emit_time.append(t)
            emit_unhealthy.append(unhealthy)
            emit_payload.append(None)
            if (unknown < _MISSES_BEFORE_NO_WAIT or carrier) and carrier.get(
                data[0] | data[1] << 8, unknown
            ) < _MISSES_BEFORE_NO_WAIT:
                n_held += 1
                held = len(emit_pos) - 1
                held_key = data[:3]
                self._skip_seq = None
            else:
                last_src = data
                last_had = False
        if not reload:
            if held >= 0:
                self._hold_from_batch(
                    out, emit_pos, emit_data, emit_time, emit_unhealthy, emit_payload
                )
                n_sets -= 1  # counted when released
            self._last_board_seq = last
            if last_src is not None:
                self._last_key = _key(last_src)
                self._last_had_payload = last_had
            if last_t is not None:
                self._last_frame_ns = last_t
                self._alive = True
        if n_fast or n_pay:
            c["frames"] += n_fast + n_pay
            c["frames_arrival_fd"] += n_fast
            c["frames_arrival_payload"] += n_pay
            c["head_timeout"] += n_head_timeout
            c["duplicates"] += n_dup
            c["board_seq_gaps"] += n_gaps
            c["frames_lost"] += n_lost
            c["board_seq_out_of_order"] += n_ooo
            c["empty_mask"] += n_empty
            c["sets_without_status"] += n_without_status
            c["dropped_clock_unlocked"] += n_unlocked
            c["sets_with_unhealthy"] += n_unhealthy_sets
            c["unhealthy_receptions"] += n_unhealthy_rx
            c["sets"] += n_sets
            c["sets_fd"] += n_sets
            c["sets_held"] += n_held
            c["sets_no_payload"] += n_no_payload
            c["sets_with_payload"] += n_with_payload
        if not emit_pos:
            return cast(list[BoardEvent], out)
        cols = codec.unpack_arrival_fd_many(emit_data)
        sets = _new_arrival_sets(
            cols.emitter_id,
            cols.seq,
            emit_time,
            cols.rx_mask,
            cols.ticks,
            cols.rx_power_dbm,
            cols.fp_power_dbm,
            cols.board_seq,
            emit_unhealthy,
            emit_payload,
        )
        if len(emit_pos) == len(out):
            return cast(list[BoardEvent], sets)
        for pos, s in zip(emit_pos, sets, strict=True):
            out[pos] = s
        return cast(list[BoardEvent], out)

    def _hold_from_batch(
        self,
        out: list[BoardEvent | None],
        emit_pos: list[int],
        emit_data: list[bytes],
        emit_time: list[int],
        emit_unhealthy: list[int],
        emit_payload: list[bytes | None],
    ) -> None:
        """The batch path's waiting set (its last entry) becomes :attr:`held`."""
        del out[emit_pos.pop()]
        data = emit_data.pop()
        emitter_id, seq, mask, ticks, rxp, fpp, bseq = codec.unpack_arrival_fd(data)
        emit_payload.pop()
        self._held = _new_arrival_set(
            emitter_id, seq, emit_time.pop(), mask, ticks, rxp, fpp, bseq, emit_unhealthy.pop()
        )
        self._seg_chunks = []
        self._seg_count = 0
        self._skip_seq = None

    # ------------------------------------------------------------------------- arrival frames

    def _arrival_fd(self, frame: RawCanFrame) -> list[BoardEvent]:
        c = self._c
        data = frame.data
        if len(data) != codec.ARRIVAL_FD_LENGTH:
            c["wrong_length"] += 1
            _logger.debug("board: ARRIVAL_FD length %d, expected 64", len(data))
            return []
        c["frames_arrival_fd"] += 1
        if not self._version_ok:
            c["dropped_protocol_mismatch"] += 1
            return []
        try:
            emitter_id, seq, mask, ticks, rxp, fpp, bseq = codec.unpack_arrival_fd(data)
        except DecodeError:  # cannot happen after the length check; counted all the same
            c["decode_errors"] += 1
            return []
        recent = self._fd_recent
        if recent.get(bseq) == data:
            c["duplicates"] += 1
            return []
        recent[bseq] = data
        last = self._last_board_seq
        if last is None:
            self._last_board_seq = bseq
        else:
            step = (bseq - last) & 0xFF
            if step == 1:
                self._last_board_seq = bseq
            elif 1 < step <= 128:
                c["board_seq_gaps"] += 1
                c["frames_lost"] += step - 1
                self._last_board_seq = bseq
            elif step == 0:
                # same counter, other content: 256 frames lost, or a reboot we did not see
                c["board_seq_gaps"] += 1
                self._last_board_seq = bseq
            else:
                c["board_seq_out_of_order"] += 1
        if mask == 0:
            c["empty_mask"] += 1
            return []
        return self._emit(emitter_id, seq, frame.host_time_ns, mask, ticks, rxp, fpp, bseq, True)

    def _arrival_head(self, frame: RawCanFrame) -> list[BoardEvent]:
        c = self._c
        data = frame.data
        if len(data) != codec.CLASSIC_LENGTH:
            c["wrong_length"] += 1
            return []
        c["frames_arrival_head"] += 1
        if not self._version_ok:
            c["dropped_protocol_mismatch"] += 1
            return []
        if data == self._last_head:
            c["duplicates"] += 1
            return []
        head = codec.decode_arrival_head(data)
        if self._pending is not None:
            c["head_incomplete"] += 1
        self._pending = _PendingHead(head, frame.host_time_ns)
        self._last_head = data
        self._last_parts = {}
        return []

    def _arrival_delta(self, frame: RawCanFrame, part: int) -> list[BoardEvent]:
        c = self._c
        data = frame.data
        if len(data) != codec.CLASSIC_LENGTH:
            c["wrong_length"] += 1
            return []
        c["frames_arrival_delta"] += 1
        if not self._version_ok:
            c["dropped_protocol_mismatch"] += 1
            return []
        if self._last_parts.get(part) == data:
            c["duplicates"] += 1
            return []
        p = self._pending
        if p is None:
            c["delta_without_head"] += 1
            return []
        d = codec.decode_arrival_delta(data, part)
        if d.seq != p.seq:
            c["delta_seq_mismatch"] += 1
            self._pending = None
            return []
        if part != p.next_part:
            c["delta_out_of_order"] += 1
            self._pending = None
            return []
        if part == 0:
            if d.rx_mask == 0:
                c["empty_mask"] += 1
                self._pending = None
                return []
            p.mask = d.rx_mask
            p.parts = codec.classic_parts_needed(d.rx_mask)
        elif d.rx_mask != p.mask:
            c["delta_mask_mismatch"] += 1
            self._pending = None
            return []
        self._last_parts[part] = data
        p.deltas.extend(d.deltas_ticks)
        p.next_part = part + 1
        if p.next_part < p.parts:
            return []
        self._pending = None
        mask = p.mask
        ticks = [0] * MAX_RECEIVERS
        k = -1
        for i in range(MAX_RECEIVERS):
            if mask >> i & 1:
                ticks[i] = p.ts_ref if k < 0 else (p.ts_ref + p.deltas[k]) & _U40_MASK
                k += 1
        return self._emit(
            p.emitter_id, p.seq, p.host_time_ns, mask, tuple(ticks), None, None, None, False
        )

    def _emit(
        self,
        emitter_id: int,
        seq: int,
        host_time_ns: int,
        rx_mask: int,
        ticks: tuple[int, ...],
        rx_power_dbm: tuple[float, ...] | None,
        fp_power_dbm: tuple[float, ...] | None,
        board_seq: int | None,
        fd: bool,
    ) -> list[BoardEvent]:
        c = self._c
        st = self._status
        unhealthy = 0
        if st is None:
            c["sets_without_status"] += 1
        else:
            if not st.flags & 0x01:
                c["dropped_clock_unlocked"] += 1
                return []
            unhealthy = ~st.rx_healthy & rx_mask & 0xFF
            if unhealthy:
                c["sets_with_unhealthy"] += 1
                c["unhealthy_receptions"] += unhealthy.bit_count()
        s = ArrivalSet(
            emitter_id=emitter_id,
            seq=seq,
            host_time_ns=host_time_ns,
            rx_mask=rx_mask,
            ticks=ticks,
            rx_power_dbm=rx_power_dbm,
            fp_power_dbm=fp_power_dbm,
            board_seq=board_seq,
            unhealthy_mask=unhealthy,
        )
        if self._carrier.get(emitter_id, self._unknown_misses) < _MISSES_BEFORE_NO_WAIT:
            # protocol 2: wait (briefly) for the payload that follows the packet's frames
            c["sets_held"] += 1
            self._held = s
            self._skip_seq = None
            return []
        # sets, sets_fd, sets_classic count the sets emitted (a waiting set when released)
        c["sets"] += 1
        c["sets_fd" if fd else "sets_classic"] += 1
        self._last_key = (emitter_id, seq)
        self._last_had_payload = False
        return [s]

    # ------------------------------------------------------------------------- payloads

    def _release(self, payload: bytes | None = None) -> list[BoardEvent]:
        """The held set, with ``payload`` if it came; resets the segment state."""
        s = self._held
        if s is None:  # pragma: no cover - callers check
            return []
        c = self._c
        self._held = None
        c["sets"] += 1
        c["sets_classic" if s.board_seq is None else "sets_fd"] += 1  # only FD sets have it
        self._seg_count = 0
        self._last_key = (s.emitter_id, s.seq)
        self._last_had_payload = payload is not None
        if payload is None:
            if self._seg_chunks:
                c["payload_incomplete"] += 1
            self._seg_chunks = []
            c["sets_no_payload"] += 1
            misses = self._carrier.get(s.emitter_id, 0)
            if misses < _MISSES_BEFORE_NO_WAIT:
                self._carrier[s.emitter_id] = misses + 1
            return [s]
        self._seg_chunks = []
        self._carrier[s.emitter_id] = 0
        c["sets_with_payload"] += 1
        return [_with_payload(s, payload)]

    def _arrival_payload(self, frame: RawCanFrame) -> list[BoardEvent]:
        c = self._c
        data = frame.data
        if len(data) < 4 if frame.is_fd else len(data) != codec.CLASSIC_LENGTH:
            c["wrong_length"] += 1
            return []
        c["frames_arrival_payload"] += 1
        if not self._version_ok:
            c["dropped_protocol_mismatch"] += 1
            return []
        if self._info is not None and not self._payload_board:
            c["payload_dropped_protocol_1"] += 1
            return []
        if frame.is_fd:
            return self._payload_fd(data)
        return self._payload_segment(data)

    def _payload_fd(self, data: bytes) -> list[BoardEvent]:
        c = self._c
        try:
            p = codec.decode_arrival_payload_fd(data)
        except DecodeError:
            c["payload_bad_length"] += 1
            return []
        key = (p.emitter_id, p.seq)
        h = self._held
        if h is not None and (h.emitter_id, h.seq) == key:
            return self._release(p.payload)
        out = self._release() if h is not None else []
        self._unmatched(key, p.emitter_id)
        return out

    def _unmatched(self, key: tuple[int, int], emitter_id: int) -> None:
        """A payload that joins no waiting set: a repeat, a late one, or an orphan."""
        c = self._c
        if key != self._last_key:
            c["payload_orphan_dropped"] += 1
        elif self._last_had_payload:
            c["duplicates"] += 1
        else:
            # the set went out without it: its emitter does carry payloads, wait next time
            c["payload_late_dropped"] += 1
            self._carrier[emitter_id] = 0

    def _payload_segment(self, data: bytes) -> list[BoardEvent]:
        c = self._c
        try:
            seg = codec.decode_arrival_payload_segment(data)
        except DecodeError:
            c["payload_bad_segment"] += 1
            return []
        h = self._held
        chunks = self._seg_chunks
        if h is not None and seg.seq == h.seq:
            n = len(chunks)
            if n == 0 and seg.index == 0:
                self._seg_count = seg.count
                chunks.append(seg.chunk)
            elif n and seg.count == self._seg_count and seg.index == n:
                chunks.append(seg.chunk)
            elif n and seg.index == n - 1 and seg.chunk == chunks[-1]:
                c["payload_segment_duplicates"] += 1
                return []
            else:
                if not n or (seg.count == self._seg_count and seg.index > n):
                    c["payload_segments_lost"] += 1
                else:
                    c["payload_segment_out_of_order"] += 1
                self._seg_chunks = []
                self._skip_seq = seg.seq
                return self._release()
            if len(chunks) < self._seg_count:
                return []
            return self._release(b"".join(chunks))
        if seg.seq == self._skip_seq:
            return []  # the rest of a payload already counted
        out = self._release() if h is not None else []
        self._skip_seq = seg.seq
        last = self._last_key
        if seg.index == 0 and last is not None and last[1] == seg.seq:
            self._unmatched(last, last[0])
        else:
            c["payload_orphan_dropped"] += 1
        return out

    # ------------------------------------------------------------------------- board state

    def _board_status(self, frame: RawCanFrame) -> list[BoardEvent]:
        c = self._c
        data = frame.data
        if len(data) != codec.CLASSIC_LENGTH:
            c["wrong_length"] += 1
            return []
        c["frames_board_status"] += 1
        if data == self._status_data:
            c["duplicates"] += 1
            return []
        st = codec.decode_board_status(data, frame.host_time_ns)
        prev = self._status
        if prev is not None:
            rebooted = False
            if st.first_after_boot:
                c["board_reboot_flag"] += 1
                rebooted = True
            else:
                # the board's time must advance like ours: residual of the wrap-aware difference
                elapsed_ns = st.host_time_ns - prev.host_time_ns
                expected_ticks = round(elapsed_ns * TICKS_PER_S / 1e9)
                residual_ticks = wrap_diff_ticks(
                    st.board_time_ticks - expected_ticks, prev.board_time_ticks
                )
                if abs(residual_ticks) > self.reboot_tolerance_ns * TICKS_PER_S / 1e9:
                    c["board_reboot_time_jump"] += 1
                    rebooted = True
            if rebooted:
                c["board_reboots"] += 1
                _logger.debug("board: reboot detected (status %s)", data.hex())
                self._reset_sequence()
            if prev.clock_locked and not st.clock_locked:
                c["clock_unlock_events"] += 1
        elif not st.clock_locked:
            c["clock_unlock_events"] += 1
        if st.rx_overflow:
            c["board_rx_overflows"] += 1
        self._status = st
        self._status_data = data
        return [st]

    def _reset_sequence(self) -> None:
        self._last_board_seq = None
        self._fd_recent.clear()
        self._pending = None
        self._last_head = None
        self._last_parts = {}

    def _board_info(self, frame: RawCanFrame) -> list[BoardEvent]:
        c = self._c
        data = frame.data
        if len(data) != codec.CLASSIC_LENGTH:
            c["wrong_length"] += 1
            return []
        c["frames_board_info"] += 1
        prev = self._info
        if (
            prev is not None
            and data == self._info_data
            and frame.host_time_ns - prev.host_time_ns < self.duplicate_window_ns
        ):
            c["duplicates"] += 1
            return []
        info = codec.decode_board_info(data, frame.host_time_ns)
        ok = info.protocol_version in self.protocol_versions
        if not ok:
            c["protocol_version_mismatch"] += 1
        self._version_ok = ok
        self._payload_board = ok and info.protocol_version >= 2
        self._unknown_misses = 0 if self._payload_board else _MISSES_BEFORE_NO_WAIT
        if not self._payload_board:
            self._carrier.clear()  # protocol 1: no set waits
        self._info = info
        self._info_data = data
        return [info]
