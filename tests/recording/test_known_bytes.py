"""Known answer: the recorder's data section, byte for byte, on a fixed mix of inputs.

The chunks (compressed or not) and their message indexes of a recording written through
``RecordingFile`` -- step outputs of many shapes (powers or none, protocol-2 payloads, board
reports, steps that released sets without reading a frame), MAVLink runs, flushes in between,
small chunks so that records split across them -- hashed, against the hashes the recorder
of commit fe13dc7 (before the ninth session's CPU work) wrote for the same inputs. A faster
encoder or writer must keep these bytes (replay exactness and the golden recordings rely on
them); a deliberate format change updates the hashes and says so in docs/recording.md.

The data section is hashed as it is; the summary's chunk indexes and statistics with their
offsets taken from the first chunk's (the header before it carries the software version).
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader

from tests.recording import fakes
from uwb_companion.config import RecordingConfig
from uwb_companion.io import mcap_wire
from uwb_companion.io import schemas as sc
from uwb_companion.io.recording_file import RecordingFile
from uwb_companion.io.scene import scene_update
from uwb_companion.model import BoardInfo, BoardStatus

_EXPECTED = {
    "zstd": "dca925f8723e5fe434914901943e31d05ec4296d0c0ef9dff0319a58bcb2bca4",
    "none": "6228b2391a0ebfc16241c7cfe58b1ae9ada51b86cc70c89b4116cea3c68d2cf5",
}
_SUMMARY_EXPECTED = {
    "zstd": "09f4346e7e29a776efdf624432d507129657524e00867adc7980369180894eab",
    "none": "3bcbd11c6eb7efda510d51b3ea8c6170edea7bab01497fc771b2c29bf8660a0b",
}


def _steps() -> list[tuple[Any, int]]:
    rng = np.random.default_rng(16)
    out: list[tuple[Any, int]] = []
    t = 1_000_000_000
    for k in range(120):
        t += int(rng.integers(1, 30_000_000))
        s = fakes.step(k, t, rng, packets=int(rng.integers(0, 40)))
        sets = list(s.arrival_sets)
        for i, a in enumerate(sets):  # the FD board's shapes: powers both, a payload or none
            if i % 3 == 0:
                sets[i] = dataclasses.replace(
                    a, fp_power_dbm=(-90.0, float("nan"), -91.5, -92.0, 0.0, 0.0, 0.0, 0.0)
                )
            if i % 3 == 1:
                sets[i] = dataclasses.replace(
                    a,
                    rx_power_dbm=None,
                    board_seq=None,
                    payload=bytes(range(16 + i % 3)),
                    unhealthy_mask=i & 0xFF,
                )
        board: list[Any] = []
        if k % 17 == 0:
            board.append(
                BoardStatus(
                    host_time_ns=t,
                    board_time_ticks=k * 977,
                    rx_healthy=0x1F,
                    flags=k & 3,
                    temperature_c=40,
                )
            )
        if k == 3:
            board.append(
                BoardInfo(
                    host_time_ns=t,
                    protocol_version=2,
                    receiver_count=5,
                    firmware=(1, 2, 3),
                    own_id=7,
                )
            )
        if k % 11 == 5:  # a step that read nothing but released sets (/uwb/steps)
            s = dataclasses.replace(s, frames=())
        tracks = list(s.tracks) + [fakes.track(0x200 + j, t + j) for j in range(k % 4)]
        s = dataclasses.replace(
            s, arrival_sets=sets, solved_sets=sets, board_events=board, tracks=tracks
        )
        out.append((s, t + 100_000))
    return out


def _data_section(path: Path) -> bytes:
    """The file's Chunk and Message Index records, in file order."""
    buf = path.read_bytes()
    pos = len(mcap_wire.MAGIC)
    parts: list[bytes] = []
    while pos + 9 <= len(buf):
        op, length = mcap_wire.RECORD_HEAD.unpack_from(buf, pos)
        end = pos + 9 + length
        if op in (mcap_wire.OP_CHUNK, mcap_wire.OP_MESSAGE_INDEX):
            parts.append(buf[pos:end])
        if op == mcap_wire.OP_DATA_END:
            break
        pos = end
    return b"".join(parts)


