"""Undecodable content is counted and reported by the reader, never dropped silently."""

from __future__ import annotations

import contextlib
import logging
from pathlib import Path

import pytest
from mcap.writer import Writer

from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile, read_can_frames, read_topic


def write(path: Path, topic: str, encoding: str, payloads: list[bytes]) -> None:
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel(topic, encoding, sid)
        for i, p in enumerate(payloads):
            w.add_message(cid, i, p, i)
        w.finish()  # type: ignore[no-untyped-call]


def test_a_channel_with_the_wrong_encoding_is_a_reported_fault(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    p = tmp_path / "w.mcap"
    write(p, sc.TOPIC_CAN, "json", [b'{"arbitration_id": 768}'] * 100)
    mf = McapFile(p)
    assert mf.scan() == 100
    assert mf.wrong_encoding == 100
    assert mf.faults() == {"file.wrong_encoding": 100}
    assert any("message encoding 'json', expected 'ros1'" in e for e in mf.errors)
    caplog.clear()
    frames = list(read_can_frames(p))
    assert len(frames) < 100
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert any("failed to decode" in r.getMessage() for r in warnings)


def test_undecodable_messages_are_counted_by_decode(tmp_path: Path) -> None:
    p = tmp_path / "d.mcap"
    write(p, sc.TOPIC_DIAGNOSTICS, "json", [b"{}", b"not json", b"{]"])
    assert len(list(read_topic(p, sc.TOPIC_DIAGNOSTICS))) == 1
    mf = McapFile(p)
    for m in mf.messages():
        with contextlib.suppress(ValueError):
            mf.decode(m)
    assert mf.decode_errors == {sc.TOPIC_DIAGNOSTICS: 2}
    assert mf.faults() == {f"file.decode_errors.{sc.TOPIC_DIAGNOSTICS}": 2}


def test_a_good_file_has_no_faults() -> None:
    mf = McapFile(Path(__file__).parent / "data" / "format2-ros1.mcap")
    mf.scan()
    assert mf.faults() == {}
    assert mf.errors == []


def test_inspect_reports_records_it_could_not_read(tmp_path: Path) -> None:
    """A recording whose records have the wrong encoding is not "faults: none" in inspect."""
    from uwb_companion.commands.inspect import inspect_file

    p = tmp_path / "w.mcap"
    write(p, sc.TOPIC_CAN, "json", [b'{"arbitration_id": 768}'] * 100)
    rep = inspect_file(p)
    assert rep.faults.get("file.wrong_encoding") == 100
    q = tmp_path / "d.mcap"
    write(q, sc.TOPIC_DIAGNOSTICS, "json", [b"{}", b"not json", b"{]"])
    assert inspect_file(q).faults == {f"file.decode_errors.{sc.TOPIC_DIAGNOSTICS}": 2}


def test_replay_reports_records_it_could_not_read(tmp_path: Path) -> None:
    from uwb_companion.config import Config
    from uwb_companion.replay import replay

    p = tmp_path / "w.mcap"
    write(p, sc.TOPIC_CAN, "json", [b'{"arbitration_id": 768}'] * 100)
    summary = replay([p], Config())
    assert summary.faults.get("file.wrong_encoding") == 100


def test_export_says_what_it_left_out(tmp_path: Path) -> None:
    import io

    from uwb_companion.commands.export import export_csv

    q = tmp_path / "d.mcap"
    write(q, sc.TOPIC_DIAGNOSTICS, "json", [b"{}", b"not json", b"{]"])
    faults: dict[str, int] = {}
    assert export_csv(q, sc.TOPIC_DIAGNOSTICS, io.StringIO(), faults=faults) == 1
    assert faults == {f"file.decode_errors.{sc.TOPIC_DIAGNOSTICS}": 2}
