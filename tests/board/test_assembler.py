"""Assembler: one set per packet, FD == classic, every fault counted, nothing raised."""

from __future__ import annotations

import dataclasses
import math
from collections import Counter
from collections.abc import Sequence

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.board.strategies import arrival_sets, raw_frames
from uwb_companion.board import (
    COUNTER_NAMES,
    Assembler,
    BoardEvent,
    codec,
    protocol_mismatch_message,
)
from uwb_companion.board.assembler import _new_arrival_set, _new_arrival_sets
from uwb_companion.model import (
    ArrivalSet,
    BoardInfo,
    BoardStatus,
    BoardStatusFlag,
    RawCanFrame,
)
from uwb_companion.timebase import TICKS_PER_S

BASE = 0x300
MS = 1_000_000


def fd_frame(s: ArrivalSet, t_ns: int | None = None, *, base: int = BASE) -> RawCanFrame:
    return RawCanFrame(
        arbitration_id=base + codec.ARRIVAL_FD_OFFSET,
        data=codec.encode_arrival_fd(s),
        host_time_ns=s.host_time_ns if t_ns is None else t_ns,
        is_fd=True,
        bitrate_switch=True,
    )


def classic_frames(
    s: ArrivalSet, t_ns: int | None = None, *, base: int = BASE
) -> list[RawCanFrame]:
    t = s.host_time_ns if t_ns is None else t_ns
    return [
        RawCanFrame(arbitration_id=base + off, data=data, host_time_ns=t)
        for off, data in codec.encode_arrival_classic(s)
    ]


def status_frame(
    t_ns: int,
    board_time_ticks: int,
    *,
    healthy: int = 0xFF,
    flags: int = BoardStatusFlag.CLOCK_LOCKED,
    temp: int = 30,
) -> RawCanFrame:
    st_ = BoardStatus(
        host_time_ns=t_ns,
        board_time_ticks=board_time_ticks % (1 << 40),
        rx_healthy=healthy,
        flags=int(flags),
        temperature_c=temp,
    )
    return RawCanFrame(
        arbitration_id=BASE + codec.BOARD_STATUS_OFFSET,
        data=codec.encode_board_status(st_),
        host_time_ns=t_ns,
    )


def info_frame(t_ns: int, *, version: int = 1, own_id: int = 7) -> RawCanFrame:
    info = BoardInfo(
        host_time_ns=t_ns,
        protocol_version=version,
        receiver_count=5,
        firmware=(1, 0, 2),
        own_id=own_id,
    )
    return RawCanFrame(
        arbitration_id=BASE + codec.BOARD_INFO_OFFSET,
        data=codec.encode_board_info(info),
        host_time_ns=t_ns,
    )


def push_all(asm: Assembler, frames: Sequence[RawCanFrame]) -> list[BoardEvent]:
    out: list[BoardEvent] = []
    for f in frames:
        out += asm.push(f)
    return out


def sets_of(events: Sequence[BoardEvent]) -> list[ArrivalSet]:
    return [e for e in events if isinstance(e, ArrivalSet)]


def timing(s: ArrivalSet) -> tuple[int, int, int, int, tuple[int, ...]]:
    return (s.emitter_id, s.seq, s.host_time_ns, s.rx_mask, s.ticks)


def make_set(
    i: int, *, t_ns: int | None = None, mask: int = 0b11111, base_ticks: int = 10_000
) -> ArrivalSet:
    ticks = tuple(
        ((base_ticks + 100 * i + 7 * k) % (1 << 40)) if mask >> k & 1 else 0 for k in range(8)
    )
    return ArrivalSet(
        emitter_id=0x10 + i % 3,
        seq=i & 0xFF,
        host_time_ns=(i + 1) * MS if t_ns is None else t_ns,
        rx_mask=mask,
        ticks=ticks,
        board_seq=i & 0xFF,
    )


def faults(asm: Assembler) -> dict[str, int]:
    totals = {
        "frames", "frames_arrival_fd", "frames_arrival_head", "frames_arrival_delta",
        "frames_board_status", "frames_board_info", "frames_beacon_config", "sets", "sets_fd",
        "sets_classic", "sets_without_status",
    }  # fmt: skip
    return {k: v for k, v in asm.counters().items() if v and k not in totals}


