"""SimBoard: frames decode back (board codec + assembler) to the swarm's sets; status, info,
faults, BEACON_CONFIG; the real-time driver on a virtual bus."""

from __future__ import annotations

import asyncio
import math
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

import can
import cantools
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwb_companion.board import Assembler, codec
from uwb_companion.board.codec import BeaconConfig
from uwb_companion.board.payload import decode_neighbour_state, encode_neighbour_state
from uwb_companion.config import SimConfig
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import ArrivalSet, BoardInfo, BoardStatus, NeighbourState, RawCanFrame
from uwb_companion.sim.board import (
    ARRIVAL_FD_FRAME_NS,
    CLASSIC_FRAME_NS,
    SimBoard,
    iter_sim_frames,
    run_sim_on_bus,
)
from uwb_companion.sim.swarm import SimPacket, Swarm
from uwb_companion.timebase import WRAP_TICKS, wrap_diff_ticks

RX = thomson_layout_m(5, 0.25)
BASE = 0x300


def _setup(fd: bool, **sim: Any) -> tuple[Swarm, SimBoard]:
    base = SimConfig(neighbours=6, rate_hz=40, clock_start_ticks=WRAP_TICKS - 64_000_000_000)
    cfg = replace(base, **sim)
    sw = Swarm(cfg, RX, rng=np.random.default_rng(11))
    board = SimBoard(BASE, fd, 5, 0x42, np.random.default_rng(12), clock=sw.clock)
    return sw, board


def _play(
    sw: Swarm, board: SimBoard, seconds: float, asm: Assembler | None = None
) -> tuple[list[SimPacket], list[object], Assembler]:
    asm = asm if asm is not None else Assembler(base_id=BASE, head_timeout_ns=20_000_000)
    packets: list[SimPacket] = []
    events: list[object] = []
    now = 0
    for step in iter_sim_frames(sw, board, seconds):
        packets += step.packets
        for f in step.frames:
            events += asm.push(f)
        events += asm.flush(step.now_ns)
        now = step.now_ns
    # protocol 2: the last set may still wait for a payload; a later flush releases it
    events += asm.flush(now + asm.payload_wait_ns + 1)
    return packets, events, asm


def _sets(events: Sequence[object]) -> list[ArrivalSet]:
    return [e for e in events if isinstance(e, ArrivalSet)]


@pytest.mark.parametrize("fd", [True, False])
def test_frames_decode_back_to_the_same_sets(fd: bool) -> None:
    sw, board = _setup(fd, miss_probability=0.2, packet_loss=0.05)
    packets, events, asm = _play(sw, board, 3.0)  # crosses the 40-bit wrap at ~1 s
    heard = [p for p in packets if not p.lost]
    sets = _sets(events)
    assert len(sets) == len(heard) > 300
    for p, s in zip(heard, sets, strict=True):
        a = p.arrival
        assert (s.emitter_id, s.seq, s.rx_mask, s.ticks) == (
            a.emitter_id,
            a.seq,
            a.rx_mask,
            a.ticks,
        )
        if fd:
            assert s.rx_power_dbm is not None
            assert a.rx_power_dbm is not None
            for i in range(8):
                if a.rx_mask >> i & 1:
                    assert s.rx_power_dbm[i] == a.rx_power_dbm[i]
                    assert s.fp_power_dbm is not None
                    assert a.fp_power_dbm is not None
                    assert s.fp_power_dbm[i] == a.fp_power_dbm[i]
        else:
            assert s.rx_power_dbm is None
    if fd:
        assert [s.board_seq for s in sets] == [i % 256 for i in range(len(sets))]
    c = asm.counters()
    faults = {
        k: v
        for k, v in c.items()
        if v
        and k not in ("frames", "sets", "sets_fd", "sets_classic")
        and not k.startswith(("frames_", "sets_"))  # sets_held / _with_payload / _no_payload
    }
    assert faults == {}, faults


def test_fd_and_classic_give_the_same_sets() -> None:
    a = _sets(_play(*_setup(True), 2.0)[1])
    b = _sets(_play(*_setup(False), 2.0)[1])
    assert [(s.emitter_id, s.seq, s.rx_mask, s.ticks) for s in a] == [
        (s.emitter_id, s.seq, s.rx_mask, s.ticks) for s in b
    ]


