"""The MCAP wire format as the recorder writes it and the reader walks it: one place.

Stage: pure helper of ``io/recording_file.py`` and ``io/mcap_source.py`` (no clocks or threads; the
writer below writes to the stream it is given).

* The opcodes of the MCAP spec (``OP_*``), the magic, and the fixed-layout heads this project
  packs and unpacks itself (little-endian ``struct`` formats): a record's ``opcode, length``
  (``RECORD_HEAD``), a Message record's head (``MESSAGE_HEAD``: opcode 0x05, record length
  ``MESSAGE_BODY`` + payload length, channel id, sequence, log_time, publish_time), a Chunk's
  head and fixed fields, a Message Index's head. The offsets of the Message fields in a
  record (``MESSAGE_CHANNEL_AT`` ...) are what the compiled kernels read.
* One chunk walker, ``walk_chunk``: the offsets of a decompressed chunk's records, walked by
  their lengths, stopping where a record runs past the end (or a Message is shorter than its
  head). The recorder's message index (``chunk_index``) and the reader's scan
  (``scan_chunk``) are built on it (numba, cached beside this file; ``warm_up`` compiles
  both).
* ``McapChunkWriter``: the lean writer of the recorder's hot path (complete Message records
  in, chunks with their message indexes out; the summary at ``finish``).

Every record written is standard MCAP (read back by ``mcap.reader.make_reader`` in tests).
"""

from __future__ import annotations

import bisect
import collections
import struct
import sys
import zlib
from collections.abc import Mapping, Sequence
from itertools import accumulate
from typing import Any, Final, Protocol

import numpy as np
import numpy.typing as npt
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

from uwb_companion._jit import jit

__all__ = [
    "CHUNK_FIXED",
    "CHUNK_HEAD",
    "MAGIC",
    "MESSAGE_BODY",
    "MESSAGE_CHANNEL_AT",
    "MESSAGE_FIELDS",
    "MESSAGE_HEAD",
    "MESSAGE_INDEX_HEAD",
    "MESSAGE_LOG_TIME_AT",
    "MESSAGE_PUBLISH_TIME_AT",
    "MESSAGE_SEQUENCE_AT",
    "OP_ATTACHMENT",
    "OP_ATTACHMENT_INDEX",
    "OP_CHANNEL",
    "OP_CHUNK",
    "OP_CHUNK_INDEX",
    "OP_DATA_END",
    "OP_FOOTER",
    "OP_HEADER",
    "OP_MESSAGE",
    "OP_MESSAGE_INDEX",
    "OP_METADATA",
    "OP_METADATA_INDEX",
    "OP_SCHEMA",
    "OP_STATISTICS",
    "OP_SUMMARY_OFFSET",
    "RECORD_HEAD",
    "McapChunkWriter",
    "WriteStream",
    "chunk_index",
    "message_record",
    "scan_chunk",
    "walk_chunk",
    "warm_up",
]

MAGIC: Final = b"\x89MCAP0\r\n"

# The opcodes of the MCAP spec (0x80-0xFF are the user's).
OP_HEADER: Final = 0x01
OP_FOOTER: Final = 0x02
OP_SCHEMA: Final = 0x03
OP_CHANNEL: Final = 0x04
OP_MESSAGE: Final = 0x05
OP_CHUNK: Final = 0x06
OP_MESSAGE_INDEX: Final = 0x07
OP_CHUNK_INDEX: Final = 0x08
OP_ATTACHMENT: Final = 0x09
OP_ATTACHMENT_INDEX: Final = 0x0A
OP_STATISTICS: Final = 0x0B
OP_METADATA: Final = 0x0C
OP_METADATA_INDEX: Final = 0x0D
OP_SUMMARY_OFFSET: Final = 0x0E
OP_DATA_END: Final = 0x0F