# ---------------------------------------------------------------------------- FD and classic


@given(arrival_sets(), st.booleans())
def test_fd_and_classic_give_the_same_set(s: ArrivalSet, near_wrap: bool) -> None:
    if near_wrap:
        s = dataclasses.replace(s)  # strategy already covers both; keep the flag for shrinking
    a_fd, a_cl = Assembler(), Assembler()
    (fd,) = sets_of(a_fd.push(fd_frame(s)))
    (cl,) = sets_of(push_all(a_cl, classic_frames(s)))
    assert timing(fd) == timing(cl) == timing(s)
    assert fd.board_seq == s.board_seq
    assert cl.board_seq is None
    assert cl.rx_power_dbm is None
    assert fd.rx_power_dbm is not None
    assert faults(a_fd) == faults(a_cl) == {}


@given(arrival_sets(near_wrap=True))
def test_sets_straddling_the_wrap(s: ArrivalSet) -> None:
    for frames in ([fd_frame(s)], classic_frames(s)):
        (got,) = sets_of(push_all(Assembler(), frames))
        assert got.ticks == s.ticks
        assert all(0 <= t < (1 << 40) for t in got.ticks)


def test_a_set_across_the_wrap_is_rebuilt_exactly() -> None:
    top = (1 << 40) - 3
    s = ArrivalSet(
        emitter_id=9,
        seq=200,
        host_time_ns=5,
        rx_mask=0b1011_0111,
        ticks=(top, 1, top + 1 - (1 << 40) + (1 << 40), 0, 4, 12, 0, top - 20),
    )
    (got,) = sets_of(push_all(Assembler(), classic_frames(s)))
    assert got.ticks == s.ticks
    assert len(classic_frames(s)) == 1 + 2


# ---------------------------------------------------------------------------- faults


def test_other_ids_lengths_and_flags_are_counted() -> None:
    asm = Assembler()
    s = make_set(0)
    frames = [
        RawCanFrame(arbitration_id=0x123, data=b"\0" * 8, host_time_ns=1),
        RawCanFrame(
            arbitration_id=BASE,
            data=codec.encode_arrival_fd(s),
            host_time_ns=1,
            is_fd=True,
            is_extended_id=True,
        ),
        RawCanFrame(arbitration_id=BASE + 0x06, data=b"\0" * 8, host_time_ns=1),
        RawCanFrame(arbitration_id=BASE + 0x22, data=b"\0" * 8, host_time_ns=1),
        RawCanFrame(arbitration_id=BASE + 0x05, data=b"\0" * 8, host_time_ns=1),
        RawCanFrame(arbitration_id=BASE + 0x05, data=b"\0" * 3, host_time_ns=1, is_fd=True),
        RawCanFrame(arbitration_id=BASE + 0x21, data=b"\0" * 8, host_time_ns=1),
        RawCanFrame(arbitration_id=BASE, data=b"\0" * 48, host_time_ns=1, is_fd=True),
        RawCanFrame(arbitration_id=BASE + 1, data=b"\0" * 7, host_time_ns=1),
        RawCanFrame(arbitration_id=BASE + 2, data=b"\0" * 9, host_time_ns=1, is_fd=True),
        RawCanFrame(arbitration_id=BASE + 0x10, data=b"", host_time_ns=1),
        RawCanFrame(arbitration_id=BASE + 0x11, data=b"\0" * 12, host_time_ns=1, is_fd=True),
        RawCanFrame(arbitration_id=BASE, data=b"", host_time_ns=1, is_error_frame=True),
        RawCanFrame(arbitration_id=BASE + 1, data=b"", host_time_ns=1, is_remote_frame=True),
        RawCanFrame(arbitration_id=BASE + 0x20, data=b"\0" * 8, host_time_ns=1),
    ]
    assert push_all(asm, frames) == []
    c = asm.counters()
    assert c["other_id"] == 4
    assert c["wrong_length"] == 6
    assert c["error_frames"] == 1
    assert c["remote_frames"] == 1
    assert c["frames_beacon_config"] == 1
    # protocol 2's frames: a segment "0 of 0" is malformed; BEACON_PAYLOAD is not an input
    assert c["frames_arrival_payload"] == 1
    assert c["payload_bad_segment"] == 1
    assert c["frames_beacon_payload"] == 1
    assert c["frames"] == len(frames)


