"""The CAN bus to the UWB board: python-can, built explicitly, read by a thread of our own.

Stage: shell (threads, file descriptors, the host clock). Output: batches of
:class:`~uwb_companion.model.RawCanFrame` (``host_time_ns`` = ``time.monotonic_ns()`` when read;
over slcan, one reading per read of the adapter, shared by the frames that read returned) for
the pure board assembler.

Why not ``can.Bus(...)`` + ``Notifier`` (pitfalls measured in ``notes/findings.md``):

- ``can.Bus(interface=…, channel=…)`` still merges ``~/.canrc``, ``/etc/can.conf`` and the
  ``CAN_*`` environment variables into the arguments (``can.util.load_config``): a stray file on
  the drone could change the bus. :func:`open_bus` instantiates the interface class directly
  with every argument from ``[can]``, so python-can never reads a config file or the environment.
- ``Notifier`` + ``AsyncBufferedReader``: an unbounded queue, a reader thread that dies
  silently (the consumer awaits forever), and a ``stop()`` that blocks the loop. :class:`CanReader`
  drains ``recv`` in batches on its own thread into a *bounded, drop-oldest* buffer (counted),
  wakes the loop with at most one ``call_soon_threadsafe`` per consumer drain (so even a stalled
  loop cannot pile up callbacks: memory stays bounded), forwards a crash of the thread to the
  consumer, stops without blocking the loop, and reopens a lost bus with exponential backoff.
- slcan adapters go through :class:`~uwb_companion.io.slcan.FastSlcanBus` (its own module:
  reads what waits per syscall, parses lines straight into records); other buses through
  ``recv`` and :func:`message_to_frame`. ``FastSlcanBus`` is re-exported here for its users.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import threading
import time
from collections.abc import Callable
from types import TracebackType
from typing import Final

import can

from uwb_companion.config import CanConfig
from uwb_companion.errors import ConfigError, SourceError
from uwb_companion.io.slcan import SLCAN_BITRATES, SLCAN_DATA_BITRATES, FastSlcanBus
from uwb_companion.model import RawCanFrame

__all__ = [
    "READER_COUNTER_NAMES",
    "CanReader",
    "FastSlcanBus",
    "check_can_config",
    "message_to_frame",
    "open_bus",
]

_logger = logging.getLogger(__name__)

# SocketCAN error frames: the error class is in arbitration_id (linux/can/error.h)
_CAN_ERR_CRTL: Final = 0x004
_CAN_ERR_BUSOFF: Final = 0x040
_CAN_ERR_RESTARTED: Final = 0x100

READER_COUNTER_NAMES: Final = (
    "frames",
    "batches",
    "dropped_overflow",
    "queue_high_water",
    "error_frames",
    "bus_lost",
    "open_failures",
    "reopens",
    "sent",
    "send_errors",
    "send_dropped",
    "slcan_bad_lines",
    "bad_messages",
    "error_bus_off",
    "error_controller",
    "error_restarted",
)
"""Every counter :meth:`CanReader.counters` reports."""


# ------------------------------------------------------------------------------ open_bus


def check_can_config(cfg: CanConfig) -> str:
    """Raise ``ConfigError`` for settings the interface cannot take (no I/O); returns a label."""
    where = f"CAN {cfg.interface} channel {cfg.channel!r}"
    if cfg.interface == "slcan":
        if cfg.bitrate not in SLCAN_BITRATES:
            raise ConfigError(
                f"{where}: [can].bitrate {cfg.bitrate} is not an slcan rate; expected one "
                f"of {sorted(SLCAN_BITRATES)}"
            )
        if cfg.fd and cfg.data_bitrate not in SLCAN_DATA_BITRATES:
            raise ConfigError(
                f"{where}: [can].data_bitrate {cfg.data_bitrate} is not an slcan FD rate; "
                f"expected one of {sorted(SLCAN_DATA_BITRATES)}"
            )
    return where


def open_bus(cfg: CanConfig) -> can.BusABC:
    """Open the bus ``[can]`` describes, passing every argument explicitly.

    The interface class is instantiated directly (not ``can.Bus``), so python-can reads no
    ``~/.canrc`` / ``/etc/can.conf`` / ``CAN_*`` environment variable.

    - ``socketcan``: ``channel`` is the interface (``can0``); bit rates are the system's
      (``ip link set can0 type can bitrate 1000000 dbitrate 5000000 fd on``), not ours.
    - ``virtual``: ``channel`` names an in-process bus (tests, the simulator in-process).
    - ``slcan``: ``channel`` is the serial device (or a pty / a stable symlink to one);
      ``bitrate`` / ``data_bitrate`` are sent as ``S``/``Y`` commands.

    Raises ``ConfigError`` for settings the interface cannot take, ``SourceError`` when the
    bus cannot be opened (device absent, permissions…).
    """
    where = check_can_config(cfg)
    try:
        if cfg.interface == "virtual":
            from can.interfaces.virtual import VirtualBus

            protocol = can.CanProtocol.CAN_FD if cfg.fd else can.CanProtocol.CAN_20
            bus: can.BusABC = VirtualBus(
                channel=cfg.channel, receive_own_messages=False, protocol=protocol
            )
        elif cfg.interface == "socketcan":
            from can.interfaces.socketcan import SocketcanBus

            bus = SocketcanBus(channel=cfg.channel, fd=cfg.fd, receive_own_messages=False)
        else:
            bus = FastSlcanBus(
                cfg.channel,
                tty_baudrate=cfg.slcan_baudrate,
                bitrate=cfg.bitrate,
                data_bitrate=cfg.data_bitrate if cfg.fd else None,
                sleep_after_open=cfg.slcan_sleep_after_open_s,
            )
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        raise SourceError(f"{where}: cannot open the bus: {exc}") from exc
    return bus


def message_to_frame(msg: can.Message, host_time_ns: int) -> RawCanFrame:
    """python-can ``Message`` -> our record (host monotonic time, not the adapter's stamp)."""
    return RawCanFrame(
        arbitration_id=msg.arbitration_id,
        data=bytes(msg.data),
        host_time_ns=host_time_ns,
        is_fd=msg.is_fd,
        is_extended_id=msg.is_extended_id,
        is_error_frame=msg.is_error_frame,
        is_remote_frame=msg.is_remote_frame,
        bitrate_switch=msg.bitrate_switch,
    )


def _safe_shutdown(bus: can.BusABC) -> None:
    try:
        bus.shutdown()
    except (can.CanError, OSError, ValueError) as exc:
        _logger.debug("CAN bus shutdown failed (already gone?): %s", exc)


# ------------------------------------------------------------------------------ the reader


class CanReader:
    """Reads the bus on its own thread; the event loop awaits :meth:`get_batch`.

    ``async with CanReader(cfg) as reader: frames = await reader.get_batch()``.

    - Bounded: at most ``[can].rx_queue_frames`` frames wait; beyond that the oldest are
      dropped and counted (``dropped_overflow``).
    - The thread drains ``recv`` in batches (up to ``batch_max`` frames per handoff). It wakes
      the loop (``call_soon_threadsafe``, a syscall) only when the consumer waits in
      :meth:`get_batch` with nothing queued: frames delivered while the consumer is busy wait
      for its next call, with no wake-up.
    - Bus lost (``recv`` raises: adapter unplugged, pty closed, interface down) or bus not
      openable: logged, counted (``bus_lost``, ``open_failures``), and reopened with exponential
      backoff from ``reopen_backoff_s`` to ``reopen_backoff_max_s``; :attr:`connected` says
      where it stands, :attr:`last_error` why the bus is not open, and :meth:`wait_open`
      returns once it is (the daemon reports READY only then). The consumer keeps awaiting.
    - A crash of the thread itself (a bug) reaches the consumer: :meth:`get_batch` raises
      ``SourceError`` from it. :meth:`get_batch` also raises ``SourceError`` once closed.
    - :meth:`aclose` never blocks the loop (the join runs in a worker thread).
    - A ``ConfigError`` on the first open is raised by ``__aenter__`` / :meth:`start`.

    ``bus_factory`` replaces :func:`open_bus` (tests inject failing buses).
    """

    def __init__(
        self,
        cfg: CanConfig,
        *,
        loop: asyncio.AbstractEventLoop | None = None,
        bus_factory: Callable[[CanConfig], can.BusABC] = open_bus,
        batch_max: int = 4096,
        poll_s: float = 0.05,
    ) -> None:
        self._cfg = cfg
        self._loop = loop
        self._factory = bus_factory
        self._batch_max = batch_max
        self._poll_s = poll_s
        self._buf: collections.deque[RawCanFrame] = collections.deque(maxlen=cfg.rx_queue_frames)
        self._lock = threading.Lock()
        self._wake_pending = False
        self._event: asyncio.Event | None = None
        self._opened: asyncio.Event | None = None
        self._last_error = ""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._bus: can.BusABC | None = None
        self._connected = False
        self._closed = False
        self._failure: BaseException | None = None
        self._send_q: collections.deque[can.Message] = collections.deque(maxlen=256)
        self._c: dict[str, int] = dict.fromkeys(READER_COUNTER_NAMES, 0)

    # ------------------------------------------------------------------------- lifecycle

    async def __aenter__(self) -> CanReader:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def start(self) -> None:
        """Open the bus (in a worker thread) and start reading.

        A ``ConfigError`` is raised; a bus that cannot be opened yet is retried by the thread.
        """
        if self._thread is not None:
            raise RuntimeError("CanReader already started")
        if self._loop is None:
            self._loop = asyncio.get_running_loop()
        self._event = asyncio.Event()
        self._opened = asyncio.Event()
        try:
            self._bus = await asyncio.to_thread(self._factory, self._cfg)
            self._connected = True
            self._opened.set()
            _logger.info("CAN bus open: %s %s", self._cfg.interface, self._cfg.channel)
        except SourceError as exc:
            self._c["open_failures"] += 1
            self._last_error = str(exc)
            _logger.warning("%s; retrying with backoff", exc)
        self._thread = threading.Thread(target=self._run, name="can-reader", daemon=True)
        self._thread.start()

    async def aclose(self) -> None:
        """Stop the thread and shut the bus down, without blocking the loop."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        thread = self._thread
        if thread is not None:
            await asyncio.to_thread(thread.join, max(2.0, 4 * self._poll_s))
            if thread.is_alive():  # pragma: no cover - a driver stuck in recv
                _logger.error("CAN reader thread did not stop in time")
        elif self._bus is not None:
            _safe_shutdown(self._bus)
        if self._event is not None:
            self._event.set()
        if self._opened is not None:
            self._opened.set()

    # ------------------------------------------------------------------------- consumer side

    @property
    def connected(self) -> bool:
        """The bus is open and reading."""
        return self._connected

    @property
    def last_error(self) -> str:
        """Why the bus is not open (the last open failure or loss); "" while it is open."""
        return "" if self._connected else self._last_error

    async def wait_open(self) -> None:
        """Return once the bus is open (at once if it is).

        Raises ``SourceError`` when the reader is closed, or from a crash of its thread.
        """
        opened = self._opened
        if opened is None:
            raise SourceError("CanReader.wait_open() before start()")
        while True:
            if self._failure is not None:
                raise SourceError(f"CAN reader failed: {self._failure!r}") from self._failure
            if self._closed:
                raise SourceError("CAN reader closed")
            if self._connected:
                return
            # the thread sets the event through the loop after it sets _connected: clearing
            # here, before awaiting, cannot lose that wake-up
            opened.clear()
            await opened.wait()

    def counters(self) -> dict[str, int]:
        """A copy of the counters (:data:`READER_COUNTER_NAMES`), plus ``queued``: the frames
        waiting for the consumer now (a gauge, not a count)."""
        with self._lock:
            out = dict(self._c)
            out["queued"] = len(self._buf)
            return out

    def take_batch(self, max_frames: int | None = None) -> list[RawCanFrame]:
        """The frames waiting now (at most ``max_frames``), oldest first, without waiting:
        ``[]`` when none waits (the daemon's output cycle takes what arrived since its last
        step). Raises ``SourceError`` from a crash of the reader's thread."""
        if self._failure is not None:
            raise SourceError(f"CAN reader failed: {self._failure!r}") from self._failure
        with self._lock:
            buf = self._buf
            if max_frames is None or max_frames >= len(buf):
                out = list(buf)
                buf.clear()
            else:
                out = [buf.popleft() for _ in range(max_frames)]
            return out

    async def get_batch(self, max_frames: int | None = None) -> list[RawCanFrame]:
        """Wait for frames and return every waiting one (at most ``max_frames``), oldest first.

        Raises ``SourceError`` when the reader is closed, or from a crash of its thread.
        """
        event = self._event
        if event is None:
            raise SourceError("CanReader.get_batch() before start()")
        while True:
            with self._lock:
                if self._buf:
                    if max_frames is None or max_frames >= len(self._buf):
                        out = list(self._buf)
                        self._buf.clear()
                    else:
                        out = [self._buf.popleft() for _ in range(max_frames)]
                    return out
                # about to wait: the next delivery must wake us (until then, deliveries
                # while we are busy need no wake-up, the next call finds their frames)
                self._wake_pending = False
                event.clear()
            if self._failure is not None:
                raise SourceError(f"CAN reader failed: {self._failure!r}") from self._failure
            if self._closed:
                raise SourceError("CAN reader closed")
            await event.wait()

    def send(self, arbitration_id: int, data: bytes, fd: bool) -> None:
        """Queue a frame (e.g. BEACON_CONFIG) for the reader thread to send; never blocks.

        Sent as soon as the bus is open (standard id; FD frames with bit-rate switch).
        Failures are counted (``send_errors``) and logged; a full send queue drops the oldest
        (``send_dropped``).
        """
        msg = can.Message(
            arbitration_id=arbitration_id,
            data=data,
            is_extended_id=False,
            is_fd=fd,
            bitrate_switch=fd,
        )
        with self._lock:
            if len(self._send_q) == self._send_q.maxlen:
                self._c["send_dropped"] += 1
            self._send_q.append(msg)

    # ------------------------------------------------------------------------- thread side

    def _wake(self) -> None:
        if self._event is not None:
            self._event.set()

    def _wake_opened(self) -> None:
        if self._opened is not None:
            self._opened.set()

    def _announce_open(self) -> None:
        """Thread side: the bus is open; wake :meth:`wait_open`."""
        self._connected = True
        self._last_error = ""
        if self._loop is not None:
            try:
                self._loop.call_soon_threadsafe(self._wake_opened)
            except RuntimeError:  # loop closed: nobody is listening any more
                self._stop.set()

    def _deliver(self, batch: list[RawCanFrame]) -> None:
        schedule = False
        with self._lock:
            buf = self._buf
            cap = buf.maxlen or 0
            over = len(buf) + len(batch) - cap
            if over > 0:
                self._c["dropped_overflow"] += over
            buf.extend(batch)
            self._c["frames"] += len(batch)
            self._c["batches"] += 1
            if len(buf) > self._c["queue_high_water"]:
                self._c["queue_high_water"] = len(buf)
            if not self._wake_pending:
                self._wake_pending = True
                schedule = True
        if schedule and self._loop is not None:
            try:
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:  # loop closed: nobody is listening any more
                self._stop.set()

    def _send_pending(self, bus: can.BusABC) -> None:
        while True:
            with self._lock:
                if not self._send_q:
                    return
                msg = self._send_q.popleft()
            try:
                bus.send(msg, timeout=0.1)
                with self._lock:
                    self._c["sent"] += 1
            except (can.CanError, OSError, ValueError) as exc:
                with self._lock:
                    self._c["send_errors"] += 1
                _logger.warning("CAN send of 0x%03X failed: %s", msg.arbitration_id, exc)

    def _count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self._c[name] += n

    def _run(self) -> None:
        try:
            self._loop_body()
        except Exception as exc:  # the one supervision point of this thread
            _logger.exception("CAN reader thread crashed")
            self._connected = False
            self._failure = exc
            if self._loop is not None:
                with contextlib.suppress(RuntimeError):
                    self._loop.call_soon_threadsafe(self._wake)
                    self._loop.call_soon_threadsafe(self._wake_opened)
        finally:
            self._connected = False
            if self._bus is not None:
                _safe_shutdown(self._bus)
                self._bus = None

    def _loop_body(self) -> None:
        cfg = self._cfg
        backoff = cfg.reopen_backoff_s
        attempts = 0
        batch_max = self._batch_max
        while not self._stop.is_set():
            bus = self._bus
            if bus is None:
                if self._stop.wait(backoff):
                    return
                attempts += 1
                try:
                    bus = self._factory(cfg)
                except SourceError as exc:
                    self._count("open_failures")
                    self._last_error = str(exc)
                    log = _logger.warning if attempts in (1, 10) else _logger.debug
                    log("%s (attempt %d); retrying in %.2f s", exc, attempts, backoff)
                    backoff = min(backoff * 2, cfg.reopen_backoff_max_s)
                    continue
                self._bus = bus
                self._announce_open()
                self._count("reopens")
                _logger.info(
                    "CAN bus reopened: %s %s (after %d attempts)",
                    cfg.interface,
                    cfg.channel,
                    attempts,
                )
                attempts = 0
                backoff = cfg.reopen_backoff_s
            if isinstance(bus, FastSlcanBus):
                lost = self._read_slcan(bus, batch_max)
            else:
                lost = self._read_generic(bus, batch_max)
            if lost is not None:
                self._connected = False
                self._last_error = f"bus lost: {lost}"
                self._count("bus_lost")
                _logger.warning(
                    "CAN bus lost (%s %s): %s; reopening with backoff from %.2f s",
                    cfg.interface,
                    cfg.channel,
                    lost,
                    cfg.reopen_backoff_s,
                )
                self._bus = None
                _safe_shutdown(bus)

    def _read_slcan(self, bus: FastSlcanBus, batch_max: int) -> Exception | None:
        """One read of the slcan adapter, lines parsed straight into records."""
        try:
            if self._send_q:
                self._send_pending(bus)
            frames = bus.recv_frames(batch_max, self._poll_s)
        except (can.CanError, OSError, ValueError) as exc:
            return exc
        finally:
            if bus.bad_lines:
                self._count("slcan_bad_lines", bus.bad_lines)
                bus.bad_lines = 0
        if frames:
            self._deliver(frames)
        return None

    def _read_generic(self, bus: can.BusABC, batch_max: int) -> Exception | None:
        """Drain ``recv``: one waiting call, then what is already there (python-can Messages)."""
        convert = message_to_frame
        clock = time.monotonic_ns
        msgs: list[can.Message] = []
        lost: Exception | None = None
        try:
            if self._send_q:
                self._send_pending(bus)
            first = bus.recv(self._poll_s)
            if first is not None:
                msgs.append(first)
                while len(msgs) < batch_max:
                    msg = bus.recv(0.0)
                    if msg is None:
                        break
                    msgs.append(msg)
        except (can.CanError, OSError, ValueError) as exc:
            lost = exc
        finally:
            # frames read before a failure are delivered, even if the thread then crashes
            if msgs:
                self._deliver_messages(bus, msgs, convert, clock)
        return lost

    def _error_frames(self, frames: list[RawCanFrame]) -> None:
        """Count bus error frames by class; bus-off and restarts are logged (they are rare)."""
        self._count("error_frames", len(frames))
        for f in frames:
            cls = f.arbitration_id
            if cls & _CAN_ERR_BUSOFF:
                self._count("error_bus_off")
                _logger.warning("CAN %s: controller is bus-off", self._cfg.channel)
            if cls & _CAN_ERR_CRTL:
                self._count("error_controller")
                _logger.debug("CAN %s: controller error %s", self._cfg.channel, f.data.hex())
            if cls & _CAN_ERR_RESTARTED:
                self._count("error_restarted")
                _logger.warning("CAN %s: controller restarted after bus-off", self._cfg.channel)

    def _deliver_messages(
        self,
        bus: can.BusABC,
        msgs: list[can.Message],
        convert: Callable[[can.Message, int], RawCanFrame],
        clock: Callable[[], int],
    ) -> None:
        batch: list[RawCanFrame] = []
        for msg in msgs:
            try:
                batch.append(convert(msg, clock()))
            except ValueError:  # an id or length no CAN frame has: a driver oddity
                self._count("bad_messages")
        errors = [f for f in batch if f.is_error_frame]
        if errors:
            self._error_frames(errors)
        if isinstance(bus, FastSlcanBus) and bus.bad_lines:
            self._count("slcan_bad_lines", bus.bad_lines)
            bus.bad_lines = 0
        if batch:
            self._deliver(batch)
