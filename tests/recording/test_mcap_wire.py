"""The one chunk walker of ``io/mcap_wire.py`` and its two users (the writer's message index,
the reader's scan) against a plain Python walk of the same bytes, on any sequence of records
and any cut; and the wire constants against the mcap library's."""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
from hypothesis import given
from hypothesis import strategies as st
from mcap.opcode import Opcode

from uwb_companion.io import mcap_wire as mw

_records = st.lists(
    st.one_of(
        st.tuples(
            st.just(mw.OP_MESSAGE),
            st.integers(0, 40),  # channel id (small: the writer's index is per channel)
            st.integers(0, 2**32 - 1),
            st.integers(0, 2**64 - 1),
            st.integers(0, 2**64 - 1),
            st.binary(max_size=12),
        ),
        st.tuples(
            st.sampled_from([mw.OP_CHANNEL, mw.OP_SCHEMA, mw.OP_MESSAGE_INDEX, 0x80]),
            st.binary(max_size=12),
        ),
    ),
    max_size=12,
)


def _build(records: list[tuple[Any, ...]]) -> bytes:
    out = b""
    for r in records:
        if r[0] == mw.OP_MESSAGE:
            _, cid, seq, log_t, pub_t, payload = r
            out += mw.message_record(cid, seq, log_t, pub_t, payload)
        else:
            op, body = r
            out += mw.RECORD_HEAD.pack(op, len(body)) + body
    return out


def _python_walk(buf: bytes) -> tuple[list[int], bool]:
    offsets: list[int] = []
    pos = 0
    while pos + 9 <= len(buf):
        op, length = mw.RECORD_HEAD.unpack_from(buf, pos)
        if length > len(buf) - pos - 9 or (op == mw.OP_MESSAGE and length < mw.MESSAGE_BODY):
            return offsets, False
        offsets.append(pos)
        pos += 9 + length
    return offsets, True


@given(_records, st.integers(0, 400))
def test_the_walker_and_its_users_agree_with_a_python_walk(
    records: list[tuple[Any, ...]], cut: int
) -> None:
    buf = _build(records)
    buf = buf[: min(cut, len(buf))] if cut < 400 else buf
    arr = np.frombuffer(buf, dtype=np.uint8)
    want_offsets, want_complete = _python_walk(buf)
    offsets, complete = mw.walk_chunk(arr)
    assert offsets.tolist() == want_offsets
    assert complete == want_complete

    messages = []
    others = []
    for p in want_offsets:
        op, length = mw.RECORD_HEAD.unpack_from(buf, p)
        if op == mw.OP_MESSAGE:
            cid, seq, log_t, pub_t = mw.MESSAGE_FIELDS.unpack_from(buf, p + 9)
            messages.append((p, length, cid, seq, log_t, pub_t))
        else:
            others.append((op, p, length))
    wanted = np.zeros(65536, dtype=np.bool_)
    wanted[::2] = True  # even channels only
    got_others, got_msgs, got_times, got_complete = mw.scan_chunk(arr, wanted)
    assert got_complete == want_complete
    assert [tuple(r) for r in got_others.tolist()] == others
    even = [m for m in messages if m[2] % 2 == 0]
    assert [tuple(r) for r in got_msgs.tolist()] == [m[:4] for m in even]
    assert [tuple(r) for r in got_times.tolist()] == [m[4:] for m in even]

    channels, counts, entries, start, end = mw.chunk_index(np.frombuffer(bytearray(buf), np.uint8))
    by_channel: dict[int, list[tuple[int, int]]] = {}
    for p, _, cid, _, log_t, _ in messages:
        by_channel.setdefault(cid, []).append((log_t, p))
    assert channels.tolist() == sorted(by_channel)
    assert counts.tolist() == [len(by_channel[c]) for c in sorted(by_channel)]
    assert [tuple(e) for e in entries.tolist()] == [
        e for c in sorted(by_channel) for e in by_channel[c]
    ]
    times = [m[4] for m in messages]
    assert (int(start), int(end)) == ((min(times), max(times)) if times else (0, 0))


def test_a_length_no_int64_holds_stops_the_walk() -> None:
    buf = mw.message_record(1, 0, 5, 5, b"x") + struct.pack("<BQ", mw.OP_MESSAGE, 2**64 - 9)
    offsets, complete = mw.walk_chunk(np.frombuffer(buf, dtype=np.uint8))
    assert offsets.tolist() == [0]
    assert not complete


def test_the_opcodes_are_the_mcap_libraries() -> None:
    for name in (
        "HEADER",
        "FOOTER",
        "SCHEMA",
        "CHANNEL",
        "MESSAGE",
        "CHUNK",
        "MESSAGE_INDEX",
        "CHUNK_INDEX",
        "ATTACHMENT",
        "ATTACHMENT_INDEX",
        "STATISTICS",
        "METADATA",
        "METADATA_INDEX",
        "SUMMARY_OFFSET",
        "DATA_END",
    ):
        assert getattr(mw, f"OP_{name}") == int(getattr(Opcode, name)), name
    assert mw.MESSAGE_HEAD.size == mw.RECORD_HEAD.size + mw.MESSAGE_BODY