def test_base_id_is_configurable() -> None:
    asm = Assembler(base_id=0x500)
    s = make_set(1)
    assert sets_of(asm.push(fd_frame(s, base=0x500))) != []
    assert asm.push(fd_frame(s)) == []
    assert asm.counters()["other_id"] == 1
    with pytest.raises(ValueError, match="base_id"):
        Assembler(base_id=0x7F0)


def test_empty_mask_is_counted() -> None:
    asm = Assembler()
    data = bytearray(codec.encode_arrival_fd(make_set(0)))
    data[3] = 0
    assert (
        asm.push(RawCanFrame(arbitration_id=BASE, data=bytes(data), host_time_ns=1, is_fd=True))
        == []
    )
    head = RawCanFrame(
        arbitration_id=BASE + 1, data=codec.encode_arrival_head(1, 2, 3), host_time_ns=1
    )
    d0 = RawCanFrame(
        arbitration_id=BASE + 2, data=codec.encode_arrival_delta(2, 0, []), host_time_ns=1
    )
    assert push_all(asm, [head, d0]) == []
    assert asm.counters()["empty_mask"] == 2


def test_delta_without_head_and_mismatches() -> None:
    s = make_set(3, mask=0xFF)  # 3 DELTA parts
    head, d0, d1, d2 = classic_frames(s)
    asm = Assembler()
    assert push_all(asm, [d0]) == []
    assert asm.counters()["delta_without_head"] == 1

    bad_seq = dataclasses.replace(d0, data=codec.encode_arrival_delta(s.seq + 1, 0xFF, [1, 2, 3]))
    assert push_all(asm, [head, bad_seq, d1, d2]) == []
    c = asm.counters()
    assert c["delta_seq_mismatch"] == 1
    assert c["delta_without_head"] == 3  # d1, d2 after the pending HEAD was dropped

    bad_mask = dataclasses.replace(d1, data=codec.encode_arrival_delta(s.seq, 0x7F, [1, 2, 3]))
    asm = Assembler()
    assert push_all(asm, [head, d0, bad_mask, d2]) == []
    assert asm.counters()["delta_mask_mismatch"] == 1

    asm = Assembler()
    assert push_all(asm, [head, d1, d0, d2]) == []
    assert asm.counters()["delta_out_of_order"] == 1
    asm = Assembler()
    assert push_all(asm, [head, d0, d2, d1]) == []
    assert asm.counters()["delta_out_of_order"] == 1
    # and a clean packet after all that still assembles
    assert len(sets_of(push_all(asm, classic_frames(make_set(4, mask=0xFF))))) == 1


def test_head_timeout_on_push_and_on_flush() -> None:
    asm = Assembler(head_timeout_ns=20 * MS)
    s = make_set(5, mask=0xFF, t_ns=100 * MS)
    head, d0, d1, d2 = classic_frames(s)
    push_all(asm, [head, d0])
    assert asm.flush(110 * MS) == []
    assert asm.counters()["head_timeout"] == 0
    asm.flush(121 * MS)
    assert asm.counters()["head_timeout"] == 1
    assert push_all(asm, [dataclasses.replace(d1, host_time_ns=122 * MS)]) == []
    assert asm.counters()["delta_without_head"] == 1

    asm = Assembler(head_timeout_ns=20 * MS)
    push_all(asm, [head, d0])
    late = [dataclasses.replace(f, host_time_ns=150 * MS) for f in (d1, d2)]
    assert push_all(asm, late) == []
    assert asm.counters()["head_timeout"] == 1


def test_a_new_head_replaces_an_incomplete_one() -> None:
    a, b = make_set(6, mask=0xFF), make_set(7, mask=0b11)
    fa, fb = classic_frames(a), classic_frames(b)
    asm = Assembler()
    got = sets_of(push_all(asm, [fa[0], fa[1], *fb]))
    assert [timing(x) for x in got] == [timing(b)]
    assert asm.counters()["head_incomplete"] == 1


