"""slcan through a pty: the fast adapter bus against the simulated adapter, in and across
processes."""

from __future__ import annotations

import asyncio
import collections
import csv
import dataclasses
import itertools
import os
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.board.slcan_board_peer import expected_sets, frames_for
from uwb_companion.board import Assembler, codec
from uwb_companion.config import CanConfig
from uwb_companion.errors import ConfigError, SourceError
from uwb_companion.io import can_bus, slcan
from uwb_companion.io.can_bus import CanReader, open_bus
from uwb_companion.io.slcan import FastSlcanBus
from uwb_companion.model import ArrivalSet, RawCanFrame
from uwb_companion.sim.slcan_pty import SlcanPtyPeer, format_slcan_frame, parse_slcan_line

REPO = Path(__file__).resolve().parents[2]


def _timing(s: ArrivalSet) -> tuple[int, int, int, tuple[int, ...]]:
    return (s.emitter_id, s.seq, s.rx_mask, s.ticks)


def _cfg(path: str, *, fd: bool = True) -> CanConfig:
    return CanConfig(
        interface="slcan",
        channel=path,
        fd=fd,
        reopen_backoff_s=0.02,
        reopen_backoff_max_s=0.1,
    )


async def wait_until(predicate: Callable[[], bool], limit_s: float = 5.0) -> None:
    async with asyncio.timeout(limit_s):
        while True:
            if predicate():
                return
            await asyncio.sleep(0.005)


async def collect_sets(
    reader: CanReader, asm: Assembler, n: int, limit_s: float = 10.0
) -> list[ArrivalSet]:
    out: list[ArrivalSet] = []
    async with asyncio.timeout(limit_s):
        while len(out) < n:
            for f in await reader.get_batch():
                out += [e for e in asm.push(f) if isinstance(e, ArrivalSet)]
    return out


@pytest.fixture
def peer(tmp_path: Path) -> Iterator[SlcanPtyPeer]:
    with SlcanPtyPeer(link_path=tmp_path / "ttyUWB0", write_timeout_s=10.0) as p:
        yield p


def test_line_format_round_trip() -> None:
    frames = [
        RawCanFrame(
            arbitration_id=0x300,
            data=bytes(range(64)),
            host_time_ns=1,
            is_fd=True,
            bitrate_switch=True,
        ),
        RawCanFrame(arbitration_id=0x301, data=b"\1\2\3", host_time_ns=1),
        RawCanFrame(
            arbitration_id=0x1ABCDEF, data=b"\xff" * 8, host_time_ns=1, is_extended_id=True
        ),
        RawCanFrame(arbitration_id=0x7FF, data=bytes(12), host_time_ns=1, is_fd=True),
        RawCanFrame(arbitration_id=0x123, data=b"", host_time_ns=1, is_remote_frame=True),
    ]
    assert format_slcan_frame(frames[0]).startswith(b"b300F000102")
    assert format_slcan_frame(frames[1]) == b"t3013010203\r"
    for f in frames:
        assert parse_slcan_line(format_slcan_frame(f)[:-1], 1) == f
    # FD payloads are padded to the next valid length, as adapters do
    odd = RawCanFrame(arbitration_id=0x300, data=b"\1" * 10, host_time_ns=1, is_fd=True)
    assert format_slcan_frame(odd).startswith(b"d3009")
    assert parse_slcan_line(b"t12", 0) is None
    assert parse_slcan_line(b"tXYZ8", 0) is None


@pytest.mark.parametrize(
    "line",
    [b"t 7F1AA", b"t-001AA", b"t+7F1AA", b"t7_F1AA", b"t0x11AA", b"T 12345671AA", b"t7F1 AA",
     b"t7F12AA 1", b"t7F1\tAA", b"b 12F" + b"00" * 64, b"d3009" + b"01" * 11 + b" 1"],
)  # fmt: skip
def test_the_simulators_parser_takes_hex_digits_only(line: bytes) -> None:
    # as the daemon's parser (test_id_digits_int_would_take_are_bad_lines): int(..., 16)
    # and bytes.fromhex took spaces, signs, "_" and "0x"
    assert parse_slcan_line(line, 0) is None


async def test_fd_and_classic_over_the_pty_give_the_same_sets(peer: SlcanPtyPeer) -> None:
    sets = expected_sets(seed=3, count=300)
    async with CanReader(_cfg(peer.path)) as reader:
        await wait_until(lambda: peer.channel_open)
        assert (peer.bitrate_code, peer.data_bitrate_code) == ("S8", "Y5")
        assert peer.write_frames(frames_for(sets, fd=True)) == 300
        fd_sets = await collect_sets(reader, Assembler(), 300)
        classic = frames_for(sets, fd=False)
        assert peer.write_frames(classic) == len(classic)
        classic_sets = await collect_sets(reader, Assembler(), 300)
    want = [_timing(s) for s in sets]
    assert [_timing(s) for s in fd_sets] == want
    assert [_timing(s) for s in classic_sets] == want
    for got, s in zip(fd_sets, sets, strict=True):
        assert got.rx_power_dbm is not None
        assert s.rx_power_dbm is not None
        for i in range(8):
            if s.rx_mask >> i & 1:
                assert got.rx_power_dbm[i] == s.rx_power_dbm[i]


