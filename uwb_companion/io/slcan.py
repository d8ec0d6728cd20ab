"""slcan (a USB-CAN adapter's serial line protocol) as a python-can bus that keeps up with FD.

Stage: shell (a serial port or pty, the host clock). Output:
:class:`~uwb_companion.model.RawCanFrame` records (:meth:`FastSlcanBus.recv_frames`,
``host_time_ns`` = ``time.monotonic_ns()`` of the read that completed the line: every frame of
one read shares it), or python-can ``Message``s through the stock ``recv``.
:class:`~uwb_companion.io.can_bus.CanReader` drives it on its own thread.

Stock slcan (python-can 4.6) reads one byte per syscall (~0.7 k FD frames/s). :class:`FastSlcanBus`
reads what is waiting (one ``os.read`` of up to 64 KiB), parses the lines straight into records
(no python-can ``Message``; a read of whole 64-byte FD lines, the board's ARRIVAL_FD stream, in
one ``unhexlify``; the protocol-2 stream's lines through a memo of their first 5 bytes: ~1 µs
of CPU a frame offline, ~2.4 % of a core for the reader thread at 7,600 frames/s live, wake-ups
and syscalls included) and survives garbage lines (counted in :attr:`FastSlcanBus.bad_lines`,
never raised).

Invariants: a line longer than any slcan line (:data:`_SLCAN_LINE_MAX`) is dropped up to its
terminator and counted; the fast paths give the same records and counts as the line-by-line
parser (``tests/io/test_can_bus_slcan.py``).
"""

from __future__ import annotations

import binascii
import collections
import contextlib
import dataclasses
import logging
import os
import select
import time
from collections.abc import Callable, Iterable
from typing import Any, Final, cast

import can
from can.interfaces.slcan import slcanBus

from uwb_companion.model import RawCanFrame

__all__ = ["SLCAN_BITRATES", "SLCAN_DATA_BITRATES", "FastSlcanBus"]

_logger = logging.getLogger(__name__)

_FD_LENGTHS: Final = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
# slcan line kinds: first byte -> (extended, fd, remote, bitrate switch, id digits, max id)
_SLCAN_KINDS: Final[dict[int, tuple[bool, bool, bool, bool, int, int]]] = {
    ord("t"): (False, False, False, False, 3, 0x7FF),
    ord("T"): (True, False, False, False, 8, 0x1FFFFFFF),
    ord("r"): (False, False, True, False, 3, 0x7FF),
    ord("R"): (True, False, True, False, 8, 0x1FFFFFFF),
    ord("d"): (False, True, False, False, 3, 0x7FF),
    ord("D"): (True, True, False, False, 8, 0x1FFFFFFF),
    ord("b"): (False, True, False, True, 3, 0x7FF),
    ord("B"): (True, True, False, True, 8, 0x1FFFFFFF),
}
_HEX_DIGITS: Final = {ord(c): int(c, 16) for c in "0123456789abcdefABCDEF"}
"""A hex digit's value: what the id and DLC digits may be (``int(digits, 16)`` would also take
whitespace around them, a sign, ``_`` between them and a ``0x`` prefix: ``t 7F1AA``,
``t-001AA`` and ``t0x11AA`` would be frames). The data digits go through ``binascii.unhexlify``,
as strict (``bytes.fromhex`` would skip whitespace)."""
_READ_BYTES: Final = 65536

# what python-can 4.6's slcanBus.set_bitrate accepts ("S0"-"S9", "Y2"/"Y5")
SLCAN_BITRATES: Final = frozenset(
    (10_000, 20_000, 50_000, 83_300, 100_000, 125_000, 250_000, 500_000, 750_000, 1_000_000)
)
SLCAN_DATA_BITRATES: Final = frozenset((2_000_000, 5_000_000))

