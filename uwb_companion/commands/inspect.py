"""``uwb-companion inspect FILE [FILE ...] [--json]``: what a recording holds.

Channels (topic, schema, count, first/last time, rate, bytes), duration, metadata (software and
dialect versions, config source, recovery notes), file health (complete, truncated, damaged
chunks) and faults: nonzero fault counters of the last ``/diagnostics`` (the assembler's payload
faults among them: ``board.payload_*``), board status problems seen on ``/uwb/board`` and solver
failures on ``/uwb/solutions``; and, when the board carried payloads (protocol 2), how many
arrival sets had one, by format, and how many format-1 payloads did not decode. Reads in file
order, so ``.part`` and truncated files work.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from uwb_companion.board.payload import NEIGHBOUR_STATE_FORMAT, decode_neighbour_state
from uwb_companion.errors import DecodeError, SourceError
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile
from uwb_companion.replay import is_fault_counter

__all__ = ["ChannelStats", "RecordingReport", "add_arguments", "inspect_file", "run"]

_META_KEYS = (
    "software_version",
    "dialect_version",
    "config_source",
    "start_utc",
    "host",
    "replay_of",
    "replay_solver",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``inspect``."""
    parser.add_argument("files", nargs="+", type=Path, metavar="FILE", help="MCAP recording(s)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")


@dataclass(slots=True)
class ChannelStats:
    """One channel's message count, time span and size."""

    topic: str
    schema: str
    encoding: str
    count: int = 0
    bytes: int = 0
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def rate_hz(self) -> float:
        """Messages per second over the channel's own span."""
        if self.count < 2 or self.first_ns is None or self.last_ns is None:
            return 0.0
        span = (self.last_ns - self.first_ns) / 1e9
        return (self.count - 1) / span if span > 0 else 0.0


@dataclass(slots=True)
class RecordingReport:
    """Everything ``inspect`` says about one file."""

    path: str
    size_bytes: int
    complete: bool = False
    truncated: bool = False
    chunks: int = 0
    bad_chunks: int = 0
    lost_bytes: int = 0
    errors: list[str] = field(default_factory=list)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    channels: dict[str, ChannelStats] = field(default_factory=dict)
    faults: dict[str, int] = field(default_factory=dict)
    last_diagnostics: dict[str, Any] | None = None
    arrivals: int = 0
    with_payload: int = 0
    payload_formats: dict[int, int] = field(default_factory=dict)
    payload_undecodable: int = 0
    """Format-1 payloads that do not decode as a neighbour state."""

    @property
    def messages(self) -> int:
        """Messages in the file."""
        return sum(c.count for c in self.channels.values())

    @property
    def start_ns(self) -> int | None:
        """First log time."""
        firsts = [c.first_ns for c in self.channels.values() if c.first_ns is not None]
        return min(firsts) if firsts else None

    @property
    def end_ns(self) -> int | None:
        """Last log time."""
        lasts = [c.last_ns for c in self.channels.values() if c.last_ns is not None]
        return max(lasts) if lasts else None

    @property
    def duration_s(self) -> float:
        """From the first to the last message (log time)."""
        s, e = self.start_ns, self.end_ns
        return (e - s) / 1e9 if s is not None and e is not None else 0.0

    def to_dict(self) -> dict[str, Any]:
        """JSON form."""
        return {
            "path": self.path,
            "size_bytes": self.size_bytes,
            "complete": self.complete,
            "truncated": self.truncated,
            "chunks": self.chunks,
            "bad_chunks": self.bad_chunks,
            "lost_bytes": self.lost_bytes,
            "errors": self.errors,
            "messages": self.messages,
            "duration_s": self.duration_s,
            "start_ns": self.start_ns,
            "end_ns": self.end_ns,
            "metadata": {
                name: {k: v for k, v in md.items() if k != "config"}
                for name, md in self.metadata.items()
            },
            "channels": {
                t: {
                    "schema": c.schema,
                    "encoding": c.encoding,
                    "count": c.count,
                    "bytes": c.bytes,
                    "first_ns": c.first_ns,
                    "last_ns": c.last_ns,
                    "rate_hz": c.rate_hz,
                }
                for t, c in self.channels.items()
            },
            "faults": self.faults,
        } | (
            {
                "payloads": {
                    "arrivals": self.arrivals,
                    "with_payload": self.with_payload,
                    "formats": {str(k): v for k, v in sorted(self.payload_formats.items())},
                    "format1_undecodable": self.payload_undecodable,
                }
            }
            if self.with_payload
            else {}
        )

    def text(self) -> str:
        """Human report."""
        state = "complete" if self.complete else "NOT CLOSED CLEANLY (no summary)"
        if self.truncated and not self.complete:
            state += f", truncated ({self.lost_bytes} bytes after the last complete record)"
        lines = [
            f"{self.path}: {self.size_bytes / 1e6:.2f} MB, {state}",
            f"  {self.messages} messages in {self.chunks} chunks over {self.duration_s:.2f} s",
        ]
        if self.bad_chunks:
            lines.append(f"  damaged chunks skipped: {self.bad_chunks}")
        run = self.metadata.get("run", {})
        meta = ", ".join(f"{k} {run[k]}" for k in _META_KEYS if k in run)
        if meta:
            lines.append(f"  {meta}")
        if "recovery" in self.metadata:
            r = self.metadata["recovery"]
            lines.append(
                f"  recovered from {r.get('source', '?')}: {r.get('messages', '?')} messages, "
                f"{r.get('lost_bytes', '?')} bytes lost"
            )
        if self.channels:
            width = max(len(t) for t in self.channels)
            lines.append(
                f"  {'topic':<{width}}  {'count':>9}  {'rate Hz':>9}  {'bytes':>11}  schema"
            )
            for t, c in sorted(self.channels.items()):
                lines.append(
                    f"  {t:<{width}}  {c.count:>9}  {c.rate_hz:>9.1f}  {c.bytes:>11}  {c.schema}"
                )
        if self.with_payload:
            share = self.with_payload / self.arrivals if self.arrivals else 0.0
            formats = ", ".join(f"format {k}: {v}" for k, v in sorted(self.payload_formats.items()))
            lines.append(
                f"  payloads: {self.with_payload} of {self.arrivals} arrival sets "
                f"({share:.1%}); {formats}; format 1 not decodable: {self.payload_undecodable}"
            )
        if self.faults:
            lines.append("  faults:")
            lines.extend(f"    {k}: {v}" for k, v in sorted(self.faults.items()))
        else:
            lines.append("  faults: none recorded")
        return "\n".join(lines)