def test_classic_drops_receivers_whose_delta_overflows_i16() -> None:
    cfg = SimConfig(
        neighbours=2, rate_hz=20, offsets_ticks=(0.0, 0.0, 40_000.0, 0.0, 0.0), noise="none"
    )
    sw = Swarm(cfg, RX, rng=np.random.default_rng(1))
    board = SimBoard(BASE, False, 5, 0, np.random.default_rng(1), clock=sw.clock)
    packets, events, _ = _play(sw, board, 1.0)
    sets = _sets(events)
    assert sets
    for p, s in zip([p for p in packets if not p.lost], sets, strict=True):
        assert p.arrival.rx_mask == 0b11111
        assert s.rx_mask == 0b11011  # receiver 2 (40000 ticks late) left out
        assert s.ticks[2] == 0


def test_status_at_1_hz_info_at_boot_and_every_10_s() -> None:
    sw, board = _setup(True, rate_hz=2)
    _, events, _ = _play(sw, board, 21.0)
    status = [e for e in events if isinstance(e, BoardStatus)]
    info = [e for e in events if isinstance(e, BoardInfo)]
    assert len(status) == pytest.approx(21, abs=1)
    assert [s.first_after_boot for s in status[:3]] == [True, False, False]
    assert all(s.clock_locked and s.rx_healthy == 0b11111 for s in status)
    assert len(info) == 3
    assert all(i.own_id == 0x42 and i.receiver_count == 5 and i.protocol_version == 2 for i in info)
    # board time follows the swarm's clock (the arrival ticks' timebase)
    assert status[5].board_time_ticks == sw.clock.wrapped_at(status[5].host_time_ns)


def test_clock_unlock_and_unhealthy_receiver_reach_the_assembler() -> None:
    sw, board = _setup(True)
    _packets, _events, asm = _play(sw, board, 1.0)
    board.set_clock_locked(False)
    frames = board.frames([], 1_000_000_001)
    st = codec.decode_board_status(frames[0].data, 0)
    assert not st.clock_locked  # sent at once, on the change
    for f in frames:
        asm.push(f)
    _, ev2, asm = _play(sw, board, 1.5, asm)
    assert asm.counters()["dropped_clock_unlocked"] > 0
    assert not _sets(ev2)
    board.set_clock_locked(True)
    board.set_receiver_healthy(3, False)
    _, ev3, asm = _play(sw, board, 2.5, asm)
    sets = _sets(ev3)
    assert sets
    assert all(s.unhealthy_mask == 0b01000 for s in sets)


def test_reboot_restarts_board_time_and_seq() -> None:
    sw, board = _setup(True)
    _, _, asm = _play(sw, board, 1.0)
    board.reboot(1_000_000_000)
    out = board.frames([], 1_000_000_000)
    info = codec.decode_board_info(out[0].data, 0)
    st = codec.decode_board_status(out[1].data, 0)
    assert info.own_id == 0x42
    assert st.first_after_boot
    assert st.board_time_ticks == 0
    for f in out:
        asm.push(f)
    packets, ev, asm = _play(sw, board, 2.0, asm)
    sets = _sets(ev)
    assert sets[0].board_seq == 0
    shift = board.tick_shift_ticks
    assert shift != 0
    heard = [p for p in packets if not p.lost]
    assert len(heard) == len(sets)
    for p, s in zip(heard, sets, strict=True):  # the truth maps onto the rebooted timebase
        assert s.ticks[0] == (p.arrival.ticks[0] + shift) % WRAP_TICKS
    assert asm.counters()["board_reboots"] >= 1
    assert max(sets[-1].ticks) < 64_000_000_000 + 10**9  # ~1 s of ticks since the reboot


