"""A USB slcan (Lawicel / CANable) adapter played on a pseudo-terminal.

Stage: simulator shell (a thread and a file descriptor). It lets a *separate process* (the
daemon, with ``[can] interface = "slcan"``) talk to the simulated board exactly as it would to a
USB-CAN adapter: the daemon opens the pty's slave side as a serial port, sends the adapter
commands, and receives the board's frames as slcan text lines.

What the peer does:

- ``os.openpty()``, slave side set raw (no echo, no line editing); the slave path is
  :attr:`SlcanPtyPeer.path`.
- A service thread reads the host's lines and answers the adapter commands with ``"\\r"``
  (``C`` close, ``O``/``L`` open, ``S0``-``S8`` bit rate, ``Y2``/``Y5`` FD data rate, ``s…``
  custom timing, ``Z``, ``M``/``m``, ``F`` → ``"F00\\r"``, ``V`` → ``"V1013\\r"``, ``v``,
  ``N`` → serial number); unknown commands get the error bell ``"\\a"``.
- Frames the host sends (``t``/``T``/``r``/``R``/``d``/``D``/``b``/``B``; e.g. BEACON_CONFIG)
  are parsed into :class:`~uwb_companion.model.RawCanFrame` and handed to ``on_frame`` (or
  kept in :attr:`SlcanPtyPeer.received`); they are acknowledged with ``"z\\r"`` / ``"Z\\r"``.
- :meth:`SlcanPtyPeer.write_frames` encodes a batch of frames as slcan lines (classic
  ``t``/``T``, FD ``d``/``b`` with the DLC code, ``F`` = 64 bytes) and writes them with as few
  syscalls as the pty allows. Like a real adapter it forwards frames only while the host has
  the channel open (``O``): before that, or when no host has the pty open, frames are dropped
  and counted. If the host stops reading, a write waits up to ``write_timeout_s`` and then drops
  the rest of the batch (counted), as an adapter's full USB buffer would.

Unplugging. A pty cannot be closed and reopened at the same path: closing the master frees its
``/dev/pts/N`` and a new pty gets a new number. So the peer can keep a *stable path* the way
udev's ``/dev/serial/by-id/…`` links do: give ``link_path`` and the peer maintains a symlink
there that points to the current slave; the daemon's config names the symlink. :meth:`unplug`
closes the master (the host's reads fail with EIO, as for a pulled USB adapter) and removes the
symlink; :meth:`replug` opens a new pty and atomically points the symlink at it. Without
``link_path`` the path changes on replug (then :attr:`path` gives the new one).
"""

from __future__ import annotations

import asyncio
import binascii
import collections
import contextlib
import errno
import logging
import os
import select
import threading
import time
import tty
from collections.abc import Callable, Iterable
from pathlib import Path
from types import TracebackType
from typing import Final

from uwb_companion.model import RawCanFrame

__all__ = ["FD_LENGTHS", "SlcanPtyPeer", "format_slcan_frame", "parse_slcan_line"]

_logger = logging.getLogger(__name__)

FD_LENGTHS: Final = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
"""CAN FD payload length of each DLC code 0x0-0xF."""
_LEN_TO_DLC: Final = {n: i for i, n in enumerate(FD_LENGTHS)}
_OK: Final = b"\r"
_BELL: Final = b"\a"
_READ_CHUNK: Final = 65_536


def _fd_dlc(length: int) -> tuple[int, int]:
    """(DLC code, padded length) for an FD payload of ``length`` bytes."""
    for code, n in enumerate(FD_LENGTHS):
        if n >= length:
            return code, n
    raise ValueError(f"a CAN FD payload is at most 64 bytes, got {length}")