# the dominant line: a 64-byte FD frame with a standard id, "b" (bit-rate switch) or "d",
# 3 id digits, DLC "F", 128 hex digits: parsed by a shorter path (same result, same checks)
_FD64_STD_LINE_LENGTH: Final = 1 + 3 + 1 + 2 * 64
_SLCAN_LINE_MAX: Final = 160
"""Longest slcan line we keep, bytes: the longest real one ("D", 8 id digits, DLC, 128 data
digits, a 4-digit timestamp) is 142. A longer run without ``\r`` is dropped and counted."""
_ID_CACHE_MAX: Final = 4096
"""Line heads :meth:`FastSlcanBus._parse_lines` remembers at most (a board uses a few)."""
_DLC_F_BYTES: Final = bytes(range(0x0F, 256, 16))
"""The bytes whose low digit is F (id digit 3 + DLC F, in :meth:`FastSlcanBus._fd64_chunk`)."""

# A trusted constructor for the parser's shorter paths: RawCanFrame's generated __init__
# (frozen: one object.__setattr__ per field, then __post_init__'s checks) costs ~1.8 µs, more
# than parsing the line; filling its slots with the descriptors' __set__ (object.__new__, then
# eight C calls) ~0.7 µs. Cheaper still (~0.3 µs): fill the slots of a plain class of the same
# layout (_FrameSlots: RawCanFrame's __slots__, no frozen __setattr__; eight plain attribute
# stores), then make it a RawCanFrame (CPython allows __class__ assignment between two classes
# of the same slots: the object is then exactly what the generated __init__ makes). The values
# are checked by the parser (id <= 0x7FF, at most 64 bytes). The field list is checked here;
# the slots are filled in three places (_new_frame, and inlined in FastSlcanBus._fd64_chunk and
# _parse_lines, where a call costs a fifth of a line), and each is run once at import
# (_check_trusted_constructors) and its record compared with the validated constructor's, so
# a field added to RawCanFrame but missed in one of them fails at import instead of being left
# unset; tests/io/test_can_bus_slcan.py checks the records equal the validated parser's.
_FRAME_FIELDS: Final = (
    "arbitration_id",
    "data",
    "host_time_ns",
    "is_fd",
    "is_extended_id",
    "is_error_frame",
    "is_remote_frame",
    "bitrate_switch",
)
if tuple(f.name for f in dataclasses.fields(RawCanFrame)) != _FRAME_FIELDS:  # pragma: no cover
    raise ImportError("RawCanFrame's fields changed: update slcan._FrameSlots")


class _FrameSlots:
    """RawCanFrame's slots on a mutable class: filled, then turned into a RawCanFrame."""

    __slots__ = _FRAME_FIELDS
    arbitration_id: int
    data: bytes
    host_time_ns: int
    is_fd: bool
    is_extended_id: bool
    is_error_frame: bool
    is_remote_frame: bool
    bitrate_switch: bool


_FRAME_SLOTS: Final[Callable[[], Any]] = _FrameSlots  # Any: it becomes a RawCanFrame


def _new_frame(
    arbitration_id: int,
    data: bytes,
    host_time_ns: int,
    is_fd: bool,
    is_extended_id: bool,
    is_remote_frame: bool,
    bitrate_switch: bool,
) -> RawCanFrame:
    """``RawCanFrame(...)`` of a data or remote frame, without the checks (the parser's
    values: an id within its kind's range, at most 64 bytes)."""
    f = _FRAME_SLOTS()
    f.arbitration_id = arbitration_id
    f.data = data
    f.host_time_ns = host_time_ns
    f.is_fd = is_fd
    f.is_extended_id = is_extended_id
    f.is_error_frame = False
    f.is_remote_frame = is_remote_frame
    f.bitrate_switch = bitrate_switch
    f.__class__ = RawCanFrame
    frame: RawCanFrame = f
    return frame


