"""The MCAP recorder: every stage's products to disk, crash-safe and never in the way.

Stage: shell (a writer thread and files). Inputs: ``StepOutputs`` of each pipeline step, MAVLink
packets, 1 Hz diagnostics, simulator truth, scene snapshots. Output: MCAP files in
``[recording].dir`` (topics and schemas in ``io/schemas.py`` and ``docs/recording.md``).
This module is the thread shell (queue, writer thread, rotation, quota, faults) and the run
metadata; one file is written by ``io/recording_file.py``'s synchronous ``RecordingFile``
(re-exported here with ``open_recording``, ``DEFER_ROWS`` and ``warm_up``).

Never in the way of control:
- ``record_*`` only appends a reference to a bounded queue (counted in messages); encoding and
  writing happen on the writer thread. A full queue drops the record and counts it.
- Any ``OSError`` while writing (``ENOSPC`` above all) stops recording for good: later records
  are dropped and counted, ``fault`` holds a one-line reason (the daemon sends it once as
  STATUSTEXT via ``take_fault``) and ``counters()`` / ``/diagnostics`` show the state. The control
  path is never raised into.

Crash safety: files are written as ``NAME.mcap.part`` with chunks of at most
``[recording].chunk_kib``; every ``flush_interval_s`` the open chunk is closed, the file flushed
(and fsync'ed), so a crash loses about that much. A clean close writes the summary and renames
to ``NAME.mcap``; ``start()`` first recovers leftover ``.part`` files into indexed MCAP.
Files rotate by size and duration; the oldest recordings beyond ``keep_gb`` are deleted.

Threading: call ``record_*`` from one thread (the event loop) or several; counts are guarded by
a lock on the caller side and written only by the writer thread on the other.
"""

from __future__ import annotations

import collections
import contextlib
import datetime
import errno
import json
import logging
import platform
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, Final, Literal

import numpy as np

from uwb_companion import __version__
from uwb_companion.config import Config, RecordingConfig, config_to_dict
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import recover_parts
from uwb_companion.io.recording_file import _ENCODE_ERRORS, RecordingFile
from uwb_companion.io.recording_file import DEFER_ROWS as DEFER_ROWS
from uwb_companion.io.recording_file import _CountingFile as _CountingFile
from uwb_companion.io.recording_file import open_recording as open_recording
from uwb_companion.io.recording_file import warm_up as warm_up
from uwb_companion.model import (
    Float64Array,
    Track,
)

__all__ = [
    "DEFER_ROWS",
    "FileOpener",
    "Recorder",
    "RecorderState",
    "RecordingFile",
    "build_metadata",
    "open_recording",
    "warm_up",
]

_logger = logging.getLogger(__name__)

RecorderState = Literal["idle", "disabled", "recording", "stopped", "closed"]
FileOpener = Callable[[Path], IO[bytes]]
"""Opens a new recording file for binary writing (a test hook: a file that raises ENOSPC)."""

_FILE_GLOB: Final = "*.mcap"
_WAKE_MESSAGES: Final = 16384  # wake the writer early once this many messages wait
_IDLE_WAIT_S: Final = 0.2
"""The writer drains at least this often (group commit; a flush due sooner wakes it sooner).
Few long bursts, not many short ones: on this VM a burst after a sleep runs at about half
speed for its first milliseconds (cold caches and core), so 0.05 s cost the writer ~20 % more
CPU at 5,000 packets/s (docs/recording.md, "CPU"). At that rate ~0.2 s is ~4,000 messages
queued (~1-2 MB of step outputs held), and ``_WAKE_MESSAGES`` about the same time."""
_BATCH_ITEMS: Final = 256  # items per drain batch before checking the clock
_SLICE_S: Final = 300e-6  # the writer runs at most about this long (its CPU) between yields
_YIELD_S: Final = 20e-6  # a real sleep (not sleep(0)): a waiting control thread takes the GIL
_CLOCK_MESSAGES: Final = 24
"""Messages written between looks at the writer's CPU clock (``thread_time`` is a system call,
~1 us on a VM): after every step (more messages than this), after a MAVLink run only every
so many (a few us each), after any other item (a scene: ~300 us) always."""


def _dialect_version() -> str:
    try:
        from uwb_companion.outputs import DIALECT_VERSION
    except ImportError:
        return "unknown"
    return str(DIALECT_VERSION)


