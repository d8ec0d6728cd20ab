"""``uwb-companion export FILE --topic T --csv OUT``: one topic as a flat CSV table.

One row per message: ``log_time_ns``, ``publish_time_ns``, ``log_time_s`` (from the first
exported message), then the message's fields flattened: nested objects join names with ``.``,
arrays get ``_0``, ``_1``, ... (``position_m_0``; ``covariance_m2_1_2`` is row 1, column 2).
Missing values and JSON ``null`` are empty cells. Binary topics are decoded (``/uwb/can``: id,
flags, DLC, data as hex; ``/mavlink/*``: name, length, bytes as hex, and with
``--mavlink-fields`` the decoded message fields; ``/uwb/arrivals``: the packet's payload as hex,
its format byte ``payload_format``, and for a neighbour state (format 1) its fields as
``payload_state.altitude_m``, ``payload_state.velocity_ned_m_s_0`` ...). ``--csv -`` writes
to stdout. Works on
``.part`` and truncated files. Read with ``pandas.read_csv(OUT)``.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any, TextIO

from uwb_companion.board.payload import decode_neighbour_state
from uwb_companion.errors import DecodeError, SourceError
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile

__all__ = ["add_arguments", "arrival_payload_fields", "export_csv", "flatten", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``export``."""
    parser.add_argument("file", type=Path, metavar="FILE", help="MCAP recording")
    parser.add_argument(
        "--topic", required=True, help=f"topic to export ({', '.join(sc.ALL_TOPICS)})"
    )
    parser.add_argument(
        "--csv", required=True, metavar="OUT", help="CSV file to write ('-' = stdout)"
    )
    parser.add_argument(
        "--mavlink-fields",
        action="store_true",
        help="for /mavlink/rx|tx: add the decoded fields of each message as columns",
    )


def flatten(value: Any, prefix: str = "", out: dict[str, Any] | None = None) -> dict[str, Any]:
    """Nested dicts and lists -> one flat ``{column: scalar}`` mapping."""
    out = {} if out is None else out
    if isinstance(value, dict):
        for k, v in value.items():
            flatten(v, f"{prefix}.{k}" if prefix else str(k), out)
    elif isinstance(value, list | tuple):
        for i, v in enumerate(value):
            flatten(v, f"{prefix}_{i}" if prefix else str(i), out)
    else:
        out[prefix or "value"] = value
    return out


def arrival_payload_fields(payload_hex: str | None) -> dict[str, Any]:
    """The columns a ``/uwb/arrivals`` payload adds: ``payload_format`` (byte 0) and, when it
    decodes as a neighbour state (format 1), ``payload_state`` (its fields, SI units)."""
    if payload_hex is None:
        return {"payload_format": None, "payload_state": None}
    raw = bytes.fromhex(payload_hex)
    out: dict[str, Any] = {"payload_format": raw[0] if raw else None, "payload_state": None}
    try:
        st = decode_neighbour_state(raw)
    except DecodeError:
        return out
    out["payload_state"] = {
        "format": 1,
        "flags": st.flags,
        "altitude_valid": st.altitude_valid,
        "velocity_valid": st.velocity_valid,
        "heading_valid": st.heading_valid,
        "landed": st.landed,
        "altitude_m": st.altitude_m,
        "velocity_ned_m_s": list(st.velocity_ned_m_s),
        "heading_rad": st.heading_rad,
        "age_ms": st.age_ms,
    }
    return out


class _MavlinkFields:
    def __init__(self) -> None:
        from uwb_companion.outputs import dialect

        self._d = dialect
        self._codec = dialect.MAVLink(None, 0, 0)
        self._codec.robust_parsing = True

    def fields(self, data: bytes) -> dict[str, Any]:
        d = self._d
        try:
            msgs = self._codec.parse_buffer(data) or []
        except (d.MAVError, ValueError, IndexError, TypeError, OverflowError):
            self._codec = d.MAVLink(None, 0, 0)
            self._codec.robust_parsing = True
            return {}
        for msg in msgs:
            if isinstance(msg, d.MAVLink_bad_data):
                continue
            out: dict[str, Any] = {"sysid": msg.get_srcSystem(), "compid": msg.get_srcComponent()}
            for name in msg.get_fieldnames():
                v = getattr(msg, name)
                out[name] = (
                    v.decode("utf-8", "replace").rstrip("\x00") if isinstance(v, bytes) else v
                )
            return flatten(out)
        return {}