def _record(path: Path, compression: str) -> bytes:
    cfg = RecordingConfig(dir=str(path.parent), chunk_kib=4, compression=compression)  # type: ignore[arg-type]
    f = RecordingFile(path, open(path, "wb"), cfg)  # noqa: SIM115 - finish() closes
    f.final = path
    f.start({"run": "known-bytes"})
    mav = bytes(range(40))
    for k, (s, now) in enumerate(_steps()):
        f.write_step(s, now)
        n = len(s.solved_sets)
        if k % 2:
            f.write_mavlinks([("tx", mav[: 10 + j], "OBSTACLE_DISTANCE_3D", now) for j in range(n)])
        else:
            for j in range(n):
                f.write_mavlink("rx" if j % 4 == 0 else "tx", mav[j:], "HEARTBEAT", now + j)
        if k % 25 == 24:
            f.flush(fsync=False)
    f.finish(fsync=False)
    assert f.encode_errors == 0
    return _data_section(path)


def _summary(path: Path) -> str:
    """The summary's chunk indexes and statistics, offsets from the first chunk's (the
    header before it carries the software version)."""
    with path.open("rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    assert summary.statistics is not None
    base = summary.chunk_indexes[0].chunk_start_offset
    chunks = [
        (
            c.message_start_time,
            c.message_end_time,
            c.chunk_start_offset - base,
            c.chunk_length,
            sorted((k, v - base) for k, v in c.message_index_offsets.items()),
            c.message_index_length,
            c.compression,
            c.compressed_size,
            c.uncompressed_size,
        )
        for c in summary.chunk_indexes
    ]
    st = summary.statistics
    stats = (
        st.message_count,
        st.chunk_count,
        st.message_start_time,
        st.message_end_time,
        sorted(st.channel_message_counts.items()),
    )
    return repr((chunks, stats))


@pytest.mark.parametrize("compression", sorted(_EXPECTED))
def test_the_data_section_is_the_known_bytes(tmp_path: Path, compression: str) -> None:
    data = _record(tmp_path / "known.mcap", compression)
    assert len(data) > 100_000  # many chunks
    assert hashlib.sha256(data).hexdigest() == _EXPECTED[compression]
    summary = hashlib.sha256(_summary(tmp_path / "known.mcap").encode()).hexdigest()
    assert summary == _SUMMARY_EXPECTED[compression]


_SCENE_EXPECTED = "06eb3bde15f6fb9c344f8e2013837c1fb5ab562cd700af4576c938e91c9cb7fb"


def _scene_tracks(rng: np.random.Generator, n: int) -> list[Any]:
    """Tracks whose covariances are diagonal (their eigen-decomposition exact whatever the
    LAPACK), in every state the scene draws; one not finite, one with a list position."""
    out: list[Any] = []
    for i in range(n):
        t = dataclasses.replace(
            fakes.track(0x100 + i, 7),
            position_body_m=rng.normal(size=3) * 5,
            covariance_body_m2=np.diag(rng.permutation([0.25, 1.0, 4.0]) * (i + 1)),
            coasting=bool(i % 3 == 1),
            range_valid=bool(i % 4),
            range_m=float(rng.normal() * 10),
            range_std_m=float(abs(rng.normal())),
        )
        if i == 5:
            t = dataclasses.replace(t, covariance_body_m2=np.full((3, 3), np.nan))
        if i == 6:
            t = dataclasses.replace(t, position_body_m=[1.5, -2.0, 0.25])  # type: ignore[arg-type]
        out.append(t)
    return out


def test_the_scene_is_the_known_bytes() -> None:
    """``/viz/scene`` messages (``scene_update`` then ``encode_json``), as fe13dc7 wrote them."""
    rng = np.random.default_rng(9)
    data = b"".join(
        sc.encode_json(
            scene_update(_scene_tracks(rng, n), rng.normal(size=(k % 9, 3)), 10**9 * k + 7)
        )
        for k, n in enumerate((0, 1, 2, 8, 20))
    )
    assert hashlib.sha256(data).hexdigest() == _SCENE_EXPECTED
