"""Reading recordings: complete, ``.part`` and truncated MCAP files, in file order; recovery.

Stage: shell (file I/O). Input: an MCAP file written by ``io/recorder.py`` (or any MCAP).
Output: messages in file order, decoded with ``io/schemas.py``.

The mcap library's indexed reader raises on a file without a summary, and its stream reader
does not notice a record cut short (a short read is returned as data). This module frames the
top-level records itself and keeps every intact chunk:

- a chunk whose CRC, size or decompression fails is skipped and counted (``bad_chunks``);
- a record that cannot be where it is (an opcode MCAP does not define, a length running past
  the end of the file) or a bad chunk loses the framing: the reader *resynchronises*
  (``resyncs``, ``skipped_bytes``). In a closed file whose footer and summary are intact it
  jumps to the next chunk of the summary's chunk index (the summary's schemas and channels are
  read first, so a lost chunk does not hide the channels it defined); otherwise it scans forward
  for the next record that checks out (a chunk whose header is consistent with its length, then
  its CRC/decompression; a footer followed by the magic; a metadata, schema or channel record
  followed by another plausible record);
- a record cut by the end of the file, with nothing valid after it, ends the read
  (``truncated``): the tail of a file killed mid-write.

``recover_part`` rewrites such a file into a valid, indexed MCAP.

File order is the order the recorder's writer thread received records, i.e. the order the
daemon produced them; replay relies on it.
"""

from __future__ import annotations

import bisect
import dataclasses
import io
import logging
import os
import re
import struct
import zlib
from collections.abc import Callable, Collection, Iterator
from pathlib import Path
from typing import Any, BinaryIO, Final, NamedTuple

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, ChunkIndex, Header, Metadata, Schema
from mcap.writer import CompressionType, Writer

from uwb_companion.errors import DecodeError, SourceError
from uwb_companion.io import mcap_wire
from uwb_companion.io.mcap_wire import (
    CHUNK_FIXED,
    MAGIC,
    MESSAGE_FIELDS,
    OP_CHANNEL,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_SCHEMA,
    RECORD_HEAD,
    scan_chunk,
)
from uwb_companion.io.schemas import (
    CHANNELS,
    TOPIC_ARRIVALS,
    TOPIC_CAN,
    TOPIC_SOLUTIONS,
    TOPIC_TRACKS,
    decode_can,
    decode_message,
)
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

_MAX_RECORD: Final = 1 << 31
_KNOWN_OPS: Final = frozenset(range(OP_HEADER, OP_DATA_END + 1))  # the spec's (0x80-0xFF: user)
_RESYNC_OPS: Final = (OP_CHUNK, OP_METADATA, OP_SCHEMA, OP_CHANNEL, OP_DATA_END, OP_FOOTER)
_SCAN_BLOCK: Final = 1 << 20
_COMPRESSIONS: Final = ("", "zstd", "lz4")
_FOOTER_LEN: Final = 9 + 20 + 8  # footer record + closing magic
_RECORD_READERS: Final[dict[int, Callable[[ReadDataStream], object]]] = {
    OP_HEADER: Header.read,
    OP_SCHEMA: Schema.read,
    OP_CHANNEL: Channel.read,
    OP_METADATA: Metadata.read,
}
_CANDIDATE: Final = re.compile(b"[" + re.escape(bytes(_RESYNC_OPS)) + b"]")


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


def warm_up() -> None:
    """Compile (or load from numba's cache) the chunk kernels (``mcap_wire.warm_up``)."""
    mcap_wire.warm_up()


_make_tuple = tuple.__new__