RECORD_HEAD: Final = struct.Struct("<BQ")
"""Every record's head: opcode, length of what follows (the record is 9 + length bytes)."""
MESSAGE_FIELDS: Final = struct.Struct("<HIQQ")
"""A Message record's fixed fields: channel id, sequence, log_time, publish_time."""
MESSAGE_BODY: Final = 22
"""The length of a Message record without its payload (``MESSAGE_FIELDS.size``)."""
MESSAGE_HEAD: Final = struct.Struct("<BQHIQQ")
"""A Message record's head: ``RECORD_HEAD`` then ``MESSAGE_FIELDS`` (then the payload); the
record encoders of ``io/ros1_topics.py`` extend this format with their payload's."""
MESSAGE_CHANNEL_AT: Final = 9  # u16
MESSAGE_SEQUENCE_AT: Final = 11  # u32
MESSAGE_LOG_TIME_AT: Final = 15  # u64
MESSAGE_PUBLISH_TIME_AT: Final = 23  # u64
CHUNK_HEAD: Final = struct.Struct("<BQQQQII")
"""A Chunk's head: opcode, length, start, end, uncompressed size, CRC, len(compression)."""
CHUNK_FIXED: Final = struct.Struct("<QQQII")
"""A Chunk's fixed fields (``CHUNK_HEAD`` less the record head)."""
MESSAGE_INDEX_HEAD: Final = struct.Struct("<BQHI")
"""A Message Index's head: opcode, length, channel id, byte length of the entries."""
_U64: Final = struct.Struct("<Q")
_LITTLE: Final = sys.byteorder == "little"

if MESSAGE_FIELDS.size != MESSAGE_BODY or MESSAGE_HEAD.size != RECORD_HEAD.size + MESSAGE_BODY:
    raise ImportError("mcap_wire: the Message record formats disagree")  # a typo, at import


def message_record(
    channel_id: int, sequence: int, log_time_ns: int, publish_time_ns: int, payload: bytes
) -> bytes:
    """One complete Message record."""
    return (
        MESSAGE_HEAD.pack(
            OP_MESSAGE,
            MESSAGE_BODY + len(payload),
            channel_id,
            sequence,
            log_time_ns,
            publish_time_ns,
        )
        + payload
    )


# --------------------------------------------------------------------------------------------
# The chunk walker and its two users (compiled; numba reads the OP_* / *_AT globals as
# constants)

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
def _le_u16(buf: U8Array, p: int | np.int64) -> np.int64:
    return np.int64(buf[p]) | np.int64(buf[p + 1]) << 8


@jit
def walk_chunk(buf: U8Array) -> tuple[IntArray, bool]:
    """The offsets of a decompressed chunk's records, walked by their lengths.

    Returns ``(offsets, complete)``: ``complete`` is False if a record runs past the end of
    ``buf`` (a length no int64 holds included) or a Message is shorter than its head, where
    the walk stops; fewer than 9 bytes left over end it as complete."""
    n = buf.shape[0]
    pos = np.int64(0)
    m = 0
    complete = True
    while pos + 9 <= n:
        length = np.int64(_le_u64(buf, pos + 1))
        if (
            length < 0
            or length > n - pos - 9  # (no int64 overflow on a huge length)
            or (buf[pos] == OP_MESSAGE and length < MESSAGE_BODY)
        ):
            complete = False
            break
        m += 1
        pos += 9 + length
    offsets = np.empty(m, np.int64)
    pos = np.int64(0)
    for i in range(m):
        offsets[i] = pos
        pos += 9 + np.int64(_le_u64(buf, pos + 1))
    return offsets, complete


