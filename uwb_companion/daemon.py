"""The service: board link -> pipeline -> autopilot link, with the recorder tapping every stage.

Shell. One ``asyncio.TaskGroup`` holds a task per source, sink and the pipeline:

- **can**: ``CanReader`` (its own thread) hands batches of frames over a bounded queue.
  Policy: drop the oldest frames and count them (``can.dropped_overflow``).
- **pipeline**: takes whatever queued since the last step and runs ``Pipeline.step`` on it, so
  packets that queue up are solved as one vectorised batch. It wakes at least every
  ``flush_period_s`` to expire incomplete classic sets; while packets gather it sleeps until
  their next step instead (the reader buffers what comes meanwhile). Under load (``busy_sets``
  or more frames waiting) packets gather for the next MAVLink output (:class:`_Gathering`): each
  step pays the solver's and tracker's calls and a track (and its record) per neighbour it
  updates, so steps follow the outputs (two per 20 Hz scan at 5,000 packets/s, ~40/s) instead of
  every read (~130-170/s). ``pre_step_s`` (10 ms) before an output is due what gathered is
  stepped once, so the output cycle, which first steps every packet read until then
  (``tracks``), carries at most ``pre_step_s`` of packets: the scans are as fresh as with a step
  every 10 ms. No packet waits more than ``busy_step_s`` (50 ms): its read -> tracks latency is
  up to that. At low rates (a few frames a read) nothing gathers: one step per read there
  updates each neighbour once anyway (measured: no CPU to gain).
- **mavlink**: ``AutopilotLink.run`` reads the autopilot's attitude/position (forwarded to the
  tracker) and sends the outputs at their own rates from the latest tracks. Outputs are
  data-aligned: when frames arrive and a scan is due, the pipeline task has it sent at once
  (``send_due_outputs``; its cycle steps the waiting packets first), so the freshest packet is
  on the wire within one step; the link's timer sends it ``output_grace_s`` late when no
  packet comes (keepalive).
  Policy: latest value per neighbour, older than ``[mavlink].max_age_s`` not sent.
- **recorder**: ``Recorder`` (its own thread) behind a bounded queue. Policy: drop and count;
  recording never blocks control.
- **stats**: 1 Hz ``/diagnostics``, the unit's ``STATUS=`` line (bus, board heard or not,
  tracks, autopilot link), and the faults that reach the autopilot as STATUSTEXT (board lost,
  clock unlocked, recording stopped).
- **ready**: ``READY=1`` only once the CAN bus is open. Until then the reader keeps retrying and
  ``STATUS=`` and the log say why (``waiting for CAN can0: ... No such device``).

systemd (``$NOTIFY_SOCKET``): a notifier task, from the first line of :meth:`Daemon.run` to the
last, sends ``WATCHDOG=1`` every half of ``$WATCHDOG_USEC`` (the unit's ``WatchdogSec=``),
whatever ``stats_interval_s``; until READY (kernels compiling, bus not open) it also sends
``EXTEND_TIMEOUT_USEC`` so a live daemon is not killed by the start timeout, while a hung one
still is. On stop it asks for ``shutdown_grace_s`` + 5 s (``EXTEND_TIMEOUT_USEC``), so the
unit's ``TimeoutStopSec`` cannot cut the recording's finalisation short.
- **our state out** (protocol 2): the autopilot's attitude, position and altitude also feed
  ``OwnStateBeacon``; once the board has said (BOARD_INFO) that it speaks protocol 2, the
  pipeline task hands it our state as BEACON_PAYLOAD every ``[beacon].interval_ms``, so every
  beacon we emit carries it (``beacon.*`` counters).

Lifecycle: SIGTERM/SIGINT/SIGHUP set ``stop``; sources stop, the tasks drain within
``[daemon].shutdown_grace_s`` and are then cancelled; the recorder is finished in ``finally``;
exit 0. SIGHUP (a closed terminal, or ``systemctl reload`` mapped to it) is the same clean
stop: the recording is finalised, and systemd's ``Restart=`` starts the service again with the
config re-read (the log file needs no re-opening: it rotates itself). A second signal exits at
once (code 1). A task that crashes ends the TaskGroup and the
process exits 1, so systemd restarts it: no silent half-running state.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import signal
import socket
import time
from collections import deque
from collections.abc import Callable, Coroutine, Sequence
from typing import Any, Literal

import numpy as np
import psutil

from uwb_companion import __version__, _jit
from uwb_companion.beacon import OwnStateBeacon
from uwb_companion.board import codec
from uwb_companion.board.payload import encode_neighbour_state
from uwb_companion.config import Config, config_to_dict, notify_socket_path, watchdog_usec
from uwb_companion.errors import ConfigError
from uwb_companion.io.can_bus import CanReader, check_can_config
from uwb_companion.io.mavlink_link import AutopilotLink
from uwb_companion.io.recorder import Recorder
from uwb_companion.io.recorder import warm_up as _warm_up_recorder
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    BoardInfo,
    OwnPositionSample,
    RawCanFrame,
    Track,
)
from uwb_companion.pipeline import BoardReport, Pipeline, StepOutputs
from uwb_companion.replay import SCENE_INTERVAL_NS

__all__ = ["Daemon", "StepObserver", "sd_notify"]

_logger = logging.getLogger(__name__)

_STOP_SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)  # all a clean stop

_NOTIFY_PERIOD_MAX_S = 5.0  # notifier period without a watchdog (start-timeout extensions)
_STOP_MARGIN_S = 5.0  # beyond shutdown_grace_s: finalising the recording, closing the links

StepObserver = Callable[[StepOutputs, int], None]
"""Called after every pipeline step with its outputs and the host time (demo, tests)."""


def sd_notify(message: str, socket_path: str) -> bool:
    """Send one datagram to systemd's notify socket (no dependency on python-systemd).

    Non-blocking: a notify socket whose queue is full (a stalled manager) drops the message
    (False) rather than stalling the event loop.
    """
    if not socket_path:
        return False
    addr = "\0" + socket_path[1:] if socket_path.startswith("@") else socket_path
    try:
        with socket.socket(
            socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK
        ) as s:
            s.connect(addr)
            s.send(message.encode())
    except OSError:
        _logger.debug("sd_notify %r to %s failed", message, socket_path, exc_info=True)
        return False
    return True


class _LatencyWindow:
    """Latencies (ns) of the last stats interval: p50, p99, max in ms on ``take``."""

    def __init__(self) -> None:
        self._values: deque[int] = deque(maxlen=200_000)

    def add(self, latency_ns: int) -> None:
        self._values.append(latency_ns)

    def take(self) -> dict[str, float]:
        if not self._values:
            return {}
        arr = np.fromiter(self._values, dtype=np.int64)
        self._values.clear()
        p50, p99, pmax = np.percentile(arr, [50, 99, 100])
        return {"p50_ms": p50 / 1e6, "p99_ms": p99 / 1e6, "max_ms": pmax / 1e6}


class _Gathering:
    """Under load, whether the packets waiting keep gathering or are stepped now (pure).

    They gather for the next output cycle (which steps them), except once per output:
    ``pre_step_ns`` before it is due, what waits is stepped, so the cycle's own step is small
    (its packets' read -> MAVLink out latency). No packet waits more than ``busy_ns``.
    """

    def __init__(self, *, busy_ns: int, pre_step_ns: int) -> None:
        self._busy_ns = busy_ns
        self._pre_step_ns = pre_step_ns
        self._pre_stepped_due_ns: int | None = None  # the output whose pre-step was made

    def next_ns(self, due_ns: int | None, oldest_ns: int) -> int:
        """When :meth:`gathers` next turns False or the output is due: until then the waiting
        packets need nothing (the daemon sleeps)."""
        cap_ns = oldest_ns + self._busy_ns
        if due_ns is None:
            return cap_ns
        if self._pre_stepped_due_ns != due_ns:
            return min(cap_ns, due_ns - self._pre_step_ns)
        return min(cap_ns, due_ns)

    def gathers(self, due_ns: int | None, oldest_ns: int, now_ns: int) -> bool:
        """``due_ns``: when the next output is due (None: no output will come); ``oldest_ns``:
        when the oldest packet waiting was read. False: step them now."""
        if now_ns - oldest_ns >= self._busy_ns:
            return False
        if due_ns is None or now_ns < due_ns - self._pre_step_ns:
            return True
        if self._pre_stepped_due_ns == due_ns:
            return True  # pre-stepped: the rest waits for the cycle
        self._pre_stepped_due_ns = due_ns
        return False


class Daemon:
    """The uwb-companion service.

    Parameters
    ----------
    cfg : Config
        The configuration in effect.
    extra_tasks : sequence of callables
        Coroutines started in the same TaskGroup, given the stop event (the demo's simulator
        and mock autopilot). They must return when ``stop`` is set.
    observer : StepObserver, optional
        Called after each pipeline step (the demo's live table).
    install_signals : bool
        Handle SIGTERM/SIGINT (the CLI); tests that drive the daemon in-process pass False.
    """

    def __init__(
        self,
        cfg: Config,
        *,
        extra_tasks: Sequence[Callable[[asyncio.Event], Coroutine[Any, Any, None]]] = (),
        observer: StepObserver | None = None,
        install_signals: bool = True,
        flush_period_s: float = 0.005,
        max_step_frames: int = 2048,
        busy_step_s: float = 0.050,
        pre_step_s: float = 0.010,
        busy_sets: int = 8,
        output_grace_s: float = 0.01,
    ) -> None:
        self._cfg = cfg
        self._pipeline = Pipeline(cfg)
        self._extra_tasks = tuple(extra_tasks)
        self._observer = observer
        self._install_signals = install_signals
        self._flush_period_s = flush_period_s
        self._max_step_frames = max_step_frames
        self._gathering = _Gathering(
            busy_ns=round(busy_step_s * 1e9), pre_step_ns=round(pre_step_s * 1e9)
        )
        self._busy_sets = busy_sets
        self._output_grace_s = output_grace_s
        self._output_grace_ns = round(output_grace_s * 1e9)
        self._payload_wait_s = cfg.board.payload_wait_ms / 1e3
        self.stop = asyncio.Event()
        self._signals_seen = 0
        self._recorder: Recorder | None = None
        self._link: AutopilotLink | None = None
        self._reader: CanReader | None = None
        self._latency = _LatencyWindow()
        self._output_age = _LatencyWindow()
        self._output_latency = _LatencyWindow()
        self._last_frame_ns = 0
        self._next_scene_ns = 0
        self._waiting: list[RawCanFrame] = []  # read, not stepped yet (gathering under load)
        self._frames_read_seen = 0
        self._board_lost = False
        self._board_info: BoardInfo | None = None
        self._beacon = OwnStateBeacon(cfg.beacon)
        self._beacon_frames_sent = 0
        self._fault_counts_seen: dict[str, int] = {}
        self._recording_fault_reported = False
        self._notify_socket = notify_socket_path()
        self._watchdog_s = watchdog_usec() / 1e6 if cfg.daemon.watchdog else 0.0
        self._ready = False
        self._status = ""
        self._waiting_logged = ("", 0)
        self._process = psutil.Process()
        self._started_ns = 0
        self.exit_reason = ""

    # ------------------------------------------------------------------ public surface

    @property
    def pipeline(self) -> Pipeline:
        """The pipeline the daemon drives."""
        return self._pipeline

    @property
    def recorder(self) -> Recorder | None:
        """The recorder, when ``[recording].enabled``."""
        return self._recorder

    @property
    def link(self) -> AutopilotLink | None:
        """The autopilot link (None before ``run``)."""
        return self._link

    def request_stop(self, reason: str = "requested") -> None:
        """Ask the daemon to stop gracefully (idempotent)."""
        if not self.stop.is_set():
            _logger.info("stopping: %s", reason)
            self.exit_reason = reason
            self.stop.set()

    def counters(self) -> dict[str, Any]:
        """Every counter of every stage, flat, for /diagnostics and the stats log."""
        out: dict[str, Any] = dict(self._pipeline.counters())
        if self._reader is not None:
            out.update({f"can.{k}": v for k, v in self._reader.counters().items()})
            out["can.connected"] = self._reader.connected
        if self._link is not None:
            out.update({f"mavlink.{k}": v for k, v in self._link.counters().items()})
            out["mavlink.alive"] = self._link.alive
        if self._recorder is not None:
            out.update({f"recording.{k}": v for k, v in self._recorder.counters().items()})
        out.update({f"beacon.{k}": v for k, v in self._beacon.counters().items()})
        out["beacon.frames_sent"] = self._beacon_frames_sent
        return out

    # TrackSource (for AutopilotLink)
    def tracks(self, now_ns: int) -> Sequence[Track]:
        """Latest tracks, predicted to ``now_ns`` (the link asks when it sends).

        The output cycle steps the pipeline first with every packet read and not stepped yet
        (under load the pipeline task lets them gather, see ``busy_step_s``), so the cycle
        carries every packet read until now.

        Two figures per output cycle go to /diagnostics: ``output_latency`` is the age of the
        newest packet the cycle carries (CAN frame read -> MAVLink out: with data-aligned
        outputs, the step's processing time); ``output_age`` is the age of each neighbour's
        newest fused packet, which also holds that neighbour's own packet interval.
        """
        reader = self._reader
        measured_ns = now_ns
        if reader is not None and not self.stop.is_set():
            # the cycle first steps every packet read so far (those the pipeline task let
            # gather under load, and those still in the reader's queue), so it carries them
            frames, self._waiting = self._waiting, []
            frames += reader.take_batch(max(self._max_step_frames - len(frames), 0))
            if frames:
                self._step(frames, now_ns)
                measured_ns = max(now_ns, time.monotonic_ns())  # that step's time counts
        tracks = self._pipeline.tracks(now_ns)
        newest = 0
        for t in tracks:
            if not t.coasting:
                self._output_age.add(measured_ns - t.last_update_ns)
                newest = max(newest, t.last_update_ns)
        if newest:
            self._output_latency.add(measured_ns - newest)
        return tracks

    # LinkEvents (from AutopilotLink)
    def on_attitude(self, s: AttitudeSample) -> None:
        """Autopilot attitude -> tracker, and our heading for our payload."""
        self._pipeline.push_attitude(s)
        self._beacon.push_attitude(s)

    def on_local_position(self, s: OwnPositionSample) -> None:
        """Autopilot LOCAL_POSITION_NED -> tracker, and our velocity for our payload."""
        self._pipeline.push_position(s)
        self._beacon.push_position(s)

    def on_altitude(self, s: AltitudeSample) -> None:
        """Autopilot ALTITUDE -> tracker, and our altitude for our payload."""
        self._pipeline.push_altitude(s)
        self._beacon.push_altitude(s)

    def on_raw(
        self, direction: Literal["rx", "tx"], data: bytes, name: str, host_time_ns: int
    ) -> None:
        """Every MAVLink message in or out -> /mavlink/rx, /mavlink/tx."""
        if self._recorder is not None:
            self._recorder.record_mavlink(direction, data, name, host_time_ns)

    def on_link_state(self, alive: bool) -> None:
        """Link up/down: logged (the link itself reconnects; we never exit on it)."""
        if alive:
            _logger.info("autopilot link up")
        elif not self.stop.is_set():  # the link also reports "down" when we stop it
            _logger.warning("autopilot link lost; outputs continue when it returns")

    # ------------------------------------------------------------------ lifecycle

    def check(self) -> AutopilotLink:
        """Validate what only the links can check (URLs, signing key, allowed messages, CAN
        rates) without opening anything; returns the autopilot link, built but not started.
        Raises ``ConfigError`` naming the config file.

        ``run`` calls it first, and ``run --check`` too, so a bad value exits 2 at start instead
        of failing inside a task (exit 1, and a systemd restart loop).
        """
        try:
            check_can_config(self._cfg.can)
            return AutopilotLink(
                self._cfg.mavlink, tracks=self, events=self, output_grace_s=self._output_grace_s
            )
        except ConfigError as exc:
            raise ConfigError(f"{self._cfg.source}: {exc}") from exc

    async def run(self) -> int:
        """Run until stopped; returns the process exit code (0 clean, 1 a task crashed).

        Raises ``ConfigError`` before anything starts when the configuration cannot work.
        """
        link = self.check()  # the link is built (and validated) before anything starts
        notifier = asyncio.create_task(self._notify_loop(), name="notify")
        try:
            return await self._run(link)
        finally:
            notifier.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await notifier
            gc.unfreeze()  # the warm-up's gc.freeze, for a process that goes on (tests, demo)

    async def _run(self, link: AutopilotLink) -> int:
        loop = asyncio.get_running_loop()
        t0 = time.perf_counter()
        if self._install_signals:
            # Nothing is open yet, so a signal while the kernels compile (the first start after
            # an install: tens of seconds) is a clean stop at once.
            for sig in _STOP_SIGNALS:
                loop.add_signal_handler(sig, self._exit_during_start, sig)
        self._set_status("loading the compiled kernels (compiling them after an install)")
        # every kernel a packet meets, the recorder's too, so none waits on the compiler
        await asyncio.to_thread(self._warm_up)
        _logger.debug("kernels ready in %.2f s", time.perf_counter() - t0)
        self._started_ns = time.monotonic_ns()
        cfg = self._cfg
        self._link = link
        if self._install_signals:
            for sig in _STOP_SIGNALS:
                loop.add_signal_handler(sig, self._on_signal, sig)
        if cfg.recording.enabled:
            self._recorder = Recorder(cfg.recording, self._metadata())
            self._recorder.start()
        code = 0
        try:
            async with CanReader(cfg.can, loop=loop) as reader:
                self._reader = reader
                if cfg.board.send_beacon_config:
                    self._send_beacon_config(reader)
                code = await self._supervise(reader, link)
        except* Exception as group:  # the one supervision point
            for exc in group.exceptions:
                _logger.exception("uwb-companion failed: %r", exc, exc_info=exc)
            code = 1
        finally:
            if self._install_signals:
                for sig in _STOP_SIGNALS:
                    loop.remove_signal_handler(sig)
            if self._recorder is not None:
                await asyncio.to_thread(self._recorder.close)
                if self._recorder.path is not None:
                    _logger.info("recording finalised: %s", self._recorder.path)
            sd_notify("STOPPING=1", self._notify_socket)
        return code

    async def _supervise(self, reader: CanReader, link: AutopilotLink) -> int:
        tasks: list[asyncio.Task[None]] = []
        async with asyncio.TaskGroup() as tg:
            tasks.append(tg.create_task(self._pipeline_loop(reader, link), name="pipeline"))
            tasks.append(tg.create_task(link.run(self.stop), name="mavlink"))
            tasks.append(tg.create_task(self._stats_loop(), name="stats"))
            tasks.extend(
                tg.create_task(t(self.stop), name=getattr(t, "__name__", "extra"))
                for t in self._extra_tasks
            )
            tg.create_task(self._deadline(tasks), name="deadline")
            tg.create_task(self._ready_when_open(reader), name="ready")
        return 0

    async def _ready_when_open(self, reader: CanReader) -> None:
        """READY=1 once the bus is open; until then STATUS= and the log say why not."""
        opened = asyncio.ensure_future(reader.wait_open())
        stopped = asyncio.ensure_future(self.stop.wait())
        try:
            while not opened.done():
                self._not_ready(reader.last_error or "opening")
                await asyncio.wait(
                    (opened, stopped),
                    timeout=self._cfg.daemon.stats_interval_s,
                    return_when=asyncio.FIRST_COMPLETED,
                )
                if stopped.done():
                    return
            opened.result()  # SourceError: the reader crashed or closed
        finally:
            for t in (opened, stopped):
                t.cancel()
        self._ready = True
        self._status = self._status_line(time.monotonic_ns(), tracks=None)
        sd_notify(f"READY=1\nSTATUS={self._status}", self._notify_socket)
        _logger.info(
            "uwb-companion %s running: CAN %s:%s (%s), MAVLink %s",
            __version__,
            self._cfg.can.interface,
            self._cfg.can.channel,
            "FD" if self._cfg.can.fd else "classic",
            self._cfg.mavlink.url,
        )

    def _not_ready(self, reason: str) -> None:
        can_cfg = self._cfg.can
        self._set_status(
            f"not ready: waiting for CAN {can_cfg.interface} {can_cfg.channel}: {reason}; retrying"
        )
        # logged when the reason changes, else once a minute (the reader logs its attempts)
        now_ns = time.monotonic_ns()
        last_reason, last_ns = self._waiting_logged
        if reason != last_reason or now_ns - last_ns > 60_000_000_000:
            self._waiting_logged = (reason, now_ns)
            _logger.warning(
                "not ready: CAN %s %s is not open (%s); retrying, READY once it opens",
                can_cfg.interface,
                can_cfg.channel,
                reason,
            )

    async def _notify_loop(self) -> None:
        """systemd: WATCHDOG=1 every half of $WATCHDOG_USEC; until READY (and not stopping),
        EXTEND_TIMEOUT_USEC of three periods, so the start timeout kills a hung start only."""
        if not self._notify_socket:
            return
        watchdog_s = self._watchdog_s
        period_s = min(watchdog_s / 2, _NOTIFY_PERIOD_MAX_S) if watchdog_s else _NOTIFY_PERIOD_MAX_S
        while True:
            lines = ["WATCHDOG=1"] if watchdog_s else []
            if not self._ready and not self.stop.is_set():
                lines.append(f"EXTEND_TIMEOUT_USEC={int(3 * period_s * 1e6)}")
            if lines:
                sd_notify("\n".join(lines), self._notify_socket)
            await asyncio.sleep(period_s)

    def _warm_up(self) -> None:
        _jit.init_target()  # before the first kernel: numba's target without scipy.linalg
        Pipeline.warm_up()
        if self._cfg.recording.enabled:
            _warm_up_recorder()
        # nothing compiles from here on: release what only compiling needs (~90 MB of RSS)
        rss0 = psutil.Process().memory_info().rss
        released = _jit.release_compile_memory()
        _logger.info(
            "kernels loaded; compile-time memory released: RSS %.0f -> %.0f MB (%s)",
            rss0 / 2**20,
            psutil.Process().memory_info().rss / 2**20,
            released,
        )
        # The ~130 k objects of the imports and numba's registries live as long as the process:
        # out of the collector's sight, a full (generation 2) collection no longer walks them,
        # which held the GIL ~65 ms about every 30 s at 5,000 packets/s on this x86 (a Pi is
        # slower). release_compile_memory has just collected: no garbage is frozen with them.
        gc.freeze()

    def _set_status(self, status: str) -> None:
        if status != self._status:
            self._status = status
            sd_notify(f"STATUS={status}", self._notify_socket)

    def _status_line(self, now_ns: int, *, tracks: int | None) -> str:
        """The unit's one-line state: the bus, the board heard or not, tracks, the link.

        ``tracks`` comes from the stats (``Pipeline.tracks`` drops timed-out tracks: calling it
        at other times would change what a replay of the recording must reproduce).
        """
        reader = self._reader
        channel = self._cfg.can.channel
        if reader is not None and reader.connected:
            bus = f"CAN {channel} open"
        else:
            why = reader.last_error if reader is not None else ""
            bus = f"CAN {channel} DOWN ({why or 'reopening'})"
        if not self._last_frame_ns:
            board = "board not heard yet"
        elif self._board_lost:
            board = f"board NOT heard for {(now_ns - self._last_frame_ns) // 1_000_000_000} s"
        else:
            board = "board heard"
            info = self._board_info
            if info is not None:
                board += " (protocol {}, firmware {}.{}.{})".format(
                    info.protocol_version, *info.firmware
                )
        link = self._link
        ap = "autopilot link up" if link is not None and link.alive else "autopilot link down"
        head = "running" if self._ready else "not ready"
        n = "" if tracks is None else f", {tracks} tracks"
        return f"{head}: {bus}, {board}{n}, {ap}"

    async def _deadline(self, tasks: list[asyncio.Task[None]]) -> None:
        """After stop, give the tasks ``shutdown_grace_s`` to drain, then cancel them."""
        await self.stop.wait()
        # the stop timeout follows shutdown_grace_s, whatever the unit's TimeoutStopSec
        extend_us = int((self._cfg.daemon.shutdown_grace_s + _STOP_MARGIN_S) * 1e6)
        sd_notify(
            f"STOPPING=1\nSTATUS=stopping: {self.exit_reason}\nEXTEND_TIMEOUT_USEC={extend_us}",
            self._notify_socket,
        )
        pending = [t for t in tasks if not t.done()]
        if not pending:
            return
        _done, still = await asyncio.wait(pending, timeout=self._cfg.daemon.shutdown_grace_s)
        for t in still:
            _logger.warning("task %s did not stop within the grace period: cancelled", t.get_name())
            t.cancel("shutdown grace period elapsed")

    @staticmethod
    def _exit_during_start(sig: signal.Signals) -> None:
        _logger.info("stopping: %s while loading the kernels (nothing was open yet)", sig.name)
        logging.shutdown()
        os._exit(0)

    def _on_signal(self, sig: signal.Signals) -> None:
        self._signals_seen += 1
        if self._signals_seen > 1:
            _logger.error("second %s: exiting at once", sig.name)
            os._exit(1)
        self.request_stop(sig.name)

    # ------------------------------------------------------------------ tasks

    async def _pipeline_loop(self, reader: CanReader, link: AutopilotLink) -> None:
        pipe = self._pipeline
        gathering = self._gathering
        while not self.stop.is_set():
            # a set waiting for its payload (protocol 2) is released at most
            # [board].payload_wait_ms later, not at the next idle wake-up
            wake_s = min(self._flush_period_s, self._payload_wait_s) if pipe.holding else None
            if self._waiting and self._busy_sets <= len(self._waiting) < self._max_step_frames:
                # Gathering: nothing is due before its next deadline (the reader buffers what
                # comes meanwhile), so the loop sleeps until then instead of waking per read.
                due_ns = link.next_output_due_ns()
                oldest_ns = self._waiting[0].host_time_ns
                sleep_ns = gathering.next_ns(due_ns, oldest_ns) - time.monotonic_ns()
                if sleep_ns > 0:
                    await asyncio.sleep(sleep_ns * 1e-9)
                frames = reader.take_batch(max(self._max_step_frames - len(self._waiting), 0))
                if due_ns is not None and time.monotonic_ns() >= due_ns:
                    # The output is due: it leaves with the next read, as without gathering
                    # (the freshest packet on the wire at once). It waits for that read as
                    # long as the link's own timer would (output_grace_s past due), so a gap
                    # between two reads does not send what was read before it: waiting only
                    # flush_period_s (5 ms) sent 10 % of the cycles at 5,000 packets/s with
                    # packets ~9 ms old (the simulator's 5 ms writes, one late).
                    self._waiting += frames
                    wait_ns = due_ns + self._output_grace_ns - time.monotonic_ns()
                    try:
                        async with asyncio.timeout(max(wait_ns * 1e-9, self._flush_period_s)):
                            frames = await reader.get_batch(max_frames=self._max_step_frames)
                    except TimeoutError:
                        frames = []
            else:
                try:
                    async with asyncio.timeout(wake_s or self._flush_period_s):
                        frames = await reader.get_batch(max_frames=self._max_step_frames)
                except TimeoutError:
                    frames = []
            now_ns = time.monotonic_ns()
            # read after the awaits: an output cycle meanwhile (tracks()) stepped and replaced it
            waiting = self._waiting
            waiting += frames
            if waiting and link.send_due_outputs(now_ns):
                # An output was due: its cycle stepped what was waiting (tracks()) and left
                # with it (data-aligned outputs: the freshest packet is on the wire at once).
                await asyncio.sleep(0)
                continue
            if (
                # also on a wake-up without frames (flush_period_s): under load reads come
                # every few ms, and stepping at each such wake-up was most of the steps
                len(waiting) >= self._busy_sets
                and len(waiting) < self._max_step_frames
                and gathering.gathers(link.next_output_due_ns(), waiting[0].host_time_ns, now_ns)
            ):
                # Under load, packets gather for the next output: they are then solved and
                # tracked as one batch (a step costs its calls and a track per neighbour it
                # updates, whatever their packets).
                await asyncio.sleep(0)
                continue
            self._waiting = []
            self._step(waiting, now_ns)
            # get_batch returns at once while frames wait: yield, so the MAVLink outputs and
            # the stats keep their rates under overload.
            await asyncio.sleep(0)
        # Drain what already queued, so a clean stop loses nothing that arrived.
        frames, self._waiting = self._waiting, []
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(0.05):
                frames += await reader.get_batch()
        now_ns = time.monotonic_ns()
        out = pipe.step(frames, now_ns)
        if self._recorder is not None and (frames or out.arrival_sets):
            self._recorder.record_step(out, now_ns)

    def _step(self, frames: list[RawCanFrame], now_ns: int) -> StepOutputs:
        """One pipeline step and what follows it: latencies, board events, our payload, the
        recording (and /viz/scene at 10 Hz), the observer."""
        pipe = self._pipeline
        rec = self._recorder
        out = pipe.step(frames, now_ns)
        if out.solved_sets:
            done_ns = time.monotonic_ns()
            latency = self._latency
            for s in out.solved_sets:
                latency.add(done_ns - s.host_time_ns)
        for ev in out.board_events:
            self._on_board_event(ev)
        reader = self._reader
        if reader is not None and self._sends_payload() and self._beacon.due(now_ns):
            self._send_beacon_payload(reader, now_ns)
        if rec is not None:
            if frames or out.arrival_sets:
                rec.record_step(out, now_ns)
            if now_ns >= self._next_scene_ns:
                # /viz/scene at 10 Hz: our receivers and each neighbour's uncertainty
                self._next_scene_ns = now_ns + SCENE_INTERVAL_NS
                rec.record_scene(pipe.tracks(now_ns), pipe.receivers_m, now_ns)
        if self._observer is not None:
            self._observer(out, now_ns)
        return out

    async def _stats_loop(self) -> None:
        interval = self._cfg.daemon.stats_interval_s
        next_log_ns = 0
        self._process.cpu_percent(None)
        while not self.stop.is_set():
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(interval):
                    await self.stop.wait()
            now_ns = time.monotonic_ns()
            stats = self._diagnostics(now_ns)
            self._check_faults(stats, now_ns)
            if self._recorder is not None:
                self._recorder.record_diagnostics(stats, now_ns)
            if self._ready:
                self._set_status(self._status_line(now_ns, tracks=int(stats.get("tracks", 0))))
            if now_ns >= next_log_ns:
                next_log_ns = now_ns + 10_000_000_000
                _logger.info(
                    "stats: %d frames, %d sets, %d solved, %d tracks, CAN drops %d, "
                    "latency p99 %.2f ms, CPU %.0f %%, RSS %.0f MB",
                    stats.get("pipeline.frames", 0),
                    stats.get("pipeline.arrival_sets", 0),
                    stats.get("pipeline.solved", 0),
                    stats.get("tracks", 0),
                    stats.get("can.dropped_overflow", 0),
                    stats.get("latency.p99_ms", float("nan")),
                    stats.get("process.cpu_percent", 0.0),
                    stats.get("process.rss_mb", 0.0),
                )

    # ------------------------------------------------------------------ helpers

    def _diagnostics(self, now_ns: int) -> dict[str, Any]:
        stats = self.counters()
        stats.update({f"latency.{k}": v for k, v in self._latency.take().items()})
        stats.update({f"output_age.{k}": v for k, v in self._output_age.take().items()})
        stats.update({f"output_latency.{k}": v for k, v in self._output_latency.take().items()})
        stats["tracks"] = len(self._pipeline.tracks(now_ns))
        stats["uptime_s"] = (now_ns - self._started_ns) / 1e9
        stats["process.cpu_percent"] = self._process.cpu_percent(None)
        stats["process.rss_mb"] = self._process.memory_info().rss / 2**20
        stats["board.lost"] = self._board_lost
        return stats

    def _check_faults(self, stats: dict[str, Any], now_ns: int) -> None:
        link = self._link
        lost_ns = int(self._cfg.board.lost_after_s * 1e9)
        # frames *read* (the reader's counter), not frames processed: a pipeline that lags
        # under load is not a lost board
        read = int(stats.get("can.frames", 0))
        if read != self._frames_read_seen:
            self._frames_read_seen = read
            self._last_frame_ns = now_ns
        last = self._last_frame_ns or self._started_ns
        lost = now_ns - last > lost_ns
        if lost and not self._board_lost:
            _logger.warning("board lost: no CAN frame for %.1f s", (now_ns - last) / 1e9)
            if link is not None:
                link.report_fault("board_lost", "UWB: board lost")
        elif not lost and self._board_lost:
            _logger.info("board back")
        self._board_lost = lost
        unlocked = int(stats.get("board.dropped_clock_unlocked", 0))
        if unlocked > self._fault_counts_seen.get("clock_unlocked", 0):
            _logger.warning("UWB clock not locked: %d sets dropped so far", unlocked)
            if link is not None:
                link.report_fault("clock_unlocked", "UWB: clock unlocked")
        self._fault_counts_seen["clock_unlocked"] = unlocked
        rec = self._recorder
        if rec is not None and rec.stopped and not self._recording_fault_reported:
            self._recording_fault_reported = True
            _logger.error("%s", rec.stop_reason or "recording stopped")
            if link is not None:
                link.report_fault("recording_stopped", "UWB: recording stopped")

    def _on_board_event(self, ev: BoardReport) -> None:
        if not isinstance(ev, BoardInfo):
            return
        prev, self._board_info = self._board_info, ev
        if prev is not None and (prev.protocol_version, prev.own_id, prev.firmware) == (
            ev.protocol_version,
            ev.own_id,
            ev.firmware,
        ):
            return
        if ev.protocol_version not in self._cfg.board.protocol_versions:
            _logger.error(
                "UWB board speaks protocol version %d, this uwb-companion accepts %s "
                "([board].protocol_versions): update the board firmware or uwb-companion; "
                "arrival frames are ignored",
                ev.protocol_version,
                ", ".join(map(str, self._cfg.board.protocol_versions)),
            )
            if self._link is not None:
                self._link.report_fault("protocol_version", "UWB: board protocol mismatch")
        else:
            _logger.info(
                "UWB board: protocol %d, %d receivers, firmware %d.%d.%d, own id 0x%04x",
                ev.protocol_version,
                ev.receiver_count,
                *ev.firmware,
                ev.own_id,
            )
        if ev.receiver_count != len(self._pipeline.receivers_m):
            _logger.warning(
                "UWB board has %d receivers but [receivers] places %d",
                ev.receiver_count,
                len(self._pipeline.receivers_m),
            )

    def _send_beacon_config(self, reader: CanReader) -> None:
        b = self._cfg.board
        data = codec.encode_beacon_config(
            codec.BeaconConfig(
                interval_ms=b.beacon_interval_ms, own_id=b.own_id, tx_power=b.tx_power
            )
        )
        reader.send(self._cfg.can.base_id + codec.BEACON_CONFIG_OFFSET, data, fd=False)
        _logger.info(
            "BEACON_CONFIG sent: interval %d ms, own id 0x%04x, tx power %d",
            b.beacon_interval_ms,
            b.own_id,
            b.tx_power,
        )

    def _sends_payload(self) -> bool:
        """Our state goes out once the board has said it speaks protocol 2 (never to a
        protocol-1 board: nothing changes on its bus)."""
        info = self._board_info
        return self._cfg.beacon.enabled and info is not None and info.protocol_version >= 2

    def _send_beacon_payload(self, reader: CanReader, now_ns: int) -> None:
        payload = encode_neighbour_state(self._beacon.take(now_ns))
        base = self._cfg.can.base_id
        for offset, data in codec.encode_beacon_payload(payload, fd=self._cfg.can.fd):
            reader.send(base + offset, data, fd=self._cfg.can.fd)
            self._beacon_frames_sent += 1

    def _metadata(self) -> dict[str, str]:
        import json

        from uwb_companion.outputs import DIALECT_VERSION

        return {
            "software_version": __version__,
            "dialect_version": str(DIALECT_VERSION),
            "config": json.dumps(config_to_dict(self._cfg)),
            "config_source": self._cfg.source,
            "start_time_unix_s": f"{time.time():.3f}",
            "hostname": socket.gethostname(),
        }
