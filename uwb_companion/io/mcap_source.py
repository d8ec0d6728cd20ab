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

import numpy as np
import numpy.typing as npt
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, Header, Metadata, Schema
from mcap.writer import CompressionType, Writer

from uwb_companion._jit import jit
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
    "warm_up",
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


def _lz4_decompress(data: bytes) -> bytes:
    import lz4.frame  # type: ignore[import-untyped]

    out: bytes = lz4.frame.decompress(data)
    return out


U8Array = npt.NDArray[np.uint8]
BoolArray = npt.NDArray[np.bool_]
U64Array = npt.NDArray[np.uint64]
IntArray = npt.NDArray[np.int64]


@jit
def _le_u64(buf: U8Array, p: int | np.int64) -> np.uint64:
    v = np.uint64(0)
    for k in range(8):
        v |= np.uint64(buf[p + k]) << np.uint64(8 * k)
    return v


@jit
def _scan_chunk(buf: U8Array, wanted: BoolArray) -> tuple[IntArray, IntArray, U64Array, bool]:
    """The records of a decompressed chunk, walked by their lengths.

    Returns ``(others, messages, times, complete)``: ``others[i] = (opcode, offset, length)``
    of every record that is not a Message; ``messages[i] = (offset, length, channel,
    sequence)`` and ``times[i] = (log_time, publish_time)`` of the Messages whose channel is
    ``wanted``, in file order; ``complete`` is False if a record runs past the end (or a
    Message is too short), where the walk stops."""
    n = buf.shape[0]
    pos = np.int64(0)
    n_other = 0
    n_msg = 0
    complete = True
    while pos + 9 <= n:
        length = np.int64(_le_u64(buf, pos + 1))
        if length < 0 or length > n - pos - 9 or (buf[pos] == 0x05 and length < 22):
            complete = False
            break
        if buf[pos] == 0x05:
            if wanted[np.int64(buf[pos + 9]) | np.int64(buf[pos + 10]) << 8]:
                n_msg += 1
        else:
            n_other += 1
        pos += 9 + length
    stop = pos
    others = np.empty((n_other, 3), np.int64)
    messages = np.empty((n_msg, 4), np.int64)
    times = np.empty((n_msg, 2), np.uint64)
    pos = np.int64(0)
    i = 0
    j = 0
    while pos < stop:
        length = np.int64(_le_u64(buf, pos + 1))
        if buf[pos] == 0x05:
            c = np.int64(buf[pos + 9]) | np.int64(buf[pos + 10]) << 8
            if wanted[c]:
                messages[j, 0] = pos
                messages[j, 1] = length
                messages[j, 2] = c
                messages[j, 3] = np.int64(
                    np.uint64(buf[pos + 11])
                    | np.uint64(buf[pos + 12]) << np.uint64(8)
                    | np.uint64(buf[pos + 13]) << np.uint64(16)
                    | np.uint64(buf[pos + 14]) << np.uint64(24)
                )
                times[j, 0] = _le_u64(buf, pos + 15)
                times[j, 1] = _le_u64(buf, pos + 23)
                j += 1
        else:
            others[i, 0] = buf[pos]
            others[i, 1] = pos
            others[i, 2] = length
            i += 1
        pos += 9 + length
    return others, messages, times, complete


def warm_up() -> None:
    """Compile (or load from numba's cache) the reader's kernel on a tiny chunk."""
    rec = struct.pack("<BQHIQQ", 0x05, 23, 1, 0, 5, 5) + b"x"
    _scan_chunk(np.frombuffer(rec * 2, dtype=np.uint8), np.ones(65536, dtype=np.bool_))


_CHUNK_FIXED: Final = struct.Struct("<QQQII")  # start, end, uncompressed size, crc, len(comp)
_make_tuple = tuple.__new__