def test_garbage_lost_and_duplicated_frames_are_counted_not_raised() -> None:
    sw, board = _setup(True)
    _, _ev0, asm = _play(sw, board, 0.5)
    board.inject_garbage(200, kinds=("other_id", "wrong_length", "unused_id"))
    board.lose_frames(3)
    board.duplicate_frames(2)
    packets, events, asm = _play(sw, board, 1.5, asm)
    c = asm.counters()
    assert c["other_id"] > 0
    assert c["wrong_length"] > 0
    assert c["frames_lost"] == 3
    assert c["duplicates"] == 2
    assert len(_sets(events)) == len([p for p in packets if not p.lost]) - 3
    board.inject_garbage(300)  # every kind, random payloads on our ids included
    _play(sw, board, 2.0, asm)  # nothing raises
    assert board.counters()["garbage"] == 500
    with pytest.raises(ValueError, match="garbage kinds"):
        board.inject_garbage(1, kinds=("nonsense",))


def test_beacon_config_is_answered_with_board_info() -> None:
    board = SimBoard(BASE, True, 5, 0x42, np.random.default_rng(1))
    payload = codec.encode_beacon_config(BeaconConfig(interval_ms=100, own_id=0x1234, tx_power=10))
    out = board.handle_frame(
        RawCanFrame(arbitration_id=BASE + 0x20, data=payload, host_time_ns=5), 5
    )
    assert len(out) == 1
    info = codec.decode_board_info(out[0].data, 0)
    assert info.own_id == 0x1234
    assert board.beacon_interval_ms == 100
    bad = board.handle_frame(
        RawCanFrame(arbitration_id=BASE + 0x20, data=b"\x01", host_time_ns=5), 5
    )
    assert bad == []
    assert board.counters()["beacon_config_invalid"] == 1
    assert (
        board.handle_frame(RawCanFrame(arbitration_id=0x123, data=payload, host_time_ns=5), 5) == []
    )


async def test_run_sim_on_a_virtual_bus_in_real_time() -> None:
    sw, board = _setup(True, neighbours=4, rate_hz=50)
    tx = can.Bus(
        interface="virtual",
        channel="sim-test",
        receive_own_messages=False,
        protocol=can.CanProtocol.CAN_FD,
    )
    rx = can.Bus(
        interface="virtual",
        channel="sim-test",
        receive_own_messages=False,
        protocol=can.CanProtocol.CAN_FD,
    )
    try:
        payload = codec.encode_beacon_config(
            BeaconConfig(interval_ms=50, own_id=0x0777, tx_power=3)
        )
        rx.send(can.Message(arbitration_id=BASE + 0x20, data=payload, is_extended_id=False))
        counts = await asyncio.wait_for(run_sim_on_bus(tx, sw, board, 0.6, step_s=0.005), 5.0)
        msgs = []
        while (m := rx.recv(0)) is not None:
            msgs.append(m)
    finally:
        tx.shutdown()
        rx.shutdown()
    asm = Assembler(base_id=BASE, head_timeout_ns=20_000_000)
    events: list[object] = []
    for m in msgs:
        events += asm.push(
            RawCanFrame(
                arbitration_id=m.arbitration_id,
                data=bytes(m.data),
                host_time_ns=0,
                is_fd=m.is_fd,
                bitrate_switch=m.bitrate_switch,
            )
        )
    sets = _sets(events)
    assert len(sets) == pytest.approx(4 * 50 * 0.6, rel=0.15)
    infos = [e for e in events if isinstance(e, BoardInfo)]
    assert any(i.own_id == 0x0777 for i in infos)
    assert counts["frames_sent"] == len(msgs)
    assert not math.isnan(counts["packets"])


async def test_run_sim_stops_on_the_event() -> None:
    sw, board = _setup(True, neighbours=2)
    bus = can.Bus(interface="virtual", channel="sim-stop", receive_own_messages=False)
    stop = asyncio.Event()
    try:
        task = asyncio.create_task(run_sim_on_bus(bus, sw, board, None, stop=stop))
        await asyncio.sleep(0.2)
        stop.set()
        counts = await asyncio.wait_for(task, 2.0)
    finally:
        bus.shutdown()
    assert counts["packets"] > 0


