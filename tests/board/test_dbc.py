"""The struct hot path against the reference DBC (cantools), on random frames.

``config/uwb_board.dbc`` describes every frame of protocols 1 and 2 (the payload frames in their
CAN FD layout; the classic segments are tested in test_codec.py); the simulator encodes with the
codec and the daemon decodes with it, so checking the codec against cantools in both directions
keeps all three equal to the spec.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cantools
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.board.strategies import arrival_sets
from uwb_companion.board import codec
from uwb_companion.model import ArrivalSet, BoardInfo, BoardStatus

DBC = Path(__file__).resolve().parents[2] / "config" / "uwb_board.dbc"
BASE = 0x300


@pytest.fixture(scope="module")
def db() -> Any:
    return cantools.database.load_file(str(DBC))


_db_cache: list[Any] = []


def _db() -> Any:
    if not _db_cache:
        _db_cache.append(cantools.database.load_file(str(DBC)))
    return _db_cache[0]


def _decode(name: str, data: bytes) -> dict[str, int]:
    msg = _db().get_message_by_name(name)
    out: dict[str, int] = msg.decode(data, decode_choices=False, scaling=False)
    return out


def _encode(name: str, values: dict[str, int]) -> bytes:
    msg = _db().get_message_by_name(name)
    out: bytes = msg.encode(values, scaling=False, strict=True)
    return out


def test_every_frame_is_described(db: Any) -> None:
    expected = {
        "ARRIVAL_FD": (BASE + 0x00, 64, True),
        "ARRIVAL_HEAD": (BASE + 0x01, 8, False),
        "ARRIVAL_DELTA0": (BASE + 0x02, 8, False),
        "ARRIVAL_DELTA1": (BASE + 0x03, 8, False),
        "ARRIVAL_DELTA2": (BASE + 0x04, 8, False),
        "ARRIVAL_PAYLOAD": (BASE + 0x05, 64, True),
        "BOARD_STATUS": (BASE + 0x10, 8, False),
        "BOARD_INFO": (BASE + 0x11, 8, False),
        "BEACON_CONFIG": (BASE + 0x20, 8, False),
        "BEACON_PAYLOAD": (BASE + 0x21, 48, True),
    }
    got = {m.name: (m.frame_id, m.length, m.is_fd) for m in db.messages}
    assert got == expected
    # the codec's frame table names the same frames at the same offsets
    assert {f.name: BASE + off for off, f in codec.FRAMES.items()} == {
        k: v[0] for k, v in expected.items()
    }
    for f in codec.FRAMES.values():
        if f.length is not None:
            assert f.length == expected[f.name][1]
        senders = db.get_message_by_name(f.name).senders
        assert senders == (["COMPANION"] if f.to_board else ["UWB_BOARD"])
    assert codec.MAX_OFFSET == 0x21
    assert all(not m.is_extended_frame for m in db.messages)
    assert codec.ARRIVAL_FD_OFFSET == 0x00
    assert codec.ARRIVAL_DELTA_OFFSETS == (0x02, 0x03, 0x04)
    assert (codec.BOARD_STATUS_OFFSET, codec.BOARD_INFO_OFFSET) == (0x10, 0x11)
    assert codec.BEACON_CONFIG_OFFSET == 0x20


def test_fd_marking_survives_dump_and_reload(db: Any, tmp_path: Path) -> None:
    out = tmp_path / "again.dbc"
    cantools.database.dump_file(db, str(out))
    again: Any = cantools.database.load_file(str(out))
    m = again.get_message_by_name("ARRIVAL_FD")
    assert (m.is_fd, m.length) == (True, 64)


def _fd_signals(s: ArrivalSet) -> dict[str, int]:
    v: dict[str, int] = {"emitter_id": s.emitter_id, "seq": s.seq, "rx_mask": s.rx_mask}
    for i in range(8):
        on = bool(s.rx_mask >> i & 1)
        rp = s.rx_power_dbm[i] if s.rx_power_dbm is not None else math.nan
        fp = s.fp_power_dbm[i] if s.fp_power_dbm is not None else math.nan
        v[f"rx_ts_{i}"] = s.ticks[i] if on else 0
        v[f"rx_power_{i}"] = (-128 if math.isnan(rp) else int(rp)) if on else 0
        v[f"fp_power_{i}"] = (-128 if math.isnan(fp) else int(fp)) if on else 0
    v["board_seq"] = s.board_seq or 0
    return v


@given(arrival_sets())
def test_arrival_fd_matches_dbc(s: ArrivalSet) -> None:
    ours = codec.encode_arrival_fd(s)
    assert ours == _encode("ARRIVAL_FD", _fd_signals(s))
    ref = _decode("ARRIVAL_FD", ours)
    d = codec.decode_arrival_fd(ours)
    assert (ref["emitter_id"], ref["seq"], ref["rx_mask"], ref["board_seq"]) == (
        d.emitter_id,
        d.seq,
        d.rx_mask,
        d.board_seq,
    )
    for i in range(8):
        if d.rx_mask >> i & 1:
            assert ref[f"rx_ts_{i}"] == d.ticks[i]


@given(st.binary(min_size=64, max_size=64))
def test_random_fd_payloads_decode_like_dbc(data: bytes) -> None:
    ref = _decode("ARRIVAL_FD", data)
    d = codec.decode_arrival_fd(data)
    assert (ref["emitter_id"], ref["seq"], ref["rx_mask"], ref["board_seq"]) == (
        d.emitter_id,
        d.seq,
        d.rx_mask,
        d.board_seq,
    )
    for i in range(8):
        if d.rx_mask >> i & 1:
            assert d.ticks[i] == ref[f"rx_ts_{i}"]
            for name, ours in (("rx_power", d.rx_power_dbm[i]), ("fp_power", d.fp_power_dbm[i])):
                raw = ref[f"{name}_{i}"]
                assert (math.isnan(ours) and raw == -128) or ours == raw
        else:
            assert d.ticks[i] == 0
            assert math.isnan(d.rx_power_dbm[i])


@given(st.binary(min_size=8, max_size=8), st.integers(0, 2))
def test_random_classic_payloads_decode_like_dbc(data: bytes, part: int) -> None:
    head = codec.decode_arrival_head(data)
    ref = _decode("ARRIVAL_HEAD", data)
    assert (head.emitter_id, head.seq, head.ts_ref_ticks) == (
        ref["emitter_id"],
        ref["seq"],
        ref["ts_ref"],
    )
    delta = codec.decode_arrival_delta(data, part)
    ref = _decode(f"ARRIVAL_DELTA{part}", data)
    assert (delta.seq, delta.rx_mask, delta.deltas_ticks) == (
        ref["seq"],
        ref["rx_mask"],
        (ref["delta_0"], ref["delta_1"], ref["delta_2"]),
    )
    status = codec.decode_board_status(data, 0)
    ref = _decode("BOARD_STATUS", data)
    assert status.board_time_ticks == ref["board_time"]
    assert status.rx_healthy == ref["rx_healthy"]
    assert status.temperature_c == ref["temperature"]
    assert (
        status.clock_locked,
        status.rx_overflow,
        status.first_after_boot,
        status.calibration_mode,
    ) == tuple(
        bool(ref[k])
        for k in ("clock_locked", "rx_overflow", "first_after_boot", "calibration_mode")
    )
    info = codec.decode_board_info(data, 0)
    ref = _decode("BOARD_INFO", data)
    assert (info.protocol_version, info.receiver_count, info.own_id) == (
        ref["protocol_version"],
        ref["receiver_count"],
        ref["own_id"],
    )
    assert info.firmware == (ref["firmware_major"], ref["firmware_minor"], ref["firmware_patch"])


@given(arrival_sets(near_wrap=True))
def test_classic_encoding_matches_dbc(s: ArrivalSet) -> None:
    frames = codec.encode_arrival_classic(s)
    head = _decode("ARRIVAL_HEAD", frames[0][1])
    assert (head["emitter_id"], head["seq"]) == (s.emitter_id, s.seq)
    for k, (off, data) in enumerate(frames[1:]):
        assert off - codec.ARRIVAL_DELTA_OFFSETS[0] == k
        ref = _decode(f"ARRIVAL_DELTA{k}", data)
        values = [ref["delta_0"], ref["delta_1"], ref["delta_2"]]
        assert data == _encode(
            f"ARRIVAL_DELTA{k}",
            {"seq": s.seq, "rx_mask": ref["rx_mask"]} | {f"delta_{j}": values[j] for j in range(3)},
        )


@given(
    st.integers(0, (1 << 40) - 1),
    st.integers(0, 255),
    st.integers(0, 255),
    st.integers(-128, 127),
)
def test_board_status_encoding_matches_dbc(t: int, healthy: int, flags: int, temp: int) -> None:
    s = BoardStatus(
        host_time_ns=0, board_time_ticks=t, rx_healthy=healthy, flags=flags, temperature_c=temp
    )
    ref = {
        "board_time": t,
        "rx_healthy": healthy,
        "clock_locked": flags & 1,
        "rx_overflow": flags >> 1 & 1,
        "first_after_boot": flags >> 2 & 1,
        "calibration_mode": flags >> 3 & 1,
        "flags_reserved": flags >> 4,
        "temperature": temp,
    }
    assert codec.encode_board_status(s) == _encode("BOARD_STATUS", ref)


@given(
    st.integers(0, 255),
    st.integers(0, 255),
    st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)),
    st.integers(0, 0xFFFF),
    st.integers(0, 0xFFFF),
    st.integers(0, 33),
)
def test_info_and_beacon_config_match_dbc(
    version: int, count: int, fw: tuple[int, int, int], own_id: int, interval: int, power: int
) -> None:
    info = BoardInfo(
        host_time_ns=0, protocol_version=version, receiver_count=count, firmware=fw, own_id=own_id
    )
    assert codec.encode_board_info(info) == _encode(
        "BOARD_INFO",
        {
            "protocol_version": version,
            "receiver_count": count,
            "firmware_major": fw[0],
            "firmware_minor": fw[1],
            "firmware_patch": fw[2],
            "own_id": own_id,
            "reserved": 0,
        },
    )
    bc = codec.BeaconConfig(interval_ms=interval, own_id=own_id, tx_power=power)
    data = codec.encode_beacon_config(bc)
    assert data == _encode(
        "BEACON_CONFIG",
        {"interval_ms": interval, "own_id": own_id, "tx_power": power, "reserved": 0},
    )
    assert codec.decode_beacon_config(data) == bc


def _padded(name: str, data: bytes) -> bytes:
    """``data`` zero-padded to the DBC message's length (the DBC has the longest layout)."""
    return data + bytes(_db().get_message_by_name(name).length - len(data))