def test_duplicates_are_dropped_and_counted() -> None:
    asm = Assembler()
    s1, s2 = make_set(1), make_set(2, mask=0xFF)
    f1 = fd_frame(s1)
    c2 = classic_frames(s2)
    st1 = status_frame(1 * MS, 1000)
    events = push_all(asm, [st1, st1, f1, f1, c2[0], c2[0], c2[1], c2[1], c2[2], c2[3], c2[3], f1])
    assert [timing(x) for x in sets_of(events)] == [timing(s1), timing(s2)]
    assert sum(isinstance(e, BoardStatus) for e in events) == 1
    assert asm.counters()["duplicates"] == 6


def test_identical_board_info_within_a_second_is_a_duplicate() -> None:
    asm = Assembler()
    ev = push_all(asm, [info_frame(0), info_frame(100 * MS), info_frame(10_000 * MS)])
    assert len(ev) == 2
    assert asm.counters()["duplicates"] == 1


def test_board_seq_gaps_count_lost_frames() -> None:
    asm = Assembler()
    sets = [make_set(i) for i in range(10)]
    keep = [s for s in sets if s.board_seq not in (3, 4, 7)]
    got = sets_of(push_all(asm, [fd_frame(s) for s in keep]))
    assert len(got) == len(keep)
    c = asm.counters()
    assert c["board_seq_gaps"] == 2
    assert c["frames_lost"] == 3


def test_board_seq_wraps_without_a_gap() -> None:
    asm = Assembler()
    for i in range(250, 262):
        asm.push(fd_frame(dataclasses.replace(make_set(i), board_seq=i & 0xFF)))
    assert asm.counters()["board_seq_gaps"] == 0


@st.composite
def _streams(draw: st.DrawFn) -> tuple[list[ArrivalSet], list[bool]]:
    n = draw(st.integers(1, 12))
    sets = [make_set(i, mask=draw(st.integers(1, 0xFF))) for i in range(n)]
    fd = [draw(st.booleans()) for _ in range(n)]
    return sets, fd


@given(_streams(), st.data())
def test_adjacent_duplicates_never_change_the_output(
    stream: tuple[list[ArrivalSet], list[bool]], data: st.DataObject
) -> None:
    sets, fd = stream
    frames: list[RawCanFrame] = []
    bseq = 0
    for s, is_fd in zip(sets, fd, strict=True):
        # board_seq counts ARRIVAL_FD frames only
        frames += [fd_frame(dataclasses.replace(s, board_seq=bseq))] if is_fd else classic_frames(s)
        bseq += is_fd
    dup = data.draw(st.lists(st.booleans(), min_size=len(frames), max_size=len(frames)))
    doubled: list[RawCanFrame] = []
    for f, d in zip(frames, dup, strict=True):
        doubled += [f, f] if d else [f]
    clean, noisy = Assembler(), Assembler()
    want = [timing(s) for s in sets_of(push_all(clean, frames))]
    got = [timing(s) for s in sets_of(push_all(noisy, doubled))]
    assert want == got == [timing(s) for s in sets]
    assert noisy.counters()["duplicates"] == sum(dup)
    assert faults(clean) == {}


@given(st.permutations(list(range(16))))
def test_fd_frames_in_any_order_give_the_same_sets(order: list[int]) -> None:
    sets = [make_set(i) for i in range(16)]
    frames = [fd_frame(sets[i]) for i in order]
    got = sets_of(push_all(Assembler(), frames))
    assert Counter(timing(s) for s in got) == Counter(timing(s) for s in sets)


