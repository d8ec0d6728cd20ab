"""The MCAP recorder: every stage's products to disk, crash-safe and never in the way.

Stage: shell (a writer thread and files). Inputs: ``StepOutputs`` of each pipeline step, MAVLink
packets, 1 Hz diagnostics, simulator truth, scene snapshots. Output: MCAP files in
``[recording].dir`` (topics and schemas in ``io/schemas.py`` and ``docs/recording.md``).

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
import os
import platform
import struct
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, Final, Literal

import numpy as np

from uwb_companion import __version__
from uwb_companion.config import Config, RecordingConfig, config_to_dict
from uwb_companion.io import mcap_wire
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import recover_parts
from uwb_companion.io.mcap_wire import McapChunkWriter, message_record
from uwb_companion.io.scene import scene_update
from uwb_companion.model import (
    Float64Array,
    Track,
    concat_solutions,
    take_rows,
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
_WAKE_MESSAGES: Final = 4096  # wake the writer early once this many messages wait
_IDLE_WAIT_S: Final = 0.05  # writer drains at least this often (group commit)
_BATCH_ITEMS: Final = 256  # items per drain batch before checking the clock
_SLICE_S: Final = 300e-6  # the writer runs at most about this long (its CPU) between yields
_YIELD_S: Final = 20e-6  # a real sleep (not sleep(0)): a waiting control thread takes the GIL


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


def warm_up() -> None:
    """Compile (or load from numba's cache) the chunk kernels (``mcap_wire.warm_up``)."""
    mcap_wire.warm_up()


class _CountingFile:
    """A binary file wrapper counting bytes written (rotation by size)."""

    def __init__(self, raw: IO[bytes]) -> None:
        self.raw = raw
        self.written = 0

    def write(self, data: bytes) -> int:
        self.raw.write(data)
        self.written += len(data)
        return len(data)

    def tell(self) -> int:
        return self.written

    def flush(self) -> None:
        self.raw.flush()

    def fileno(self) -> int:
        return self.raw.fileno()

    def close(self) -> None:
        self.raw.close()


DEFER_ROWS: Final = 128
"""Derived-topic rows (board events, arrival sets, solutions, tracks) a ``RecordingFile``
collects before it encodes them as one batch (see ``RecordingFile.write_step``)."""

_ENCODE_ERRORS: Final = (
    ValueError,
    TypeError,
    AttributeError,
    KeyError,
    IndexError,
    OverflowError,
    struct.error,
)
"""What an encoder raises for a record it cannot encode (a bug upstream, never the disk)."""


def _can_row(fr: Any) -> tuple[int, bytes]:
    return int(fr.host_time_ns), sc.encode_can(fr)


def _board_row(row: tuple[Any, int]) -> tuple[int, bytes]:
    ev, now_ns = row
    return int(getattr(ev, "host_time_ns", now_ns)), sc.encode_json(sc.board_event_to_dict(ev))


def _arrival_row(a: Any) -> tuple[int, bytes]:
    return int(a.host_time_ns), sc.encode_arrival(a)


def _solution_row(row: tuple[Any, Any, int]) -> tuple[int, bytes]:
    a, sol, i = row
    return int(a.host_time_ns), sc.encode_solution(a, sol, i)


def _track_row(t: Any) -> tuple[int, bytes]:
    return int(t.host_time_ns), sc.encode_track(t)


class RecordingFile:
    """One MCAP file being written, synchronously: the encoders of every topic.

    The recorder's writer thread drives one; ``replay`` drives one directly (no thread). Call
    ``start(metadata)`` first and ``finish()`` at the end (both may raise ``OSError``).
    """

    def __init__(self, part: Path, raw: IO[bytes], cfg: RecordingConfig) -> None:
        self.part = part
        self.final = part.with_name(part.name.removesuffix(".part"))
        self.stream = _CountingFile(raw)
        self.writer = McapChunkWriter(
            self.stream, chunk_size=cfg.chunk_kib * 1024, compression=cfg.compression
        )
        self.channels: dict[str, int] = {}
        self.sequence: list[int] = [0] * (len(sc.CHANNELS) + 1)  # next sequence per channel id
        self.opened_s = time.monotonic()
        self.messages = 0
        self.encode_errors = 0  # rows skipped because they could not be encoded
        self._step_cids = (0, 0, 0, 0, 0)  # /uwb/can, board, arrivals, solutions, tracks
        self._pending: list[tuple[sc.StepLike, int]] = []  # steps: derived topics not written
        self._pending_rows = 0
        self._mav_cids = (0, 0)  # /mavlink/rx, /mavlink/tx

    def start(self, metadata: Mapping[str, str]) -> None:
        w = self.writer
        w.start(library=f"uwb-companion {__version__}")
        w.add_metadata("run", metadata)
        for i, (topic, spec) in enumerate(sc.CHANNELS.items(), start=1):
            w.add_schema(i, spec.schema_name, spec.schema_encoding, spec.schema_data)
            w.add_channel(i, topic, spec.message_encoding, i)
            self.channels[topic] = i
        ch = self.channels
        self._step_cids = (
            ch[sc.TOPIC_CAN],
            ch[sc.TOPIC_BOARD],
            ch[sc.TOPIC_ARRIVALS],
            ch[sc.TOPIC_SOLUTIONS],
            ch[sc.TOPIC_TRACKS],
        )
        self._mav_cids = (ch[sc.TOPIC_MAVLINK_RX], ch[sc.TOPIC_MAVLINK_TX])

    def add(self, topic: str, log_time_ns: int, data: bytes, publish_time_ns: int) -> None:
        """One already-encoded message."""
        cid = self.channels[topic]
        seq = self.sequence[cid]
        self.sequence[cid] = seq + 1
        self.writer.add_message(cid, log_time_ns, data, publish_time_ns, seq)
        self.messages += 1

    def add_batch(
        self, topic: str, messages: Sequence[tuple[int, bytes]], publish_time_ns: int
    ) -> None:
        """Already-encoded ``(log_time_ns, data)`` messages of one topic, in order."""
        if not messages:
            return
        cid = self.channels[topic]
        seq = self.sequence[cid]
        self.sequence[cid] = seq + len(messages)
        self.writer.add_messages(cid, messages, publish_time_ns, seq)
        self.messages += len(messages)

    def write_step(self, out: sc.StepLike, now_ns: int) -> int:
        """Every product of one pipeline step; returns its message count.

        ``/uwb/can`` is written at once: its order relative to ``/mavlink/*`` and
        ``/sim/truth`` is what replay relies on. The derived topics (board events, arrival
        sets, solutions, tracks) wait until ``DEFER_ROWS`` of them are pending, or the next
        ``flush``/``finish``, and are then encoded together (one numpy layout for every
        solution, one writer call): each topic keeps its order, and each record the
        ``publish_time`` of its step. Rows that cannot be encoded are skipped and counted
        (``encode_errors``); the rest is written."""
        n = 0
        frames = out.frames
        if frames:
            n = self.write_frames(frames, now_ns)
        elif out.arrival_sets:
            # a step that read nothing but released sets (waiting for a payload): replay needs
            # to know it happened (written at once, in order with /uwb/can and /mavlink)
            self.add(sc.TOPIC_STEPS, now_ns, sc.encode_step(len(out.arrival_sets)), now_ns)
            n = 1
        sol = out.solutions
        rows = (
            len(out.board_events)
            + len(out.arrival_sets)
            + (min(len(out.solved_sets), len(sol)) if sol is not None else 0)
            + len(out.tracks)
        )
        if rows:
            self._pending.append((out, now_ns))
            self._pending_rows += rows
            if self._pending_rows >= DEFER_ROWS:
                self.write_pending()
        return n + rows

    def write_pending(self) -> int:
        """Write the derived topics of the steps waiting (see ``write_step``); returns the
        message count."""
        steps = self._pending
        if not steps:
            return 0
        self._pending = []
        self._pending_rows = 0
        records: list[bytes] = []
        _, board_cid, arr_cid, sol_cid, trk_cid = self._step_cids
        seq = self.sequence
        board = [(_board_row, (ev, now), now) for out, now in steps for ev in out.board_events]
        if board:
            r = self._rows(board_cid, board)
            records += r
            seq[board_cid] += len(r)
        sets = [a for out, _ in steps for a in out.arrival_sets]
        if sets:
            pubs = [now for out, now in steps for _ in out.arrival_sets]
            r = self._batch(arr_cid, sets, pubs, sc.arrival_records, _arrival_row)
            records += r
            seq[arr_cid] += len(r)
        solved = [
            (out.solved_sets, out.solutions, now) for out, now in steps if out.solutions is not None
        ]
        if solved:
            r = self._solution_records(sol_cid, solved)
            records += r
            seq[sol_cid] += len(r)
        tracks = [trk for out, _ in steps for trk in out.tracks]
        if tracks:
            pubs = [now for out, now in steps for _ in out.tracks]
            r = self._batch(trk_cid, tracks, pubs, sc.track_records, _track_row)
            records += r
            seq[trk_cid] += len(r)
        self.writer.add_records(records)
        self.messages += len(records)
        return len(records)

    def _batch(
        self,
        cid: int,
        items: Sequence[Any],
        pubs: Sequence[int],
        encode: Callable[[Sequence[Any], int, int, Sequence[int]], list[bytes]],
        row: Callable[[Any], tuple[int, bytes]],
    ) -> list[bytes]:
        """``items`` encoded as one batch; if that fails, row by row (bad rows counted)."""
        try:
            return encode(items, cid, self.sequence[cid], pubs)
        except _ENCODE_ERRORS:
            return self._rows(cid, [(row, x, p) for x, p in zip(items, pubs, strict=True)])

    def _solution_records(
        self, cid: int, solved: Sequence[tuple[Sequence[Any], Any, int]]
    ) -> list[bytes]:
        """The solutions of several steps as one batch (their rows stacked)."""
        parts = []
        for sets, sol, now in solved:
            n = min(len(sets), len(sol))
            if n < len(sol):  # rows without a set: not recorded (solution_records does the same)
                sol = take_rows(sol, 0, n)
            parts.append((sets if n == len(sets) else sets[:n], sol, now))
        sets = [a for s, _, _ in parts for a in s]
        pubs = [now for s, _, now in parts for _ in s]
        try:
            sol = concat_solutions([p[1] for p in parts])
            return sc.solution_records(sets, sol, cid, self.sequence[cid], pubs)
        except _ENCODE_ERRORS:
            rows = [
                (_solution_row, (a, sol, i), now) for s, sol, now in parts for i, a in enumerate(s)
            ]
            return self._rows(cid, rows)

    def _rows(
        self, cid: int, rows: Sequence[tuple[Callable[[Any], tuple[int, bytes]], Any, int]]
    ) -> list[bytes]:
        """Records one row at a time with the reference encoders (``(encoder, row,
        publish_time)``); rows that fail are counted in ``encode_errors`` and skipped (a bug
        upstream must not lose the rest of the step)."""
        records: list[bytes] = []
        seq = self.sequence[cid]
        record = message_record
        for encode, row, pub in rows:
            try:
                t, payload = encode(row)
                rec = record(cid, seq, t, pub, payload)
            except _ENCODE_ERRORS as exc:
                self.encode_errors += 1
                _logger.debug("cannot encode a record of channel %d: %s", cid, exc)
                continue
            records.append(rec)
            seq += 1
        return records

    def write_frames(self, frames: Sequence[Any], now_ns: int) -> int:
        """Raw CAN frames (``/uwb/can``), written at once; returns the count."""
        cid = self._step_cids[0]
        seq = self.sequence
        try:
            r = sc.can_records(frames, cid, seq[cid], now_ns)
        except _ENCODE_ERRORS:
            r = self._rows(cid, [(_can_row, fr, now_ns) for fr in frames])
        self.writer.add_records(r)
        seq[cid] += len(r)
        self.messages += len(r)
        return len(r)

    def write_mavlinks(self, packets: Sequence[tuple[str, bytes, str, int]]) -> int:
        """MAVLink packets ``(direction, data, name, host_time_ns)``, in order: one writer call
        (all or nothing: an exception writes none)."""
        rx, tx = self._mav_cids
        seq = self.sequence
        n_rx, n_tx = seq[rx], seq[tx]
        record = sc.mavlink_record
        records = []
        for direction, data, name, t in packets:
            if direction == "rx":
                records.append(record(name, data, rx, n_rx, t, t))
                n_rx += 1
            else:
                records.append(record(name, data, tx, n_tx, t, t))
                n_tx += 1
        seq[rx], seq[tx] = n_rx, n_tx
        self.writer.add_records(records)
        self.messages += len(records)
        return len(records)

    def write_mavlink(self, direction: str, data: bytes, name: str, host_time_ns: int) -> int:
        """One MAVLink packet (``rx`` or ``tx``)."""
        cid = self._mav_cids[0] if direction == "rx" else self._mav_cids[1]
        seq = self.sequence
        s = seq[cid]
        seq[cid] = s + 1
        self.writer.add_record(sc.mavlink_record(name, data, cid, s, host_time_ns, host_time_ns))
        self.messages += 1
        return 1

    def write_diagnostics(
        self, stats: Mapping[str, Any], now_ns: int, recording: Mapping[str, Any]
    ) -> int:
        """One ``/diagnostics`` message."""
        msg = {"host_time_ns": now_ns, "stats": sc.plain(stats), "recording": dict(recording)}
        self.add(sc.TOPIC_DIAGNOSTICS, now_ns, sc.encode_json(msg), now_ns)
        return 1

    def write_truth(self, packets: Sequence[Any]) -> int:
        """Simulator ground truth, one message per packet."""
        for p in packets:
            d = sc.truth_to_dict(p)
            t = int(d.get("time_ns", 0))
            self.add(sc.TOPIC_TRUTH, t, sc.encode_json(d), t)
        return len(packets)

    def write_scene(self, tracks: Sequence[Track], receivers_m: Float64Array, now_ns: int) -> int:
        """One ``foxglove.SceneUpdate``."""
        msg = scene_update(tracks, receivers_m, now_ns)
        self.add(sc.TOPIC_SCENE, now_ns, sc.encode_json(msg), now_ns)
        return 1

    def flush(self, *, fsync: bool) -> None:
        """Close the open chunk and push the file to the OS (and the disk with ``fsync``)."""
        self.write_pending()
        self.writer.flush_chunk()
        self.stream.flush()
        if fsync:
            with contextlib.suppress(OSError, ValueError):  # not every stream has an fd
                os.fsync(self.stream.fileno())

    def finish(self, *, fsync: bool) -> None:
        """Summary and index, close, rename ``.part`` -> ``.mcap``."""
        self.write_pending()
        self.writer.finish()
        self.stream.flush()
        if fsync:
            with contextlib.suppress(OSError, ValueError):
                os.fsync(self.stream.fileno())
        self.stream.close()
        if self.part != self.final:
            os.replace(self.part, self.final)


def open_recording(
    path: str | os.PathLike[str], metadata: Mapping[str, str], cfg: RecordingConfig | None = None
) -> RecordingFile:
    """A synchronous ``RecordingFile`` at ``path`` (written in place, no ``.part``), started."""
    p = Path(path)
    f = RecordingFile(p, open(p, "wb"), cfg or RecordingConfig())  # noqa: SIM115 - finish() closes
    f.final = p
    f.start(metadata)
    return f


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
        self._put(("mav", 1, direction, data, name, host_time_ns), 1)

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
            else:
                n = self._write_item(f, item)
            self._dequeued += n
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