@jit
def chunk_index(buf: U8Array) -> tuple[IntArray, IntArray, U64Array, np.uint64, np.uint64]:
    """The message index of a chunk's records (the writer's, at ``flush_chunk``).

    Returns ``(channels, counts, entries, start, end)``: the channel ids present (ascending),
    their message counts, ``entries[i] = (log_time, offset)`` grouped by channel (file order
    within a channel), and the first and last log time (0, 0 without messages)."""
    offsets, _ = walk_chunk(buf)
    m = 0
    top = np.int64(0)
    for p in offsets:
        if buf[p] == OP_MESSAGE:
            c = _le_u16(buf, p + MESSAGE_CHANNEL_AT)
            if c > top:
                top = c
            m += 1
    per = np.zeros(top + 1, np.int64)
    cids = np.empty(m, np.int64)
    offs = np.empty(m, np.int64)
    i = 0
    for p in offsets:
        if buf[p] == OP_MESSAGE:
            c = _le_u16(buf, p + MESSAGE_CHANNEL_AT)
            per[c] += 1
            cids[i] = c
            offs[i] = p
            i += 1
    k = 0
    for ch in range(top + 1):
        if per[ch]:
            k += 1
    channels = np.empty(k, np.int64)
    counts = np.empty(k, np.int64)
    first = np.zeros(top + 1, np.int64)
    j = 0
    acc = 0
    for ch in range(top + 1):
        if per[ch]:
            channels[j] = ch
            counts[j] = per[ch]
            first[ch] = acc
            acc += per[ch]
            j += 1
    entries = np.empty((m, 2), np.uint64)
    start = np.uint64(0xFFFFFFFFFFFFFFFF)
    end = np.uint64(0)
    for i in range(m):
        t = _le_u64(buf, offs[i] + MESSAGE_LOG_TIME_AT)
        start = min(start, t)
        end = max(end, t)
        c = cids[i]
        entries[first[c], 0] = t
        entries[first[c], 1] = np.uint64(offs[i])
        first[c] += 1
    if m == 0:
        start = np.uint64(0)
    return channels, counts, entries, start, end


@jit
def scan_chunk(buf: U8Array, wanted: BoolArray) -> tuple[IntArray, IntArray, U64Array, bool]:
    """The records of a decompressed chunk (the reader's).

    Returns ``(others, messages, times, complete)``: ``others[i] = (opcode, offset, length)``
    of every record that is not a Message; ``messages[i] = (offset, length, channel,
    sequence)`` and ``times[i] = (log_time, publish_time)`` of the Messages whose channel is
    ``wanted`` (65536 flags), in file order; ``complete`` as :func:`walk_chunk`."""
    offsets, complete = walk_chunk(buf)
    n_other = 0
    n_msg = 0
    for p in offsets:
        if buf[p] == OP_MESSAGE:
            if wanted[_le_u16(buf, p + MESSAGE_CHANNEL_AT)]:
                n_msg += 1
        else:
            n_other += 1
    others = np.empty((n_other, 3), np.int64)
    messages = np.empty((n_msg, 4), np.int64)
    times = np.empty((n_msg, 2), np.uint64)
    i = 0
    j = 0
    for p in offsets:
        length = np.int64(_le_u64(buf, p + 1))
        if buf[p] == OP_MESSAGE:
            c = _le_u16(buf, p + MESSAGE_CHANNEL_AT)
            if wanted[c]:
                s = p + MESSAGE_SEQUENCE_AT
                messages[j, 0] = p
                messages[j, 1] = length
                messages[j, 2] = c
                messages[j, 3] = np.int64(
                    np.uint64(buf[s])
                    | np.uint64(buf[s + 1]) << np.uint64(8)
                    | np.uint64(buf[s + 2]) << np.uint64(16)
                    | np.uint64(buf[s + 3]) << np.uint64(24)
                )
                times[j, 0] = _le_u64(buf, p + MESSAGE_LOG_TIME_AT)
                times[j, 1] = _le_u64(buf, p + MESSAGE_PUBLISH_TIME_AT)
                j += 1
        else:
            others[i, 0] = buf[p]
            others[i, 1] = p
            others[i, 2] = length
            i += 1
    return others, messages, times, complete


def warm_up() -> None:
    """Compile (or load from numba's cache) the chunk kernels on a tiny chunk, with the array
    kinds their callers pass (the writer's buffer is writeable, the reader's read-only: each
    would otherwise compile a second variant on first use)."""
    rec = message_record(1, 0, 5, 5, b"x") * 2
    chunk_index(np.frombuffer(bytearray(rec), dtype=np.uint8))
    scan_chunk(np.frombuffer(rec, dtype=np.uint8), np.ones(65536, dtype=np.bool_))


# --------------------------------------------------------------------------------------------
# The writer


class WriteStream(Protocol):
    """What ``McapChunkWriter`` writes to: a binary stream counting the bytes written."""

    @property
    def written(self) -> int: ...
    def write(self, data: bytes) -> int: ...