async def test_unplug_and_replug_reopens_the_bus(peer: SlcanPtyPeer) -> None:
    sets = expected_sets(seed=4, count=20)
    async with CanReader(_cfg(peer.path)) as reader:
        await wait_until(lambda: peer.channel_open)
        peer.write_frames(frames_for(sets[:10], fd=True))
        assert len(await collect_sets(reader, Assembler(), 10)) == 10
        peer.unplug()
        await wait_until(lambda: not reader.connected)
        await asyncio.sleep(0.1)  # a few failed reopen attempts while the link is gone
        peer.replug()
        await wait_until(lambda: reader.connected and peer.channel_open)
        peer.write_frames(frames_for(sets[10:], fd=True))
        got = await collect_sets(reader, Assembler(), 10)
        assert [_timing(s) for s in got] == [_timing(s) for s in sets[10:]]
        c = reader.counters()
        assert c["bus_lost"] == 1
        assert c["reopens"] == 1
        assert c["open_failures"] >= 1


async def test_beacon_config_reaches_the_board(peer: SlcanPtyPeer) -> None:
    async with CanReader(_cfg(peer.path)) as reader:
        await wait_until(lambda: peer.channel_open)
        payload = codec.encode_beacon_config(
            codec.BeaconConfig(interval_ms=50, own_id=0x42, tx_power=20)
        )
        reader.send(0x320, payload, False)
        await wait_until(lambda: len(peer.received) == 1)
    f = peer.received[0]
    assert (f.arbitration_id, f.is_fd, f.is_extended_id) == (0x320, False, False)
    assert codec.decode_beacon_config(f.data) == codec.BeaconConfig(
        interval_ms=50, own_id=0x42, tx_power=20
    )


async def test_garbage_lines_are_counted_not_raised(peer: SlcanPtyPeer) -> None:
    async with CanReader(_cfg(peer.path)) as reader:
        await wait_until(lambda: peer.channel_open)
        peer._write_lines([b"tZZZ8\r", b"d300F00\r", b"\x01\x02\r", b"t3011\r"])
        peer.write_frames(frames_for(expected_sets(seed=5, count=3), fd=True))
        got = await collect_sets(reader, Assembler(), 3)
        assert len(got) == 3
        await wait_until(lambda: reader.counters()["slcan_bad_lines"] >= 4)
        assert reader.counters()["bus_lost"] == 0


def test_fast_bus_basics_and_guarded_shutdown(peer: SlcanPtyPeer) -> None:
    bus = open_bus(_cfg(peer.path))
    assert isinstance(bus, FastSlcanBus)
    assert bus.get_version(1.0) == (10, 13)
    with pytest.raises(NotImplementedError):
        bus.fileno()
    peer.unplug()
    bus.shutdown()  # the stock slcan raises here: the adapter is gone


def test_frames_are_dropped_while_the_channel_is_closed(peer: SlcanPtyPeer) -> None:
    frames = frames_for(expected_sets(seed=6, count=5), fd=True)
    assert peer.write_frames(frames) == 0
    assert peer.counters()["frames_dropped_closed"] == 5


def test_missing_device_is_a_source_error(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="cannot open the bus"):
        open_bus(_cfg(str(tmp_path / "nothing")))