@given(st.lists(raw_frames(), max_size=60), st.integers(0, 1 << 62))
def test_arbitrary_frames_give_only_counted_drops(frames: list[RawCanFrame], now: int) -> None:
    asm = Assembler()
    for f in frames:
        for e in asm.push(f):
            assert isinstance(e, ArrivalSet | BoardStatus | BoardInfo)
    asm.flush(now)
    c = asm.counters()
    assert set(c) == set(COUNTER_NAMES)
    assert c["frames"] == len(frames)
    assert all(v >= 0 for v in c.values())
    # every frame lands in exactly one first-level bucket: nothing is dropped uncounted
    buckets = (
        "error_frames", "other_id", "remote_frames", "wrong_length", "frames_arrival_fd",
        "frames_arrival_head", "frames_arrival_delta", "frames_board_status",
        "frames_board_info", "frames_beacon_config", "frames_arrival_payload",
        "frames_beacon_payload",
    )  # fmt: skip
    assert sum(c[k] for k in buckets) == len(frames)


@given(st.lists(st.binary(max_size=64), max_size=40), st.lists(st.integers(0, 0x22), max_size=40))
def test_arbitrary_payloads_on_our_ids(payloads: list[bytes], offs: list[int]) -> None:
    asm = Assembler()
    for i, (p, o) in enumerate(zip(payloads, offs, strict=False)):
        asm.push(
            RawCanFrame(arbitration_id=BASE + o, data=p, host_time_ns=i * MS, is_fd=len(p) > 8)
        )
    assert asm.counters()["frames"] == min(len(payloads), len(offs))


# ---------------------------------------------------------------------------- board state


def test_clock_unlocked_sets_are_dropped_with_the_reason() -> None:
    asm = Assembler()
    push_all(asm, [status_frame(0, 0, flags=0)])
    assert asm.push(fd_frame(make_set(1))) == []
    assert sets_of(push_all(asm, classic_frames(make_set(2)))) == []
    c = asm.counters()
    assert c["dropped_clock_unlocked"] == 2
    assert c["clock_unlock_events"] == 1
    push_all(asm, [status_frame(1000 * MS, int(TICKS_PER_S), flags=BoardStatusFlag.CLOCK_LOCKED)])
    assert len(sets_of(asm.push(fd_frame(make_set(3))))) == 1


def test_unhealthy_receivers_are_marked() -> None:
    asm = Assembler()
    (st_,) = asm.push(status_frame(0, 0, healthy=0b11101))
    assert isinstance(st_, BoardStatus)
    assert st_.rx_healthy == 0b11101
    (s,) = sets_of(asm.push(fd_frame(make_set(1, mask=0b11111))))
    assert s.unhealthy_mask == 0b00010
    assert s.usable_mask == 0b11101
    assert asm.counters()["unhealthy_receptions"] == 1
    assert asm.counters()["sets_with_unhealthy"] == 1


def test_reboot_by_flag_resets_the_sequence() -> None:
    asm = Assembler()
    push_all(
        asm,
        [status_frame(0, 0, flags=BoardStatusFlag.CLOCK_LOCKED | BoardStatusFlag.FIRST_AFTER_BOOT)],
    )
    assert asm.counters()["board_reboots"] == 0  # the first status we see: a boot, not a reboot
    push_all(asm, [fd_frame(make_set(i)) for i in range(5)])
    flags = BoardStatusFlag.CLOCK_LOCKED | BoardStatusFlag.FIRST_AFTER_BOOT
    push_all(asm, [status_frame(2000 * MS, 12345, flags=flags)])
    push_all(
        asm,
        [fd_frame(dataclasses.replace(make_set(i), board_seq=i - 100)) for i in range(100, 103)],
    )
    c = asm.counters()
    assert (c["board_reboots"], c["board_reboot_flag"]) == (1, 1)
    assert c["board_seq_gaps"] == 0
    assert c["board_seq_out_of_order"] == 0


def test_reboot_by_board_time_jump() -> None:
    asm = Assembler()
    one_s = int(TICKS_PER_S)
    push_all(asm, [status_frame(0, 5 * one_s), status_frame(1000 * MS, 6 * one_s)])
    assert asm.counters()["board_reboots"] == 0
    push_all(asm, [status_frame(2000 * MS, 1000)])  # the counter restarted
    c = asm.counters()
    assert (c["board_reboots"], c["board_reboot_time_jump"]) == (1, 1)


