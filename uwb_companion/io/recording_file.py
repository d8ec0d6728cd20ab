"""One MCAP recording file, written synchronously: every topic's encoder, the deferred derived
rows, flush and finish.

Stage: shell (file I/O, no threads). Inputs: ``StepOutputs`` of pipeline steps, MAVLink packets,
diagnostics, simulator truth, scene snapshots, each with its host monotonic ``_ns`` time.
Output: one MCAP file (topics and schemas in ``io/schemas.py`` and ``docs/recording.md``).
``io/recorder.py``'s writer thread drives one ``RecordingFile`` at a time; ``replay`` drives one
directly (``open_recording``). Methods may raise ``OSError`` (the disk); a row that cannot be
encoded is counted in ``encode_errors`` and skipped.
"""

from __future__ import annotations

import contextlib
import logging
import os
import struct
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any, Final

from uwb_companion import __version__
from uwb_companion.config import RecordingConfig
from uwb_companion.io import mcap_wire
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_wire import McapChunkWriter, message_record
from uwb_companion.io.scene import scene_update
from uwb_companion.model import Float64Array, Track

__all__ = ["DEFER_ROWS", "RecordingFile", "open_recording", "warm_up"]

_logger = logging.getLogger(__name__)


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
        one = len(steps) == 1  # (a step of many packets: its rows as they are, one publish time)
        sets: Sequence[Any]
        pubs: int | list[int]
        if one:
            sets, pubs = steps[0][0].arrival_sets, steps[0][1]
        else:
            sets = [a for out, _ in steps for a in out.arrival_sets]
            pubs = [now for out, now in steps for _ in out.arrival_sets]
        if sets:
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
        tracks: Sequence[Any]
        if one:
            tracks, pubs = steps[0][0].tracks, steps[0][1]
        else:
            tracks = [trk for out, _ in steps for trk in out.tracks]
            pubs = [now for out, now in steps for _ in out.tracks]
        if tracks:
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
        pubs: int | Sequence[int],
        encode: Callable[[Sequence[Any], int, int, int | Sequence[int]], list[bytes]],
        row: Callable[[Any], tuple[int, bytes]],
    ) -> list[bytes]:
        """``items`` encoded as one batch; if that fails, row by row (bad rows counted).
        ``pubs``: one publish time for all, or one per item."""
        try:
            return encode(items, cid, self.sequence[cid], pubs)
        except _ENCODE_ERRORS:
            each = [pubs] * len(items) if isinstance(pubs, int) else pubs
            return self._rows(cid, [(row, x, p) for x, p in zip(items, each, strict=True)])

    def _solution_records(
        self, cid: int, solved: Sequence[tuple[Sequence[Any], Any, int]]
    ) -> list[bytes]:
        """The solutions of several steps as one batch (``step_solution_records``)."""
        try:
            return sc.step_solution_records(solved, cid, self.sequence[cid])
        except _ENCODE_ERRORS:
            rows = [
                (_solution_row, (a, sol, i), now)
                for sets, sol, now in solved
                for i, a in enumerate(sets[: min(len(sets), len(sol))])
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
        records, seq[rx], seq[tx] = sc.mavlink_records(packets, rx, tx, seq[rx], seq[tx])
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
