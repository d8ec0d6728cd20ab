"""Damage inside a recording (issue 14): one corrupted record length must not throw away the
intact chunks after it, in a ``.part`` (recovery) nor in a closed file (the readers)."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from tests.recording import fakes
from uwb_companion.io.mcap_source import McapFile, read_metadata, recover_part, recover_parts


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fakes.multi_chunk_recording(
        tmp_path_factory.mktemp("dmg"),
        steps=160,
        seed=7,
        chunk_kib=8,
        pause_every=8,
        pause_s=0.03,
        metadata={"a": "b"},
    )


def records(data: bytes, end: int) -> list[tuple[int, int, int]]:
    """``(opcode, offset, length)`` of the top-level records before ``end``."""
    out = []
    pos = 8
    while pos + 9 <= end:
        op, length = struct.unpack_from("<BQ", data, pos)
        out.append((op, pos, length))
        pos += 9 + length
    return out


def summary_start(data: bytes) -> int:
    return int(struct.unpack_from("<Q", data, len(data) - 8 - 20)[0])


def keys(path: Path) -> list[tuple[str, int, int]]:
    return [(m.topic, m.log_time_ns, m.sequence) for m in McapFile(path).messages()]


def is_subsequence(small: list[tuple[str, int, int]], big: list[tuple[str, int, int]]) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


def corrupt_length(data: bytes, offset: int, length: int) -> bytes:
    buf = bytearray(data)
    struct.pack_into("<Q", buf, offset + 1, length)
    return bytes(buf)


def chunk_offsets(data: bytes, end: int) -> list[int]:
    return [p for op, p, _ in records(data, end) if op == 0x06]


def smash_chunk_head(data: bytes, offset: int) -> bytes:
    """The chunk's length and header fields overwritten with junk: it cannot be framed."""
    buf = bytearray(data)
    buf[offset + 1 : offset + 9 + 48] = bytes((37 * i + 11) & 0xFF for i in range(56))
    return bytes(buf)