class McapFile:
    """A recording read in file order, tolerant of truncation.

    After (or during) iteration of :meth:`messages`: ``metadata`` (name -> dict), ``channels``,
    ``schemas``, ``truncated`` (the file ends inside a record, or before the footer),
    ``complete`` (the footer and closing magic were read), ``bad_chunks``, ``errors``.

    A chunk is decompressed once and its records are walked by a compiled kernel that picks
    the wanted channels' messages; only those become Python objects.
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
        self._wanted: set[str] | None = None
        self._mask = np.zeros(1 << 16, dtype=np.bool_)  # channel id -> wanted and known
        self._info: dict[int, tuple[str, str, str]] = {}  # id -> topic, encoding, schema name
        self._zstd: Any = None

    def _error(self, text: str) -> None:
        self.errors.append(text)
        _logger.warning("%s: %s", self.path, text)

    def _refresh(self) -> None:
        """The wanted mask and the channel info after channels or schemas changed."""
        self._mask[:] = False
        self._info.clear()
        wanted = self._wanted
        for cid, ch in self.channels.items():
            schema = self.schemas.get(ch.schema_id)
            self._info[cid] = (ch.topic, ch.message_encoding, schema.name if schema else "")
            self._mask[cid] = wanted is None or ch.topic in wanted

    def _chunk_records(self, body: bytes, offset: int) -> bytes | None:
        start = 0
        try:
            _, _, size, crc, n = _CHUNK_FIXED.unpack_from(body, 0)
            compression = body[32 : 32 + n].decode()
            (length,) = struct.unpack_from("<Q", body, 32 + n)
            start = 40 + n
        except (struct.error, UnicodeDecodeError) as exc:
            self.bad_chunks += 1
            self._error(f"chunk at byte {offset} is malformed: {exc}")
            return None
        packed = memoryview(body)[start : start + length]
        if len(packed) != length:
            self.bad_chunks += 1
            self._error(f"chunk at byte {offset} is shorter than it says; skipped")
            return None
        try:
            if compression == "zstd":
                if self._zstd is None:
                    import zstandard

                    self._zstd = zstandard.ZstdDecompressor()
                data: bytes = self._zstd.decompress(packed, max_output_size=size)
            elif compression == "lz4":
                data = _lz4_decompress(bytes(packed))
            elif compression == "":
                data = bytes(packed)
            else:
                self._error(f"chunk at byte {offset}: unknown compression {compression!r}")
                return None
        except Exception as exc:  # noqa: BLE001 - any codec failure means a damaged chunk
            self.bad_chunks += 1
            self._error(f"chunk at byte {offset} does not decompress: {exc}")
            return None
        if len(data) != size or (crc != 0 and zlib.crc32(data) != crc):
            self.bad_chunks += 1
            self._error(f"chunk at byte {offset} fails its CRC or size check; skipped")
            return None
        return data

    def _message(self, body: bytes) -> RecordedMessage | None:
        cid, seq, log_t, pub_t = _MSG_HEAD.unpack_from(body, 0)
        if not self._mask[cid]:
            return None
        topic, encoding, schema_name = self._info[cid]
        return RecordedMessage(
            topic, cid, encoding, schema_name, log_t, pub_t, seq, bytes(body[_MSG_HEAD.size :])
        )

    def _inner(self, data: bytes, offset: int) -> Iterator[RecordedMessage]:
        buf = np.frombuffer(data, dtype=np.uint8)
        others, msgs, times, complete = _scan_chunk(buf, self._mask)
        if others.shape[0]:
            # Schemas and channels inside the chunk (other writers put them there): define
            # them all, then pick the messages again.
            for op, p, length in others.tolist():
                body = data[p + 9 : p + 9 + length]
                if op == _OP_CHANNEL:
                    ch = Channel.read(ReadDataStream(io.BytesIO(body)))
                    self.channels[ch.id] = ch
                elif op == _OP_SCHEMA:
                    sch = Schema.read(ReadDataStream(io.BytesIO(body)))
                    self.schemas[sch.id] = sch
            self._refresh()
            others, msgs, times, complete = _scan_chunk(buf, self._mask)
        info = self._info
        make = _make_tuple
        cls = RecordedMessage
        for (p, length, cid, seq), (log_t, pub_t) in zip(
            msgs.tolist(), times.tolist(), strict=True
        ):
            topic, encoding, schema_name = info[cid]
            yield make(
                cls,
                (
                    topic,
                    cid,
                    encoding,
                    schema_name,
                    log_t,
                    pub_t,
                    seq,
                    data[p + 31 : p + 9 + length],
                ),
            )
        if not complete:
            self.bad_chunks += 1
            self._error(f"chunk at byte {offset}: record runs past the chunk end")

    def messages(self, topics: Collection[str] | None = None) -> Iterator[RecordedMessage]:
        """Every readable message in file order (``topics`` filters; ``None`` = all).

        Raises ``SourceError`` if the file cannot be opened or is not MCAP at all.
        """
        wanted = set(topics) if topics is not None else None
        self._wanted = wanted
        self._refresh()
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
            data = self._chunk_records(body, offset)
            if data is not None:
                yield from self._inner(data, offset)
        elif op == _OP_MESSAGE:
            m = self._message(body)
            if m is not None:
                yield m
        elif op == _OP_CHANNEL:
            ch = Channel.read(ReadDataStream(io.BytesIO(body)))
            if ch.id not in self.channels:
                self.channels[ch.id] = ch
                self._refresh()
        elif op == _OP_SCHEMA:
            sch = Schema.read(ReadDataStream(io.BytesIO(body)))
            if sch.id not in self.schemas:
                self.schemas[sch.id] = sch
                self._refresh()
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
