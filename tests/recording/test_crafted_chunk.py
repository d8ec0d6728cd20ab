"""A chunk whose record claims a huge length (near 2**63) is a bad chunk, counted: never a crash
of the compiled chunk scanner (an int64 overflow once walked it outside the buffer)."""

from __future__ import annotations

import struct
from pathlib import Path

from uwb_companion.config import RecordingConfig
from uwb_companion.io.mcap_source import McapFile
from uwb_companion.io.recorder import open_recording
from uwb_companion.model import RawCanFrame


def _frames(n: int) -> list[RawCanFrame]:
    return [
        RawCanFrame(host_time_ns=1_000 + i, arbitration_id=0x300, data=bytes(8), is_fd=False)
        for i in range(n)
    ]


def test_huge_record_length_in_a_chunk_is_a_bad_chunk(tmp_path: Path) -> None:
    path = tmp_path / "crafted.mcap"
    f = open_recording(path, {}, RecordingConfig(compression="none"))
    f.write_frames(_frames(3), 1_000)
    f.finish(fsync=False)
    buf = bytearray(path.read_bytes())
    pos = 8  # magic; walk the top-level records to the first chunk (opcode 0x06)
    while buf[pos] != 0x06:
        pos += 9 + struct.unpack_from("<Q", buf, pos + 1)[0]
    body = pos + 9
    crc_at = body + 24  # after start, end, uncompressed size
    struct.pack_into("<I", buf, crc_at, 0)  # 0 = "not computed": the records are walked
    (clen,) = struct.unpack_from("<I", buf, crc_at + 4)
    records = crc_at + 4 + 4 + clen + 8
    first_len = struct.unpack_from("<Q", buf, records + 1)[0]
    second = records + 9 + first_len  # the second message record of the chunk
    struct.pack_into("<Q", buf, second + 1, 2**63 - 5)
    path.write_bytes(bytes(buf))
    mf = McapFile(path)
    got = list(mf.messages())
    assert mf.bad_chunks == 1
    assert len(got) <= 1  # what precedes the damage may be read; nothing after it in the chunk