def _new_std_fd_frame(
    arbitration_id: int, data: bytes, host_time_ns: int, bitrate_switch: bool
) -> RawCanFrame:
    """``RawCanFrame(...)`` of an FD data frame with a standard id, without the checks."""
    return _new_frame(arbitration_id, data, host_time_ns, True, False, False, bitrate_switch)


class FastSlcanBus(slcanBus):
    """slcan that reads every waiting byte per syscall, and never raises on a garbage line.

    python-can 4.6.1's ``slcanBus._read`` reads one byte per ``read(1)`` call (~0.7 k FD
    frames/s over a pty). Upstream fix: python-can PR #2028 (merged, not released in 4.6.1);
    drop this subclass once a release with it is the minimum version.

    Also: a line that is not a valid frame (noise while the adapter starts, a half line after a
    reconnect) is counted in :attr:`bad_lines` and skipped, where the stock parser raises
    ``ValueError`` out of ``recv``. ``fileno()`` is hidden, since this bus buffers lines and a
    ``select`` on the fd would miss them. ``shutdown()`` tolerates an adapter that is already
    gone (the stock one raises when the other end closed).
    """

    def __init__(
        self,
        channel: str,
        *,
        tty_baudrate: int,
        bitrate: int,
        data_bitrate: int | None,
        sleep_after_open: float = 0.0,
        **kwargs: Any,
    ) -> None:
        self._init_parser()
        self._defer_open = True  # the stock __init__ sends "O" before any rate: skip that one
        super().__init__(
            channel,
            tty_baudrate=tty_baudrate,
            bitrate=None,
            sleep_after_open=sleep_after_open,
            timeout=0.001,
            **kwargs,
        )
        # set both rates in one close/set/open sequence: "C", "S8", "Y5" (FD), then "O"
        self._defer_open = False
        with can.exceptions.error_check(exception_type=can.CanInitializationError):
            self.set_bitrate(bitrate, data_bitrate)
        if data_bitrate:
            self._can_protocol = can.CanProtocol.CAN_FD

    def _init_parser(self) -> None:
        """The line parser's state (also what a test needs to drive the parser without a
        port: ``FastSlcanBus.__new__``, this, and a ``_read_chunk`` of its own)."""
        self.bad_lines = 0
        self.long_lines = 0  # of bad_lines: runs longer than _SLCAN_LINE_MAX, dropped
        self._discarding = False  # inside such a run: drop up to its terminator
        self._lines: collections.deque[bytes] = collections.deque()
        self._rxbuf = bytearray()
        self._fill_time_ns = 0
        # the first 5 bytes of standard-id FD lines -> (id, bit-rate switch, line length)
        self._std_heads: dict[bytes, tuple[int, bool, int]] = {}

    def _fill(
        self, timeout: float | None, frames: list[RawCanFrame] | None = None, room: int = 0
    ) -> None:
        """Read what is waiting (waiting up to ``timeout`` for the first byte) into lines.

        One ``os.read`` of up to 64 KiB per wake-up on a real fd (pyserial opens it
        non-blocking); ports without an fd (``socket://`` URLs…) go through pyserial. Lines are
        stored without their ``\r``; a line ended by a bell (``\a``, a NACK) keeps the bell.
        :attr:`_fill_time_ns` is the host time of the read that completed the lines: every
        line of one read shares it.

        With ``frames``: a read made only of whole 64-byte standard-id FD lines (the board's
        ARRIVAL_FD stream), at most ``room`` of them, is parsed straight into ``frames``
        (:meth:`_fd64_chunk`) instead of into lines.
        """
        port = self.serialPortOrig
        fd = getattr(port, "fd", None)
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            try:  # what python-can's error_check does, without a generator per read
                chunk = self._read_chunk(port, fd, deadline)
            except Exception as exc:
                raise can.CanOperationError("Could not read from serial device") from exc
            if chunk and self._discarding:
                ends = [i for i in (chunk.find(b"\r"), chunk.find(b"\a")) if i >= 0]
                if ends:  # the overlong line ends here: keep what follows
                    chunk = chunk[min(ends) + 1 :]
                    self._discarding = False
                else:
                    chunk = b""
            if chunk:
                buf = self._rxbuf
                if 7 in chunk:
                    self._fill_time_ns = time.monotonic_ns()
                    buf += chunk
                    self._split_with_bells(buf)
                    return
                if 13 in chunk:
                    self._fill_time_ns = t_ns = time.monotonic_ns()
                    if frames is None or room <= 0 or self._lines:
                        if buf:  # a line begun by the previous read
                            buf += chunk
                            chunk = bytes(buf)
                            buf.clear()
                        parts = chunk.split(b"\r")
                        rest = parts.pop()
                        self._lines.extend(parts)
                        if rest:
                            buf += rest
                        return
                    self._fill_frames(chunk, t_ns, frames, room)
                    return
                buf += chunk
                if len(buf) > _SLCAN_LINE_MAX:  # no slcan line is this long: drop it
                    buf.clear()
                    self.bad_lines += 1
                    self.long_lines += 1
                    self._discarding = True
            if deadline is not None and time.monotonic() >= deadline:
                return

    def _fill_frames(
        self, chunk: bytes, host_time_ns: int, frames: list[RawCanFrame], room: int
    ) -> None:
        """A read with a ``\r`` (no bell), nothing queued: the lines it completes, in order.

        A line begun by the previous read is parsed first, into ``frames``; then the whole
        lines of this read, straight into ``frames`` when :meth:`_fd64_chunk` takes them,
        else by :meth:`_parse_lines` (queued as lines when there are more than ``room``); a
        line this read leaves unfinished waits in :attr:`_rxbuf`. (Reads of a pty stop at
        4095 bytes, mid-line: without this, every other read of the board's stream would go
        line by line.)
        """
        buf = self._rxbuf
        start = 0
        if buf:
            start = chunk.index(b"\r") + 1
            buf += chunk[: start - 1]
            line = bytes(buf)
            buf.clear()
            before = len(frames)
            self._parse_lines((line,), host_time_ns, frames)
            room -= len(frames) - before
        end = chunk.rindex(b"\r") + 1
        if end > start:
            body = chunk[start:end] if start or end < len(chunk) else chunk
            if not self._fd64_chunk(body, host_time_ns, frames, room):
                parts = body.split(b"\r")
                parts.pop()  # b"": the body ends with its last line's \r
                if len(parts) <= room:  # a line gives at most one frame: parse them now
                    self._parse_lines(parts, host_time_ns, frames)
                else:
                    self._lines.extend(parts)
        if end < len(chunk):
            buf += chunk[end:]

    @staticmethod
    def _fd64_chunk(chunk: bytes, host_time_ns: int, frames: list[RawCanFrame], room: int) -> bool:
        """Parse a read made only of whole ``b``/``d`` 64-byte standard-id lines into
        ``frames`` (at most ``room``); ``False`` (nothing done) for any other read.

        Same frames as :meth:`_parse_frame` line by line, with one ``unhexlify`` for the whole
        read: every such line is 133 hex digits (``b``, ``d`` and ``F`` are hex digits too), so
        ``"0" + line`` is 67 bytes: ``0b``/``0d``, the id's two high digits, the id's low digit
        with the DLC, then the 64 payload bytes.
        """
        size = _FD64_STD_LINE_LENGTH + 1
        n, extra = divmod(len(chunk), size)
        if extra or not n or n > room or chunk[size - 1 :: size] != b"\r" * n:
            return False
        if chunk.count(13) != n:
            return False  # a \r inside a line: two lines (garbage), the line path counts them
        kinds = chunk[::size]
        if kinds.translate(None, b"bd"):
            return False  # another kind of line ("B"/"D" are extended: other layout)
        try:
            raw = binascii.unhexlify(b"0" + chunk[:-1].replace(b"\r", b"0"))
        except ValueError:  # binascii.Error: not hex (garbage; the line path counts it)
            return False
        step = size // 2
        id_hi = raw[1::step]
        id_lo = raw[2::step]
        if id_lo.translate(None, _DLC_F_BYTES) or max(id_hi) > 0x7F:
            return False  # a DLC other than F, an id above 0x7FF
        append = frames.append
        if id_hi.count(id_hi[0]) == n and id_lo.count(id_lo[0]) == n and kinds.count(98) in (0, n):
            # one id, one kind (the board's ARRIVAL_FD stream): the constructor inlined
            aid = id_hi[0] << 4 | id_lo[0] >> 4
            brs = kinds[0] == 98
            slots, frame_class = _FRAME_SLOTS, RawCanFrame
            for i in range(3, step * n, step):
                f = slots()
                f.arbitration_id = aid
                f.data = raw[i : i + 64]
                f.host_time_ns = host_time_ns
                f.is_fd = True
                f.is_extended_id = False
                f.is_error_frame = False
                f.is_remote_frame = False
                f.bitrate_switch = brs
                f.__class__ = frame_class
                append(f)
            return True
        for k in range(n):
            i = step * k
            append(
                _new_std_fd_frame(
                    raw[i + 1] << 4 | raw[i + 2] >> 4,
                    raw[i + 3 : i + step],
                    host_time_ns,
                    kinds[k] == 98,
                )
            )
        return True

    @staticmethod
    def _read_chunk(port: Any, fd: int | None, deadline: float | None) -> bytes:
        # with an fd: select, then one read (2 syscalls per wake-up; a raw tty, VMIN = VTIME =
        # 0, also returns b"" when nothing waits, so only a readable-but-empty read is EOF)
        if not isinstance(fd, int) and port.in_waiting:
            return bytes(port.read(port.in_waiting))
        left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
        wait_s = 0.05 if left is None else min(left, 0.05)  # recv(0): no wait
        ready, _, _ = select.select([port.fileno()], [], [], wait_s)
        if not ready:
            return b""
        if isinstance(fd, int):
            try:
                chunk = os.read(fd, _READ_BYTES)
            except BlockingIOError:
                return b""
            if not chunk:  # readable with nothing to read: the other end hung up
                raise can.CanOperationError("serial device reports readiness but no data")
            return chunk
        # readable with nothing waiting = hang-up: pyserial's read raises then
        return bytes(port.read(max(1, port.in_waiting)))

    def _split_with_bells(self, buf: bytearray) -> None:
        start = 0
        for i, byte in enumerate(buf):
            if byte == 13:
                self._lines.append(bytes(buf[start:i]))
                start = i + 1
            elif byte == 7:
                self._lines.append(bytes(buf[start : i + 1]))
                start = i + 1
        del buf[:start]

    def _read(self, timeout: float | None) -> str | None:
        # used by get_version() / get_serial_number(): same buffering as _recv_internal
        if not self._lines:
            self._fill(timeout)
        if self._lines:
            line = self._lines.popleft()
            if line[-1:] != b"\a":
                line += b"\r"
            return line.decode("ascii", errors="replace")
        return None

    def recv_frames(self, max_frames: int, timeout: float | None) -> list[RawCanFrame]:
        """Up to ``max_frames`` frames, parsed straight into records (no python-can Message).

        Waits up to ``timeout`` for a frame (``None``: forever; ``0``: no wait); returns
        ``[]`` when none came. Every frame of one read shares that read's ``host_time_ns``
        (taken when the read returned): the frames of one read arrived together, and the
        assembler's timeouts only compare times across reads. Raises ``CanOperationError``
        when the adapter is gone. Garbage lines are counted in :attr:`bad_lines`.
        """
        lines = self._lines
        parse = self._parse_frame
        out: list[RawCanFrame] = []
        append = out.append
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if not lines:
                left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
                self._fill(left, out, max_frames - len(out))
            t_ns = self._fill_time_ns
            if lines and len(lines) <= max_frames - len(out):
                # every waiting line fits (a line gives at most one frame): one pass
                self._parse_lines(lines, t_ns, out)
                lines.clear()
            while lines and len(out) < max_frames:
                frame = parse(lines.popleft(), t_ns)
                if frame is not None:
                    append(frame)
            if out or (deadline is not None and time.monotonic() >= deadline):
                return out

    def _parse_lines(
        self, lines: Iterable[bytes], host_time_ns: int, out: list[RawCanFrame]
    ) -> None:
        """:meth:`_parse_frame` of every line, appended to ``out``; a shorter path for the
        standard-id FD lines without a timestamp (the board's ARRIVAL_FD and ARRIVAL_PAYLOAD),
        same results and counts.

        The shorter path knows a line by its first 5 bytes (kind, id digits, DLC digit): a
        head :meth:`_parse_frame` once took as a standard-id FD line without timestamp gives
        the id, the bit-rate switch and the line's length (a bounded memo); a line of that
        head and length whose data digits are hex is that frame, anything else goes through
        :meth:`_parse_frame` (which counts it)."""
        heads = self._std_heads
        append = out.append
        unhexlify = binascii.unhexlify
        # _new_std_fd_frame inlined (its call was a fifth of a line's cost)
        slots, frame_class = _FRAME_SLOTS, RawCanFrame
        for line in lines:
            head = heads.get(line[:5])
            if head is not None and len(line) == head[2]:
                try:
                    data = unhexlify(line[5:])
                except ValueError:  # binascii.Error: not hex (garbage, or a NACK's bell)
                    pass
                else:
                    f = slots()
                    f.arbitration_id = head[0]
                    f.data = data
                    f.host_time_ns = host_time_ns
                    f.is_fd = True
                    f.is_extended_id = False
                    f.is_error_frame = False
                    f.is_remote_frame = False
                    f.bitrate_switch = head[1]
                    f.__class__ = frame_class
                    append(f)
                    continue
            frame = self._parse_frame(line, host_time_ns)
            if frame is None:
                continue
            if (
                frame.is_fd
                and not frame.is_extended_id
                and len(line) == 5 + 2 * len(frame.data)
                and len(heads) < _ID_CACHE_MAX
            ):
                # a standard-id FD line without timestamp: remember its head
                heads[line[:5]] = (frame.arbitration_id, frame.bitrate_switch, len(line))
            append(frame)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            if not self._lines:
                left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
                self._fill(left)
            while self._lines:
                msg = self._parse(self._lines.popleft())
                if msg is not None:
                    return msg, False
            if deadline is not None and time.monotonic() >= deadline:
                return None, False

    def _parse(self, line: bytes) -> can.Message | None:
        f = self._parse_frame(line, 0)
        if f is None:
            return None
        return can.Message(
            arbitration_id=f.arbitration_id,
            is_extended_id=f.is_extended_id,
            timestamp=time.time(),  # python-can's own convention (wall clock)
            is_remote_frame=f.is_remote_frame,
            is_fd=f.is_fd,
            bitrate_switch=f.bitrate_switch,
            dlc=len(f.data),
            data=f.data,
            check=False,
        )

    def _parse_frame(self, line: bytes, host_time_ns: int) -> RawCanFrame | None:
        """One stored line (``\r`` stripped) -> a record, or ``None`` (answer, garbage)."""
        if not line:
            return None  # "\r": an acknowledgement
        spec = _SLCAN_KINDS.get(line[0])
        if spec is None or line[-1] == 7:
            # command answers ("z", "V1013"…), a NACK; anything else is garbage
            if line[-1] != 7 and not line[:1].isalpha():
                self.bad_lines += 1
            return None
        ext, fd, remote, brs, n_id, max_id = spec
        try:
            # hex digits only: not int(digits, 16), which takes " 7F", "-01", "7_F", "0x1"
            if n_id == 3:
                h = _HEX_DIGITS
                aid = h[line[1]] << 8 | h[line[2]] << 4 | h[line[3]]
            else:
                aid = int.from_bytes(binascii.unhexlify(line[1:9]), "big")
            dlc = _HEX_DIGITS[line[1 + n_id]]
            length = _FD_LENGTHS[dlc] if fd else dlc
            if remote:
                data = b""
            else:
                start = 2 + n_id
                data = binascii.unhexlify(line[start : start + 2 * length])
        except (ValueError, IndexError, KeyError):  # binascii.Error is a ValueError
            self.bad_lines += 1
            return None
        if (length > 8 and not fd) or not 0 <= aid <= max_id or len(data) != length:
            self.bad_lines += 1
            return None
        return _new_frame(aid, data, host_time_ns, fd, ext, remote, brs)

    def open(self) -> None:
        if not self._defer_open:
            super().open()

    def flush(self) -> None:
        self._lines.clear()
        self._rxbuf.clear()
        super().flush()

    def fileno(self) -> int:
        raise NotImplementedError("FastSlcanBus buffers lines: do not select() on its fd")

    def shutdown(self) -> None:
        try:
            super().shutdown()
        except (can.CanError, OSError) as exc:
            _logger.debug("slcan shutdown: adapter already gone (%s)", exc)
            with contextlib.suppress(Exception):
                self.serialPortOrig.close()