@settings(max_examples=25)
@given(
    seed=st.integers(0, 2**32 - 1),
    neighbours=st.integers(1, 12),
    miss=st.sampled_from([0.0, 0.3, 0.8]),
    count=st.sampled_from([4, 5, 6, 8]),
    start=st.integers(0, WRAP_TICKS - 1),
    offsets=st.lists(st.integers(-40_000, 40_000), min_size=8, max_size=8),
)
def test_property_fd_and_classic_frames_decode_to_the_swarm_sets(
    seed: int, neighbours: int, miss: float, count: int, start: int, offsets: list[int]
) -> None:
    rx = thomson_layout_m(count, 0.25)
    cfg = SimConfig(
        neighbours=neighbours, rate_hz=30, miss_probability=miss, clock_start_ticks=start
    )
    off = np.array(offsets[:count], dtype=np.float64)
    for fd in (True, False):
        sw = Swarm(cfg, rx, rng=np.random.default_rng(seed), offsets_ticks=off)
        board = SimBoard(BASE, fd, count, 1, np.random.default_rng(seed), clock=sw.clock)
        packets, events, asm = _play(sw, board, 0.5)
        heard = [p.arrival for p in packets if not p.lost]
        sets = _sets(events)
        assert len(sets) == len(heard)
        for a, s in zip(heard, sets, strict=True):
            assert (s.emitter_id, s.seq) == (a.emitter_id, a.seq)
            if fd:
                assert (s.rx_mask, s.ticks) == (a.rx_mask, a.ticks)
            else:  # receivers > 32767 ticks from the reference are left out by the board
                assert s.rx_mask & ~a.rx_mask == 0
                ref = (a.rx_mask & -a.rx_mask).bit_length() - 1
                for i in range(8):
                    if s.rx_mask >> i & 1:
                        assert s.ticks[i] == a.ticks[i]
                    elif a.rx_mask >> i & 1:
                        assert abs(wrap_diff_ticks(a.ticks[i], a.ticks[ref])) > 32767
        assert asm.counters()["decode_errors"] == 0


def test_simulator_frames_read_by_the_reference_dbc(repo_root: Path) -> None:
    """The simulator's bytes, decoded by cantools from config/uwb_board.dbc, give the truth."""
    db: Any = cantools.database.load_file(str(repo_root / "config" / "uwb_board.dbc"))
    for fd in (True, False):
        sw, board = _setup(fd, miss_probability=0.2)
        pk = [p for p in sw.advance(2_000_000_000) if not p.lost]
        frames = board.frames(pk, 2_000_000_000)
        arrivals = [f for f in frames if f.arbitration_id in (BASE, BASE + 1)]
        assert len(arrivals) == len(pk)
        heads = iter(arrivals)
        for p in pk:
            f = next(heads)
            msg: Any = db.decode_message(f.arbitration_id, f.data, decode_choices=False)
            a = p.arrival
            assert (msg["emitter_id"], msg["seq"]) == (a.emitter_id, a.seq)
            if fd:
                assert msg["rx_mask"] == a.rx_mask
                for i in range(8):
                    if a.rx_mask >> i & 1:
                        assert msg[f"rx_ts_{i}"] == a.ticks[i]
                        assert a.rx_power_dbm is not None
                        assert msg[f"rx_power_{i}"] == a.rx_power_dbm[i]
            else:
                ref = (a.rx_mask & -a.rx_mask).bit_length() - 1
                assert msg["ts_ref"] == a.ticks[ref]
        status = [f for f in frames if f.arbitration_id == BASE + 0x10]
        st_msg: Any = db.decode_message(
            status[0].arbitration_id, status[0].data, decode_choices=False
        )
        assert st_msg["board_time"] == board.board_time_ticks(2_000_000_000)
        assert st_msg["clock_locked"] == 1