def build_metadata(cfg: Config, **extra: str) -> dict[str, str]:
    """The ``run`` metadata: config in effect (JSON), software and dialect versions, host."""
    md = {
        "software": "uwb-companion",
        "software_version": __version__,
        "dialect_version": _dialect_version(),
        "config": json.dumps(config_to_dict(cfg), sort_keys=True),
        "config_source": cfg.source,
        "python": sys.version.split()[0],
        "host": platform.node(),
        "platform": platform.platform(),
        "start_utc": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
    }
    md.update(extra)
    return md


class Recorder:
    """MCAP recorder with its own writer thread (see the module docstring).

    Parameters
    ----------
    cfg : RecordingConfig
        ``[recording]``; ``enabled = false`` makes every call a cheap no-op.
    metadata : Mapping[str, str]
        Written as the ``run`` metadata record of every file (see :func:`build_metadata`).
    open_file : FileOpener, optional
        Opens each new file (default: ``open(path, "wb")``); tests inject failing files.
    prefix : str
        File names are ``PREFIX-YYYYmmddTHHMMSSZ-NNN.mcap``.
    switch_interval_s : float or None
        While recording, the interpreter's GIL switch interval is lowered to this (if higher;
        restored by ``close``). A thread waiting for the GIL forces a hand-over after this long,
        and the holder then waits until it was taken: with the default 5 ms the writer thread
        could delay the control thread by up to 5 ms. ``None`` leaves the interpreter alone.
    """

    def __init__(
        self,
        cfg: RecordingConfig,
        metadata: Mapping[str, str],
        *,
        open_file: FileOpener | None = None,
        prefix: str = "uwb",
        switch_interval_s: float | None = 0.0005,
    ) -> None:
        self._cfg = cfg
        self._metadata = dict(metadata)
        self._open_file: FileOpener = open_file or (lambda p: open(p, "wb"))  # noqa: SIM115
        self._prefix = prefix
        self._switch_interval_s = switch_interval_s
        self._saved_switch_interval: float | None = None
        self._dir = Path(cfg.dir)
        self._queue: collections.deque[tuple[Any, ...]] = collections.deque()
        self._lock = threading.Lock()
        self._count_lock = threading.Lock()  # _written/_encode_errors with _file (counters())
        self._wake = threading.Event()
        self._closing = False
        self._thread: threading.Thread | None = None
        self._state: RecorderState = "idle" if cfg.enabled else "disabled"
        self._accepting = False
        self._capacity = cfg.queue_messages
        # caller side (under _lock)
        self._enqueued = 0
        self._dropped_queue = 0
        self._dropped_stopped = 0
        # writer side (writer thread only)
        self._dequeued = 0
        self._written = 0  # messages in the files closed (or abandoned) so far
        self._encode_errors = 0  # items that failed as a whole, and rows of closed files
        self._flushes = 0
        self._files_closed = 0
        self._files_deleted = 0
        self._recovered = 0
        self._write_errors = 0
        self._max_queue = 0
        self._file: RecordingFile | None = None
        self._file_index = 0
        self._files: list[Path] = []
        self._fault: str | None = None
        self._fault_taken = False
        self._disk_full = False

    # ---- lifecycle -----------------------------------------------------------------------

    def start(self) -> None:
        """Start the writer thread; it recovers leftover ``.part`` files, then opens a file.

        Returns at once and never raises for I/O problems: a directory that cannot be created
        or written stops recording (``state == "stopped"``, ``fault`` set) and the caller keeps
        running. Records made before the first file is open wait in the queue.
        """
        if self._state != "idle":
            return
        self._state = "recording"
        self._accepting = True
        si = self._switch_interval_s
        if si is not None and sys.getswitchinterval() > si:
            self._saved_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(si)
        self._thread = threading.Thread(target=self._run, name="mcap-writer", daemon=True)
        self._thread.start()

    def _open_first(self) -> None:
        self._dir.mkdir(parents=True, exist_ok=True)
        self._recovered = len([r for r in recover_parts(self._dir) if r.output is not None])
        self._open_next()
        self._enforce_quota()
        _logger.info("recording to %s", self._file.part if self._file else self._dir)

    def close(self, timeout_s: float = 10.0) -> None:
        """Write what is queued, finish the file (summary, index) and rename it to ``.mcap``."""
        with self._lock:  # no record slips in after the writer's last look at the queue
            self._accepting = False
            self._closing = True
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                _logger.error(
                    "MCAP writer did not finish within %.1f s; file left as .part", timeout_s
                )
        if self._state == "recording":
            self._state = "closed"
        if self._saved_switch_interval is not None:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None

    def __enter__(self) -> Recorder:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- state ---------------------------------------------------------------------------

    @property
    def state(self) -> RecorderState:
        """``idle`` (not started), ``disabled``, ``recording``, ``stopped`` (fault), ``closed``."""
        return self._state

    @property
    def path(self) -> Path | None:
        """The file being written (``.part``), or the last file closed."""
        if self._file is not None:
            return self._file.part
        return self._files[-1] if self._files else None

    @property
    def files(self) -> list[Path]:
        """Files closed cleanly so far (``.mcap``), oldest first."""
        return list(self._files)

    @property
    def disk_full(self) -> bool:
        """Recording stopped because the disk is full."""
        return self._disk_full

    @property
    def stopped(self) -> bool:
        """Recording stopped by a fault (disk full, I/O error); see ``fault``."""
        return self._state == "stopped"

    @property
    def stop_reason(self) -> str | None:
        """Alias of ``fault``."""
        return self._fault

    @property
    def fault(self) -> str | None:
        """Why recording stopped (one line), or ``None`` while all is well."""
        return self._fault

    def take_fault(self) -> str | None:
        """The fault text the first time it is asked for (for one STATUSTEXT), else ``None``."""
        if self._fault is None or self._fault_taken:
            return None
        self._fault_taken = True
        return self._fault

    def queue_depth(self) -> int:
        """Messages waiting for the writer."""
        return self._enqueued - self._dequeued

    def counters(self) -> dict[str, int]:
        """Recorder counters (also written in every ``/diagnostics`` message)."""
        with self._count_lock:  # the closed files' totals and the open file, consistently
            f = self._file
            written = self._written + (f.messages if f is not None else 0)
            encode_errors = self._encode_errors + (f.encode_errors if f is not None else 0)
        return {
            "enqueued": self._enqueued,
            "written": written,
            "queue_depth": self.queue_depth(),
            "queue_max": self._max_queue,
            "dropped_queue_full": self._dropped_queue,
            "dropped_stopped": self._dropped_stopped,
            "encode_errors": encode_errors,
            "write_errors": self._write_errors,
            "flushes": self._flushes,
            "files_closed": self._files_closed,
            "files_deleted": self._files_deleted,
            "recovered_files": self._recovered,
            "recording": int(self._state == "recording"),
            "disk_full": int(self._disk_full),
        }

    # ---- the control-path side -------------------------------------------------------------

    def _put(self, item: tuple[Any, ...], n: int) -> None:
        with self._lock:
            if not self._accepting:
                if self._state != "disabled":
                    self._dropped_stopped += n
                return
            if self._enqueued - self._dequeued + n > self._capacity:
                self._dropped_queue += n
                return
            self._queue.append(item)
            self._enqueued += n
            pending = self._enqueued - self._dequeued
        if pending >= _WAKE_MESSAGES and not self._wake.is_set():
            self._wake.set()

    def record_step(self, out: sc.StepLike, now_ns: int) -> None:
        """Every product of one pipeline step: CAN frames, board events, sets, solutions, tracks."""
        n = (
            len(out.frames)
            + len(out.board_events)
            + len(out.arrival_sets)
            + (len(out.solved_sets) if out.solutions is not None else 0)
            + len(out.tracks)
        )
        if n:
            self._put(("step", n, out, now_ns), n)

    def record_frames(self, frames: Sequence[Any], now_ns: int) -> None:
        """Raw CAN frames only (e.g. when the pipeline is not running)."""
        if frames:
            self._put(("frames", len(frames), tuple(frames), now_ns), len(frames))

    def record_mavlink(
        self, direction: Literal["rx", "tx"], data: bytes, name: str, host_time_ns: int
    ) -> None:
        """One MAVLink packet sent (``tx``) or received (``rx``), raw bytes and its name."""
        if type(data) is not bytes:
            data = bytes(data)  # a bytearray may be reused by the caller
        item = ("mav", 1, direction, data, name, host_time_ns)
        # ``_put(item, 1)`` written out: one call fewer on the control path, per packet sent
        with self._lock:
            pending = self._enqueued - self._dequeued
            if not self._accepting or pending + 1 > self._capacity:
                if not self._accepting:
                    if self._state != "disabled":
                        self._dropped_stopped += 1
                else:
                    self._dropped_queue += 1
                return
            self._queue.append(item)
            self._enqueued += 1
        if pending + 1 >= _WAKE_MESSAGES and not self._wake.is_set():
            self._wake.set()

    def record_diagnostics(self, stats: Mapping[str, Any], now_ns: int) -> None:
        """1 Hz statistics (every counter, drops, queue depths, CPU); the recorder adds its own."""
        self._put(("diag", 1, dict(stats), now_ns, self.counters()), 1)

    def record_truth(self, packets: Sequence[Any]) -> None:
        """Simulator ground truth (``SimPacket``s), one message per packet."""
        if packets:
            self._put(("truth", len(packets), tuple(packets)), len(packets))

    def record_scene(self, tracks: Sequence[Track], receivers_m: Float64Array, now_ns: int) -> None:
        """A ``foxglove.SceneUpdate`` of our receivers and the neighbours' uncertainty."""
        self._put(("scene", 1, tuple(tracks), np.array(receivers_m, dtype=np.float64), now_ns), 1)

    # ---- the writer thread -------------------------------------------------------------------

    def _run(self) -> None:
        try:
            warm_up()  # the chunk index kernel: compiled or loaded here, not at the first flush
            self._open_first()
            next_flush = time.monotonic() + self._cfg.flush_interval_s
            while True:
                self._wake.wait(min(_IDLE_WAIT_S, max(0.0, next_flush - time.monotonic())))
                self._wake.clear()
                while self._queue:
                    self._drain_batch()
                    if time.monotonic() >= next_flush:
                        break
                now = time.monotonic()
                if now >= next_flush:
                    self._flush()
                    next_flush = now + self._cfg.flush_interval_s
                    self._maybe_rotate()
                if self._closing and not self._queue:
                    break
            self._close_file()
        except OSError as exc:
            self._fail(exc)
        except Exception as exc:  # supervision point of the writer thread
            _logger.exception("MCAP writer failed")
            self._fail(exc)

    def _drain_batch(self) -> None:
        f = self._file
        if f is None:
            return
        q = self._queue
        # The slice is measured in this thread's CPU time: time spent waiting for the GIL (the
        # control thread running) does not count, or a busy control thread would make this
        # one sleep after every item (a syscall and two context switches each).
        clock = time.thread_time
        depth = self._enqueued - self._dequeued
        self._max_queue = max(self._max_queue, depth)
        slice_end = clock() + _SLICE_S
        unclocked = 0  # messages written since the clock was read
        for _ in range(_BATCH_ITEMS):
            try:
                item = q.popleft()
            except IndexError:
                break
            if item[0] == "mav":
                # consecutive MAVLink packets: one writer call
                run = [item]
                while q and q[0][0] == "mav" and len(run) < _BATCH_ITEMS:
                    run.append(q.popleft())
                self._write_mavlink_items(f, run)
                n = len(run)
                unclocked += n
            else:
                n = self._write_item(f, item)
                unclocked = _CLOCK_MESSAGES
            self._dequeued += n
            if unclocked < _CLOCK_MESSAGES:
                continue
            unclocked = 0
            if clock() >= slice_end:
                # Encoding is pure Python and holds the GIL: hand it to the control thread
                # every ~300 us. sleep(0) is not enough (this thread would take it back first).
                time.sleep(_YIELD_S)
                slice_end = clock() + _SLICE_S

    def _write_mavlink_items(self, f: RecordingFile, items: Sequence[tuple[Any, ...]]) -> None:
        """Queued ``("mav", 1, direction, data, name, host_time_ns)`` items, in order."""
        try:
            f.write_mavlinks([it[2:] for it in items])
        except _ENCODE_ERRORS:
            for it in items:  # find the bad one(s); write the rest
                self._write_item(f, it)

    def _write_item(self, f: RecordingFile, item: tuple[Any, ...]) -> int:
        """Encode and write one queued item ``(kind, size in messages, *args)``; returns its
        size."""
        kind = item[0]
        try:
            if kind == "step":
                f.write_step(item[2], item[3])
            elif kind == "mav":
                f.write_mavlink(item[2], item[3], item[4], item[5])
            elif kind == "frames":
                f.write_frames(item[2], item[3])
            elif kind == "diag":
                rec = dict(item[4])
                rec["queue_depth"] = self.queue_depth()
                f.write_diagnostics(item[2], item[3], rec)
            elif kind == "truth":
                f.write_truth(item[2])
            elif kind == "scene":
                f.write_scene(item[2], item[3], item[4])
        except _ENCODE_ERRORS as exc:
            # A record we cannot encode is a bug upstream; count it, keep recording.
            self._encode_errors += 1
            _logger.debug("cannot encode %s record: %s", kind, exc)
        n: int = item[1]
        return n

    def _flush(self) -> None:
        if self._file is not None:
            self._file.flush(fsync=self._cfg.fsync)
            self._flushes += 1

    # ---- files ---------------------------------------------------------------------------

    def _new_name(self) -> Path:
        stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
        while True:
            self._file_index += 1
            p = self._dir / f"{self._prefix}-{stamp}-{self._file_index:03d}.mcap.part"
            if not p.exists() and not p.with_name(p.name.removesuffix(".part")).exists():
                return p

    def _open_next(self) -> None:
        part = self._new_name()
        raw = self._open_file(part)
        f = RecordingFile(part, raw, self._cfg)
        self._file = f
        md = dict(self._metadata)
        md["file_index"] = str(self._file_index)
        md["file_opened_monotonic_ns"] = str(time.monotonic_ns())
        f.start(md)
        f.stream.flush()

    def _close_file(self) -> None:
        f = self._file
        if f is None:
            return
        f.finish(fsync=self._cfg.fsync)
        with self._count_lock:
            self._written += f.messages
            self._encode_errors += f.encode_errors
            self._file = None
        self._files.append(f.final)
        self._files_closed += 1
        _logger.info("recording closed: %s (%d messages)", f.final, f.messages)

    def _maybe_rotate(self) -> None:
        f = self._file
        if f is None:
            return
        too_big = f.stream.written >= self._cfg.max_file_mb * 1024 * 1024
        too_long = time.monotonic() - f.opened_s >= self._cfg.max_file_s
        if too_big or too_long:
            self._close_file()
            self._open_next()
            self._enforce_quota()

    def _enforce_quota(self) -> None:
        """Delete our oldest closed recordings until the total is within ``keep_gb``."""
        keep = self._cfg.keep_gb * 1024**3
        current = self._file.part if self._file is not None else None
        ours = []
        for p in self._dir.glob(_FILE_GLOB):
            if not p.name.startswith(self._prefix + "-"):
                continue
            with contextlib.suppress(OSError):
                st = p.stat()
                ours.append((st.st_mtime, p.name, p, st.st_size))
        total = sum(s for *_, s in ours)
        if current is not None:
            with contextlib.suppress(OSError):
                total += current.stat().st_size
        for _, _, p, size in sorted(ours):
            if total <= keep:
                break
            try:
                p.unlink()
            except OSError as exc:
                _logger.warning("cannot delete old recording %s: %s", p, exc)
                continue
            total -= size
            self._files_deleted += 1
            _logger.info("deleted old recording %s (keep_gb = %s)", p, self._cfg.keep_gb)

    def _fail(self, exc: BaseException) -> None:
        """Stop recording for good; keep the ``.part`` for recovery at the next start."""
        self._accepting = False
        self._write_errors += 1
        is_full = isinstance(exc, OSError) and exc.errno in (errno.ENOSPC, errno.EDQUOT)
        self._disk_full = self._disk_full or is_full
        where = str(self._file.part) if self._file is not None else str(self._dir)
        if is_full:
            self._fault = f"recording stopped: disk full ({where})"
        else:
            self._fault = f"recording stopped: {type(exc).__name__}: {exc} ({where})"
        self._state = "stopped"
        with self._count_lock:
            f, self._file = self._file, None
            if f is not None:
                self._written += f.messages
                self._encode_errors += f.encode_errors
        if f is not None:
            with contextlib.suppress(OSError, ValueError):
                f.stream.close()
        with self._lock:
            dropped = self._enqueued - self._dequeued
            self._queue.clear()
            self._dequeued = self._enqueued
            self._dropped_stopped += dropped
        _logger.error("%s", self._fault)