def _is_record(got: object, want: RawCanFrame) -> bool:
    """``got`` is a record equal to ``want`` (``False`` if one of its slots was left unset)."""
    try:
        return type(got) is RawCanFrame and got == want and hash(got) == hash(want)
    except AttributeError:  # a slot the trusted constructor did not fill
        return False


class _ParserStandIn:
    """What :meth:`FastSlcanBus._parse_lines` uses of a bus (no port, no python-can state:
    a bus made without its ``__init__`` would log "not properly shut down" when collected)."""

    def __init__(self, heads: dict[bytes, tuple[int, bool, int]]) -> None:
        self.bad_lines = 0
        self._std_heads = heads

    def _parse_frame(self, line: bytes, host_time_ns: int) -> RawCanFrame | None:
        bus = cast(FastSlcanBus, self)
        return FastSlcanBus._parse_frame(bus, line, host_time_ns)  # noqa: SLF001 - its class


def _check_trusted_constructors() -> None:
    """At import: each place that fills a record's slots (:func:`_new_frame`, the inlined
    copies in :meth:`FastSlcanBus._fd64_chunk` and :meth:`FastSlcanBus._parse_lines`) makes
    the validated constructor's record, run once on a known line."""
    data = bytes(range(64))
    want = RawCanFrame(
        arbitration_id=0x123, data=data, host_time_ns=5, is_fd=True, bitrate_switch=True
    )
    line = b"b123F" + data.hex().encode()
    got: list[object] = [_new_std_fd_frame(0x123, data, 5, True)]
    fd64: list[RawCanFrame] = []
    took = FastSlcanBus._fd64_chunk(line + b"\r", 5, fd64, 1)  # noqa: SLF001 - its class
    lines: list[RawCanFrame] = []
    heads: dict[bytes, tuple[int, bool, int]] = {}
    stand_in = _ParserStandIn(heads)
    # the first line through _parse_frame (it learns the head), the second through the memo
    parse_lines = FastSlcanBus._parse_lines  # noqa: SLF001 - its class
    parse_lines(cast(FastSlcanBus, stand_in), (line, line), 5, lines)
    got += fd64 + lines
    if (
        not took
        or len(got) != 4
        or stand_in.bad_lines
        or line[:5] not in heads
        or not all(_is_record(g, want) for g in got)
    ):  # pragma: no cover
        raise ImportError(
            "slcan: _new_frame, _fd64_chunk or _parse_lines does not make RawCanFrame's records"
        )


_check_trusted_constructors()