@pytest.mark.parametrize(("fd", "capacity"), [(True, 1e9 / 181_000), (False, 1e9 / (3 * 125_000))])
def test_bus_capacity_overflow_drops_packets_and_sets_the_flag(fd: bool, capacity: float) -> None:
    cfg = SimConfig(neighbours=300, rate_hz=30, noise="none")  # 9000 packets/s offered
    sw = Swarm(cfg, RX, rng=np.random.default_rng(2))
    # protocol 1: arrival frames only (the payload frames' share: the test below)
    board = SimBoard(BASE, fd, 5, 0, np.random.default_rng(2), clock=sw.clock, protocol_version=1)
    packets, events, asm = _play(sw, board, 1.0)
    sets = _sets(events)
    heard = sum(1 for p in packets if not p.lost)
    assert len(sets) / 1.0 == pytest.approx(capacity, rel=0.05)
    assert board.counters()["bus_overflow_dropped"] == heard - len(sets)
    assert any(e.rx_overflow for e in events if isinstance(e, BoardStatus))
    assert asm.counters()["board_rx_overflows"] >= 1
    if fd:
        assert asm.counters()["board_seq_gaps"] == 0  # dropped before numbering: no gap
    light = SimBoard(BASE, fd, 5, 0, np.random.default_rng(2), clock=sw.clock)
    sw2 = Swarm(SimConfig(neighbours=20, rate_hz=30), RX, rng=np.random.default_rng(2))
    light.clock = sw2.clock
    _play(sw2, light, 1.0)
    assert light.counters().get("bus_overflow_dropped", 0) == 0


# ---------------------------------------------------------------------------- protocol 2


def _state(k: int) -> NeighbourState:
    return NeighbourState(
        flags=0x07,
        altitude_m=100.0 + k * 0.25,
        velocity_ned_m_s=(0.5 * k, -1.0, 0.1),
        heading_rad=0.1 * k,
        age_ms=k,
    )


@pytest.mark.parametrize("fd", [True, False])
def test_protocol_2_payloads_follow_their_packets_and_decode_to_the_states(fd: bool) -> None:
    sw, board = _setup(fd)
    pk = [p for p in sw.advance(1_000_000_000) if not p.lost]
    # the packets of odd emitters carry a state, the others none
    pk = [
        replace(p, state=_state(k) if p.arrival.emitter_id % 2 else None) for k, p in enumerate(pk)
    ]
    frames = board.frames(pk, 1_000_000_000)
    pay_id = BASE + codec.ARRIVAL_PAYLOAD_OFFSET
    # each payload frame comes right after its packet's frames
    for i, f in enumerate(frames):
        if f.arbitration_id == pay_id and (i == 0 or frames[i - 1].arbitration_id != pay_id):
            assert frames[i - 1].arbitration_id in (BASE + 0, BASE + 2, BASE + 3, BASE + 4)
    n_with = sum(p.state is not None for p in pk)
    assert board.counters()["arrival_payload"] == n_with * (1 if fd else 3)
    asm = Assembler(base_id=BASE)
    events = asm.push_many(frames) + asm.flush(1 << 50)
    sets = _sets(events)
    assert [(s.emitter_id, s.seq) for s in sets] == [
        (p.arrival.emitter_id, p.arrival.seq) for p in pk
    ]
    for p, s in zip(pk, sets, strict=True):
        if p.state is None:
            assert s.payload is None
        else:
            assert s.payload is not None
            assert s.payload[:16] == encode_neighbour_state(p.state)
            got = decode_neighbour_state(s.payload)
            assert got.altitude_m == pytest.approx(p.state.altitude_m, abs=1e-3)
    c = asm.counters()
    assert c["sets_with_payload"] == n_with
    assert {k: v for k, v in c.items() if v and k.startswith("payload_")} == {}


def test_protocol_1_board_sends_no_payloads_and_ignores_beacon_payload() -> None:
    sw, _ = _setup(True)
    board = SimBoard(BASE, True, 5, 0x42, clock=sw.clock, protocol_version=1)
    pk = [replace(p, state=_state(1)) for p in sw.advance(500_000_000) if not p.lost]
    frames = board.frames(pk, 500_000_000)
    assert all(f.arbitration_id != BASE + codec.ARRIVAL_PAYLOAD_OFFSET for f in frames)
    infos = [
        codec.decode_board_info(f.data, 0)
        for f in frames
        if f.arbitration_id == BASE + codec.BOARD_INFO_OFFSET
    ]
    assert [i.protocol_version for i in infos] == [1]
    ((off, data),) = codec.encode_beacon_payload(b"abc", fd=True)
    board.handle_frame(RawCanFrame(arbitration_id=BASE + off, data=data, host_time_ns=0), 0)
    assert board.own_payload is None
    assert board.counters()["beacon_payload_ignored"] == 1
    with pytest.raises(ValueError, match="protocol_version"):
        SimBoard(protocol_version=3)