@given(st.integers(0, 0xFFFF), st.integers(0, 255), st.binary(max_size=60))
def test_arrival_payload_fd_matches_dbc(emitter_id: int, seq: int, payload: bytes) -> None:
    ours = codec.encode_arrival_payload_fd(emitter_id, seq, payload)
    assert len(ours) in codec.FD_LENGTHS
    values = {"emitter_id": emitter_id, "seq": seq, "length": len(payload)}
    values |= {f"payload_{i}": payload[i] if i < len(payload) else 0 for i in range(60)}
    assert _padded("ARRIVAL_PAYLOAD", ours) == _encode("ARRIVAL_PAYLOAD", values)
    ref = _decode("ARRIVAL_PAYLOAD", _padded("ARRIVAL_PAYLOAD", ours))
    d = codec.decode_arrival_payload_fd(ours)
    assert (d.emitter_id, d.seq, len(d.payload)) == (ref["emitter_id"], ref["seq"], ref["length"])
    assert d.payload == bytes(ref[f"payload_{i}"] for i in range(ref["length"]))


@given(st.binary(max_size=32))
def test_beacon_payload_fd_matches_dbc(payload: bytes) -> None:
    ours = codec.encode_beacon_payload_fd(payload)
    assert len(ours) in codec.FD_LENGTHS
    values = {"length": len(payload)}
    values |= {f"payload_{i}": payload[i] if i < len(payload) else 0 for i in range(32)}
    assert _padded("BEACON_PAYLOAD", ours) == _encode("BEACON_PAYLOAD", values)
    ref = _decode("BEACON_PAYLOAD", _padded("BEACON_PAYLOAD", ours))
    assert codec.decode_beacon_payload_fd(ours) == bytes(
        ref[f"payload_{i}"] for i in range(ref["length"])
    )