@pytest.mark.parametrize("gap_s", [1, 3, 9, 17, 30, 100])
def test_no_false_reboot_across_the_board_time_wrap(gap_s: int) -> None:
    asm = Assembler()
    one_s = int(TICKS_PER_S)
    start = (1 << 40) - 2 * one_s
    frames = [
        status_frame(k * gap_s * 1000 * MS + 3 * MS * (k % 2), start + k * gap_s * one_s)
        for k in range(8)
    ]
    push_all(asm, frames)
    assert asm.counters()["board_reboots"] == 0


def test_rx_overflow_is_counted() -> None:
    asm = Assembler()
    push_all(
        asm, [status_frame(0, 0, flags=BoardStatusFlag.CLOCK_LOCKED | BoardStatusFlag.RX_OVERFLOW)]
    )
    assert asm.counters()["board_rx_overflows"] == 1
    assert asm.last_status is not None
    assert asm.last_status.rx_overflow


def test_protocol_version_mismatch_drops_arrivals() -> None:
    asm = Assembler()
    (info,) = asm.push(info_frame(0, version=3))
    assert isinstance(info, BoardInfo)
    msg = protocol_mismatch_message(info)
    assert msg is not None
    assert "version 3" in msg
    assert "accepts 1, 2" in msg
    assert protocol_mismatch_message(info, accepted=(1, 2, 3)) is None
    assert asm.push(fd_frame(make_set(1))) == []
    c = asm.counters()
    assert (c["protocol_version_mismatch"], c["dropped_protocol_mismatch"]) == (1, 1)
    (ok,) = asm.push(info_frame(5000 * MS, version=1))
    assert isinstance(ok, BoardInfo)
    assert protocol_mismatch_message(ok) is None
    assert len(sets_of(asm.push(fd_frame(make_set(2))))) == 1


def test_only_the_accepted_versions_pass() -> None:
    asm = Assembler(protocol_versions=[1])
    (info,) = asm.push(info_frame(0, version=2))
    assert isinstance(info, BoardInfo)
    assert protocol_mismatch_message(info, accepted=asm.protocol_versions) is not None
    assert asm.push(fd_frame(make_set(1))) == []
    assert asm.counters()["dropped_protocol_mismatch"] == 1


def alive(asm: Assembler) -> bool:
    return asm.board_alive  # a function call: mypy does not narrow it between calls


def test_board_lost_after_silence() -> None:
    asm = Assembler(lost_after_ns=3000 * MS)
    assert not alive(asm)
    asm.push(status_frame(0, 0))
    assert alive(asm)
    asm.flush(2000 * MS)
    assert alive(asm)
    asm.flush(3500 * MS)
    asm.flush(4000 * MS)
    assert not alive(asm)
    assert asm.counters()["board_lost"] == 1
    asm.push(status_frame(5000 * MS, int(5 * TICKS_PER_S)))
    assert alive(asm)


@given(st.permutations(list(range(12))), st.lists(st.integers(1, 0xFF), min_size=4, max_size=4))
def test_classic_frames_in_any_order_never_give_a_corrupted_set(
    order: list[int], masks: list[int]
) -> None:
    """Shuffled classic frames (distinct seqs): only genuine sets come out, the rest is counted."""
    sets = [make_set(i, mask=m) for i, m in enumerate(masks)]
    frames = [f for s in sets for f in classic_frames(s, t_ns=MS)]
    frames = (frames * 2)[: max(12, len(frames))]
    shuffled = [frames[i % len(frames)] for i in order] + frames[12:]
    asm = Assembler()
    genuine = {timing(dataclasses.replace(s, host_time_ns=MS)) for s in sets}
    for s in sets_of(push_all(asm, shuffled)):
        assert timing(s) in genuine


def test_from_config_uses_the_can_and_board_sections() -> None:
    from uwb_companion.config import BoardConfig, CanConfig

    asm = Assembler.from_config(
        CanConfig(base_id=0x400),
        BoardConfig(
            head_timeout_ms=5.0, lost_after_s=1.5, protocol_versions=(2,), payload_wait_ms=3.5
        ),
    )
    assert (asm.base_id, asm.head_timeout_ns, asm.lost_after_ns) == (
        0x400,
        5_000_000,
        1_500_000_000,
    )
    assert (asm.protocol_versions, asm.payload_wait_ns) == (frozenset({2}), 3_500_000)
    assert Assembler.from_config(CanConfig(), BoardConfig()).protocol_versions == frozenset({1, 2})
    bc = codec.beacon_config_from(BoardConfig(beacon_interval_ms=50, own_id=0x77, tx_power=12))
    assert bc == codec.BeaconConfig(interval_ms=50, own_id=0x77, tx_power=12)


