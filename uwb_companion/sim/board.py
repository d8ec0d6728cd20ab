"""The simulated UWB hub board: real CAN frames from simulated packets, and drivers.

Stage: ``SimBoard`` and :func:`iter_sim_frames` are pure (time is an argument; randomness from
the generator given); :func:`run_sim_on_bus` and :func:`run_sim_on_pty` are the asyncio shell
that paces them in real time.

``SimBoard`` encodes with the daemon's own codec (:mod:`uwb_companion.board.codec`), so the two
cannot drift. What it emits (``protocol_version`` 2 by default, or 1; ``base_id`` + offset):

- ARRIVAL_FD (FD, one per heard packet, ``board_seq`` +1 per frame), or classic ARRIVAL_HEAD +
  DELTA parts (the codec leaves out receivers whose delta overflows an i16, as the spec says);
- protocol 2: ARRIVAL_PAYLOAD right after the frames of each packet whose ``SimPacket.state``
  is set (its neighbour-state payload, format 1: one FD frame or 3 classic segments);
- BOARD_STATUS at 1 Hz and at every change of flags or healthy mask (clock locked, RX
  overflow, first status after boot, calibration mode);
- BOARD_INFO at boot, every 10 s, and as the answer to BEACON_CONFIG (carrying the new own_id).

Protocol 2 also takes our BEACON_PAYLOAD (FD frame or classic segments) in
:meth:`SimBoard.handle_frame` and keeps the latest complete one (:attr:`SimBoard.own_payload`),
forgotten after 1 s without a new one, as the spec says. Protocol 1 ignores it.

Fault injection for tests: :meth:`SimBoard.inject_garbage`, :meth:`SimBoard.reboot` (board time
restarts at 0, board_seq at 0, first-after-boot status), :meth:`SimBoard.set_clock_locked`,
:meth:`SimBoard.set_receiver_healthy`, :meth:`SimBoard.signal_overflow`,
:meth:`SimBoard.lose_frames`, :meth:`SimBoard.duplicate_frames`, :meth:`SimBoard.lose_payloads`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any, Final, Protocol

import numpy as np

from uwb_companion.board import bustime, codec
from uwb_companion.board.payload import encode_neighbour_state
from uwb_companion.errors import DecodeError
from uwb_companion.model import (
    MAX_RECEIVERS,
    ArrivalSet,
    BoardInfo,
    BoardStatus,
    BoardStatusFlag,
    RawCanFrame,
)
from uwb_companion.sim.swarm import BoardClock, SimPacket, Swarm
from uwb_companion.timebase import WRAP_TICKS

__all__ = [
    "ARRIVAL_FD_FRAME_NS",
    "BEACON_PAYLOAD_TIMEOUT_NS",
    "BOARD_INFO_INTERVAL_NS",
    "BOARD_STATUS_INTERVAL_NS",
    "CLASSIC_FRAME_NS",
    "GARBAGE_KINDS",
    "FrameSink",
    "SimBoard",
    "SimStep",
    "iter_sim_frames",
    "run_sim",
    "run_sim_on_bus",
    "run_sim_on_pty",
]

_logger = logging.getLogger(__name__)

BOARD_STATUS_INTERVAL_NS: Final = 1_000_000_000
BOARD_INFO_INTERVAL_NS: Final = 10_000_000_000
FIRMWARE: Final = (1, 0, 0)
GARBAGE_KINDS: Final = ("other_id", "wrong_length", "random_payload", "unused_id")
ARRIVAL_FD_FRAME_NS: Final = 181_000
"""Bus time of one 64-byte ARRIVAL_FD at 1/5 Mbit/s with bit-rate switch (the spec's figure)."""
CLASSIC_FRAME_NS: Final = 125_000
"""Bus time of one 8-byte classic frame at 1 Mbit/s (111 bits + stuffing)."""
_GARBAGE_OFFSETS: Final = tuple(
    o for o, f in codec.FRAMES.items() if not f.to_board and f.length is not None
)
"""The board's fixed-length frames (0x00-0x04, 0x10, 0x11): garbage of the right kind."""
_UNUSED_OFFSETS: Final = tuple(o for o in range(codec.MAX_OFFSET + 1) if o not in codec.FRAMES)
"""Offsets in our range that the protocol does not use."""
BEACON_PAYLOAD_TIMEOUT_NS: Final = 1_000_000_000
"""No BEACON_PAYLOAD for this long: the board's beacons go out without payload (the spec)."""


class SimBoard:
    """The board: :meth:`frames` turns packets into the CAN frames the real board would send.

    Parameters
    ----------
    base_id : the protocol's base identifier (``[can].base_id``).
    fd : ARRIVAL_FD frames (True) or classic HEAD + DELTA.
    receiver_count : receivers fitted (4-8; BOARD_INFO and the healthy mask).
    own_id : the short address our UAV emits with (BOARD_INFO; BEACON_CONFIG changes it).
    rng : randomness for fault injection (garbage frames).
    clock : the board tick counter (use the swarm's: ``swarm.clock``).
    bus_limit : model the bus capacity: packets beyond it are dropped with RX_OVERFLOW.
    tx_queue_frames : the board's transmit queue, frames.
    protocol_version : 2 (payloads: ARRIVAL_PAYLOAD out, BEACON_PAYLOAD in) or 1 (neither).
    """

    def __init__(
        self,
        base_id: int = 0x300,
        fd: bool = True,
        receiver_count: int = 5,
        own_id: int = 0,
        rng: np.random.Generator | None = None,
        *,
        clock: BoardClock | None = None,
        temperature_c: int = 35,
        firmware: tuple[int, int, int] = FIRMWARE,
        bus_limit: bool = True,
        tx_queue_frames: int = 64,
        protocol_version: int = 2,
    ) -> None:
        if not 0 <= base_id <= 0x7FF - codec.MAX_OFFSET:
            raise ValueError(
                f"base_id must be in [0, {0x7FF - codec.MAX_OFFSET:#x}], got {base_id:#x}"
            )
        if protocol_version not in codec.PROTOCOL_VERSIONS:
            raise ValueError(f"protocol_version must be 1 or 2, got {protocol_version}")
        if not 1 <= receiver_count <= MAX_RECEIVERS:
            raise ValueError(f"receiver_count must be in [1, 8], got {receiver_count}")
        self.base_id = base_id
        self.protocol_version = protocol_version
        self.fd = fd
        self.receiver_count = receiver_count
        self.bus_limit = bus_limit
        self.tx_queue_frames = tx_queue_frames
        self._bus_busy_until_ns = 0
        self._boot_own_id = own_id
        self.own_id = own_id
        self.beacon_interval_ms = 0
        self.tx_power = 0
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self.clock = clock if clock is not None else BoardClock()
        self.temperature_c = temperature_c
        self.firmware = firmware
        self._booted = False
        self._shift_ticks = 0  # added to the clock: a reboot restarts board time at 0
        self._board_seq = 0
        self._healthy = (1 << receiver_count) - 1
        self._locked = True
        self._calibration = False
        self._overflow = False
        self._first_status = True
        self._status_due = False
        self._last_status_ns = 0
        self._last_info_ns = 0
        self._pending: list[RawCanFrame] = []
        self._garbage: list[tuple[str, ...]] = []
        self._lose = 0
        self._duplicate = 0
        self._lose_payloads = 0
        self._counts: collections.Counter[str] = collections.Counter()
        # protocol 2: our BEACON_PAYLOAD (latest complete) and the classic segments so far
        self._own_payload: bytes | None = None
        self._own_payload_ns = 0
        self._beacon_segments: list[bytes] = []
        self._beacon_count = 0
        self._now_ns = 0

    # ------------------------------------------------------------------------- state

    @property
    def rx_healthy(self) -> int:
        """The healthy mask BOARD_STATUS reports."""
        return self._healthy

    @property
    def clock_locked(self) -> bool:
        """The clock-locked flag."""
        return self._locked

    @property
    def tick_shift_ticks(self) -> int:
        """Added (mod 2^40) to the swarm's ticks since the last :meth:`reboot` (0 before)."""
        return self._shift_ticks

    def board_time_ticks(self, now_ns: int) -> int:
        """The board's 40-bit tick counter at sim time ``now_ns``."""
        return (self.clock.ticks_at(now_ns) + self._shift_ticks) % WRAP_TICKS

    def counters(self) -> dict[str, int]:
        """arrival_fd, arrival_head, arrival_delta, arrival_payload (frames), board_status,
        board_info, garbage, lost, duplicated, payloads_lost, beacon_config,
        beacon_config_invalid, beacon_payload (complete payloads taken),
        beacon_payload_invalid, beacon_payload_ignored (protocol 1), beacon_payload_expired,
        packets_dropped_empty, bus_overflow_dropped."""
        return dict(self._counts)

    def own_payload_at(self, now_ns: int) -> bytes | None:
        """The payload our beacons carry at ``now_ns``: the latest complete BEACON_PAYLOAD,
        ``None`` before the first or once 1 s has passed without a new one (protocol 2)."""
        p = self._own_payload
        if p is None:
            return None
        if now_ns - self._own_payload_ns > BEACON_PAYLOAD_TIMEOUT_NS:
            self._own_payload = None
            self._counts["beacon_payload_expired"] += 1
            return None
        return p

    @property
    def own_payload(self) -> bytes | None:
        """:meth:`own_payload_at` the latest time the board saw (a ``frames`` or
        ``handle_frame`` call)."""
        return self.own_payload_at(self._now_ns)

    # ------------------------------------------------------------------------- faults

    def inject_garbage(self, count: int = 1, kinds: Sequence[str] = GARBAGE_KINDS) -> None:
        """Add ``count`` bad frames to the next :meth:`frames`, of the given kinds (drawn in
        turn at random): ``other_id`` (another device's frame), ``wrong_length`` (our ids),
        ``random_payload`` (our ids, right length, random bytes: may decode as a status with
        odd flags), ``unused_id`` (an id in our range the protocol does not use)."""
        bad = [k for k in kinds if k not in GARBAGE_KINDS]
        if bad or not kinds:
            raise ValueError(f"garbage kinds must be among {GARBAGE_KINDS}, got {list(kinds)}")
        self._garbage.extend([tuple(kinds)] * count)

    def reboot(self, now_ns: int) -> None:
        """The board restarts at ``now_ns``: board time from 0, board_seq from 0, BOARD_INFO and
        a first-after-boot BOARD_STATUS, BEACON_CONFIG forgotten."""
        self._shift_ticks = -self.clock.ticks_at(now_ns)
        self._board_seq = 0
        self._booted = False
        self._first_status = True
        self._overflow = False
        self._bus_busy_until_ns = 0
        self.own_id = self._boot_own_id
        self.beacon_interval_ms = 0
        self._counts["reboots"] += 1

    def set_clock_locked(self, locked: bool) -> None:
        """Set the clock-locked flag (a status goes out at the next :meth:`frames` on change)."""
        if locked != self._locked:
            self._locked = locked
            self._status_due = True

    def set_receiver_healthy(self, index: int, healthy: bool) -> None:
        """Mark receiver ``index`` healthy or not in BOARD_STATUS (its timestamps still flow)."""
        if not 0 <= index < self.receiver_count:
            raise ValueError(f"receiver index must be in [0, {self.receiver_count}), got {index}")
        new = self._healthy | (1 << index) if healthy else self._healthy & ~(1 << index)
        if new != self._healthy:
            self._healthy = new
            self._status_due = True

    def set_calibration_mode(self, on: bool) -> None:
        """Set the calibration-mode flag."""
        if on != self._calibration:
            self._calibration = on
            self._status_due = True

    def signal_overflow(self) -> None:
        """The board dropped receptions: the next status carries RX_OVERFLOW."""
        if not self._overflow:
            self._overflow = True
            self._status_due = True

    def lose_frames(self, count: int = 1) -> None:
        """The next ``count`` arrival frames are lost on the bus (FD: a board_seq gap)."""
        self._lose += count

    def duplicate_frames(self, count: int = 1) -> None:
        """The next ``count`` arrival frames are sent twice."""
        self._duplicate += count

    def lose_payloads(self, count: int = 1) -> None:
        """The ARRIVAL_PAYLOAD frames of the next ``count`` packets with a payload are lost
        (their arrival frames still go out)."""
        self._lose_payloads += count

    # ------------------------------------------------------------------------- frames

    def _frame(self, offset: int, data: bytes, now_ns: int, fd: bool = False) -> RawCanFrame:
        return RawCanFrame(
            arbitration_id=self.base_id + offset,
            data=data,
            host_time_ns=now_ns,
            is_fd=fd,
            bitrate_switch=fd,
        )

    def _status(self, now_ns: int) -> RawCanFrame:
        flags = BoardStatusFlag.CLOCK_LOCKED if self._locked else BoardStatusFlag(0)
        if self._overflow:
            flags |= BoardStatusFlag.RX_OVERFLOW
        if self._first_status:
            flags |= BoardStatusFlag.FIRST_AFTER_BOOT
        if self._calibration:
            flags |= BoardStatusFlag.CALIBRATION_MODE
        status = BoardStatus(
            host_time_ns=now_ns,
            board_time_ticks=self.board_time_ticks(now_ns),
            rx_healthy=self._healthy,
            flags=int(flags),
            temperature_c=self.temperature_c,
        )
        self._first_status = False
        self._overflow = False
        self._status_due = False
        self._last_status_ns = now_ns
        self._counts["board_status"] += 1
        return self._frame(codec.BOARD_STATUS_OFFSET, codec.encode_board_status(status), now_ns)

    def _info(self, now_ns: int) -> RawCanFrame:
        info = BoardInfo(
            host_time_ns=now_ns,
            protocol_version=self.protocol_version,
            receiver_count=self.receiver_count,
            firmware=self.firmware,
            own_id=self.own_id,
        )
        self._last_info_ns = now_ns
        self._counts["board_info"] += 1
        return self._frame(codec.BOARD_INFO_OFFSET, codec.encode_board_info(info), now_ns)

    def _garbage_frame(self, kinds: tuple[str, ...], now_ns: int) -> RawCanFrame:
        g = self._rng
        kind = GARBAGE_KINDS.index(kinds[int(g.integers(0, len(kinds)))])
        if kind == 0:  # a frame of another device on the bus
            aid = int(g.integers(0, 0x800))
            while self.base_id <= aid <= self.base_id + codec.MAX_OFFSET:
                aid = int(g.integers(0, 0x800))
            n = int(g.integers(0, 9))
            return RawCanFrame(arbitration_id=aid, data=g.bytes(n), host_time_ns=now_ns)
        offsets = _GARBAGE_OFFSETS
        off = offsets[int(g.integers(0, len(offsets)))]
        if kind == 1:  # our id, wrong length
            n = int(g.integers(0, 8)) if off else int(g.integers(0, 64))
            return self._frame(off, g.bytes(n), now_ns, fd=off == 0)
        if kind == 2:  # our id, right length, random bytes
            n = codec.ARRIVAL_FD_LENGTH if off == 0 else codec.CLASSIC_LENGTH
            return self._frame(off, g.bytes(n), now_ns, fd=off == 0)
        # an id inside our range that the protocol does not use
        return self._frame(
            _UNUSED_OFFSETS[int(g.integers(0, len(_UNUSED_OFFSETS)))], g.bytes(8), now_ns
        )

    def _arrival_frames(self, a: ArrivalSet, now_ns: int) -> list[RawCanFrame]:
        if self._shift_ticks:
            ticks = tuple(
                (t + self._shift_ticks) % WRAP_TICKS if a.rx_mask >> i & 1 else 0
                for i, t in enumerate(a.ticks)
            )
            a = replace(a, ticks=ticks)
        if self.fd:
            a = replace(a, board_seq=self._board_seq)
            self._board_seq = (self._board_seq + 1) & 0xFF
            self._counts["arrival_fd"] += 1
            return [self._frame(0, codec.encode_arrival_fd(a), now_ns, fd=True)]
        parts = codec.encode_arrival_classic(a)
        self._counts["arrival_head"] += 1
        self._counts["arrival_delta"] += len(parts) - 1
        return [self._frame(off, data, now_ns) for off, data in parts]

    def _payload(self, p: SimPacket) -> bytes | None:
        """The payload this packet carries on the air (protocol 2 and a state), else None."""
        if self.protocol_version < 2 or p.state is None:
            return None
        return encode_neighbour_state(p.state)

    def _payload_frames(self, a: ArrivalSet, payload: bytes, now_ns: int) -> list[RawCanFrame]:
        frames = codec.encode_arrival_payload(a.emitter_id, a.seq, payload, fd=self.fd)
        self._counts["arrival_payload"] += len(frames)
        return [self._frame(off, data, now_ns, fd=self.fd) for off, data in frames]

    def _bus_accepts(self, p: SimPacket, payload: bytes | None) -> bool:
        """The bus as a queue: the packet's frames (and its payload frames) wait for the bus
        from the packet's time; when the board's TX queue (``tx_queue_frames``) is full the
        packet is dropped and RX_OVERFLOW set, as the board would (FD about 5,500 packets/s
        without payloads, 3,800 with a 16-byte one; classic with 5 receivers about 2,700 and
        1,330)."""
        if self.fd:
            cost = ARRIVAL_FD_FRAME_NS
            if payload is not None:
                cost += round(bustime.can_fd_frame_s(codec.fd_length(4 + len(payload))) * 1e9)
        else:
            cost = CLASSIC_FRAME_NS * (1 + codec.classic_parts_needed(p.arrival.rx_mask))
            if payload is not None:
                cost += CLASSIC_FRAME_NS * -(-len(payload) // 6)
        start = max(self._bus_busy_until_ns, p.time_ns)
        limit = self.tx_queue_frames * (ARRIVAL_FD_FRAME_NS if self.fd else CLASSIC_FRAME_NS)
        if start - p.time_ns > limit:
            self._counts["bus_overflow_dropped"] += 1
            self.signal_overflow()
            return False
        self._bus_busy_until_ns = start + cost
        return True

    def frames(self, packets: Sequence[SimPacket], now_ns: int) -> list[RawCanFrame]:
        """The frames the board sends by ``now_ns`` for these packets (in order), plus the
        BOARD_INFO / BOARD_STATUS that are due. Lost packets produce nothing."""
        out: list[RawCanFrame] = list(self._pending)
        self._pending.clear()
        self._now_ns = max(self._now_ns, now_ns)
        if not self._booted:
            self._booted = True
            out.append(self._info(now_ns))
            out.append(self._status(now_ns))
        elif self._status_due:
            out.append(self._status(now_ns))
        out.extend(self._garbage_frame(k, now_ns) for k in self._garbage)
        self._counts["garbage"] += len(self._garbage)
        self._garbage.clear()
        for p in packets:
            if p.lost or p.arrival.rx_mask == 0:
                self._counts["packets_dropped_empty"] += 1
                continue
            payload = self._payload(p)
            if self.bus_limit and not self._bus_accepts(p, payload):
                continue
            fr = self._arrival_frames(p.arrival, now_ns)
            pay: list[RawCanFrame] = []
            if payload is not None:
                if self._lose_payloads:
                    self._lose_payloads -= 1
                    self._counts["payloads_lost"] += 1
                else:
                    pay = self._payload_frames(p.arrival, payload, now_ns)
            if self._lose:
                self._lose -= 1
                self._counts["lost"] += 1
                continue
            out.extend(fr)
            out.extend(pay)
            if self._duplicate:  # the arrival frames (not the payload) go out again
                self._duplicate -= 1
                self._counts["duplicated"] += 1
                out.extend(fr)
        if now_ns - self._last_status_ns >= BOARD_STATUS_INTERVAL_NS:
            out.append(self._status(now_ns))
        if now_ns - self._last_info_ns >= BOARD_INFO_INTERVAL_NS:
            out.append(self._info(now_ns))
        return out

    def handle_frame(self, frame: RawCanFrame, now_ns: int) -> list[RawCanFrame]:
        """A frame from the companion. BEACON_CONFIG sets own_id / interval / power and is
        answered with a BOARD_INFO (returned); BEACON_PAYLOAD (protocol 2) sets the payload of
        our beacons (:attr:`own_payload`); anything else is ignored."""
        self._now_ns = max(self._now_ns, now_ns)
        if frame.arbitration_id == self.base_id + codec.BEACON_PAYLOAD_OFFSET:
            self._beacon_payload(frame, now_ns)
            return []
        if frame.arbitration_id != self.base_id + codec.BEACON_CONFIG_OFFSET:
            return []
        try:
            cfg = codec.decode_beacon_config(frame.data)
        except DecodeError as exc:
            self._counts["beacon_config_invalid"] += 1
            _logger.debug("sim board: bad BEACON_CONFIG: %s", exc)
            return []
        self._counts["beacon_config"] += 1
        self.own_id = cfg.own_id
        self.beacon_interval_ms = cfg.interval_ms
        self.tx_power = cfg.tx_power
        _logger.info(
            "sim board: BEACON_CONFIG own_id %#06x, interval %d ms, tx_power %d",
            cfg.own_id,
            cfg.interval_ms,
            cfg.tx_power,
        )
        return [self._info(now_ns)]

    def _beacon_payload(self, frame: RawCanFrame, now_ns: int) -> None:
        c = self._counts
        if self.protocol_version < 2:
            c["beacon_payload_ignored"] += 1
            return
        try:
            if frame.is_fd:
                self._take_beacon_payload(codec.decode_beacon_payload_fd(frame.data), now_ns)
                return
            seg = codec.decode_beacon_payload_segment(frame.data)
        except DecodeError as exc:
            c["beacon_payload_invalid"] += 1
            _logger.debug("sim board: bad BEACON_PAYLOAD: %s", exc)
            return
        segs = self._beacon_segments
        if seg.index == 0:
            if segs:
                c["beacon_payload_invalid"] += 1  # the previous one never completed
            self._beacon_segments = segs = [seg.chunk]
            self._beacon_count = seg.count
        elif segs and seg.count == self._beacon_count and seg.index == len(segs):
            segs.append(seg.chunk)
        else:
            c["beacon_payload_invalid"] += 1
            self._beacon_segments = []
            return
        if len(segs) == self._beacon_count:
            self._beacon_segments = []
            # the segments carry 7 bytes each, the last zero-padded (the format says its length)
            self._take_beacon_payload(b"".join(segs), now_ns)

    def _take_beacon_payload(self, payload: bytes, now_ns: int) -> None:
        self._counts["beacon_payload"] += 1
        if self._counts["beacon_payload"] == 1:
            _logger.info("sim board: first BEACON_PAYLOAD taken (%d bytes)", len(payload))
        self._own_payload = payload or None  # an empty payload: beacons without one
        self._own_payload_ns = now_ns


# ----------------------------------------------------------------------------- drivers


@dataclass(frozen=True, slots=True, kw_only=True)
class SimStep:
    """One step of a simulation run: the frames sent at ``now_ns`` and the packets behind them."""

    now_ns: int
    frames: list[RawCanFrame]
    packets: list[SimPacket]


def _sync_beacon(swarm: Swarm, board: SimBoard, now_ns: int) -> None:
    """Our own beacons follow the board's BEACON_CONFIG (and stop at a reboot)."""
    if swarm.own_beacon_interval_ms != board.beacon_interval_ms:
        swarm.set_own_beacon(board.beacon_interval_ms, now_ns)


def iter_sim_frames(
    swarm: Swarm, board: SimBoard, duration_s: float, *, step_s: float = 0.01
) -> Iterator[SimStep]:
    """As fast as possible: steps of ``step_s`` sim time until ``duration_s`` (sim time = the
    frames' ``host_time_ns``). A packet's frames go out at the end of its step."""
    if not step_s > 0:
        raise ValueError(f"step_s must be > 0, got {step_s}")
    step_ns = max(1, round(step_s * 1e9))
    end_ns = round(duration_s * 1e9)
    now = max(swarm.time_ns, 0)
    while now < end_ns:
        now = min(now + step_ns, end_ns)
        _sync_beacon(swarm, board, now)
        packets = swarm.advance(now)
        yield SimStep(now_ns=now, frames=board.frames(packets, now), packets=packets)


class FrameSink(Protocol):
    """Where a real-time run sends frames (a python-can bus, an slcan pty peer)."""

    async def send(self, frames: list[RawCanFrame]) -> int:
        """Send a batch; returns how many were sent."""
        ...

    def received(self) -> list[RawCanFrame]:
        """Frames from the companion since the last call (non-blocking)."""
        ...


class _BusSink:
    """A python-can bus: sends and polls in a worker thread (the loop never blocks on it)."""

    def __init__(self, bus: Any) -> None:
        self._bus = bus
        self._inbox: collections.deque[RawCanFrame] = collections.deque(maxlen=10_000)
        self.errors = 0

    def _send_blocking(self, frames: list[RawCanFrame]) -> int:
        import can

        sent = 0
        for f in frames:
            msg = can.Message(
                arbitration_id=f.arbitration_id,
                data=f.data,
                is_extended_id=f.is_extended_id,
                is_fd=f.is_fd,
                bitrate_switch=f.bitrate_switch,
            )
            try:
                self._bus.send(msg, timeout=0.1)
                sent += 1
            except can.CanError as exc:
                self.errors += 1
                _logger.debug("sim: bus send failed: %s", exc)
        while True:
            try:
                m = self._bus.recv(0)
            except can.CanError as exc:
                _logger.debug("sim: bus recv failed: %s", exc)
                break
            if m is None:
                break
            if m.is_error_frame or m.is_remote_frame:
                continue
            self._inbox.append(
                RawCanFrame(
                    arbitration_id=m.arbitration_id,
                    data=bytes(m.data),
                    host_time_ns=time.monotonic_ns(),
                    is_fd=m.is_fd,
                    is_extended_id=m.is_extended_id,
                    bitrate_switch=m.bitrate_switch,
                )
            )
        return sent

    async def send(self, frames: list[RawCanFrame]) -> int:
        return await asyncio.to_thread(self._send_blocking, frames)

    def received(self) -> list[RawCanFrame]:
        out = list(self._inbox)
        self._inbox.clear()
        return out


class _PtySink:
    """The slcan pty peer of :mod:`uwb_companion.sim.slcan_pty` (created without ``on_frame``,
    so the host's frames wait in its thread-safe ``received`` deque)."""

    def __init__(self, peer: Any) -> None:
        self._peer = peer

    async def send(self, frames: list[RawCanFrame]) -> int:
        n: int = await self._peer.write_frames_async(frames)
        return n

    def received(self) -> list[RawCanFrame]:
        out: list[RawCanFrame] = []
        box = self._peer.received
        with contextlib.suppress(IndexError):
            while True:
                out.append(box.popleft())
        return out


async def run_sim(
    sink: FrameSink,
    swarm: Swarm,
    board: SimBoard,
    duration_s: float | None,
    *,
    stop: asyncio.Event | None = None,
    step_s: float = 0.005,
    on_step: Callable[[SimStep], None] | None = None,
    powered: Callable[[], bool] | None = None,
) -> dict[str, int]:
    """Play the swarm and board in real time into ``sink`` until ``duration_s`` (``None``: until
    ``stop`` is set). Sim time 0 is the call time; frames carry host monotonic ns. Companion
    frames (BEACON_CONFIG) are answered. Returns counters.

    ``powered``: the board stays off (sends nothing, has not booted) until this first returns
    True; the swarm runs meanwhile (its packets are counted as ``packets_unpowered``)."""
    stop = stop if stop is not None else asyncio.Event()
    is_on = powered is None
    step_ns = max(1, round(step_s * 1e9))
    end_ns = None if duration_s is None else round(duration_s * 1e9)
    t0 = time.monotonic_ns() - max(swarm.time_ns, 0)
    counts: collections.Counter[str] = collections.Counter()
    next_ns = max(swarm.time_ns, 0)
    while not stop.is_set():
        now = time.monotonic_ns() - t0
        if end_ns is not None:
            now = min(now, end_ns)
        out: list[RawCanFrame] = []
        received = sink.received()
        if not is_on and powered is not None and (received or powered()):
            # (frames from the host mean it has opened the channel: the board is up)
            is_on = True
            _logger.info("sim board: powered at sim time %.3f s", now * 1e-9)
        _sync_beacon(swarm, board, now)
        packets = swarm.advance(now)
        if is_on:
            out.extend(board.frames(packets, now))
        else:
            counts["packets_unpowered"] += len(packets)
        for f in received:  # after frames(): a boot's BOARD_INFO goes out first
            out.extend(board.handle_frame(f, now))
        if out:
            host = t0 + now
            out = [replace(f, host_time_ns=host) for f in out]
            counts["frames_sent"] += await sink.send(out)
            counts["frames"] += len(out)
        counts["packets"] += len(packets)
        if on_step is not None:
            on_step(SimStep(now_ns=now, frames=out, packets=packets))
        if end_ns is not None and now >= end_ns:
            break
        next_ns += step_ns
        delay = (next_ns - (time.monotonic_ns() - t0)) * 1e-9
        if delay > 0:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(delay):
                    await stop.wait()
        else:
            next_ns = time.monotonic_ns() - t0  # fell behind: do not try to catch up in a burst
            await asyncio.sleep(0)
    counts["frames_dropped"] = counts["frames"] - counts["frames_sent"]
    return dict(counts)


async def run_sim_on_bus(
    bus: Any,
    swarm: Swarm,
    board: SimBoard,
    duration_s: float | None,
    *,
    stop: asyncio.Event | None = None,
    step_s: float = 0.005,
    on_step: Callable[[SimStep], None] | None = None,
) -> dict[str, int]:
    """:func:`run_sim` on a python-can bus (virtual in-process, socketcan, slcan, …); it also
    polls the bus for BEACON_CONFIG. The caller owns (and shuts down) the bus."""
    sink = _BusSink(bus)
    counts = await run_sim(
        sink, swarm, board, duration_s, stop=stop, step_s=step_s, on_step=on_step
    )
    counts["bus_errors"] = sink.errors
    return counts


async def run_sim_on_pty(
    peer: Any,
    swarm: Swarm,
    board: SimBoard,
    duration_s: float | None,
    *,
    stop: asyncio.Event | None = None,
    step_s: float = 0.005,
    on_step: Callable[[SimStep], None] | None = None,
    boot_on_open: bool = True,
) -> dict[str, int]:
    """:func:`run_sim` on an open :class:`~uwb_companion.sim.slcan_pty.SlcanPtyPeer` (made
    without ``on_frame``): frames go out as slcan lines while the host has the channel open;
    the host's BEACON_CONFIG is answered. With ``boot_on_open`` the board boots (BOARD_INFO,
    first status) when the host first opens the channel, as if both were powered together,
    instead of booting into a closed adapter and being heard only at the next 10 s info."""
    sink = _PtySink(peer)
    powered: Callable[[], bool] | None = None
    if boot_on_open:

        def powered() -> bool:
            return bool(peer.channel_open)

    return await run_sim(
        sink, swarm, board, duration_s, stop=stop, step_s=step_s, on_step=on_step, powered=powered
    )
