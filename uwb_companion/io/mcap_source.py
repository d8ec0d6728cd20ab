"""Reading recordings: complete, ``.part`` and truncated MCAP files, in file order; recovery.

Stage: shell (file I/O). Input: an MCAP file written by ``io/recorder.py`` (or any MCAP).
Output: messages in file order, decoded with ``io/schemas.py``.

The mcap library's indexed reader raises on a file without a summary, and its stream reader
does not notice a record cut short (a short read is returned as data). This module frames the
top-level records itself: a record whose length runs past the end of the file ends the read
(``truncated``), a chunk whose CRC or decompression fails is skipped and counted
(``bad_chunks``), and everything complete before is returned. That recovers every complete chunk
of a file killed mid-write. ``recover_part`` rewrites such a file into a valid, indexed MCAP.

File order is the order the recorder's writer thread received records, i.e. the order the
daemon produced them; replay relies on it.
"""

from __future__ import annotations

import dataclasses
import io
import logging
import os
import struct
import zlib
from collections.abc import Collection, Iterator
from pathlib import Path
from typing import Any, BinaryIO, Final, NamedTuple

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Header, Metadata, Schema
from mcap.writer import CompressionType, Writer

from uwb_companion.errors import DecodeError, SourceError
from uwb_companion.io.schemas import TOPIC_CAN, decode_can, decode_message
from uwb_companion.model import RawCanFrame

__all__ = [
    "McapFile",
    "RecordedMessage",
    "RecoveryResult",
    "read_can_frames",
    "read_metadata",
    "read_topic",
    "recover_part",
    "recover_parts",
]

_logger = logging.getLogger(__name__)

MAGIC: Final = b"\x89MCAP0\r\n"
_OP_HEADER: Final = 0x01
_OP_FOOTER: Final = 0x02
_OP_SCHEMA: Final = 0x03
_OP_CHANNEL: Final = 0x04
_OP_MESSAGE: Final = 0x05
_OP_CHUNK: Final = 0x06
_OP_METADATA: Final = 0x0C
_OP_DATA_END: Final = 0x0F
_REC_HEAD: Final = struct.Struct("<BQ")
_MSG_HEAD: Final = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_MAX_RECORD: Final = 1 << 31


class RecordedMessage(NamedTuple):
    """One message as stored, with its channel's topic and encoding (a tuple: cheap to make)."""

    topic: str
    channel_id: int
    message_encoding: str
    schema_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int
    data: bytes

    def decode(self) -> Any:
        """The message as plain data (see ``schemas.decode_message``)."""
        return decode_message(self.topic, self.message_encoding, self.data, self.log_time_ns)


def _zstd_decompress(data: bytes, size: int) -> bytes:
    import zstandard

    out: bytes = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    return out


def _lz4_decompress(data: bytes) -> bytes:
    import lz4.frame  # type: ignore[import-untyped]

    out: bytes = lz4.frame.decompress(data)
    return out