def _expected_encodings(topic: str) -> frozenset[str]:
    """The message encodings our decoders take for one of our topics (empty: not ours)."""
    spec = CHANNELS.get(topic)
    if spec is None:
        return frozenset()
    if topic in (TOPIC_ARRIVALS, TOPIC_SOLUTIONS, TOPIC_TRACKS):
        return frozenset((spec.message_encoding, "json"))  # format 1 recorded them as JSON
    return frozenset((spec.message_encoding,))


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
        self.resyncs = 0
        self.skipped_bytes = 0
        self.repaired_lengths = 0
        self.damaged_tail_bytes = 0  # an unreadable end that is not a crash's cut record
        self.wrong_encoding = 0  # messages read whose channel's encoding is not the topic's
        self.decode_errors: dict[str, int] = {}  # topic -> messages that failed ``decode``
        self._bad_encoding = np.zeros(0, dtype=np.int64)
        self._bad_encoding_reported: set[int] = set()
        self.used_chunk_index = False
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
        bad = []
        for cid, ch in self.channels.items():
            schema = self.schemas.get(ch.schema_id)
            self._info[cid] = (ch.topic, ch.message_encoding, schema.name if schema else "")
            self._mask[cid] = wanted is None or ch.topic in wanted
            expected = _expected_encodings(ch.topic)
            if expected and ch.message_encoding not in expected:
                bad.append(cid)
                if cid not in self._bad_encoding_reported:
                    self._bad_encoding_reported.add(cid)
                    self._error(
                        f"channel {cid} {ch.topic}: message encoding {ch.message_encoding!r}, "
                        f"expected {' or '.join(repr(e) for e in sorted(expected))}: its "
                        "messages cannot be decoded (counted in wrong_encoding)"
                    )
        self._bad_encoding = np.array(sorted(bad), dtype=np.int64)

    def decode(self, m: RecordedMessage) -> Any:
        """``m.decode()``, a failure counted in ``decode_errors`` (per topic) and re-raised."""
        try:
            return m.decode()
        except DecodeError:
            self.decode_errors[m.topic] = self.decode_errors.get(m.topic, 0) + 1
            raise

    def faults(self) -> dict[str, int]:
        """The file's damage and undecodable content as nonzero counters (for reports)."""
        out = {
            "file.bad_chunks": self.bad_chunks,
            "file.resyncs": self.resyncs,
            "file.skipped_bytes": self.skipped_bytes,
            "file.repaired_lengths": self.repaired_lengths,
            "file.damaged_tail_bytes": self.damaged_tail_bytes,
            "file.wrong_encoding": self.wrong_encoding,
        }
        out.update({f"file.decode_errors.{t}": n for t, n in self.decode_errors.items()})
        return {k: v for k, v in out.items() if v}

    def _chunk_records(self, body: bytes, offset: int) -> bytes | None:
        start = 0
        try:
            _, _, size, crc, n = CHUNK_FIXED.unpack_from(body, 0)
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
        cid, seq, log_t, pub_t = MESSAGE_FIELDS.unpack_from(body, 0)
        if not self._mask[cid]:
            return None
        topic, encoding, schema_name = self._info[cid]
        if self._bad_encoding.size and cid in self._bad_encoding:
            self.wrong_encoding += 1
        return RecordedMessage(
            topic, cid, encoding, schema_name, log_t, pub_t, seq, bytes(body[MESSAGE_FIELDS.size :])
        )

    def _inner(self, data: bytes, offset: int) -> Iterator[RecordedMessage]:
        buf = np.frombuffer(data, dtype=np.uint8)
        others, msgs, times, complete = scan_chunk(buf, self._mask)
        if others.shape[0]:
            # Schemas and channels inside the chunk (other writers put them there): define
            # them all, then pick the messages again.
            for op, p, length in others.tolist():
                body = data[p + 9 : p + 9 + length]
                if op == OP_CHANNEL:
                    ch = Channel.read(ReadDataStream(io.BytesIO(body)))
                    self.channels[ch.id] = ch
                elif op == OP_SCHEMA:
                    sch = Schema.read(ReadDataStream(io.BytesIO(body)))
                    self.schemas[sch.id] = sch
            self._refresh()
            others, msgs, times, complete = scan_chunk(buf, self._mask)
        if self._bad_encoding.size and msgs.shape[0]:
            self.wrong_encoding += int(np.isin(msgs[:, 2], self._bad_encoding).sum())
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
            size = os.fstat(f.fileno()).st_size
            index = self._read_summary(f, size)
            pos = 8
            self.valid_bytes = 8
            while True:
                f.seek(pos)
                head = f.read(9)
                if len(head) < 9:
                    self.truncated = True  # no footer: a .part or a cut file
                    return
                op, length = RECORD_HEAD.unpack(head)
                own = self._own_length(f, pos, op, length, size)
                if own is not None and own != length:
                    # The record's own fields say where it ends: its length field is damaged.
                    self.repaired_lengths += 1
                    self._error(
                        f"record at byte {pos} (opcode 0x{op:02x}) claims {length} bytes, its "
                        f"fields say {own}: read as {own}"
                    )
                    length = own
                f.seek(pos + 9)
                end = pos + 9 + length
                if (op not in _KNOWN_OPS and op < 0x80) or length > _MAX_RECORD or end > size:
                    nxt = self._resync(f, pos, size, index)
                    if nxt is None:
                        self.truncated = True
                        if not self._cut_by_the_end(f, pos, op, length, size):
                            self.damaged_tail_bytes = size - pos
                            self._error(
                                f"record at byte {pos} (opcode 0x{op:02x}, length {length}) is "
                                f"not valid and nothing valid follows; {size - pos} bytes "
                                "unreadable"
                            )
                        return
                    self._skip(
                        pos,
                        nxt,
                        f"record at byte {pos} (opcode 0x{op:02x}, length {length}) is not valid",
                    )
                    pos = nxt
                    continue
                body = f.read(length)
                if op == OP_CHUNK:
                    self.chunks += 1
                    if wanted is None or wanted:
                        data = self._chunk_records(body, pos)
                        if data is None:  # the framing may be lost with it: resynchronise
                            nxt = self._resync(f, pos, size, index)
                            if nxt is not None and nxt != end:
                                self._skip(pos, nxt, f"after the bad chunk at byte {pos}")
                            pos = end if nxt is None else nxt
                            continue
                        yield from self._inner(data, pos)
                else:
                    try:
                        yield from self._top_record(op, body, wanted, pos)
                    except (McapError, struct.error, UnicodeDecodeError, ValueError) as exc:
                        self._error(f"record 0x{op:02x} at byte {pos} is malformed: {exc}")
                pos = end
                self.valid_bytes = pos
                if op == OP_FOOTER:
                    f.seek(pos)
                    self.complete = f.read(8) == MAGIC
                    self.truncated = not self.complete
                    return
        finally:
            f.close()

    def _own_length(self, f: BinaryIO, pos: int, op: int, length: int, size: int) -> int | None:
        """The body length the record's own fields imply, when it differs from ``length`` and
        the record parses and is followed by a plausible record (or the end of the file);
        else ``None`` (trust ``length``). Leaves the file positioned anywhere."""
        room = size - pos - 9
        if op == OP_CHUNK:
            if room < 40:
                return None
            f.seek(pos + 9 + 28)
            (n,) = struct.unpack("<I", f.read(4))
            if n > 8 or room < 40 + n:
                return None
            f.seek(pos + 9 + 32 + n)
            (records_len,) = struct.unpack("<Q", f.read(8))
            own = 40 + n + int(records_len)
        elif op == OP_FOOTER:
            own = 20
        elif op == OP_DATA_END:
            own = 4
        elif op == OP_MESSAGE_INDEX:  # channel id, then a byte-length-prefixed array
            if room < 6:
                return None
            f.seek(pos + 9 + 2)
            (entries_len,) = struct.unpack("<I", f.read(4))
            own = 6 + int(entries_len)
        elif op in (OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_METADATA):
            window = min(room, 16 << 20, max(length, 1 << 16))
            f.seek(pos + 9)
            stream = ReadDataStream(io.BytesIO(f.read(window)))
            try:
                _RECORD_READERS[op](stream)
            except (McapError, struct.error, UnicodeDecodeError, ValueError, EOFError):
                return None
            own = int(stream.count)
        else:
            return None
        own = int(own)
        if own == length or own > room:
            return None
        if own == room:
            return own
        if own + 9 > room:
            return None
        f.seek(pos + 9 + own)
        nop, nlen = RECORD_HEAD.unpack(f.read(9))
        plausible = (nop in _KNOWN_OPS or nop >= 0x80) and nlen <= _MAX_RECORD
        return own if plausible else None

    @staticmethod
    def _cut_by_the_end(f: BinaryIO, pos: int, op: int, length: int, size: int) -> bool:
        """True if the record at ``pos`` looks like a complete record cut by the end of the
        file (a crash mid-write), not like damage."""
        if op not in _KNOWN_OPS or length > _MAX_RECORD or pos + 9 + length <= size:
            return False
        if op != OP_CHUNK:
            return True
        room = size - pos - 9
        if room < 32:
            return True
        f.seek(pos + 9)
        t0, t1, usize, _, n = CHUNK_FIXED.unpack(f.read(CHUNK_FIXED.size))
        if n > 8 or t0 > t1 or usize > _MAX_RECORD:
            return False
        if room < 40 + n:
            return True
        rest = f.read(n + 8)
        if bytes(rest[:n]).decode("latin-1") not in _COMPRESSIONS:
            return False
        (records_len,) = struct.unpack_from("<Q", rest, n)
        return bool(int(records_len) == length - 40 - n)

    def _skip(self, pos: int, nxt: int, why: str) -> None:
        self.resyncs += 1
        self.skipped_bytes += max(nxt - pos, 0)
        how = "the chunk index" if self.used_chunk_index else "a scan"
        self._error(f"{why}; resynchronised at byte {nxt} ({how}, {nxt - pos} bytes skipped)")

    def _read_summary(self, f: BinaryIO, size: int) -> tuple[list[int], int] | None:
        """The chunk starts and the summary start of a closed file whose footer and summary
        are intact (schemas and channels of the summary are defined now); else ``None``."""
        if size < 8 + _FOOTER_LEN:
            return None
        footer_pos = size - _FOOTER_LEN
        f.seek(footer_pos)
        tail = f.read(_FOOTER_LEN)
        if tail[-8:] != MAGIC or tail[0] != OP_FOOTER or RECORD_HEAD.unpack_from(tail)[1] != 20:
            return None
        summary_start, _, summary_crc = struct.unpack_from("<QQI", tail, 9)
        if summary_start == 0 or not 8 <= summary_start <= footer_pos:
            return None
        if footer_pos - summary_start > 64 * _SCAN_BLOCK:
            return None  # not our recorder's summary: read in file order only
        f.seek(summary_start)
        summary = f.read(footer_pos - summary_start)
        if summary_crc != 0 and zlib.crc32(tail[:25], zlib.crc32(summary)) != summary_crc:
            self._error("the summary fails its CRC: not used")
            return None
        starts: list[int] = []
        p = 0
        try:
            while p + 9 <= len(summary):
                op, length = RECORD_HEAD.unpack_from(summary, p)
                body = summary[p + 9 : p + 9 + length]
                if len(body) < length:
                    return None
                stream = ReadDataStream(io.BytesIO(body))
                if op == OP_SCHEMA:
                    sch = Schema.read(stream)
                    self.schemas.setdefault(sch.id, sch)
                elif op == OP_CHANNEL:
                    ch = Channel.read(stream)
                    self.channels.setdefault(ch.id, ch)
                elif op == OP_CHUNK_INDEX:
                    starts.append(ChunkIndex.read(stream).chunk_start_offset)
                p += 9 + length
        except (McapError, struct.error, UnicodeDecodeError, ValueError):
            return None
        self._refresh()
        return sorted(s for s in starts if 8 <= s < summary_start), summary_start

    def _resync(
        self, f: BinaryIO, pos: int, size: int, index: tuple[list[int], int] | None
    ) -> int | None:
        """Where the next valid record after ``pos`` starts (``None``: nothing valid)."""
        if index is not None:
            starts, summary_start = index
            self.used_chunk_index = True
            i = bisect.bisect_right(starts, pos)
            if i < len(starts):
                return starts[i]
            return summary_start if summary_start > pos else None
        return self._scan(f, pos + 1, size)

    def _scan(self, f: BinaryIO, start: int, size: int) -> int | None:
        """The first offset >= ``start`` where a record checks out (see the module docstring)."""
        pos = start
        while pos + 9 <= size:
            f.seek(pos)
            block = f.read(_SCAN_BLOCK + 8)
            for hit in _CANDIDATE.finditer(block, 0, min(_SCAN_BLOCK, len(block) - 8)):
                i = hit.start()
                op, length = RECORD_HEAD.unpack_from(block, i)
                p = pos + i
                fits = length <= _MAX_RECORD and p + 9 + length <= size
                if fits and self._plausible(f, p, op, length, size):
                    return p
            pos += _SCAN_BLOCK
        return None

    def _plausible(self, f: BinaryIO, p: int, op: int, length: int, size: int) -> bool:
        end = p + 9 + length
        if op == OP_FOOTER:
            f.seek(end)
            return length == 20 and f.read(8) == MAGIC
        if op == OP_CHUNK:
            if length < 40:
                return False
            f.seek(p + 9)
            t0, t1, usize, _, n = CHUNK_FIXED.unpack(f.read(CHUNK_FIXED.size))
            if n > 8 or t0 > t1 or usize > _MAX_RECORD:
                return False
            f.seek(p + 9 + CHUNK_FIXED.size)
            rest = f.read(n + 8)
            if len(rest) < n + 8 or bytes(rest[:n]).decode("latin-1") not in _COMPRESSIONS:
                return False
            (records_len,) = struct.unpack_from("<Q", rest, n)
            return bool(int(records_len) == length - 40 - n)
        if op == OP_DATA_END and length != 4:
            return False
        if length > _SCAN_BLOCK:
            return False
        f.seek(p + 9)
        body = f.read(length)
        try:
            stream = ReadDataStream(io.BytesIO(body))
            if op == OP_METADATA:
                Metadata.read(stream)
            elif op == OP_SCHEMA:
                Schema.read(stream)
            elif op == OP_CHANNEL:
                Channel.read(stream)
        except (McapError, struct.error, UnicodeDecodeError, ValueError, EOFError):
            return False
        if end == size:
            return True
        f.seek(end)
        head = f.read(9)
        if len(head) < 9:
            return False
        nop, nlen = RECORD_HEAD.unpack(head)
        return bool((nop in _KNOWN_OPS or nop >= 0x80) and nlen <= _MAX_RECORD)

    def _top_record(
        self, op: int, body: bytes, wanted: Collection[str] | None, offset: int
    ) -> Iterator[RecordedMessage]:
        if op == OP_CHUNK:
            self.chunks += 1
            if wanted is not None and not wanted:
                return  # metadata only: no need to decompress
            data = self._chunk_records(body, offset)
            if data is not None:
                yield from self._inner(data, offset)
        elif op == OP_MESSAGE:
            m = self._message(body)
            if m is not None:
                yield m
        elif op == OP_CHANNEL:
            ch = Channel.read(ReadDataStream(io.BytesIO(body)))
            if ch.id not in self.channels:
                self.channels[ch.id] = ch
                self._refresh()
        elif op == OP_SCHEMA:
            sch = Schema.read(ReadDataStream(io.BytesIO(body)))
            if sch.id not in self.schemas:
                self.schemas[sch.id] = sch
                self._refresh()
        elif op == OP_METADATA:
            md = Metadata.read(ReadDataStream(io.BytesIO(body)))
            self.metadata[md.name] = dict(md.metadata)
        elif op == OP_HEADER:
            self.header = Header.read(ReadDataStream(io.BytesIO(body)))
        # Footer, DataEnd, indexes, statistics, attachments: nothing to return.

    def scan(self) -> int:
        """Read the whole file (filling the attributes); returns the message count."""
        return sum(1 for _ in self.messages())