@given(st.lists(st.booleans(), min_size=1, max_size=300))
def test_lost_fd_frames_are_counted_exactly(kept: list[bool]) -> None:
    """Drop any frames (runs shorter than 128): frames_lost counts exactly the missing ones."""
    kept = [True, *kept, True]
    run = 0
    for k in kept:
        run = 0 if k else run + 1
        if run >= 127:
            return
    sets = [make_set(i) for i in range(len(kept))]
    asm = Assembler()
    got = sets_of(push_all(asm, [fd_frame(s) for s, k in zip(sets, kept, strict=True) if k]))
    assert len(got) == sum(kept)
    assert asm.counters()["frames_lost"] == len(kept) - sum(kept)
    assert asm.counters()["board_seq_out_of_order"] == 0


# ---------------------------------------------------------------------------- batch path


@st.composite
def _mixed_frames(draw: st.DrawFn) -> RawCanFrame:
    """Any frame the board link sees, weighted towards well-formed FD frames."""
    kind = draw(st.sampled_from(["fd"] * 6 + ["fd_odd", "classic", "status", "info", "raw"]))
    t = draw(st.integers(0, 400 * MS))
    if kind in ("fd", "fd_odd"):
        s = dataclasses.replace(draw(arrival_sets()), board_seq=draw(st.integers(0, 6)))
        data = bytearray(codec.encode_arrival_fd(s))
        if draw(st.booleans()):
            data[3] = draw(st.sampled_from([0, data[3]]))  # an empty mask now and then
        f = fd_frame(s, t)
        f = dataclasses.replace(f, data=bytes(data))
        if kind == "fd_odd":  # the flags and lengths the batch path hands to push()
            f = draw(
                st.sampled_from(
                    [
                        dataclasses.replace(f, is_error_frame=True),
                        dataclasses.replace(f, is_remote_frame=True),
                        dataclasses.replace(f, is_extended_id=True),
                        dataclasses.replace(f, data=f.data[:48]),
                        dataclasses.replace(f, arbitration_id=BASE + 0x22),
                    ]
                )
            )
        return f
    if kind == "classic":
        frames = classic_frames(draw(arrival_sets(with_powers=False)), t)
        return frames[draw(st.integers(0, len(frames) - 1))]
    if kind == "status":
        return status_frame(
            t,
            draw(st.integers(0, 1 << 40)),
            healthy=draw(st.sampled_from([0xFF, 0x7F, 0x00, 0x3C])),
            flags=draw(st.sampled_from([1, 0, 3, 5])),
        )
    if kind == "info":
        return info_frame(t, version=draw(st.sampled_from([1, 1, 2])))
    return draw(raw_frames())


def _state(asm: Assembler) -> tuple[object, ...]:
    return (asm.counters(), asm.board_alive, asm.last_status, asm.last_info)


@given(
    st.lists(_mixed_frames(), max_size=80),
    st.lists(st.sampled_from([0, 0, MS, 40 * MS, 120 * MS, 4000 * MS]), min_size=1),
    st.lists(st.integers(1, 30), min_size=1, max_size=10),
    st.integers(0, 400 * MS),
)
def test_push_many_equals_push_one_by_one(
    frames: list[RawCanFrame], steps_ns: list[int], sizes: list[int], now: int
) -> None:
    # host times in bus order, with gaps that expire HEADs and lose the board now and then
    t = 0
    for j, f in enumerate(frames):
        t += steps_ns[j % len(steps_ns)]
        frames[j] = dataclasses.replace(f, host_time_ns=t)
    now += t
    one, many = Assembler(), Assembler()
    i = k = 0
    while i < len(frames):
        batch = frames[i : i + sizes[k % len(sizes)]]
        i += len(batch)
        k += 1
        want = [e for f in batch for e in one.push(f)]
        got = many.push_many(batch)
        # repr: the NaN of an unknown power compares unequal to itself
        assert repr(got) == repr(want)
        assert all(type(e) is type(w) for e, w in zip(got, want, strict=True))
        assert _state(many) == _state(one)
    assert many.push_many([]) == []
    assert repr(many.flush(now)) == repr(one.flush(now))
    assert _state(many) == _state(one)
    # the next frame sees the same state (pending HEAD, frame sequence, duplicates)
    tail = [fd_frame(make_set(i), now) for i in range(3)]
    assert repr(many.push_many(tail)) == repr([e for f in tail for e in one.push(f)])
    assert _state(many) == _state(one)