class McapFile:
    """A recording read in file order, tolerant of truncation.

    After (or during) iteration of :meth:`messages`: ``metadata`` (name -> dict), ``channels``,
    ``schemas``, ``truncated`` (the file ends inside a record, or before the footer),
    ``complete`` (the footer and closing magic were read), ``bad_chunks``, ``errors``.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.metadata: dict[str, dict[str, str]] = {}
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        self.header: Header | None = None
        self.truncated = False
        self.complete = False
        self.bad_chunks = 0
        self.chunks = 0
        self.valid_bytes = 0
        self.errors: list[str] = []

    def _error(self, text: str) -> None:
        self.errors.append(text)
        _logger.warning("%s: %s", self.path, text)

    def _chunk_records(self, chunk: Chunk, offset: int) -> bytes | None:
        try:
            if chunk.compression == "zstd":
                data = _zstd_decompress(chunk.data, chunk.uncompressed_size)
            elif chunk.compression == "lz4":
                data = _lz4_decompress(chunk.data)
            elif chunk.compression == "":
                data = chunk.data
            else:
                self._error(f"chunk at byte {offset}: unknown compression {chunk.compression!r}")
                return None
        except Exception as exc:  # noqa: BLE001 - any codec failure means a damaged chunk
            self.bad_chunks += 1
            self._error(f"chunk at byte {offset} does not decompress: {exc}")
            return None
        if len(data) != chunk.uncompressed_size or (
            chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc
        ):
            self.bad_chunks += 1
            self._error(f"chunk at byte {offset} fails its CRC or size check; skipped")
            return None
        return data

    def _message(self, body: memoryview, wanted: Collection[str] | None) -> RecordedMessage | None:
        cid, seq, log_t, pub_t = _MSG_HEAD.unpack_from(body, 0)
        ch = self.channels.get(cid)
        if ch is None:
            return None
        if wanted is not None and ch.topic not in wanted:
            return None
        schema = self.schemas.get(ch.schema_id)
        return RecordedMessage(
            ch.topic,
            cid,
            ch.message_encoding,
            schema.name if schema is not None else "",
            log_t,
            pub_t,
            seq,
            bytes(body[_MSG_HEAD.size :]),
        )

    def _inner(
        self, data: bytes, wanted: Collection[str] | None, offset: int
    ) -> Iterator[RecordedMessage]:
        view = memoryview(data)
        pos, end = 0, len(data)
        while pos + 9 <= end:
            op, length = _REC_HEAD.unpack_from(view, pos)
            body = view[pos + 9 : pos + 9 + length]
            pos += 9 + length
            if len(body) != length:
                self.bad_chunks += 1
                self._error(f"chunk at byte {offset}: record runs past the chunk end")
                return
            if op == _OP_MESSAGE:
                m = self._message(body, wanted)
                if m is not None:
                    yield m
            elif op == _OP_CHANNEL:
                ch = Channel.read(ReadDataStream(io.BytesIO(bytes(body))))
                self.channels[ch.id] = ch
            elif op == _OP_SCHEMA:
                sc = Schema.read(ReadDataStream(io.BytesIO(bytes(body))))
                self.schemas[sc.id] = sc

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RecordedMessage]:
        """Every readable message in file order (``topics`` filters; ``None`` = all).

        Raises ``SourceError`` if the file cannot be opened or is not MCAP at all.
        """
        wanted = set(topics) if topics is not None else None
        try:
            f: BinaryIO = open(self.path, "rb")  # noqa: SIM115 - closed in finally below
        except OSError as exc:
            raise SourceError(f"{self.path}: cannot open the recording: {exc.strerror}") from exc
        try:
            if f.read(8) != MAGIC:
                raise SourceError(f"{self.path}: not an MCAP file (bad magic)")
            offset = 8
            self.valid_bytes = 8
            while True:
                head = f.read(9)
                if len(head) == 0:
                    self.truncated = True  # no footer: a .part or a cut file
                    return
                if len(head) < 9:
                    self.truncated = True
                    return
                op, length = _REC_HEAD.unpack(head)
                if length > _MAX_RECORD:
                    self.truncated = True
                    self._error(f"record at byte {offset} claims {length} bytes; stopping")
                    return
                body = f.read(length)
                if len(body) < length:
                    self.truncated = True
                    return
                rec_offset = offset
                offset += 9 + length
                try:
                    yield from self._top_record(op, body, wanted, rec_offset)
                except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
                    self._error(f"record 0x{op:02x} at byte {rec_offset} is malformed: {exc}")
                self.valid_bytes = offset
                if op == _OP_FOOTER:
                    self.complete = f.read(8) == MAGIC
                    self.truncated = not self.complete
                    return
        finally:
            f.close()

    def _top_record(
        self, op: int, body: bytes, wanted: Collection[str] | None, offset: int
    ) -> Iterator[RecordedMessage]:
        if op == _OP_CHUNK:
            self.chunks += 1
            if wanted is not None and not wanted:
                return  # metadata only: no need to decompress
            chunk = Chunk.read(ReadDataStream(io.BytesIO(body)))
            data = self._chunk_records(chunk, offset)
            if data is not None:
                yield from self._inner(data, wanted, offset)
        elif op == _OP_MESSAGE:
            m = self._message(memoryview(body), wanted)
            if m is not None:
                yield m
        elif op == _OP_CHANNEL:
            ch = Channel.read(ReadDataStream(io.BytesIO(body)))
            self.channels.setdefault(ch.id, ch)
        elif op == _OP_SCHEMA:
            sc = Schema.read(ReadDataStream(io.BytesIO(body)))
            self.schemas.setdefault(sc.id, sc)
        elif op == _OP_METADATA:
            md = Metadata.read(ReadDataStream(io.BytesIO(body)))
            self.metadata[md.name] = dict(md.metadata)
        elif op == _OP_HEADER:
            self.header = Header.read(ReadDataStream(io.BytesIO(body)))
        # Footer, DataEnd, indexes, statistics, attachments: nothing to return.

    def scan(self) -> int:
        """Read the whole file (filling the attributes); returns the message count."""
        return sum(1 for _ in self.messages())


def read_topic(path: str | os.PathLike[str], topic: str) -> Iterator[tuple[int, Any]]:
    """``(log_time_ns, decoded message)`` of one topic, in file order; tolerates truncation.

    Messages that fail to decode are skipped and logged.
    """
    for m in McapFile(path).messages([topic]):
        try:
            yield m.log_time_ns, m.decode()
        except DecodeError as exc:
            _logger.debug("%s: %s", path, exc)


def read_can_frames(path: str | os.PathLike[str]) -> Iterator[RawCanFrame]:
    """Every ``/uwb/can`` frame of a recording, in file order (works on ``.part`` files)."""
    for m in McapFile(path).messages([TOPIC_CAN]):
        try:
            yield decode_can(m.data, m.log_time_ns)
        except DecodeError as exc:
            _logger.debug("%s: %s", path, exc)


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """The metadata records of a recording (chunks are skipped, not decompressed)."""
    mf = McapFile(path)
    it = mf.messages(topics=())
    for _ in it:
        pass
    return mf.metadata


# --------------------------------------------------------------------------------------------
# Recovery


@dataclasses.dataclass(frozen=True, slots=True, kw_only=True)
class RecoveryResult:
    """What ``recover_part`` did with one ``.part`` file."""

    source: Path
    output: Path | None  # None when nothing was recoverable
    messages: int
    bad_chunks: int
    lost_bytes: int  # bytes after the last complete record


def _final_name(part: Path) -> Path:
    name = part.name.removesuffix(".part")
    if not name.endswith(".mcap"):
        name += ".mcap"
    out = part.with_name(name)
    if out.exists():
        out = part.with_name(name.removesuffix(".mcap") + ".recovered.mcap")
    return out


def recover_part(
    part: str | os.PathLike[str],
    *,
    chunk_size: int = 256 * 1024,
    compression: CompressionType = CompressionType.ZSTD,
) -> RecoveryResult:
    """Rewrite a ``NAME.mcap.part`` (or any truncated MCAP) into a valid, indexed ``NAME.mcap``.

    Every complete chunk is kept, with schemas, channels and metadata; a ``recovery`` metadata
    record says what happened. The ``.part`` file is removed once the new file is on disk. A file
    with nothing recoverable is renamed ``NAME.mcap.unrecoverable`` (kept for a human).
    """
    src = Path(part)
    mf = McapFile(src)
    out = _final_name(src)
    tmp = out.with_name(out.name + ".recovering")
    size = src.stat().st_size
    count = 0
    try:
        with open(tmp, "wb") as fh:
            w = Writer(fh, chunk_size=chunk_size, compression=compression)
            w.start(profile="", library=mf.header.library if mf.header else "uwb-companion")
            schema_map: dict[int, int] = {}
            chan_map: dict[int, int] = {}
            metadata_written = False
            for m in mf.messages():
                if not metadata_written:
                    for name, md in mf.metadata.items():
                        w.add_metadata(name, md)
                    metadata_written = True
                cid = chan_map.get(m.channel_id)
                if cid is None:
                    src_ch = mf.channels[m.channel_id]
                    sid = schema_map.get(src_ch.schema_id, 0)
                    if sid == 0 and src_ch.schema_id in mf.schemas:
                        sc = mf.schemas[src_ch.schema_id]
                        sid = w.register_schema(sc.name, sc.encoding, sc.data)
                        schema_map[src_ch.schema_id] = sid
                    cid = w.register_channel(
                        src_ch.topic, src_ch.message_encoding, sid, dict(src_ch.metadata)
                    )
                    chan_map[m.channel_id] = cid
                w.add_message(cid, m.log_time_ns, m.data, m.publish_time_ns, m.sequence)
                count += 1
            if not metadata_written:
                for name, md in mf.metadata.items():
                    w.add_metadata(name, md)
            w.add_metadata(
                "recovery",
                {
                    "source": src.name,
                    "messages": str(count),
                    "bad_chunks": str(mf.bad_chunks),
                    "lost_bytes": str(size - mf.valid_bytes),
                    "note": "recovered from a file not closed cleanly (crash or power cut)",
                },
            )
            w.finish()  # type: ignore[no-untyped-call]
            fh.flush()
            os.fsync(fh.fileno())
    except SourceError:
        tmp.unlink(missing_ok=True)
        bad = src.with_name(src.name.removesuffix(".part") + ".unrecoverable")
        src.replace(bad)
        _logger.warning("%s: not an MCAP file; kept as %s", src, bad.name)
        return RecoveryResult(source=src, output=None, messages=0, bad_chunks=0, lost_bytes=size)
    if count == 0 and not mf.metadata:
        tmp.unlink(missing_ok=True)
        src.unlink()
        _logger.info("%s: nothing recorded before the crash; removed", src)
        return RecoveryResult(source=src, output=None, messages=0, bad_chunks=0, lost_bytes=size)
    tmp.replace(out)
    src.unlink()
    lost = size - mf.valid_bytes
    _logger.warning(
        "recovered %s -> %s: %d messages, %d bad chunks, %d bytes lost at the end",
        src,
        out.name,
        count,
        mf.bad_chunks,
        lost,
    )
    return RecoveryResult(
        source=src, output=out, messages=count, bad_chunks=mf.bad_chunks, lost_bytes=lost
    )


def recover_parts(
    directory: str | os.PathLike[str], *, exclude: Collection[Path] = ()
) -> list[RecoveryResult]:
    """Recover every ``*.mcap.part`` in ``directory`` (except ``exclude``), oldest first."""
    d = Path(directory)
    if not d.is_dir():
        return []
    skip = {p.resolve() for p in exclude}
    parts = sorted(
        (p for p in d.glob("*.mcap.part") if p.resolve() not in skip), key=lambda p: p.name
    )
    results = []
    for p in parts:
        try:
            results.append(recover_part(p))
        except OSError as exc:
            _logger.error("cannot recover %s: %s", p, exc)  # noqa: TRY400 - the message suffices
    return results