def read_topic(path: str | os.PathLike[str], topic: str) -> Iterator[tuple[int, Any]]:
    """``(log_time_ns, decoded message)`` of one topic, in file order; tolerates truncation.

    Messages that fail to decode are skipped, each logged at DEBUG, their count once at the
    end (WARNING).
    """
    mf = McapFile(path)
    for m in mf.messages([topic]):
        try:
            yield m.log_time_ns, mf.decode(m)
        except DecodeError as exc:
            _logger.debug("%s: %s", path, exc)
    _warn_undecodable(mf)


def _warn_undecodable(mf: McapFile) -> None:
    if mf.decode_errors:
        _logger.warning(
            "%s: messages that failed to decode, skipped: %s", mf.path, mf.decode_errors
        )


def read_can_frames(path: str | os.PathLike[str]) -> Iterator[RawCanFrame]:
    """Every ``/uwb/can`` frame of a recording, in file order (works on ``.part`` files)."""
    mf = McapFile(path)
    for m in mf.messages([TOPIC_CAN]):
        try:
            yield decode_can(m.data, m.log_time_ns)
        except DecodeError as exc:
            mf.decode_errors[m.topic] = mf.decode_errors.get(m.topic, 0) + 1
            _logger.debug("%s: %s", path, exc)
    _warn_undecodable(mf)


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
    skipped_bytes: int = 0  # bytes skipped inside the file to resynchronise (damage)
    kept: Path | None = None  # the damaged original, kept beside the output (``NAME.mcap.damaged``)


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

    Every intact chunk is kept (the reader resynchronises after damage), with schemas, channels
    and metadata; a ``recovery`` metadata record says what happened and what was lost. The
    ``.part`` is removed once the new file is on disk when only its cut tail was lost (a crash
    mid-write); when chunks inside it were damaged it is kept, renamed ``NAME.mcap.damaged``
    (not recovered again at the next start). A file that is not MCAP at all is renamed
    ``NAME.mcap.unrecoverable`` (kept for a human); an empty one (0 bytes, or no more than the
    magic) is removed.
    """
    src = Path(part)
    size = src.stat().st_size
    if size <= len(MAGIC) and MAGIC.startswith(src.read_bytes()):
        src.unlink()
        _logger.info("%s: nothing recorded before the crash; removed", src)
        return RecoveryResult(source=src, output=None, messages=0, bad_chunks=0, lost_bytes=size)
    mf = McapFile(src)
    out = _final_name(src)
    tmp = out.with_name(out.name + ".recovering")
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
                    "skipped_bytes": str(mf.skipped_bytes),
                    "damaged_tail_bytes": str(mf.damaged_tail_bytes),
                    "resyncs": str(mf.resyncs),
                    "repaired_lengths": str(mf.repaired_lengths),
                    "errors": "; ".join(mf.errors[:20]),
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
        if mf.bad_chunks or mf.skipped_bytes or mf.damaged_tail_bytes:  # keep it for a human
            bad = src.with_name(src.name.removesuffix(".part") + ".unrecoverable")
            src.replace(bad)
            _logger.warning("%s: nothing readable (damaged); kept as %s", src, bad.name)
            return RecoveryResult(
                source=src,
                output=None,
                messages=0,
                bad_chunks=mf.bad_chunks,
                lost_bytes=size,
                skipped_bytes=mf.skipped_bytes,
                kept=bad,
            )
        src.unlink()
        _logger.info("%s: nothing recorded before the crash; removed", src)
        return RecoveryResult(source=src, output=None, messages=0, bad_chunks=0, lost_bytes=size)
    tmp.replace(out)
    kept: Path | None = None
    if mf.bad_chunks or mf.skipped_bytes or mf.damaged_tail_bytes:
        kept = src.with_name(src.name.removesuffix(".part") + ".damaged")
        src.replace(kept)
    else:
        src.unlink()
    lost = size - mf.valid_bytes
    _logger.warning(
        "recovered %s -> %s: %d messages, %d bad chunks, %d bytes skipped inside, "
        "%d bytes lost at the end%s",
        src,
        out.name,
        count,
        mf.bad_chunks,
        mf.skipped_bytes,
        lost,
        f"; the damaged original is kept as {kept.name}" if kept is not None else "",
    )
    return RecoveryResult(
        source=src,
        output=out,
        messages=count,
        bad_chunks=mf.bad_chunks,
        lost_bytes=lost,
        skipped_bytes=mf.skipped_bytes,
        kept=kept,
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