class McapChunkWriter:
    """A lean MCAP writer for the recorder's hot path.

    The mcap library's ``Writer`` costs ~5 us per message (a record object per message) and has
    no public "close the chunk now" for the periodic flush. This one packs each message with one
    ``struct`` call into the open chunk, builds the message indexes with one ``struct.pack`` per
    channel, and closes a chunk on demand (``flush_chunk``). Schemas, channels and metadata are
    written outside chunks right after the header, so every later chunk is readable on its own
    (a crash cannot lose the channel definitions). ``finish`` writes the summary (schemas,
    channels, statistics, chunk and metadata indexes, summary offsets) with the library's record
    classes. The output is standard MCAP (read back by ``mcap.reader.make_reader`` in tests).
    """

    def __init__(self, stream: WriteStream, *, chunk_size: int, compression: str) -> None:
        self._stream = stream
        self._chunk_size = chunk_size
        self._compression = "" if compression == "none" else compression
        self._zstd: Any = None
        if self._compression == "zstd":
            import zstandard

            self._zstd = zstandard.ZstdCompressor(level=1, write_checksum=True)
        elif self._compression == "lz4":
            import lz4.frame  # type: ignore[import-untyped]

            self._lz4 = lz4.frame
        self._buf = bytearray()
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._chunk_indexes: list[ChunkIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: collections.Counter[int] = collections.Counter()
        self._message_count = 0
        self._start_time = 0
        self._end_time = 0

    def _write_record(self, record: Any) -> tuple[int, int]:
        rb = RecordBuilder()
        record.write(rb)
        data: bytes = rb.end()  # type: ignore[no-untyped-call]
        offset = self._stream.written
        self._stream.write(data)
        return offset, len(data)

    def start(self, library: str) -> None:
        self._stream.write(MAGIC)
        self._write_record(Header(profile="", library=library))

    def add_schema(self, schema_id: int, name: str, encoding: str, data: bytes) -> None:
        sch = Schema(id=schema_id, name=name, encoding=encoding, data=data)
        self._schemas.append(sch)
        self._write_record(sch)

    def add_channel(self, channel_id: int, topic: str, encoding: str, schema_id: int) -> None:
        ch = Channel(
            id=channel_id,
            topic=topic,
            message_encoding=encoding,
            schema_id=schema_id,
            metadata={},
        )
        self._channels.append(ch)
        self._write_record(ch)

    def add_metadata(self, name: str, data: Mapping[str, str]) -> None:
        offset, length = self._write_record(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_record(self, record: bytes) -> None:
        """One complete MCAP Message record (``schemas.*_record``)."""
        buf = self._buf
        buf += record
        if len(buf) >= self._chunk_size:
            self.flush_chunk()

    def add_records(self, records: Sequence[bytes]) -> None:
        """Complete MCAP Message records (``schemas.*_records``), in order (any channels).

        The same file as ``add_record`` once per record: the chunk closes right after the
        record that reaches ``chunk_size``. One ``join`` per call; the message indexes, time
        range and counts are read off the records when the chunk closes."""
        n = len(records)
        if not n:
            return
        buf = self._buf
        pos = len(buf)
        buf += records[0] if n == 1 else b"".join(records)
        limit = self._chunk_size
        if len(buf) < limit:
            return
        if n > 1:
            ends = list(accumulate(map(len, records), initial=pos))
            k = bisect.bisect_left(ends, limit, 1)  # records[:k] fill the chunk
            if k < n:
                del buf[ends[k] :]
                self.flush_chunk()
                self.add_records(records[k:])
                return
        self.flush_chunk()

    def add_message(
        self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int
    ) -> None:
        """One message (payload ``data``)."""
        self.add_record(message_record(channel_id, sequence, log_time, publish_time, data))

    def add_messages(
        self,
        channel_id: int,
        messages: Sequence[tuple[int, bytes]],
        publish_time: int,
        sequence: int,
    ) -> None:
        """Several ``(log_time, data)`` messages of one channel, sequences ``sequence, +1, ...``.

        The same records as ``add_message`` called once per message (chunks close at the same
        places)."""
        pack = MESSAGE_HEAD.pack
        op, body = OP_MESSAGE, MESSAGE_BODY
        self.add_records(
            [
                pack(op, body + len(data), channel_id, sequence + i, t, publish_time) + data
                for i, (t, data) in enumerate(messages)
            ]
        )

    def flush_chunk(self) -> None:
        """Close the open chunk (if any) and write it with its message indexes."""
        records = self._buf
        if not records:
            return
        self._buf = bytearray()
        channels, counts, entries, lo, hi = chunk_index(np.frombuffer(records, dtype=np.uint8))
        start, end = int(lo), int(hi)
        if self._compression == "zstd":
            payload = self._zstd.compress(records)  # releases the GIL
            crc = 0  # the zstd frame carries its own checksum (xxh64), checked on read
        elif self._compression == "lz4":
            payload = self._lz4.compress(records)
            crc = zlib.crc32(records)
        else:
            payload = records
            crc = zlib.crc32(records)
        comp = self._compression.encode()
        head = CHUNK_HEAD.pack(
            OP_CHUNK,
            8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(payload),
            start,
            end,
            len(records),
            crc,
            len(comp),
        )
        stream = self._stream
        chunk_offset = stream.written
        parts: list[Any] = [head, comp, _U64.pack(len(payload)), payload]
        chunk_length = len(head) + len(comp) + 8 + len(payload)
        if not _LITTLE:
            entries = entries.astype("<u8")
        offsets: dict[int, int] = {}
        pos = chunk_offset + chunk_length
        first = 0
        tally = self._counts
        index_head = MESSAGE_INDEX_HEAD.pack
        for cid, m in zip(channels.tolist(), counts.tolist(), strict=True):
            offsets[cid] = pos
            parts.append(index_head(OP_MESSAGE_INDEX, 2 + 4 + 16 * m, cid, 16 * m))
            parts.append(entries[first : first + m])  # (C-contiguous rows: their bytes)
            first += m
            pos += MESSAGE_INDEX_HEAD.size + 16 * m
            tally[cid] += m
        # the chunk and its message indexes in one write (one system call, not three)
        stream.write(b"".join(parts))
        index_length = pos - chunk_offset - chunk_length
        if self._message_count == 0:
            self._start_time, self._end_time = start, end
        else:
            self._start_time = min(self._start_time, start)
            self._end_time = max(self._end_time, end)
        self._message_count += first
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=start,
                message_end_time=end,
                chunk_start_offset=chunk_offset,
                chunk_length=chunk_length,
                message_index_offsets=offsets,
                message_index_length=index_length,
                compression=self._compression,
                compressed_size=len(payload),
                uncompressed_size=len(records),
            )
        )

    def finish(self) -> None:
        """The last chunk, DataEnd, the summary and the footer."""
        self.flush_chunk()
        self._write_record(DataEnd(data_section_crc=0))
        summary_start = self._stream.written
        rb = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: Sequence[Any]) -> None:
            if not records:
                return
            start = rb.count
            for r in records:
                r.write(rb)
            offsets.append(
                SummaryOffset(
                    group_opcode=opcode,
                    group_start=summary_start + start,
                    group_length=rb.count - start,
                )
            )

        group(Opcode.SCHEMA, self._schemas)
        group(Opcode.CHANNEL, self._channels)
        stats = Statistics(
            message_count=self._message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=0,
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._start_time,
            message_end_time=self._end_time,
            channel_message_counts=dict(self._counts),
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + rb.count
        for o in offsets:
            o.write(rb)
        summary: bytes = rb.end()  # type: ignore[no-untyped-call]
        crc = zlib.crc32(summary)
        crc = zlib.crc32(
            struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
            crc,
        )
        self._stream.write(summary)
        fb = RecordBuilder()
        Footer(
            summary_start=summary_start,
            summary_offset_start=summary_offset_start,
            summary_crc=crc,
        ).write(fb)
        self._stream.write(fb.end())  # type: ignore[no-untyped-call]
        self._stream.write(MAGIC)