def format_slcan_frame(frame: RawCanFrame) -> bytes:
    """One slcan line (with its ``\\r``) for ``frame``.

    Classic: ``tIIILDD…`` / ``TIIIIIIIILDD…``; FD: ``d``/``D`` (no bit-rate switch) or ``b``/``B``
    (bit-rate switch) with the DLC code as one hex digit; FD payloads are zero-padded to the next
    valid length. Remote frames: ``rIIIL`` / ``RIIIIIIIIL``.
    """
    aid = frame.arbitration_id
    data = frame.data
    if frame.is_remote_frame:
        head = f"R{aid:08X}" if frame.is_extended_id else f"r{aid:03X}"
        return f"{head}{min(len(data), 8)}\r".encode()
    if frame.is_fd:
        code, n = _fd_dlc(len(data))
        if n != len(data):
            data = data + bytes(n - len(data))
        if frame.is_extended_id:
            head = f"B{aid:08X}" if frame.bitrate_switch else f"D{aid:08X}"
        else:
            head = f"b{aid:03X}" if frame.bitrate_switch else f"d{aid:03X}"
        return f"{head}{code:X}{data.hex().upper()}\r".encode()
    if len(data) > 8:
        raise ValueError(f"a classic CAN payload is at most 8 bytes, got {len(data)}")
    head = f"T{aid:08X}" if frame.is_extended_id else f"t{aid:03X}"
    return f"{head}{len(data)}{data.hex().upper()}\r".encode()


_HEX_DIGITS: Final = b"0123456789abcdefABCDEF"


def parse_slcan_line(line: bytes, host_time_ns: int) -> RawCanFrame | None:
    """Parse one slcan frame line (without its ``\\r``); ``None`` if it is not a valid frame."""
    if not line:
        return None
    kind = chr(line[0])
    ext = kind in "TRDB"
    fd = kind in "dDbB"
    remote = kind in "rR"
    if kind not in "tTrRdDbB":
        return None
    id_len = 8 if ext else 3
    head = line[1 : 2 + id_len]
    if len(head) != 1 + id_len or head.translate(None, _HEX_DIGITS):
        return None  # int(..., 16) would take spaces, signs, "_" and "0x" there
    try:
        aid = int(head[:id_len], 16)
        dlc = int(head[id_len:], 16)
        n = FD_LENGTHS[dlc] if fd else dlc
        if not fd and n > 8:
            return None
        start = 2 + id_len
        # unhexlify: hex digits only (bytes.fromhex skips whitespace between bytes)
        payload = b"" if remote else binascii.unhexlify(line[start : start + 2 * n])
        if len(payload) != (0 if remote else n):
            return None
        return RawCanFrame(
            arbitration_id=aid,
            data=payload,
            host_time_ns=host_time_ns,
            is_fd=fd,
            is_extended_id=ext,
            is_remote_frame=remote,
            bitrate_switch=kind in "bB",
        )
    except (ValueError, IndexError, binascii.Error):
        return None


