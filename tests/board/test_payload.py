"""Protocol 2: payload frames (ARRIVAL_PAYLOAD, BEACON_PAYLOAD) and the neighbour state (format 1).

Round trips, known-answer vectors from the spec's tables, and only DecodeError on any bytes."""

from __future__ import annotations

import contextlib
import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from uwb_companion.board import codec
from uwb_companion.board.payload import (
    NEIGHBOUR_STATE_LENGTH,
    decode_neighbour_state,
    decode_neighbour_states,
    encode_neighbour_state,
)
from uwb_companion.errors import DecodeError
from uwb_companion.model import NeighbourState, NeighbourStateFlag, NeighbourStates

# ---------------------------------------------------------------------------- neighbour state

finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
any_float = st.floats(width=64)


@st.composite
def states(draw: st.DrawFn, *, wire: bool = False) -> NeighbourState:
    """Any state; ``wire``: values inside the wire's range (so the round trip is exact up to
    the resolution)."""
    if wire:
        alt = draw(st.floats(-2_000_000.0, 2_000_000.0))
        vel = draw(st.tuples(*[st.floats(-327.0, 327.0)] * 3))
        hdg = draw(st.floats(-100.0, 100.0))
    else:
        alt = draw(any_float)
        vel = draw(st.tuples(any_float, any_float, any_float))
        hdg = draw(any_float)
    return NeighbourState(
        flags=draw(st.integers(0, 0xFF)),
        altitude_m=alt,
        velocity_ned_m_s=vel,
        heading_rad=hdg,
        age_ms=draw(st.integers(0, 0xFFFF)),
    )


@given(states(wire=True))
def test_state_round_trip_within_resolution(s: NeighbourState) -> None:
    data = encode_neighbour_state(s)
    assert len(data) == NEIGHBOUR_STATE_LENGTH
    d = decode_neighbour_state(data)
    assert d.flags == s.flags
    assert d.age_ms == s.age_ms
    assert abs(d.altitude_m - s.altitude_m) <= 0.0005 + 1e-9
    for a, b in zip(d.velocity_ned_m_s, s.velocity_ned_m_s, strict=True):
        assert abs(a - b) <= 0.005 + 1e-9
    assert 0.0 <= d.heading_rad < 2 * math.pi
    # the heading is the same direction, to 0.005° (a wrap near 0 / 2π counts as close)
    diff = math.remainder(d.heading_rad - s.heading_rad, 2 * math.pi)
    assert abs(diff) <= math.radians(0.005) + 1e-9
    # encoding the decoded state gives the same bytes (the wire values are fixed points)
    assert encode_neighbour_state(d) == data


@given(states())
def test_any_state_encodes_and_decodes(s: NeighbourState) -> None:
    data = encode_neighbour_state(s)
    d = decode_neighbour_state(data)
    # non-finite fields go out as 0 with their valid bit cleared; the others saturate
    if not math.isfinite(s.altitude_m):
        assert d.altitude_m == 0.0
        assert not d.altitude_valid
    else:
        assert abs(d.altitude_m) <= 2**31 / 1000
    if not all(math.isfinite(v) for v in s.velocity_ned_m_s):
        assert d.velocity_ned_m_s == (0.0, 0.0, 0.0)
        assert not d.velocity_valid
    else:
        assert all(abs(v) <= 327.68 for v in d.velocity_ned_m_s)
    if not math.isfinite(s.heading_rad):
        assert not d.heading_valid
    assert d.flags & ~0x07 == s.flags & ~0x07  # landed and the spare bits pass unchanged
    assert 0.0 <= d.heading_rad < 2 * math.pi


def test_state_known_answer_vector() -> None:
    s = NeighbourState(
        flags=NeighbourStateFlag.ALTITUDE_VALID | NeighbourStateFlag.VELOCITY_VALID,
        altitude_m=-12.3456,
        velocity_ned_m_s=(1.234, -0.006, 400.0),
        heading_rad=-math.radians(90.0),
        age_ms=65535,
    )
    data = encode_neighbour_state(s)
    # format 1, flags 0x03, -12346 mm, (123, -1, 32767 saturated)
    # cm/s, 27000 cdeg (-90° = 270°), 65535 ms
    assert data == bytes.fromhex("0103" + "c6cfffff" + "7b00" + "ffff" + "ff7f" + "7869" + "ffff")
    d = decode_neighbour_state(data)
    assert d.altitude_m == -12.346
    assert d.velocity_ned_m_s == (1.23, -0.01, 327.67)
    assert d.heading_rad == pytest.approx(math.radians(270.0))
    # 359.996° rounds to 0, not to 36000
    near = encode_neighbour_state(
        NeighbourState(
            flags=4, altitude_m=0.0, velocity_ned_m_s=(0, 0, 0), heading_rad=math.radians(359.996),
            age_ms=0,
        )
    )  # fmt: skip
    assert near[12:14] == b"\0\0"


