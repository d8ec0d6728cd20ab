"""Assembler, protocol 2: a packet's payload joins its set; every payload fault counted."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

from hypothesis import given
from hypothesis import strategies as st

from tests.board.test_assembler import (
    BASE,
    MS,
    classic_frames,
    fd_frame,
    info_frame,
    make_set,
    push_all,
    sets_of,
    timing,
)
from uwb_companion.board import Assembler, BoardEvent, codec
from uwb_companion.model import ArrivalSet, RawCanFrame

P16 = bytes(range(1, 17))


def payload_frames(
    s: ArrivalSet, payload: bytes = P16, *, fd: bool = True, dt_ns: int = 100_000
) -> list[RawCanFrame]:
    return [
        RawCanFrame(
            arbitration_id=BASE + off, data=d, host_time_ns=s.host_time_ns + dt_ns, is_fd=fd
        )
        for off, d in codec.encode_arrival_payload(s.emitter_id, s.seq, payload, fd=fd)
    ]


def v2() -> Assembler:
    asm = Assembler()
    asm.push(info_frame(0, version=2))
    return asm


def faults(asm: Assembler) -> dict[str, int]:
    return {
        k: v
        for k, v in asm.counters().items()
        if v and (k.startswith("payload_") or k in ("duplicates", "other_id", "wrong_length"))
    }


def payloads(events: Sequence[BoardEvent]) -> list[tuple[int, bytes | None]]:
    return [(s.seq, s.payload) for s in sets_of(events)]


def test_fd_payload_joins_its_set() -> None:
    asm = v2()
    s = make_set(1)
    assert asm.push(fd_frame(s)) == []  # waits for its payload
    assert asm.held is not None
    (got,) = push_all(asm, payload_frames(s))
    assert isinstance(got, ArrivalSet)
    assert got.payload == P16
    assert timing(got) == timing(s)
    c = asm.counters()
    assert (c["sets_held"], c["sets_with_payload"], c["frames_arrival_payload"]) == (1, 1, 1)
    assert faults(asm) == {}


def test_classic_payload_segments_join_their_set() -> None:
    asm = v2()
    s = make_set(2)
    assert push_all(asm, classic_frames(s)) == []
    out = push_all(asm, payload_frames(s, fd=False))
    # three segments of 6: the payload with its zero padding (the format says the length)
    assert payloads(out) == [(2, P16 + b"\0\0")]
    assert faults(asm) == {}


def test_a_set_without_payload_goes_out_with_the_next_board_frame_or_the_wait() -> None:
    asm = v2()
    a, b = make_set(1), make_set(2)
    assert asm.push(fd_frame(a)) == []
    # the next packet's frame ends the wait: a goes out first, then b waits in turn
    assert payloads(asm.push(fd_frame(b))) == [(1, None)]
    wait = asm.payload_wait_ns
    assert asm.flush(b.host_time_ns + wait) == []  # not yet
    assert payloads(asm.flush(b.host_time_ns + wait + 1)) == [(2, None)]
    assert asm.held is None
    c = asm.counters()
    assert (c["sets_held"], c["sets_no_payload"], c["sets"]) == (2, 2, 2)


def test_a_status_frame_ends_the_wait_and_keeps_the_order() -> None:
    from tests.board.test_assembler import status_frame

    asm = v2()
    s = make_set(1)
    asm.push(fd_frame(s))
    out = asm.push(status_frame(s.host_time_ns + 1, 0))
    assert [type(e).__name__ for e in out] == ["ArrivalSet", "BoardStatus"]


def test_our_own_beacon_frames_do_not_end_the_wait() -> None:
    asm = v2()
    s = make_set(1)
    asm.push(fd_frame(s))
    for off, d in codec.encode_beacon_payload(P16, fd=False):
        assert asm.push(RawCanFrame(arbitration_id=BASE + off, data=d, host_time_ns=1)) == []
    assert payloads(push_all(asm, payload_frames(s))) == [(1, P16)]
    assert asm.counters()["frames_beacon_payload"] == 3


def test_a_payload_too_late_is_dropped_and_the_set_keeps_its_timestamps() -> None:
    asm = v2()
    s = make_set(1)
    asm.push(fd_frame(s))
    late = payload_frames(s, dt_ns=asm.payload_wait_ns + 1)
    assert payloads(push_all(asm, late)) == [(1, None)]
    assert faults(asm) == {"payload_late_dropped": 1}


def test_orphan_and_malformed_payloads_are_counted() -> None:
    asm = v2()
    s, other = make_set(1), make_set(7)
    asm.push(fd_frame(s))
    # another packet's payload: s goes out without one, the payload is an orphan
    assert payloads(push_all(asm, payload_frames(other))) == [(1, None)]
    assert faults(asm) == {"payload_orphan_dropped": 1}
    asm.push(fd_frame(make_set(2)))
    bad = RawCanFrame(
        arbitration_id=BASE + codec.ARRIVAL_PAYLOAD_OFFSET,
        data=bytes.fromhex("1200021f") + bytes(8),  # length 31 in a 12-byte frame
        host_time_ns=3 * MS,
        is_fd=True,
    )
    assert asm.push(bad) == []
    short = dataclasses.replace(bad, data=b"\1\2")
    assert asm.push(short) == []
    assert faults(asm) == {"payload_orphan_dropped": 1, "payload_bad_length": 1, "wrong_length": 1}
    # the set still goes out
    assert len(sets_of(asm.flush(10 * MS))) == 1


def test_classic_segment_faults() -> None:
    def run(segments: list[int]) -> tuple[list[tuple[int, bytes | None]], dict[str, int]]:
        asm = v2()
        s = make_set(3)
        segs = payload_frames(s, fd=False)
        out = push_all(asm, classic_frames(s))
        out += push_all(asm, [segs[k] for k in segments])
        out += asm.flush(1 << 40)
        return payloads(out), faults(asm)

    assert run([0, 1, 2]) == ([(3, P16 + b"\0\0")], {})
    assert run([0, 0, 1, 2]) == ([(3, P16 + b"\0\0")], {"payload_segment_duplicates": 1})
    assert run([0, 2]) == ([(3, None)], {"payload_segments_lost": 1})
    assert run([1, 2]) == ([(3, None)], {"payload_segments_lost": 1})
    assert run([0, 1]) == ([(3, None)], {"payload_incomplete": 1})
    assert run([1, 0, 2]) == ([(3, None)], {"payload_segments_lost": 1})
    assert run([0, 1, 0]) == ([(3, None)], {"payload_segment_out_of_order": 1})
    # a segment whose seq is not the waiting set's
    asm = v2()
    s = make_set(3)
    push_all(asm, classic_frames(s))
    stray = payload_frames(make_set(9), fd=False)
    assert payloads(push_all(asm, stray)) == [(3, None)]
    assert faults(asm) == {"payload_orphan_dropped": 1}  # once per payload, not per segment
    bad = RawCanFrame(
        arbitration_id=BASE + codec.ARRIVAL_PAYLOAD_OFFSET, data=bytes(8), host_time_ns=1
    )
    assert asm.push(bad) == []
    assert faults(asm)["payload_bad_segment"] == 1


def test_a_repeated_payload_is_a_duplicate() -> None:
    asm = v2()
    s = make_set(1)
    asm.push(fd_frame(s))
    frames = payload_frames(s)
    assert payloads(push_all(asm, frames + frames)) == [(1, P16)]
    assert faults(asm) == {"duplicates": 1}


def test_emitters_without_payloads_stop_waiting_and_are_learned_again() -> None:
    asm = v2()
    # emitter 0x10 (make_set(i) for i % 3 == 0) never sends a payload
    out: list[BoardEvent] = []
    for i in range(0, 30, 3):
        out += asm.push(fd_frame(make_set(i)))
    c = asm.counters()
    assert c["sets_held"] == 3  # after 3 sets without payload, its sets go out at once
    assert len(sets_of(out)) == 10
    assert asm.held is None
    # then it starts sending payloads: the first is late, the next ones join their sets
    s = make_set(30)
    assert len(sets_of(asm.push(fd_frame(s)))) == 1
    assert push_all(asm, payload_frames(s)) == []
    assert faults(asm) == {"payload_late_dropped": 1}
    t = make_set(33)
    asm.push(fd_frame(t))
    assert payloads(push_all(asm, payload_frames(t))) == [(33, P16)]


def test_protocol_1_board_no_set_waits_and_payload_frames_are_dropped() -> None:
    asm = Assembler()
    asm.push(info_frame(0, version=1))
    s = make_set(1)
    assert payloads(asm.push(fd_frame(s))) == [(1, None)]
    assert push_all(asm, payload_frames(s)) == []
    c = asm.counters()
    assert (c["sets_held"], c["payload_dropped_protocol_1"]) == (0, 1)


def test_before_any_board_info_sets_do_not_wait() -> None:
    # a board not heard yet may be protocol 1: nothing waits until its emitter shows payloads
    asm = Assembler()
    s = make_set(1)
    assert payloads(asm.push(fd_frame(s))) == [(1, None)]
    assert push_all(asm, payload_frames(s)) == []
    assert faults(asm) == {"payload_late_dropped": 1}
    t = make_set(4)  # the same emitter: now it waits
    asm.push(fd_frame(t))
    assert payloads(push_all(asm, payload_frames(t))) == [(4, P16)]


# ---------------------------------------------------------------------------- properties


@st.composite
def packets(
    draw: st.DrawFn, n_max: int = 12, *, all_carry: bool = False
) -> list[tuple[ArrivalSet, bytes | None, bool]]:
    """Packets of 3 emitters: (set, payload or None, fd)."""
    n = draw(st.integers(1, n_max))
    out = []
    for i in range(n):
        s = make_set(i)
        some = st.binary(min_size=1, max_size=24)
        pay = draw(some if all_carry else st.one_of(st.none(), some))
        out.append((s, pay, draw(st.booleans())))
    return out


def _frames(pk: list[tuple[ArrivalSet, bytes | None, bool]]) -> list[RawCanFrame]:
    frames: list[RawCanFrame] = []
    for s, pay, fd in pk:
        frames += [fd_frame(s)] if fd else classic_frames(s)
        if pay is not None:
            frames += payload_frames(s, pay, fd=fd)
    return frames


def _as_received(pay: bytes, fd: bool) -> bytes:
    """A payload as the assembler gives it: classic segments keep their zero padding."""
    return pay if fd else pay + bytes(-(-len(pay) // 6) * 6 - len(pay))


def _run(pk: list[tuple[ArrivalSet, bytes | None, bool]]) -> list[ArrivalSet]:
    asm = v2()
    return sets_of(asm.push_many(_frames(pk)) + asm.flush(1 << 50))


@given(st.booleans(), st.data())
def test_packets_in_any_order_give_the_same_sets_and_payloads(
    all_carry: bool, data: st.DataObject
) -> None:
    pk = data.draw(packets(all_carry=all_carry))
    shuffled = data.draw(st.permutations(pk))
    own = {(s.seq, s.emitter_id): (pay, fd) for s, pay, fd in pk}
    runs = [_run(pk), _run(shuffled)]
    assert (
        sorted(map(timing, runs[0]))
        == sorted(map(timing, runs[1]))
        == sorted(timing(s) for s, _p, _f in pk)
    )
    for sets in runs:
        for s in sets:
            pay, fd = own[(s.seq, s.emitter_id)]
            if s.payload is not None:  # never another packet's payload
                assert pay is not None
                assert s.payload == _as_received(pay, fd)
            elif all_carry:  # every emitter carries payloads: every one is found, in any order
                raise AssertionError(f"payload of {timing(s)} not found")


@given(
    packets(),
    st.lists(st.integers(0, 200), max_size=6),
    st.lists(st.integers(1, 30), min_size=1, max_size=6),
    st.integers(0, 2),
)
def test_push_many_equals_push_with_payloads(
    pk: list[tuple[ArrivalSet, bytes | None, bool]],
    drops: list[int],
    sizes: list[int],
    version: int,
) -> None:
    frames = _frames(pk)
    for d in drops:  # lose or repeat some frames
        if frames:
            j = d % len(frames)
            if d % 2:
                del frames[j]
            else:
                frames.insert(j, frames[j])
    head = [info_frame(0, version=version)] if version else []
    one, many = Assembler(), Assembler()
    frames = head + frames
    i = k = 0
    while i < len(frames):
        batch = frames[i : i + sizes[k % len(sizes)]]
        i += len(batch)
        k += 1
        want = [e for f in batch for e in one.push(f)]
        assert repr(many.push_many(batch)) == repr(want)
        assert many.counters() == one.counters()
        assert repr(many.held) == repr(one.held)
    assert repr(many.flush(1 << 50)) == repr(one.flush(1 << 50))
    assert many.counters() == one.counters()


def test_a_large_batch_with_payloads_gives_ordinary_records() -> None:
    """40 FD packets and their payloads in one push_many (the sets are then filled field by
    field): the records push gives, one by one, and the validated constructor accepts."""
    pk: list[tuple[ArrivalSet, bytes | None, bool]] = [
        (dataclasses.replace(make_set(i), board_seq=i), bytes([i, 1, 2, i]) * 4, True)
        for i in range(40)
    ]
    frames = _frames(pk)
    many, one = v2(), v2()
    got = sets_of(many.push_many(frames) + many.flush(1 << 50))
    want = sets_of([e for f in frames for e in one.push(f)] + one.flush(1 << 50))
    assert len(got) == 40
    assert repr(got) == repr(want)
    assert many.counters() == one.counters()
    for g in got:
        assert type(g) is ArrivalSet
        assert dataclasses.replace(g) == g
        assert g.payload is not None