def test_beacon_payload_is_taken_fd_or_in_segments_and_expires_after_1_s() -> None:
    board = SimBoard(BASE)
    payload = encode_neighbour_state(_state(3))

    def send(fd: bool, t: int, frames: list[tuple[int, bytes]] | None = None) -> None:
        for off, data in frames or codec.encode_beacon_payload(payload, fd=fd):
            board.handle_frame(
                RawCanFrame(arbitration_id=BASE + off, data=data, host_time_ns=t, is_fd=fd), t
            )

    assert board.own_payload_at(0) is None
    send(True, 0)
    assert board.own_payload == payload  # as of the board's latest time (0 here)
    assert board.own_payload_at(1_000_000_000) == payload
    assert board.own_payload_at(1_000_000_001) is None  # 1 s without a new one
    assert board.counters()["beacon_payload_expired"] == 1
    segs = codec.encode_beacon_payload(payload, fd=False)
    assert len(segs) == 3
    send(False, 2_000_000_000, segs[:2])
    assert board.own_payload_at(2_000_000_000) is None  # not complete yet
    send(False, 2_000_000_000, segs[2:])
    # three 7-byte segments: the payload and its zero padding
    assert board.own_payload_at(2_000_000_000) == payload + bytes(5)
    # a segment out of order: counted, the payload so far is dropped, the last complete kept
    send(False, 2_100_000_000, [segs[0], segs[2], segs[1]])
    assert board.counters()["beacon_payload_invalid"] == 2
    assert board.own_payload_at(2_100_000_000) == payload + bytes(5)
    send(False, 2_200_000_000, [(codec.BEACON_PAYLOAD_OFFSET, bytes(8))])  # "0 of 0"
    assert board.counters()["beacon_payload_invalid"] == 3
    assert board.counters()["beacon_payload"] == 2


def test_lost_payload_frames_leave_the_sets_without_payload() -> None:
    sw, board = _setup(True)
    pk = [replace(p, state=_state(2)) for p in sw.advance(300_000_000) if not p.lost]
    board.lose_payloads(2)
    asm = Assembler(base_id=BASE)
    sets = _sets(asm.push_many(board.frames(pk, 300_000_000)) + asm.flush(1 << 50))
    assert len(sets) == len(pk)
    assert [s.payload is None for s in sets[:3]] == [True, True, False]
    assert board.counters()["payloads_lost"] == 2


@pytest.mark.parametrize(
    ("fd", "capacity"),
    [(True, 1e9 / (ARRIVAL_FD_FRAME_NS + 81_600)), (False, 1e9 / (6 * CLASSIC_FRAME_NS))],
)
def test_bus_capacity_counts_the_payload_frames(fd: bool, capacity: float) -> None:
    # 9000 packets/s offered, each with a 16-byte payload: the bus carries what the arrival
    # and payload frames' bus time allows (FD 64 + 20 bytes; classic HEAD, 2 DELTAs, 3 segments)
    cfg = SimConfig(neighbours=300, rate_hz=30, noise="none", miss_probability=0.0)
    sw = Swarm(cfg, RX, rng=np.random.default_rng(2))
    board = SimBoard(BASE, fd, 5, 0, np.random.default_rng(2), clock=sw.clock)
    asm = Assembler(base_id=BASE)
    got = 0
    t = 0
    while t < 1_000_000_000:
        t += 10_000_000
        pk = [replace(p, state=_state(1)) for p in sw.advance(t)]
        got += sum(s.payload is not None for s in _sets(asm.push_many(board.frames(pk, t))))
    got += sum(s.payload is not None for s in _sets(asm.flush(1 << 50)))
    assert got == pytest.approx(capacity, rel=0.05)
    assert board.counters()["bus_overflow_dropped"] > 0