def test_state_decode_errors() -> None:
    good = encode_neighbour_state(
        NeighbourState(flags=0, altitude_m=1.0, velocity_ned_m_s=(0, 0, 0), heading_rad=0.0,
                       age_ms=5)
    )  # fmt: skip
    with pytest.raises(DecodeError, match="15 bytes"):
        decode_neighbour_state(good[:15])
    with pytest.raises(DecodeError, match="format 2"):
        decode_neighbour_state(b"\x02" + good[1:])
    with pytest.raises(DecodeError, match="heading 36000"):
        decode_neighbour_state(good[:12] + (36000).to_bytes(2, "little") + good[14:])
    # classic padding after the 16 bytes is ignored
    assert decode_neighbour_state(good + b"\0\0") == decode_neighbour_state(good)


@given(st.binary(max_size=64))
def test_state_decode_raises_only_decode_error(data: bytes) -> None:
    try:
        s = decode_neighbour_state(data)
    except DecodeError:
        return
    assert len(data) >= 16
    assert data[0] == 1
    assert 0.0 <= s.heading_rad < 2 * math.pi


# ---------------------------------------------------------------------------- payload frames


# a batch: mostly valid payloads (format 1, any heading, classic padding), some odd ones
_batch_payloads = st.lists(
    st.one_of(
        st.none(),
        st.binary(max_size=20),
        st.builds(lambda b, pad: b"\x01" + b + pad, st.binary(min_size=15, max_size=15),
                  st.sampled_from((b"", b"\x00\x00"))),
        states(wire=True).map(encode_neighbour_state),
    ),
    max_size=12,
)  # fmt: skip


@given(_batch_payloads)
def test_batch_decode_is_the_per_payload_decode(payloads: list[bytes | None]) -> None:
    """decode_neighbour_states: row i is decode_neighbour_state(payloads[i]) exactly (floats
    bit for bit) where that decodes; the others absent and counted as the pipeline counts."""
    got = decode_neighbour_states(payloads)
    carried = [p for p in payloads if p is not None]
    assert got.payloads == len(carried)
    unknown = [p for p in carried if not p or p[0] != 1]
    assert got.unknown_format == len(unknown)
    if not carried:
        assert got.states is None
        return
    assert got.states is not None
    assert len(got.states) == len(payloads)
    invalid = 0
    for i, p in enumerate(payloads):
        want = None
        if p is not None and p and p[0] == 1:
            try:
                want = decode_neighbour_state(p)
            except DecodeError:
                invalid += 1
        assert got.states.row(i) == want
    assert got.invalid == invalid


@given(
    st.lists(
        st.builds(lambda b: b"\x01" + b, st.binary(min_size=15, max_size=15))
        | states(wire=True).map(encode_neighbour_state),
        min_size=1,
        max_size=40,
    ),
    st.sampled_from([None, b"", b"\x02" + bytes(15), b"\x01" + bytes(14), b"\x01" + bytes(17)]),
    st.integers(0, 40),
)
def test_a_batch_of_fd_states_gives_the_rows_columns(
    payloads: list[bytes], odd: bytes | None, where: int
) -> None:
    """The batch of 16-byte format-1 payloads (the FD stream: a shorter path) and the same
    batch with one odd payload: the columns of the per-payload decode, dtypes and bits."""
    for batch in (payloads, [*payloads[:where], odd, *payloads[where:]]):
        got = decode_neighbour_states(batch)
        rows: list[NeighbourState | None] = []
        for p in batch:
            try:
                rows.append(None if p is None else decode_neighbour_state(p))
            except DecodeError:
                rows.append(None)
        want = NeighbourStates.from_rows(rows)
        assert got.states is not None
        for name in ("present", "flags", "altitude_m", "velocity_ned_m_s", "heading_rad", "age_ms"):
            a, b = getattr(got.states, name), getattr(want, name)
            assert a.dtype == b.dtype
            assert a.shape == b.shape
            assert a.tobytes() == b.tobytes()
        assert got.payloads == sum(p is not None for p in batch)


@given(st.integers(0, 0xFFFF), st.integers(0, 255), st.binary(max_size=60))
def test_arrival_payload_fd_round_trip(emitter_id: int, seq: int, payload: bytes) -> None:
    ((off, data),) = codec.encode_arrival_payload(emitter_id, seq, payload, fd=True)
    assert off == codec.ARRIVAL_PAYLOAD_OFFSET
    assert len(data) == codec.fd_length(4 + len(payload))
    d = codec.decode_arrival_payload_fd(data)
    assert (d.emitter_id, d.seq, d.payload) == (emitter_id, seq, payload)


