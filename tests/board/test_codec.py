"""Protocol v1 codec: round trips, known-answer vectors, and only DecodeError on bad bytes."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.board.strategies import arrival_sets
from uwb_companion.board import codec
from uwb_companion.errors import DecodeError
from uwb_companion.model import ArrivalSet, BoardInfo, BoardStatus


def _same_powers(a: tuple[float, ...] | None, b: tuple[float, ...], mask: int) -> bool:
    for i in range(8):
        want = a[i] if (a is not None and mask >> i & 1) else math.nan
        if not (math.isnan(want) and math.isnan(b[i])) and want != b[i]:
            return False
    return True


@given(arrival_sets())
def test_fd_round_trip(s: ArrivalSet) -> None:
    data = codec.encode_arrival_fd(s)
    assert len(data) == 64
    assert data[61:] == b"\0\0\0"
    d = codec.decode_arrival_fd(data)
    assert (d.emitter_id, d.seq, d.rx_mask, d.board_seq) == (
        s.emitter_id,
        s.seq,
        s.rx_mask,
        s.board_seq,
    )
    assert d.ticks == s.ticks
    assert _same_powers(s.rx_power_dbm, d.rx_power_dbm, s.rx_mask)
    assert _same_powers(s.fp_power_dbm, d.fp_power_dbm, s.rx_mask)


@given(arrival_sets(near_wrap=True))
def test_classic_round_trip_straddling_wrap(s: ArrivalSet) -> None:
    frames = codec.encode_arrival_classic(s)
    assert frames[0][0] == codec.ARRIVAL_HEAD_OFFSET
    head = codec.decode_arrival_head(frames[0][1])
    ref = (s.rx_mask & -s.rx_mask).bit_length() - 1
    assert head.ts_ref_ticks == s.ticks[ref]
    deltas: list[int] = []
    for k, (off, data) in enumerate(frames[1:]):
        assert off == codec.ARRIVAL_DELTA_OFFSETS[k]
        d = codec.decode_arrival_delta(data, k)
        assert d.seq == s.seq
        assert d.rx_mask == s.rx_mask  # every delta fits (spread < 32767)
        deltas += d.deltas_ticks
    assert len(frames) - 1 == codec.classic_parts_needed(s.rx_mask)
    others = [i for i in range(8) if s.rx_mask >> i & 1][1:]
    for j, i in enumerate(others):
        assert (head.ts_ref_ticks + deltas[j]) % (1 << 40) == s.ticks[i]
    assert all(x == 0 for x in deltas[len(others) :])


def test_classic_leaves_out_receivers_whose_delta_does_not_fit() -> None:
    s = ArrivalSet(
        emitter_id=1,
        seq=2,
        host_time_ns=0,
        rx_mask=0b111,
        ticks=(1000, 1000 + 40_000, 1000 - 5, 0, 0, 0, 0, 0),
    )
    frames = codec.encode_arrival_classic(s)
    d = codec.decode_arrival_delta(frames[1][1], 0)
    assert d.rx_mask == 0b101
    assert d.deltas_ticks == (-5, 0, 0)


def test_known_answer_vectors() -> None:
    """Bytes written by hand from the spec tables (little-endian, u40 = 5 bytes)."""
    s = ArrivalSet(
        emitter_id=0x1234,
        seq=0x56,
        host_time_ns=0,
        rx_mask=0b0000_0101,
        ticks=(0x01_0203_0405, 0, 0xFF_FFFF_FFFF, 0, 0, 0, 0, 0),
        rx_power_dbm=(-80.0, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan, math.nan),
        fp_power_dbm=(-90.0,) + (math.nan,) * 7,
        board_seq=0xAB,
    )
    fd = codec.encode_arrival_fd(s)
    expected = bytearray(64)
    expected[0:4] = bytes([0x34, 0x12, 0x56, 0x05])
    expected[4:11] = bytes([0x05, 0x04, 0x03, 0x02, 0x01, 0xB0, 0xA6])  # -80, -90 as i8
    expected[18:25] = bytes([0xFF] * 5 + [0x80, 0x80])  # slot 2, powers unknown
    expected[60] = 0xAB
    assert fd == bytes(expected)
    classic = codec.encode_arrival_classic(s)
    assert classic == [
        (0x01, bytes([0x34, 0x12, 0x56, 0x05, 0x04, 0x03, 0x02, 0x01])),
        # delta = 0xFF_FFFF_FFFF - 0x01_0203_0405 does not fit an i16: receiver 2 left out
        (0x02, bytes([0x56, 0x01, 0, 0, 0, 0, 0, 0])),
    ]
    st_ = BoardStatus(
        host_time_ns=0,
        board_time_ticks=0x0A_0B0C_0D0E,
        rx_healthy=0x1F,
        flags=0x05,
        temperature_c=-3,
    )
    assert codec.encode_board_status(st_) == bytes([0x0E, 0x0D, 0x0C, 0x0B, 0x0A, 0x1F, 0x05, 0xFD])
    info = BoardInfo(
        host_time_ns=0, protocol_version=1, receiver_count=5, firmware=(1, 2, 3), own_id=0xBEEF
    )
    assert codec.encode_board_info(info) == bytes([1, 5, 1, 2, 3, 0xEF, 0xBE, 0])
    bc = codec.BeaconConfig(interval_ms=100, own_id=0x0102, tx_power=33)
    assert codec.encode_beacon_config(bc) == bytes([100, 0, 0x02, 0x01, 33, 0, 0, 0])
    assert codec.decode_board_status(codec.encode_board_status(st_), 7) == BoardStatus(
        host_time_ns=7,
        board_time_ticks=0x0A_0B0C_0D0E,
        rx_healthy=0x1F,
        flags=0x05,
        temperature_c=-3,
    )
    assert codec.decode_board_info(codec.encode_board_info(info), 0) == info
    assert codec.decode_beacon_config(codec.encode_beacon_config(bc)) == bc


@given(st.binary(max_size=80), st.integers(-2, 4))
def test_decoders_raise_only_decode_error(data: bytes, part: int) -> None:
    decoders = [
        codec.decode_arrival_fd,
        codec.decode_arrival_head,
        lambda b: codec.decode_arrival_delta(b, part),
        lambda b: codec.decode_board_status(b, 0),
        lambda b: codec.decode_board_info(b, 0),
        codec.decode_beacon_config,
    ]
    for dec in decoders:
        try:
            dec(data)
        except DecodeError:
            continue


def test_decode_error_message_names_frame_and_length() -> None:
    with pytest.raises(DecodeError, match=r"ARRIVAL_HEAD \[000102\]: payload length 3, expected 8"):
        codec.decode_arrival_head(b"\0\1\2")


def test_encoders_reject_caller_bugs() -> None:
    s = ArrivalSet(emitter_id=1, seq=1, host_time_ns=0, rx_mask=0, ticks=(0,) * 8)
    with pytest.raises(ValueError, match="rx_mask 0"):
        codec.encode_arrival_fd(s)
    s2 = ArrivalSet(emitter_id=1, seq=1, host_time_ns=0, rx_mask=1, ticks=(1 << 40,) + (0,) * 7)
    with pytest.raises(ValueError, match="u40"):
        codec.encode_arrival_classic(s2)
    with pytest.raises(ValueError, match="tx_power"):
        codec.BeaconConfig(interval_ms=1, own_id=1, tx_power=34)
    with pytest.raises(ValueError, match="at most 3"):
        codec.encode_arrival_delta(0, 1, [1, 2, 3, 4])


@pytest.mark.parametrize(
    ("mask", "parts"), [(0b1, 1), (0b11, 1), (0b1111, 1), (0b11111, 2), (0x7F, 2), (0xFF, 3)]
)
def test_parts_needed(mask: int, parts: int) -> None:
    assert codec.classic_parts_needed(mask) == parts


@given(st.lists(st.binary(min_size=64, max_size=64), max_size=40))
def test_fd_batch_decode_equals_one_by_one(payloads: list[bytes]) -> None:
    cols = codec.unpack_arrival_fd_many(payloads)
    rows = [codec.unpack_arrival_fd(p) for p in payloads]
    # repr: the NaN of an unknown power compares unequal to itself
    assert repr([tuple(r) for r in zip(*cols, strict=True)]) == repr(rows)
    assert all(len(col) == len(payloads) for col in cols)
    for r in zip(*cols, strict=True):
        assert all(type(t) is int for t in r[3])
        assert all(type(p) is float for p in r[4] + r[5])


@pytest.mark.parametrize("n", [1, 7, 8, 30])
def test_fd_batch_decode_rejects_a_wrong_length(n: int) -> None:
    payloads = [bytes(64)] * n
    for bad in (bytes(63), bytes(65)):
        with pytest.raises(DecodeError, match=r"ARRIVAL_FD.*length"):
            codec.unpack_arrival_fd_many([*payloads[:-1], bad])
    # lengths that add up to n * 64 are still caught
    if n >= 2:
        with pytest.raises(DecodeError, match="length 63"):
            codec.unpack_arrival_fd_many([bytes(63), bytes(65), *payloads[2:]])