class SlcanPtyPeer:
    """The adapter side of an slcan link on a pty (see the module docstring).

    Use as a context manager, or call :meth:`open` and :meth:`close`. Thread-safe:
    :meth:`write_frames` may be called from any thread while the service thread answers the host.
    """

    def __init__(
        self,
        *,
        link_path: str | os.PathLike[str] | None = None,
        on_frame: Callable[[RawCanFrame], None] | None = None,
        write_timeout_s: float = 1.0,
        version: str = "V1013",
        serial_number: str = "NUWB1",
        received_max: int = 10_000,
    ) -> None:
        self._link_path = Path(link_path) if link_path is not None else None
        self._on_frame = on_frame
        self._write_timeout_s = write_timeout_s
        self._version = version.encode()
        self._serial = serial_number.encode()
        self.received: collections.deque[RawCanFrame] = collections.deque(maxlen=received_max)
        """Frames the host sent (when no ``on_frame`` callback is given)."""
        self._master: int | None = None
        self._slave_name = ""
        self._lock = threading.Lock()  # serialises writes to the master
        self._state = threading.Lock()  # guards _master swaps against the service thread
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._channel_open = False
        self._host_present = False
        self.bitrate_code = ""
        """Last ``S`` command (e.g. ``"S8"`` = 1 Mbit/s)."""
        self.data_bitrate_code = ""
        """Last ``Y`` command (e.g. ``"Y5"`` = 5 Mbit/s)."""
        self._counts: collections.Counter[str] = collections.Counter()

    # ------------------------------------------------------------------------- lifecycle

    def __enter__(self) -> SlcanPtyPeer:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    @property
    def path(self) -> str:
        """The path the host opens: ``link_path`` if given, else the pty slave."""
        return str(self._link_path) if self._link_path is not None else self._slave_name

    @property
    def slave_name(self) -> str:
        """The current ``/dev/pts/N``."""
        return self._slave_name

    @property
    def channel_open(self) -> bool:
        """The host sent ``O`` (or ``L``) and no ``C`` since, and still has the pty open."""
        return self._channel_open and self._master is not None

    def open(self) -> str:
        """Create the pty (and the symlink) and start the service thread; returns :attr:`path`."""
        if self._thread is not None:
            raise RuntimeError("SlcanPtyPeer is already open")
        self._make_pty()
        self._stop.clear()
        self._thread = threading.Thread(target=self._service, name="slcan-pty-peer", daemon=True)
        self._thread.start()
        return self.path

    def close(self) -> None:
        """Stop the service thread, close the pty and remove the symlink."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        self._drop_pty()

    def unplug(self) -> None:
        """Simulate pulling the adapter: close the pty (host reads fail) and remove the link."""
        self._counts["unplugs"] += 1
        self._drop_pty()
        _logger.info("slcan pty peer: unplugged")

    def replug(self) -> str:
        """Simulate plugging it back: a new pty; the symlink (if any) now points to it."""
        self._counts["replugs"] += 1
        self._drop_pty()
        self._make_pty()
        _logger.info("slcan pty peer: plugged in at %s (%s)", self.path, self._slave_name)
        return self.path

    def _make_pty(self) -> None:
        master, slave = os.openpty()
        try:
            tty.setraw(slave)
            name = os.ttyname(slave)
        finally:
            # The peer does not keep the slave open: then the master sees POLLHUP while no host
            # has the port open, which is how the peer knows to drop frames like an adapter.
            os.close(slave)
        os.set_blocking(master, False)
        if self._link_path is not None:
            tmp = self._link_path.with_name(self._link_path.name + ".tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(name)
            tmp.replace(self._link_path)  # atomic: the host never sees a missing link mid-swap
        with self._state:
            self._master = master
            self._slave_name = name
            self._channel_open = False
            self._host_present = False

    def _drop_pty(self) -> None:
        with self._state, self._lock:
            master, self._master = self._master, None
            self._channel_open = False
            self._host_present = False
            if self._link_path is not None:
                with contextlib.suppress(FileNotFoundError):
                    self._link_path.unlink()
            if master is not None:
                os.close(master)

    def counters(self) -> dict[str, int]:
        """frames_written, frames_dropped_closed, frames_dropped_full, commands, host_frames, …"""
        return dict(self._counts)

    # ------------------------------------------------------------------------- board -> host

    def write_frames(self, frames: Iterable[RawCanFrame]) -> int:
        """Send frames to the host as slcan lines, batched; returns how many were written.

        Frames are dropped (and counted) while the host has not opened the channel, and when the
        host has not read for ``write_timeout_s``.
        """
        batch = list(frames)
        if not batch:
            return 0
        if not self.channel_open:
            self._counts["frames_dropped_closed"] += len(batch)
            return 0
        lines = [format_slcan_frame(f) for f in batch]
        written_lines = self._write_lines(lines)
        self._counts["frames_written"] += written_lines
        if written_lines < len(batch):
            self._counts["frames_dropped_full"] += len(batch) - written_lines
        return written_lines

    async def write_frames_async(self, frames: Iterable[RawCanFrame]) -> int:
        """:meth:`write_frames` in a worker thread, so the event loop never blocks on the pty."""
        batch = list(frames)
        return await asyncio.to_thread(self.write_frames, batch)

    def _write_lines(self, lines: list[bytes]) -> int:
        """Write whole lines; returns how many lines were completely written.

        A line is never left half written (the host's parser would merge it with the next
        one): when the deadline passes mid-line, the peer waits a little longer for that line
        only, then gives up on the rest of the batch.
        """
        buf = memoryview(b"".join(lines))
        ends: list[int] = []
        total = 0
        for line in lines:
            total += len(line)
            ends.append(total)
        target = total
        deadline = time.monotonic() + self._write_timeout_s
        extended = False
        done = 0
        with self._lock:
            master = self._master
            if master is None:
                return 0
            while done < target:
                try:
                    done += os.write(master, buf[done:target])
                    continue
                except BlockingIOError:
                    pass
                except OSError as exc:
                    _logger.debug("slcan pty peer: write failed: %s", exc)
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    if extended:
                        break
                    extended = True
                    target = next((e for e in ends if e >= done), total)
                    deadline = time.monotonic() + 1.0
                    left = 1.0
                select.select([], [master], [], min(left, 0.05))
        return sum(1 for e in ends if e <= done)

    def _answer(self, data: bytes) -> None:
        with self._lock:
            if self._master is None:
                return
            with contextlib.suppress(OSError):
                os.write(self._master, data)

    # ------------------------------------------------------------------------- host -> board

    def _service(self) -> None:
        pending = bytearray()
        poller = select.poll()
        registered: int | None = None
        while not self._stop.is_set():
            with self._state:
                master = self._master
            if master is None:
                time.sleep(0.01)
                continue
            if registered != master:
                if registered is not None:
                    with contextlib.suppress(KeyError, ValueError):
                        poller.unregister(registered)
                poller.register(master, select.POLLIN)
                registered = master
                pending.clear()
            events = poller.poll(50)
            if not events:
                continue
            ev = events[0][1]
            if ev & select.POLLIN:
                chunk = b""
                with self._state:
                    # read only if the fd is still ours (a closed fd number may be reused)
                    if self._master == master:
                        try:
                            chunk = os.read(master, _READ_CHUNK)
                        except BlockingIOError:
                            continue
                        except OSError as exc:
                            if exc.errno not in (errno.EIO, errno.EBADF):
                                _logger.warning("slcan pty peer: read failed: %s", exc)
                if chunk:
                    self._host_present = True
                    pending += chunk
                    while (i := pending.find(b"\r")) >= 0:
                        line = bytes(pending[:i])
                        del pending[: i + 1]
                        self._command(line.lstrip(b"\n"))
                    continue
            if ev & (select.POLLHUP | select.POLLERR | select.POLLNVAL):
                # no host has the slave open: the adapter's channel is closed
                if self._host_present:
                    _logger.debug("slcan pty peer: host closed the port")
                self._host_present = False
                self._channel_open = False
                time.sleep(0.01)

    def _command(self, line: bytes) -> None:
        self._counts["commands"] += 1
        c = line[:1]
        if c in (b"t", b"T", b"r", b"R", b"d", b"D", b"b", b"B"):
            frame = parse_slcan_line(line, time.monotonic_ns())
            if frame is None or not self._channel_open:
                self._counts["host_frames_rejected"] += 1
                self._answer(_BELL)
                return
            self._counts["host_frames"] += 1
            if self._on_frame is not None:
                try:
                    self._on_frame(frame)
                except Exception:  # the one supervision point of this thread
                    _logger.exception("slcan pty peer: on_frame callback failed")
            else:
                self.received.append(frame)
            self._answer(b"Z\r" if frame.is_extended_id else b"z\r")
            return
        if c in (b"O", b"L"):
            self._channel_open = True
            _logger.debug("slcan pty peer: channel open (%s)", line.decode(errors="replace"))
            self._answer(_OK)
        elif c == b"C":
            self._channel_open = False
            self._answer(_OK)
        elif c == b"S" and line[1:2] in b"012345678" and len(line) == 2:
            self.bitrate_code = line.decode()
            self._answer(_OK)
        elif c == b"Y" and len(line) == 2:
            self.data_bitrate_code = line.decode()
            self._answer(_OK)
        elif c in (b"s", b"Z", b"M", b"m", b"X", b"W", b"Q", b"U") or line == b"":
            self._answer(_OK)
        elif c == b"F":
            self._answer(b"F00\r")
        elif c == b"V":
            self._answer(self._version + b"\r")
        elif c == b"v":
            self._answer(b"vUWB-SIM\r")
        elif c == b"N":
            self._answer(self._serial + b"\r")
        else:
            self._counts["unknown_commands"] += 1
            self._answer(_BELL)