def _rows(
    path: Path, topic: str, mavlink_fields: bool, faults: dict[str, int] | None = None
) -> Iterator[dict[str, Any]]:
    mav = _MavlinkFields() if mavlink_fields and topic.startswith("/mavlink/") else None
    t0: int | None = None
    mf = McapFile(path)
    for m in mf.messages([topic]):
        try:
            d = mf.decode(m)
        except DecodeError:
            continue
        if t0 is None:
            t0 = m.log_time_ns
        row: dict[str, Any] = {
            "log_time_ns": m.log_time_ns,
            "publish_time_ns": m.publish_time_ns,
            "log_time_s": (m.log_time_ns - t0) / 1e9,
        }
        if topic == sc.TOPIC_ARRIVALS and isinstance(d, dict):
            d.update(arrival_payload_fields(d.get("payload")))
        flatten(d, "", row)
        if mav is not None:
            row.update({f"field.{k}": v for k, v in mav.fields(bytes.fromhex(d["data"])).items()})
        yield row
    if faults is not None:
        faults.update(mf.faults())


def export_csv(
    path: Path,
    topic: str,
    out: TextIO,
    *,
    mavlink_fields: bool = False,
    faults: dict[str, int] | None = None,
) -> int:
    """Write ``topic`` of ``path`` as CSV to ``out``; returns the row count.

    Two passes: the first collects the columns (in first-seen order), the second writes.
    ``faults`` (optional) receives the file's damage and the records that could not be read
    (``McapFile.faults``): they are left out of the CSV, and said.
    """
    columns: dict[str, None] = {}
    n = 0
    for row in _rows(path, topic, mavlink_fields):
        for k in row:
            columns.setdefault(k, None)
        n += 1
    w = csv.DictWriter(out, fieldnames=list(columns), restval="", extrasaction="ignore")
    w.writeheader()
    for row in _rows(path, topic, mavlink_fields, faults):
        w.writerow({k: ("" if v is None else v) for k, v in row.items()})
    return n


def run(args: argparse.Namespace) -> int:
    """Entry point of ``uwb-companion export``."""
    path: Path = args.file
    topic: str = args.topic
    if not path.is_file():
        print(f"uwb-companion export: {path}: no such file", file=sys.stderr)
        return 1
    topics = {m.topic for m in McapFile(path).messages()} if topic not in sc.ALL_TOPICS else set()
    if topic not in sc.ALL_TOPICS and topic not in topics:
        known = ", ".join(sorted(topics | set(sc.ALL_TOPICS)))
        print(
            f"uwb-companion export: no topic {topic!r} in {path}; topics: {known}", file=sys.stderr
        )
        return 1
    faults: dict[str, int] = {}
    try:
        if args.csv == "-":
            try:
                n = export_csv(
                    path, topic, sys.stdout, mavlink_fields=args.mavlink_fields, faults=faults
                )
                sys.stdout.flush()
            except BrokenPipeError:  # `| head`: the reader has seen enough
                devnull = os.open(os.devnull, os.O_WRONLY)
                os.dup2(devnull, sys.stdout.fileno())
                return 0
        else:
            out = Path(args.csv)
            out.parent.mkdir(parents=True, exist_ok=True)
            with open(out, "w", newline="", encoding="utf-8") as f:
                n = export_csv(path, topic, f, mavlink_fields=args.mavlink_fields, faults=faults)
            print(f"wrote {n} rows of {topic} to {out}", file=sys.stderr)
    except SourceError as exc:
        print(f"uwb-companion export: {exc}", file=sys.stderr)
        return 1
    if faults:
        print(
            f"uwb-companion export: {path}: not all of it could be read, left out of the CSV: "
            + ", ".join(f"{k} {v}" for k, v in sorted(faults.items())),
            file=sys.stderr,
        )
    if n == 0:
        print(f"uwb-companion export: {path} has no {topic} messages", file=sys.stderr)
    return 0