def test_push_many_sets_are_ordinary_records() -> None:
    s = dataclasses.replace(
        make_set(1, mask=0b1010_0101),
        rx_power_dbm=(-80.0, math.nan, -81.0, math.nan, math.nan, -3.0, math.nan, 127.0),
        fp_power_dbm=(-90.0,) * 8,
    )
    frames = [fd_frame(dataclasses.replace(s, board_seq=b)) for b in range(20)]
    got = sets_of(Assembler().push_many(frames))
    want = sets_of(push_all(Assembler(), frames))
    assert len(got) == 20
    for g, w in zip(got, want, strict=True):
        assert type(g) is ArrivalSet
        assert dataclasses.astuple(g)[:5] == dataclasses.astuple(w)[:5]
        assert repr(g) == repr(w)
        assert dataclasses.replace(g) == g  # validated constructor accepts the same values
        assert hash(g.ticks) == hash(w.ticks)
        with pytest.raises(dataclasses.FrozenInstanceError):
            g.seq = 3  # type: ignore[misc]


@given(st.lists(raw_frames(), max_size=60), st.integers(0, 1 << 62))
def test_arbitrary_frames_through_push_many_give_only_counted_drops(
    frames: list[RawCanFrame], now: int
) -> None:
    asm = Assembler()
    for e in asm.push_many(frames):
        assert isinstance(e, ArrivalSet | BoardStatus | BoardInfo)
    asm.flush(now)
    c = asm.counters()
    assert c["frames"] == len(frames)
    buckets = (
        "error_frames", "other_id", "remote_frames", "wrong_length", "frames_arrival_fd",
        "frames_arrival_head", "frames_arrival_delta", "frames_board_status",
        "frames_board_info", "frames_beacon_config", "frames_arrival_payload",
        "frames_beacon_payload",
    )  # fmt: skip
    assert sum(c[k] for k in buckets) == len(frames)


_FIELDS = tuple(f.name for f in dataclasses.fields(ArrivalSet))


@given(
    st.lists(
        st.tuples(
            arrival_sets() | arrival_sets(with_powers=False),
            st.integers(0, 0xFF),
            st.none() | st.binary(max_size=60),
        ),
        max_size=40,
    )
)
def test_the_batch_constructor_makes_the_validated_records(
    rows: list[tuple[ArrivalSet, int, bytes | None]],
) -> None:
    """_new_arrival_set / _new_arrival_sets (ArrivalSet's slots filled on a plain class, then
    its class set) give what ArrivalSet(...) gives: equal, same repr and hash, the exact type,
    frozen."""
    want = [dataclasses.replace(s, unhealthy_mask=u & s.rx_mask, payload=p) for s, u, p in rows]
    columns = [[getattr(w, name) for w in want] for name in _FIELDS]
    one = [_new_arrival_set(*(getattr(w, name) for name in _FIELDS)) for w in want]
    for got in (one, _new_arrival_sets(*columns)):
        assert repr(got) == repr(want)  # repr: a NaN power is unequal to itself
        for g, w in zip(got, want, strict=True):
            assert type(g) is ArrivalSet
            assert dataclasses.replace(g) == g
            assert dataclasses.astuple(g)[:5] == dataclasses.astuple(w)[:5]
            assert hash(g) == hash(w)
            with pytest.raises(dataclasses.FrozenInstanceError):
                g.seq = 1  # type: ignore[misc]