@given(st.integers(0, 255), st.binary(min_size=1, max_size=24))
def test_arrival_payload_segments_round_trip(seq: int, payload: bytes) -> None:
    frames = codec.encode_arrival_payload(0x42, seq, payload, fd=False)
    assert len(frames) == -(-len(payload) // 6)
    chunks = []
    for k, (off, data) in enumerate(frames):
        assert off == codec.ARRIVAL_PAYLOAD_OFFSET
        seg = codec.decode_arrival_payload_segment(data)
        assert (seg.seq, seg.index, seg.count) == (seq, k, len(frames))
        chunks.append(seg.chunk)
    joined = b"".join(chunks)
    assert joined[: len(payload)] == payload
    assert joined[len(payload) :] == bytes(len(joined) - len(payload))


@given(st.binary(max_size=32))
def test_beacon_payload_round_trip(payload: bytes) -> None:
    ((off, data),) = codec.encode_beacon_payload(payload, fd=True)
    assert off == codec.BEACON_PAYLOAD_OFFSET
    assert codec.decode_beacon_payload_fd(data) == payload
    if not payload:
        return
    frames = codec.encode_beacon_payload(payload, fd=False)
    assert len(frames) == -(-len(payload) // 7)
    segs = [codec.decode_beacon_payload_segment(d) for _o, d in frames]
    assert [(s.index, s.count) for s in segs] == [(k, len(frames)) for k in range(len(frames))]
    assert b"".join(s.chunk for s in segs)[: len(payload)] == payload


def test_payload_known_answer_vectors() -> None:
    p = bytes(range(1, 17))
    # FD: emitter 0x1234, seq 7, length 16, 20 bytes (a valid DLC)
    assert codec.encode_arrival_payload_fd(0x1234, 7, p) == bytes.fromhex("34120710") + p
    # 13 bytes -> 17 -> padded to 20
    assert codec.encode_arrival_payload_fd(1, 2, p[:13]) == bytes.fromhex("0100020d") + p[
        :13
    ] + bytes(3)
    # classic: 3 segments "k of 3"
    assert codec.encode_arrival_payload_segments(7, p) == [
        bytes.fromhex("0703") + p[0:6],
        bytes.fromhex("0713") + p[6:12],
        bytes.fromhex("0723") + p[12:16] + b"\0\0",
    ]
    assert codec.encode_beacon_payload_fd(p) == b"\x10" + p + bytes(3)
    assert codec.encode_beacon_payload_segments(p) == [
        b"\x03" + p[0:7],
        b"\x13" + p[7:14],
        b"\x23" + p[14:16] + bytes(5),
    ]


def test_payload_encoders_reject_caller_bugs() -> None:
    with pytest.raises(ValueError, match="60"):
        codec.encode_arrival_payload_fd(1, 1, bytes(61))
    with pytest.raises(ValueError, match="1 to 24"):
        codec.encode_arrival_payload_segments(1, bytes(25))
    with pytest.raises(ValueError, match="1 to 24"):
        codec.encode_arrival_payload_segments(1, b"")
    with pytest.raises(ValueError, match="32"):
        codec.encode_beacon_payload_fd(bytes(33))
    with pytest.raises(ValueError, match="1 to 35"):
        codec.encode_beacon_payload_segments(bytes(36))
    with pytest.raises(ValueError, match="64"):
        codec.fd_length(65)


def test_payload_decode_errors() -> None:
    with pytest.raises(DecodeError, match="expected >= 4"):
        codec.decode_arrival_payload_fd(b"\1\2\3")
    with pytest.raises(DecodeError, match="beyond the frame"):
        codec.decode_arrival_payload_fd(bytes.fromhex("01000210") + bytes(8))
    with pytest.raises(DecodeError, match="segment 2 of 2"):
        codec.decode_arrival_payload_segment(bytes.fromhex("0122") + bytes(6))
    with pytest.raises(DecodeError, match="segment 0 of 5"):
        codec.decode_arrival_payload_segment(bytes.fromhex("0105") + bytes(6))
    with pytest.raises(DecodeError, match="length 7, expected 8"):
        codec.decode_beacon_payload_segment(bytes(7))
    with pytest.raises(DecodeError, match="beyond"):
        codec.decode_beacon_payload_fd(b"\x21" + bytes(47))


@given(st.binary(max_size=64))
def test_payload_decoders_raise_only_decode_error(data: bytes) -> None:
    for decode in (
        codec.decode_arrival_payload_fd,
        codec.decode_arrival_payload_segment,
        codec.decode_beacon_payload_fd,
        codec.decode_beacon_payload_segment,
    ):
        with contextlib.suppress(DecodeError):
            decode(data)