@pytest.mark.parametrize("new_length", [2**40, 100, 2**31 + 1])
def test_part_with_a_corrupted_chunk_length_is_read_whole(
    recording: Path, tmp_path: Path, new_length: int
) -> None:
    full = recording.read_bytes()
    data = full[: summary_start(full)]  # a .part: the data section only, no summary
    chunks = chunk_offsets(data, len(data))
    assert len(chunks) >= 12
    part = tmp_path / "x.mcap.part"
    part.write_bytes(corrupt_length(data, chunks[len(chunks) // 5], new_length))
    res = recover_part(part)
    assert res.output is not None
    assert keys(res.output) == keys(recording)  # the chunk's own fields give its length
    assert res.bad_chunks == 0
    assert int(read_metadata(res.output)["recovery"]["repaired_lengths"]) == 1


def test_part_with_a_smashed_chunk_keeps_every_other_chunk(recording: Path, tmp_path: Path) -> None:
    full = recording.read_bytes()
    data = full[: summary_start(full)]
    chunks = chunk_offsets(data, len(data))
    part = tmp_path / "x.mcap.part"
    part.write_bytes(smash_chunk_head(data, chunks[len(chunks) // 5]))
    original = keys(recording)
    res = recover_part(part)
    assert res.output is not None
    got = keys(res.output)
    assert is_subsequence(got, original)  # in order, nothing invented
    assert len(got) >= 0.95 * len(original), (len(got), len(original))
    assert len(got) < len(original)
    assert res.skipped_bytes > 0
    assert res.kept == tmp_path / "x.mcap.damaged"  # the damaged original is kept
    assert res.kept.exists()
    assert not part.exists()
    assert recover_parts(tmp_path) == []  # not recovered again at the next start
    with open(res.output, "rb") as f:
        assert make_reader(f).get_summary() is not None
    md = read_metadata(res.output)["recovery"]
    assert int(md["skipped_bytes"]) == res.skipped_bytes
    assert int(md["resyncs"]) >= 1


@pytest.mark.parametrize("damage", ["length", "smash"])
def test_closed_file_with_a_damaged_chunk_keeps_every_other_chunk(
    recording: Path, tmp_path: Path, damage: str
) -> None:
    full = recording.read_bytes()
    victim = chunk_offsets(full, summary_start(full))[5]
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(
        corrupt_length(full, victim, 2**40)
        if damage == "length"
        else smash_chunk_head(full, victim)
    )
    original = keys(recording)
    mf = McapFile(bad)
    got = [(m.topic, m.log_time_ns, m.sequence) for m in mf.messages()]
    assert is_subsequence(got, original)
    assert len(got) >= 0.95 * len(original), (len(got), len(original))
    assert mf.complete  # the footer was reached: the summary is there
    if damage == "smash":
        assert mf.used_chunk_index
        assert mf.resyncs >= 1
    else:
        assert got == original
        assert mf.repaired_lengths == 1


def test_closed_file_whose_summary_is_damaged_is_scanned(recording: Path, tmp_path: Path) -> None:
    full = bytearray(recording.read_bytes())
    start = summary_start(bytes(full))
    chunks = chunk_offsets(bytes(full), start)
    full[:] = smash_chunk_head(bytes(full), chunks[3])
    full[start + 20] ^= 0xFF  # the summary's CRC fails: not trusted
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(full))
    original = keys(recording)
    mf = McapFile(bad)
    got = [(m.topic, m.log_time_ns, m.sequence) for m in mf.messages()]
    assert not mf.used_chunk_index
    assert len(got) >= 0.95 * len(original)


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(which=st.integers(0, 10_000), new_length=st.integers(0, 2**64 - 1))
def test_any_corrupted_record_length_loses_at_most_that_record(
    recording: Path, tmp_path_factory: pytest.TempPathFactory, which: int, new_length: int
) -> None:
    full = recording.read_bytes()
    data = full[: summary_start(full)]
    recs = records(data, len(data))
    _, offset, length = recs[which % len(recs)]
    d = tmp_path_factory.mktemp("any")
    part = d / "y.mcap.part"
    part.write_bytes(corrupt_length(data, offset, new_length))
    original = keys(recording)
    per_chunk = max(
        sum(1 for _ in McapFile(recording).messages())
        // max(len(chunk_offsets(data, len(data))), 1),
        1,
    )
    res = recover_part(part)  # never raises
    assert res.output is not None
    got = keys(res.output)
    assert is_subsequence(got, original)
    if new_length != length:
        # One chunk's messages (plus slack for uneven chunks) at most.
        assert len(got) >= len(original) - 3 * per_chunk


def test_zero_byte_part_is_removed(tmp_path: Path) -> None:
    p = tmp_path / "z.mcap.part"
    p.write_bytes(b"")
    q = tmp_path / "h.mcap.part"
    q.write_bytes(b"\x89MC")  # killed while writing the magic
    results = recover_parts(tmp_path)
    assert [r.output for r in results] == [None, None]
    assert list(tmp_path.iterdir()) == []


def test_a_damaged_part_with_nothing_readable_is_kept(recording: Path, tmp_path: Path) -> None:
    full = recording.read_bytes()
    data = full[: summary_start(full)]
    chunks = chunk_offsets(data, len(data))
    buf = bytearray(data[: chunks[1]])  # the header, metadata, schemas, channels, one chunk
    for op, p, _ in records(bytes(buf), len(buf)):
        if op != 0x01:
            buf[p + 1 : p + 9] = b"\xff" * 8  # every length but the header's: nothing frames
    part = tmp_path / "n.mcap.part"
    part.write_bytes(bytes(buf))
    res = recover_part(part)
    if res.output is None:
        assert res.kept == tmp_path / "n.mcap.unrecoverable"
        assert res.kept.exists()
    else:  # the lengths were all repaired from the records' own fields
        assert res.messages > 0