def _flatten_counters(d: Any, prefix: str = "") -> dict[str, int]:
    out: dict[str, int] = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten_counters(v, f"{prefix}{k}."))
    elif isinstance(d, int) and not isinstance(d, bool):
        out[prefix.rstrip(".")] = d
    return out


def inspect_file(path: Path) -> RecordingReport:
    """Scan one recording (file order; tolerant of truncation)."""
    mf = McapFile(path)
    rep = RecordingReport(path=str(path), size_bytes=path.stat().st_size)
    board: Counter[str] = Counter()
    solutions: Counter[str] = Counter()
    formats: Counter[int] = Counter()
    last_healthy: int | None = None
    for m in mf.messages():
        c = rep.channels.get(m.topic)
        if c is None:
            c = rep.channels[m.topic] = ChannelStats(m.topic, m.schema_name, m.message_encoding)
        c.count += 1
        c.bytes += len(m.data)
        t = m.log_time_ns
        c.first_ns = t if c.first_ns is None else min(c.first_ns, t)
        c.last_ns = t if c.last_ns is None else max(c.last_ns, t)
        if m.topic == sc.TOPIC_ARRIVALS:
            try:
                d = mf.decode(m)
            except DecodeError:
                continue
            rep.arrivals += 1
            hexed = d.get("payload")
            if hexed is not None:
                raw = bytes.fromhex(hexed)
                rep.with_payload += 1
                fmt = raw[0] if raw else -1
                formats[fmt] += 1
                if fmt == NEIGHBOUR_STATE_FORMAT:
                    try:
                        decode_neighbour_state(raw)
                    except DecodeError:
                        rep.payload_undecodable += 1
            continue
        if m.topic in (sc.TOPIC_DIAGNOSTICS, sc.TOPIC_BOARD, sc.TOPIC_SOLUTIONS):
            try:
                d = mf.decode(m)
            except DecodeError:
                continue
            if m.topic == sc.TOPIC_DIAGNOSTICS:
                rep.last_diagnostics = d
            elif m.topic == sc.TOPIC_BOARD and d.get("type") == "BoardStatus":
                flags = int(d.get("flags", 0))
                if not flags & 0x01:
                    board["board_status.clock_unlocked"] += 1
                if flags & 0x02:
                    board["board_status.rx_overflow"] += 1
                if flags & 0x04 and last_healthy is not None:
                    board["board_status.reboot"] += 1
                healthy = int(d.get("rx_healthy", 0))
                if last_healthy is not None and healthy != last_healthy:
                    board["board_status.healthy_mask_changes"] += 1
                last_healthy = healthy
            elif m.topic == sc.TOPIC_SOLUTIONS and not d.get("ok", True):
                solutions["solutions.not_ok"] += 1
    rep.payload_formats = dict(formats)
    rep.complete = mf.complete
    rep.truncated = mf.truncated
    rep.chunks = mf.chunks
    rep.bad_chunks = mf.bad_chunks
    rep.lost_bytes = rep.size_bytes - mf.valid_bytes if not mf.complete else 0
    rep.errors = list(mf.errors)
    rep.metadata = mf.metadata
    faults: dict[str, int] = {}
    if rep.last_diagnostics is not None:
        flat = _flatten_counters(rep.last_diagnostics.get("stats", {}))
        flat.update(
            {
                f"recording.{k}": v
                for k, v in _flatten_counters(rep.last_diagnostics.get("recording", {})).items()
            }
        )
        faults.update({k: v for k, v in flat.items() if v and is_fault_counter(k)})
    faults.update(board)
    faults.update(solutions)
    # the file's own damage and undecodable content (a wrong encoding, records that do not
    # decode): never "faults: none" for a file whose records were dropped
    faults.update(mf.faults())
    if rep.bad_chunks:
        faults["file.bad_chunks"] = rep.bad_chunks
    rep.faults = faults
    return rep


def run(args: argparse.Namespace) -> int:
    """Entry point of ``uwb-companion inspect``."""
    code = 0
    reports = []
    for p in args.files:
        try:
            reports.append(inspect_file(p))
        except (SourceError, OSError) as exc:
            print(f"uwb-companion inspect: {p}: {exc}", file=sys.stderr)
            code = 1
    if args.json:
        print(json.dumps([r.to_dict() for r in reports], indent=2))
    else:
        print("\n\n".join(r.text() for r in reports))
    return code
