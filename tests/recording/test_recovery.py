from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from tests.recording import fakes
from uwb_companion.errors import SourceError
from uwb_companion.io.mcap_source import McapFile, read_can_frames, recover_part, recover_parts


@pytest.fixture(scope="module")
def multi_chunk(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fakes.multi_chunk_recording(
        tmp_path_factory.mktemp("mc"),
        steps=60,
        seed=5,
        chunk_kib=8,
        pause_every=6,
        pause_s=0.03,
        metadata={"a": "b"},
    )


def _count_can(p: Path) -> int:
    return sum(1 for _ in read_can_frames(p))


@settings(max_examples=40)
@given(frac=st.floats(0.0, 1.0))
def test_any_truncation_recovers_a_valid_prefix(
    multi_chunk: Path, tmp_path_factory: pytest.TempPathFactory, frac: float
) -> None:
    data = multi_chunk.read_bytes()
    d = tmp_path_factory.mktemp("cut")
    part = d / "x.mcap.part"
    cut = max(8, int(len(data) * frac))
    part.write_bytes(data[:cut])
    frames_before = _count_can(part)  # reading a cut file never raises
    res = recover_part(part)
    assert not part.exists()
    if res.output is None:
        assert frames_before == 0
        return
    with open(res.output, "rb") as f:
        summary = make_reader(f).get_summary()  # valid and indexed
        assert summary is not None
    got = list(read_can_frames(res.output))
    full = list(read_can_frames(multi_chunk))
    assert got == full[: len(got)]  # a prefix, in order, nothing invented
    assert len(got) == frames_before


def test_corrupt_chunk_is_skipped_and_later_chunks_kept(multi_chunk: Path, tmp_path: Path) -> None:
    data = bytearray(multi_chunk.read_bytes())
    with open(multi_chunk, "rb") as f:
        s = make_reader(f).get_summary()
        assert s is not None
        idx = s.chunk_indexes
    assert len(idx) >= 4
    victim = idx[2]
    mid = victim.chunk_start_offset + victim.chunk_length // 2
    data[mid] ^= 0xFF
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    mf = McapFile(bad)
    n = sum(1 for _ in mf.messages())  # any topic: which ones a chunk holds is the writer's
    assert mf.bad_chunks == 1
    assert 0 < n < McapFile(multi_chunk).scan()
    assert mf.complete


def test_not_mcap_is_kept_as_unrecoverable(tmp_path: Path) -> None:
    p = tmp_path / "junk.mcap.part"
    p.write_bytes(b"hello world, not mcap")
    [res] = recover_parts(tmp_path)
    assert res.output is None
    assert (tmp_path / "junk.mcap.unrecoverable").exists()
    with pytest.raises(SourceError, match="not an MCAP file"):
        list(McapFile(tmp_path / "junk.mcap.unrecoverable").messages())


def test_empty_part_is_removed(tmp_path: Path) -> None:
    p = tmp_path / "e.mcap.part"
    p.write_bytes(b"\x89MCAP0\r\n")
    [res] = recover_parts(tmp_path)
    assert res.output is None
    assert not p.exists()