@pytest.mark.slow
@pytest.mark.parametrize("classic", [False, True])
async def test_cross_process_board_on_a_pty(tmp_path: Path, classic: bool) -> None:
    """The board (a separate process) on a pty; the reader and assembler in this one."""
    link = tmp_path / "ttyUWB-x"
    count = 2000
    cmd = [
        sys.executable,
        "-m",
        "tests.board.slcan_board_peer",
        "--link",
        str(link),
        "--count",
        str(count),
        "--seed",
        "11",
        "--wait-s",
        "60",
    ]
    if classic:
        cmd.append("--classic")
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = await asyncio.create_subprocess_exec(
        *cmd, cwd=REPO, env=env, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(20):
            line = (await proc.stdout.readline()).decode().split()
        assert line[0] == "READY"
        assert line[1] == str(link)
        asm = Assembler(head_timeout_ns=1_000_000_000)  # host read times on a loaded machine
        t0 = time.monotonic()
        async with CanReader(_cfg(str(link), fd=True)) as reader:
            events: list[object] = []
            sets: list[ArrivalSet] = []
            async with asyncio.timeout(50):
                while len(sets) < count:
                    for f in await reader.get_batch():
                        for e in asm.push(f):
                            events.append(e)
                            if isinstance(e, ArrivalSet):
                                sets.append(e)
            elapsed = time.monotonic() - t0
            reader.send(
                0x320,
                codec.encode_beacon_config(
                    codec.BeaconConfig(interval_ms=100, own_id=7, tx_power=0)
                ),
                False,
            )
            async with asyncio.timeout(20):
                out = []
                while True:
                    raw = await proc.stdout.readline()
                    if not raw:
                        break
                    out.append(raw.decode().strip())
            assert any(x.startswith("BEACON 320 6400070000000000") for x in out), out
        want = expected_sets(seed=11, count=count)
        assert [_timing(s) for s in sets] == [_timing(s) for s in want]
        assert asm.counters()["frames_board_info"] == 1
        assert asm.counters()["frames_board_status"] == 1
        faults = {
            k: v
            for k, v in asm.counters().items()
            if v
            and k
            in (
                "duplicates",
                "board_seq_gaps",
                "wrong_length",
                "other_id",
                "delta_out_of_order",
                "delta_without_head",
                "head_timeout",
                "head_incomplete",
                "dropped_clock_unlocked",
            )
        }
        assert faults == {}
        assert elapsed < 60
    finally:
        if proc.returncode is None:
            proc.kill()
        await proc.wait()


@pytest.mark.slow
async def test_cross_process_simulate_command_on_a_pty(tmp_path: Path) -> None:
    """``uwb-companion simulate --slcan-pty`` in its own process; reader + assembler here."""
    link = tmp_path / "ttyUWB-sim"
    truth_csv = tmp_path / "truth.csv"
    cmd = [
        sys.executable, "-m", "uwb_companion", "simulate", "--slcan-pty", "--slcan-link", str(link),
        "--fd", "--duration-s", "4", "--neighbours", "4", "--rate-hz", "50", "--seed", "3",
        "--truth-csv", str(truth_csv),
    ]  # fmt: skip
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = await asyncio.create_subprocess_exec(
        *cmd, cwd=REPO, env=env, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
    )
    assert proc.stdout is not None
    try:
        async with asyncio.timeout(20):
            line = (await proc.stdout.readline()).decode().strip()
        assert line == f"slcan pty: {link}"
        asm = Assembler()
        sets: list[ArrivalSet] = []
        kinds: set[str] = set()
        async with CanReader(_cfg(str(link), fd=True)) as reader:
            async with asyncio.timeout(30):
                while proc.returncode is None:
                    try:
                        async with asyncio.timeout(0.5):
                            frames = await reader.get_batch()
                    except TimeoutError:
                        continue
                    for f in frames:
                        for e in asm.push(f):
                            kinds.add(type(e).__name__)
                            if isinstance(e, ArrivalSet):
                                sets.append(e)
        async with asyncio.timeout(20):
            await proc.wait()
        assert proc.returncode == 0
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    with truth_csv.open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    heard = {
        (int(r["emitter_id"]), int(r["seq"]), int(r["rx_mask"]))
        for r in rows
        if r["lost"] in ("0", "False") and r["collided"] in ("0", "False")
    }
    got = {(s.emitter_id, s.seq, s.rx_mask) for s in sets}
    assert len(sets) >= 300  # 4 x 50 packets/s for ~3 s after the reader connected
    assert got <= heard
    assert {"ArrivalSet", "BoardStatus"} <= kinds
    c = asm.counters()
    assert c["wrong_length"] == c["other_id"] == c["duplicates"] == 0
    assert c["dropped_clock_unlocked"] == 0


def _ask(port: object, command: bytes) -> bytes:
    """Send one command on a raw serial port and read the answer up to its terminator."""
    import serial

    assert isinstance(port, serial.Serial)
    port.write(command + b"\r")
    out = b""
    deadline = time.monotonic() + 2.0
    while time.monotonic() < deadline:
        got: bytes = port.read(1)
        out += got
        if out.endswith((b"\r", b"\a")):
            return out
    return out


def is_open(peer: SlcanPtyPeer) -> bool:
    return peer.channel_open  # a call: mypy does not narrow it across calls


def test_peer_answers_the_adapter_commands(peer: SlcanPtyPeer) -> None:
    import serial

    with serial.Serial(peer.path, timeout=0.05) as port:
        assert _ask(port, b"V") == b"V1013\r"
        assert _ask(port, b"N") == b"NUWB1\r"
        assert _ask(port, b"F") == b"F00\r"
        assert _ask(port, b"S8") == b"\r"
        assert _ask(port, b"Y5") == b"\r"
        assert _ask(port, b"t3201AA") == b"\a"  # a frame while the channel is closed
        assert _ask(port, b"O") == b"\r"
        assert peer.channel_open
        assert _ask(port, b"t3201AA") == b"z\r"
        assert _ask(port, b"?") == b"\a"
        assert _ask(port, b"C") == b"\r"
        assert not is_open(peer)
        assert _ask(port, b"O") == b"\r"
    # the host closed the port without "C": the peer notices and stops forwarding
    deadline = time.monotonic() + 2.0
    while is_open(peer) and time.monotonic() < deadline:
        time.sleep(0.01)
    assert not is_open(peer)
    assert [f.data for f in peer.received] == [b"\xaa"]
    assert peer.counters()["unknown_commands"] == 1


def _parse(line: bytes, host_time_ns: int = 5) -> tuple[RawCanFrame | None, int]:
    """FastSlcanBus's line parser on a stand-in bus (it only touches ``bad_lines``)."""
    stand_in = type("StandIn", (), {"bad_lines": 0})()
    frame = FastSlcanBus._parse_frame(stand_in, line, host_time_ns)
    return frame, int(stand_in.bad_lines)


def test_lines_parse_straight_into_records() -> None:
    frames = [
        RawCanFrame(
            arbitration_id=0x300,
            data=bytes(range(64)),
            host_time_ns=5,
            is_fd=True,
            bitrate_switch=True,
        ),
        RawCanFrame(arbitration_id=0x301, data=b"\1\2\3", host_time_ns=5),
        RawCanFrame(
            arbitration_id=0x1ABCDEF, data=b"\xff" * 8, host_time_ns=5, is_extended_id=True
        ),
        RawCanFrame(arbitration_id=0x7FF, data=bytes(12), host_time_ns=5, is_fd=True),
        RawCanFrame(
            arbitration_id=0x1FFFFFFF,
            data=bytes(20),
            host_time_ns=5,
            is_fd=True,
            is_extended_id=True,
            bitrate_switch=True,
        ),
        RawCanFrame(arbitration_id=0x123, data=b"", host_time_ns=5, is_remote_frame=True),
    ]
    for f in frames:
        line = format_slcan_frame(f)
        assert line.endswith(b"\r")
        assert _parse(line[:-1]) == (f, 0)
        assert parse_slcan_line(line[:-1], 5) == f  # the simulator's parser agrees
    # answers and NACKs are skipped, not counted
    for answer in (b"", b"z", b"Z", b"V1013", b"\a", b"t3011\a"):
        assert _parse(answer) == (None, 0), answer
    # garbage is counted: bad hex, short lines, an id or length no frame has
    for bad in (
        b"tZZZ8",
        b"t-018" + b"00" * 8,
        b"t800100",
        b"t30",
        b"t3019" + b"00" * 9,
        b"d300F00",
        b"T2000000010FF",
        b"d300G",
        b"\x01\x02",
        b"t3012zz00",
    ):
        assert _parse(bad) == (None, 1), bad


@st.composite
def _line_frames(draw: st.DrawFn) -> RawCanFrame:
    """A data or remote frame of any slcan kind (FD data at a valid FD length)."""
    ext = draw(st.booleans())
    fd = draw(st.booleans())
    remote = not fd and draw(st.booleans())
    if remote:
        data = b""
    elif fd:
        data = draw(st.binary(min_size=8, max_size=8)) * 8
        data = data[: draw(st.sampled_from(codec.FD_LENGTHS))]
    else:
        data = draw(st.binary(max_size=8))
    return RawCanFrame(
        arbitration_id=draw(st.integers(0, 0x1FFFFFFF if ext else 0x7FF)),
        data=data,
        host_time_ns=5,
        is_fd=fd,
        is_extended_id=ext,
        is_remote_frame=remote,
        bitrate_switch=fd and draw(st.booleans()),
    )


@given(st.lists(_line_frames(), min_size=1, max_size=30), st.booleans())
def test_every_kind_of_line_parses_into_validated_records(
    frames: list[RawCanFrame], twice: bool
) -> None:
    """The parser's records (made without RawCanFrame's checks: its slots filled on a plain
    class, then its class set) are the validated constructor's: equal, same hash, the exact
    type, frozen; line by line (_parse_frame) and through the heads memo (_parse_lines)."""
    lines = [format_slcan_frame(f)[:-1] for f in frames]
    bus = _stand_in_bus([])
    got: list[RawCanFrame] = []
    bus._parse_lines(lines * 2 if twice else lines, 5, got)
    one = [_parse(line)[0] for line in lines]
    assert bus.bad_lines == 0
    assert got == (frames * 2 if twice else frames)
    assert one == frames
    for g, w in zip(got + one, (frames * 2 if twice else frames) + frames, strict=True):
        assert type(g) is RawCanFrame
        assert dataclasses.replace(g) == g
        assert hash(g) == hash(w)
        with pytest.raises(dataclasses.FrozenInstanceError):
            g.data = b""  # type: ignore[misc]


_HEX = b"0123456789abcdefABCDEF"
_NOT_HEX = st.one_of(
    st.sampled_from(b" \t\n\x0b\x0c\x1c+-_xX.\x00\xa0\xff"),  # what int(..., 16) takes or trims
    st.integers(0, 255).filter(lambda b: b not in _HEX and b not in b"\r\a"),
)
"""A byte no digit of an slcan line may be (not ``\\r``, which ends a line, nor ``\\a``, which
ends a NACK)."""


@given(_line_frames(), st.sampled_from(["id", "dlc", "data"]), st.data())
def test_a_non_hex_digit_makes_a_bad_line_never_a_frame(
    frame: RawCanFrame, where: str, data: st.DataObject
) -> None:
    """A line whose id, DLC or data digits hold a non-hex byte (one put over a digit, or in
    before one) is a bad line: counted, no frame, no exception; line by line, through the heads
    memo (warm: the good line before and after it) and through reads, and the memo never learns
    its head."""
    line = format_slcan_frame(frame)[:-1]
    n_id = 8 if frame.is_extended_id else 3
    first, last = {  # the digits' positions in the line
        "id": (1, n_id),
        "dlc": (1 + n_id, 1 + n_id),
        "data": (2 + n_id, 1 + n_id + 2 * len(frame.data)),
    }[where]
    if first > last:  # no data digits (a remote frame, or no data): any digit
        first = 1
    pos = data.draw(st.integers(first, last), label="pos")
    byte = bytes((data.draw(_NOT_HEX, label="byte"),))
    over = data.draw(st.booleans(), label="over")
    bad = line[:pos] + byte + line[pos + over :]
    assert _parse(bad) == (None, 1)
    bus = _stand_in_bus([])
    got: list[RawCanFrame] = []
    bus._parse_lines([line, bad, line, bad], 5, got)
    assert got == [frame, frame]
    assert bus.bad_lines == 2
    assert set(bus._std_heads) <= {line[:5]}  # learned from the good line only
    reads = (
        ([line + b"\r" + bad + b"\r" + line + b"\r"], 2),
        ([bad + b"\r", line + b"\r"], 1),
        ([line + b"\r" + bad[:3], bad[3:] + b"\r"], 1),  # the bad line across two reads
    )
    for chunks, n_frames in reads:
        reader = _stand_in_bus(chunks)
        read: list[RawCanFrame] = []
        for _ in range(len(chunks) + 2):
            read += reader.recv_frames(64, 0)
        assert [dataclasses.replace(f, host_time_ns=5) for f in read] == [frame] * n_frames
        assert reader.bad_lines == 1


def test_id_digits_int_would_take_are_bad_lines() -> None:
    """The reviewer's lines: int(digits, 16) takes spaces, signs, "_" and "0x"; each is a bad
    line, line by line and through the heads memo (which must not learn it)."""
    fd = b"00" * 64
    for bad in (
        b"t 7F1AA",
        b"t7F 1AA",
        b"t-001AA",
        b"t+7F1AA",
        b"t7_F1AA",
        b"t0x11AA",
        b"t\t7F1AA",
        b"T 12345671AA",
        b"T1_2345671AA",
        b"T0x1234561AA",
        b"r 7F0",
        b"b 12F" + fd,
        b"d0x1F" + fd,
        b"b+12F" + fd,
    ):
        assert _parse(bad) == (None, 1), bad
        bus = _stand_in_bus([])
        got: list[RawCanFrame] = []
        bus._parse_lines([bad, bad], 5, got)
        assert (got, bus.bad_lines, bus._std_heads) == ([], 2, {}), bad


def test_frames_of_one_read_share_its_host_time(peer: SlcanPtyPeer) -> None:
    bus = open_bus(_cfg(peer.path))
    assert isinstance(bus, FastSlcanBus)
    try:
        deadline = time.monotonic() + 5.0
        while not peer.channel_open and time.monotonic() < deadline:
            time.sleep(0.005)
        frames = frames_for(expected_sets(seed=7, count=20), fd=True)
        before_ns = time.monotonic_ns()
        assert peer.write_frames(frames) == len(frames)
        got: list[RawCanFrame] = []
        first = bus.recv_frames(3, 1.0)  # at most max_frames; the rest stay queued
        assert 1 <= len(first) <= 3
        got += first
        while len(got) < len(frames) and time.monotonic() < deadline:
            got += bus.recv_frames(1000, 0.2)
        after_ns = time.monotonic_ns()
        assert [(f.arbitration_id, f.data) for f in got] == [
            (f.arbitration_id, f.data) for f in frames
        ]
        stamps = [f.host_time_ns for f in got]
        assert stamps == sorted(stamps)  # never backwards
        assert before_ns <= stamps[0]
        assert stamps[-1] <= after_ns
        # one clock reading per read, not per frame: far fewer distinct stamps than frames
        assert len(set(stamps)) < len(frames)
        assert bus.recv_frames(10, 0.0) == []  # nothing left, no wait
        assert bus.bad_lines == 0
    finally:
        bus.shutdown()


async def test_a_crash_in_the_slcan_read_reaches_the_consumer(peer: SlcanPtyPeer) -> None:
    def broken(max_frames: int, timeout: float | None) -> list[RawCanFrame]:
        raise RuntimeError("a bug in the parser")

    def factory(cfg: CanConfig) -> FastSlcanBus:
        bus = open_bus(cfg)
        assert isinstance(bus, FastSlcanBus)
        bus.recv_frames = broken  # type: ignore[method-assign]
        return bus

    async with CanReader(_cfg(peer.path), bus_factory=factory) as reader:
        with pytest.raises(SourceError, match="a bug in the parser"):
            async with asyncio.timeout(5.0):
                await reader.get_batch()
        assert not reader.connected


# ---------------------------------------------------------------------------- batch parsing


def _fd64_line(aid: int = 0x300, *, brs: bool = True, fill: int = 0) -> bytes:
    frame = RawCanFrame(
        arbitration_id=aid,
        data=bytes((fill + k) & 0xFF for k in range(64)),
        host_time_ns=0,
        is_fd=True,
        bitrate_switch=brs,
    )
    return format_slcan_frame(frame)


def _odd_lines() -> list[bytes]:
    """Lines next to the FD64 shape: each must parse exactly as :meth:`_parse_frame` says."""
    ok = _fd64_line()
    return [
        _fd64_line(brs=False),
        _fd64_line(0x7FF),
        _fd64_line(0x123, fill=9).lower(),
        b"B" + ok[1:],  # extended kinds: another layout
        b"D" + ok[1:],
        ok[:1] + b"800" + ok[4:],  # an id above 0x7FF
        ok[:1] + b"FFF" + ok[4:],
        ok[:1] + b" 30" + ok[4:],  # int() takes these digits, unhexlify does not
        ok[:1] + b"+30" + ok[4:],
        ok[:4] + b"E" + ok[5:],  # DLC 14: 48 bytes, the line is too long
        ok[:4] + b"f" + ok[5:],
        ok[:50] + b"G" + ok[51:],  # not hex
        ok[:-2] + b"\a",  # a NACK's bell at the end
        ok[:-1] + b"00\r",  # trailing digits (ignored by the line parser)
        b"t3118" + b"01" * 8 + b"\r",  # BOARD_STATUS, classic
        b"z\r",
        b"\r",
        b"\x01\x02\r",
    ]


def _fd_line(aid: int = 0x305, size: int = 24, *, brs: bool = True, fill: int = 0) -> bytes:
    """A standard-id FD line of ``size`` bytes (protocol 2's ARRIVAL_PAYLOAD is 24 or 20)."""
    frame = RawCanFrame(
        arbitration_id=aid,
        data=bytes((fill + k) & 0xFF for k in range(size)),
        host_time_ns=0,
        is_fd=True,
        bitrate_switch=brs,
    )
    return format_slcan_frame(frame)


def _odd_short_fd_lines() -> list[bytes]:
    """Lines next to the shorter FD shapes: each must parse as :meth:`_parse_frame` says."""
    ok = _fd_line()  # "b305C" + 48 digits
    return [
        _fd_line(0x305, 0),
        _fd_line(0x7FF, 8, brs=False),
        _fd_line(0x10, 12).lower(),
        ok[:4] + b"B" + ok[5:],  # DLC 11 (20 bytes): the line is too long
        ok[:4] + b"D" + ok[5:],  # DLC 13 (32 bytes): too short
        ok[:4] + b"c" + ok[5:],
        ok[:1] + b"+30" + ok[4:],
        ok[:20] + b"x" + ok[21:],  # not hex
        ok[:-1] + b"1234\r",  # a timestamp
        ok[:-2] + b"\a",
    ]


_LINE = st.one_of(
    st.builds(
        _fd64_line, st.sampled_from([0x300, 0x300, 0x300, 0x301, 0x0]), fill=st.integers(0, 255)
    ),
    st.builds(
        _fd_line,
        st.sampled_from([0x305, 0x305, 0x7FF]),
        st.sampled_from([24, 20, 0, 8, 48]),
        brs=st.booleans(),
        fill=st.integers(0, 255),
    ),
    st.sampled_from(_odd_lines()),
    st.sampled_from(_odd_short_fd_lines()),
    # a line cut in two by a \r: the two pieces are lines of their own
    st.builds(
        lambda line, i: line[:i] + b"\r" + line[i + 1 :], st.just(_fd64_line()), st.integers(1, 132)
    ),
)


def _stand_in_bus(chunks: list[bytes]) -> FastSlcanBus:
    """A FastSlcanBus without a port: its reads return ``chunks``, then nothing."""
    bus = FastSlcanBus.__new__(FastSlcanBus)
    bus._init_parser()
    bus.serialPortOrig = None
    it = iter(chunks)

    def read_chunk(port: object, fd: object, deadline: object) -> bytes:
        return next(it, b"")

    bus._read_chunk = read_chunk  # type: ignore[method-assign]
    return bus


def _reference(stream: bytes) -> tuple[list[RawCanFrame], int]:
    """Line by line with the reference parser: ``\\r`` ends a line, a bell ends it too (kept)."""
    frames: list[RawCanFrame] = []
    bad = 0
    start = 0
    for i, byte in enumerate(stream):
        if byte in (13, 7):
            frame, n_bad = _parse(stream[start : i + (byte == 7)], 0)
            bad += n_bad
            if frame is not None:
                frames.append(frame)
            start = i + 1
    return frames, bad


@given(
    st.lists(_LINE, max_size=120),
    st.lists(st.integers(0, 6000), max_size=12),
    st.booleans(),
    st.sampled_from([1, 3, 50, 4096]),
)
def test_reads_parse_as_the_line_parser_says(
    lines: list[bytes], cuts: list[int], aligned: bool, max_frames: int
) -> None:
    stream = b"".join(lines)
    if aligned:  # reads that end at line ends (the batch path), or anywhere
        ends = sorted({sum(len(x) for x in lines[: c % (len(lines) + 1)]) for c in cuts})
    else:
        ends = sorted({c % (len(stream) + 1) for c in cuts})
    bounds = [0, *ends, len(stream)]
    chunks = [stream[a:b] for a, b in itertools.pairwise(bounds) if b > a]
    bus = _stand_in_bus(chunks)
    got: list[RawCanFrame] = []
    for _ in range(len(chunks) + len(lines) + 2):
        batch = bus.recv_frames(max_frames, 0)
        assert len(batch) <= max_frames
        assert len({f.host_time_ns for f in batch}) <= 1 or len(chunks) > 1
        got += batch
    want, bad = _reference(stream)
    assert [dataclasses.replace(f, host_time_ns=0) for f in got] == want
    assert bus.bad_lines == bad
    assert all(type(f) is RawCanFrame for f in got)
    assert all(dataclasses.replace(f) == f for f in got)  # the validated constructor agrees


def test_a_line_without_end_is_bounded_counted_and_dropped() -> None:
    good = _fd64_line(0x300, fill=7)
    junk = b"A" * 65536  # e.g. a serial console, not an slcan adapter: no \r for megabytes
    chunks = [good, *([junk] * 160), b"AAAA\r" + good, good]  # 10 MiB without a \r
    bus = _stand_in_bus(chunks)
    got: list[RawCanFrame] = []
    peak = 0
    for _ in range(len(chunks) + 4):
        got += bus.recv_frames(64, 0)
        peak = max(peak, len(bus._rxbuf))
    assert peak <= 160 + 65536  # never more than the bound and one read
    assert len(bus._rxbuf) == 0
    assert bus.long_lines == 1
    assert bus.bad_lines == 1  # one overlong line: one drop
    assert len(got) == 3  # the frames before and after it
    assert got[0].data == got[1].data == got[2].data


def test_the_slcan_bus_lives_in_its_own_module_and_keeps_its_old_name() -> None:
    """issue 17: the slcan bus is ``io/slcan.py``; ``can_bus.FastSlcanBus`` still imports, and
    ``open_bus`` builds it for ``interface = "slcan"``."""
    assert can_bus.FastSlcanBus is slcan.FastSlcanBus
    assert FastSlcanBus.__module__ == "uwb_companion.io.slcan"
    assert "FastSlcanBus" in can_bus.__all__
    with pytest.raises(ConfigError, match="not an slcan rate"):
        can_bus.check_can_config(CanConfig(interface="slcan", channel="/dev/null", bitrate=42))


def test_a_read_of_fd64_sized_lines_with_an_inner_cr_goes_line_by_line() -> None:
    """A read of 134 bytes ending in \\r looks like one 64-byte FD line, but a \\r inside it
    makes two garbage lines: the batch path must not decode it as one frame."""
    line = _fd64_line(0x300, fill=3)
    broken = line[:70] + b"\r" + line[71:]
    for chunks in ([broken], [line + broken + line]):
        bus = _stand_in_bus(chunks)
        got = bus.recv_frames(64, 0) + bus.recv_frames(64, 0)
        want, bad = _reference(b"".join(chunks))
        assert [dataclasses.replace(f, host_time_ns=0) for f in got] == want
        assert bus.bad_lines == bad == 2


def _mutations(line: bytes) -> list[bytes]:
    """A good line, and lines one byte away from it (each a line of its own: ``\\r`` kept)."""
    body = line[:-1]
    out = [line, body[:5] + b"\r" + body[6:] + b"\r", body[:-3] + b"\r" + body[-2:] + b"\r"]
    out += [
        body[:i] + b + body[i + 1 :] + b"\r"
        for i in (0, 1, 3, 4, 5, len(body) - 1)
        for b in (b"B", b"D", b"t", b"8", b"F", b"0", b"x", b"\r")
    ]
    out.append(body + b"0\r")  # one digit too many
    out.append(body[:-1] + b"\r")  # one too few
    return out


_BOARD_STREAM = st.sampled_from([20, 24, 0]).flatmap(
    lambda size: st.lists(
        st.tuples(
            st.builds(_fd64_line, st.sampled_from([0x300, 0x300, 0x7FF]), fill=st.integers(0, 255)),
            st.builds(
                _fd_line,
                st.sampled_from([0x305, 0x305, 0x123]),
                st.just(size),
                brs=st.booleans(),
                fill=st.integers(0, 255),
            ),
        ),
        min_size=1,
        max_size=40,
    )
)
"""The board's stream: each ARRIVAL_FD line, then its ARRIVAL_PAYLOAD (one size a stream)."""


@given(
    _BOARD_STREAM,
    st.booleans(),
    st.booleans(),
    st.lists(st.tuples(st.integers(0, 80), st.integers(0, 2) | st.integers(0, 400)), max_size=3),
)
def test_the_read_fast_path_is_the_line_parser(
    pairs: list[tuple[bytes, bytes]],
    start_with_payload: bool,
    end_with_fd: bool,
    faults: list[tuple[int, int]],
) -> None:
    """The batch path (_fd64_chunk) on whole-line reads like the board's (ARRIVAL_FD +
    ARRIVAL_PAYLOAD, or one kind alone), some with a line replaced by a near miss: either it
    declines (nothing appended), or its frames are the line parser's and that parser finds no
    bad line."""
    lines = [x for pair in pairs for x in pair]
    if start_with_payload:
        lines = lines[1:]
    if end_with_fd and len(lines) > 1:
        lines = lines[:-1]
    for where, which in faults:  # a near miss instead of a line
        if lines:
            j = where % len(lines)
            near = _mutations(lines[j])
            lines[j] = near[which % len(near)]
    for read in (b"".join(lines), b"".join(lines[::2]), b"".join(lines[1::2])):
        if not read:
            continue
        want, bad = _reference(read)
        for room in (len(want), 4096, max(len(want) - 1, 0)):
            got = [RawCanFrame(arbitration_id=1, data=b"", host_time_ns=0)]  # stays first
            took = FastSlcanBus._fd64_chunk(read, 7, got, room)
            if not took:
                assert len(got) == 1
                continue
            assert bad == 0
            assert len(want) <= room
            assert [dataclasses.replace(f, host_time_ns=0) for f in got[1:]] == want
            assert all(f.host_time_ns == 7 and type(f) is RawCanFrame for f in got[1:])
            assert all(dataclasses.replace(f) == f for f in got[1:])
    fd64 = [x for x in lines if len(x) == 134]
    if not faults and fd64:  # the board's protocol-1 stream: the fast path takes it
        assert FastSlcanBus._fd64_chunk(b"".join(fd64), 7, [], 4096)


@given(
    _BOARD_STREAM,
    st.lists(st.tuples(st.integers(0, 80), st.integers(0, 2) | st.integers(0, 400)), max_size=6),
)
def test_the_line_fast_path_is_the_line_parser(
    pairs: list[tuple[bytes, bytes]], faults: list[tuple[int, int]]
) -> None:
    """_parse_lines (its heads memo warm: the stream twice) on the board's lines with near
    misses of the same heads: the line parser's frames and bad-line count, line by line."""
    lines = [x for pair in pairs for x in pair]
    for where, which in faults:
        j = where % len(lines)
        near = _mutations(lines[j])
        lines[j] = near[which % len(near)]
    stream = b"".join(lines) * 2
    bus = _stand_in_bus([])
    parts = stream.split(b"\r")[:-1]
    got: list[RawCanFrame] = []
    bus._parse_lines(collections.deque(parts), 0, got)
    want, bad = _reference(stream)
    assert got == want
    assert bus.bad_lines == bad
    assert all(type(f) is RawCanFrame and dataclasses.replace(f) == f for f in got)


@given(
    _BOARD_STREAM,
    st.lists(st.tuples(st.integers(0, 1 << 16), st.booleans()), max_size=5),
    st.lists(st.integers(0, 1 << 16), max_size=40),
    st.sampled_from([1, 2, 7, 33, 4096]),
)
def test_a_board_stream_with_a_cr_anywhere_reads_as_the_line_parser_says(
    pairs: list[tuple[bytes, bytes]],
    crs: list[tuple[int, bool]],
    cuts: list[int],
    max_frames: int,
) -> None:
    """The board's protocol-2 stream (ARRIVAL_FD, ARRIVAL_PAYLOAD, ...) with a \\r put in, or
    written over a byte, at any position, read in pieces cut anywhere, at most ``max_frames``
    a call: the frames and the bad-line count of the line parser, whatever path each read
    takes (the heads memo, a line straddling two reads, lines queued beyond ``max_frames``)."""
    stream = bytearray(b"".join(x for pair in pairs for x in pair))
    for where, over in crs:
        i = where % (len(stream) + 1)
        stream[i : i + over] = b"\r"
    data = bytes(stream)
    ends = sorted({c % (len(data) + 1) for c in cuts})
    chunks = [data[a:b] for a, b in itertools.pairwise([0, *ends, len(data)]) if b > a]
    bus = _stand_in_bus(chunks)
    got: list[RawCanFrame] = []
    for _ in range(len(chunks) + len(pairs) * 2 + 2):
        batch = bus.recv_frames(max_frames, 0)
        assert len(batch) <= max_frames
        got += batch
    want, bad = _reference(data)
    assert [dataclasses.replace(f, host_time_ns=0) for f in got] == want
    assert bus.bad_lines == bad
    assert all(type(f) is RawCanFrame for f in got)
