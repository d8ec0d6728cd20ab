"""CAN I/O shell on the virtual bus: explicit config, bounded reader, errors, reopen, stop."""

from __future__ import annotations

import asyncio
import itertools
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import can
import pytest
from can.interfaces.virtual import VirtualBus

from uwb_companion.config import CanConfig
from uwb_companion.errors import ConfigError, SourceError
from uwb_companion.io import can_bus
from uwb_companion.io.can_bus import CanReader, FastSlcanBus, open_bus
from uwb_companion.model import RawCanFrame

_counter = [0]


def _channel() -> str:
    _counter[0] += 1
    return f"uwb-test-{time.monotonic_ns()}-{_counter[0]}"


def _cfg(**kw: Any) -> CanConfig:
    base: dict[str, Any] = {
        "interface": "virtual",
        "channel": _channel(),
        "fd": True,
        "reopen_backoff_s": 0.01,
        "reopen_backoff_max_s": 0.05,
    }
    base.update(kw)
    return CanConfig(**base)


def _msg(i: int, *, fd: bool = True) -> can.Message:
    return can.Message(
        arbitration_id=0x300 + (i % 3),
        data=i.to_bytes(4, "little") * (16 if fd else 2),
        is_fd=fd,
        bitrate_switch=fd,
        is_extended_id=False,
    )


async def _collect(reader: CanReader, n: int, limit_s: float = 5.0) -> list[RawCanFrame]:
    out: list[RawCanFrame] = []
    async with asyncio.timeout(limit_s):
        while len(out) < n:
            out += await reader.get_batch()
    return out


async def wait_until(predicate: Callable[[], bool], limit_s: float = 5.0) -> None:
    """Poll a condition the reader thread changes (bounded)."""
    async with asyncio.timeout(limit_s):
        while True:
            if predicate():
                return
            await asyncio.sleep(0.005)


class ScriptedBus(can.BusABC):
    """A bus whose recv follows a script: messages, then an exception or silence."""

    def __init__(self, messages: list[can.Message], error: BaseException | None = None) -> None:
        self._messages = list(messages)
        self._error = error
        self.sent: list[can.Message] = []
        self.shut = False
        super().__init__(channel="scripted")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._messages:
            return self._messages.pop(0), False
        if self._error is not None:
            raise self._error
        time.sleep(min(timeout or 0.0, 0.01))
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:  # noqa: ARG002
        self.sent.append(msg)

    def shutdown(self) -> None:
        self.shut = True
        super().shutdown()


# ---------------------------------------------------------------------------- explicit config


def test_open_bus_reads_no_canrc_and_no_environment(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    (tmp_path / ".canrc").write_text("[default]\ninterface = socketcan\nchannel = nope\n")
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    monkeypatch.setenv("CAN_CHANNEL", "bogus0")
    monkeypatch.setenv("CAN_BITRATE", "1")
    monkeypatch.setenv("CAN_CONFIG", '{"receive_own_messages": true}')

    def forbidden(*args: object, **kwargs: object) -> dict[str, Any]:
        raise AssertionError("python-can's load_config must not be called")

    monkeypatch.setattr(can.util, "load_config", forbidden)
    # the stock factory does read them: that is what open_bus avoids
    with pytest.raises(AssertionError, match="load_config"):
        can.Bus(interface="virtual", channel="x")

    cfg = _cfg()
    bus = open_bus(cfg)
    peer = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    try:
        assert isinstance(bus, VirtualBus)
        assert bus.channel_info == f"Virtual bus channel {cfg.channel}"
        assert bus.protocol == can.CanProtocol.CAN_FD
        bus.send(_msg(1))
        assert bus.recv(0.05) is None  # receive_own_messages is ours (False), not CAN_CONFIG's
        got = peer.recv(1.0)
        assert got is not None
        assert got.is_fd
    finally:
        bus.shutdown()
        peer.shutdown()


def test_open_bus_errors_are_clear() -> None:
    with pytest.raises(ConfigError, match=r"\[can\]\.bitrate 123 is not an slcan rate"):
        open_bus(_cfg(interface="slcan", channel="/dev/null", bitrate=123))
    with pytest.raises(ConfigError, match=r"\[can\]\.data_bitrate 4000000"):
        open_bus(_cfg(interface="slcan", channel="/dev/null", data_bitrate=4_000_000))
    with pytest.raises(SourceError, match=r"CAN slcan channel '/nonexistent/tty': cannot open"):
        open_bus(_cfg(interface="slcan", channel="/nonexistent/tty"))
    with pytest.raises(SourceError, match="CAN socketcan channel 'uwbnope0'"):
        open_bus(_cfg(interface="socketcan", channel="uwbnope0"))


def test_fast_slcan_hides_fileno() -> None:
    assert FastSlcanBus.fileno is not can.interfaces.slcan.slcanBus.fileno


# ---------------------------------------------------------------------------- the reader


async def test_reader_end_to_end_in_order() -> None:
    cfg = _cfg()
    tx = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    try:
        async with CanReader(cfg) as reader:
            assert reader.connected
            for i in range(500):
                tx.send(_msg(i, fd=i % 2 == 0))
            frames = await _collect(reader, 500)
            assert [int.from_bytes(f.data[:4], "little") for f in frames] == list(range(500))
            assert all(f.is_fd == (i % 2 == 0) for i, f in enumerate(frames))
            assert all(f.bitrate_switch == f.is_fd for f in frames)
            assert all(not f.is_extended_id for f in frames)
            times = [f.host_time_ns for f in frames]
            assert times == sorted(times)
            c = reader.counters()
            assert c["frames"] == 500
            assert c["dropped_overflow"] == 0
            assert c["batches"] <= 500
    finally:
        tx.shutdown()


async def test_reader_is_bounded_and_drops_the_oldest() -> None:
    cfg = _cfg(rx_queue_frames=16)
    tx = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    try:
        async with CanReader(cfg) as reader:
            for i in range(1000):
                tx.send(_msg(i))
            await wait_until(lambda: reader.counters()["frames"] >= 1000)
            assert reader.counters()["queued"] == 16
            frames = await reader.get_batch()
            assert len(frames) == 16
            assert reader.counters()["queued"] == 0
            assert [int.from_bytes(f.data[:4], "little") for f in frames] == list(range(984, 1000))
            c = reader.counters()
            assert c["dropped_overflow"] == 984
            assert c["queue_high_water"] == 16
    finally:
        tx.shutdown()


async def test_get_batch_max_frames() -> None:
    cfg = _cfg()
    tx = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    try:
        async with CanReader(cfg) as reader:
            for i in range(10):
                tx.send(_msg(i))
            await wait_until(lambda: reader.counters()["frames"] >= 10)
            first = await reader.get_batch(max_frames=4)
            rest = await reader.get_batch()
            assert len(first) == 4
            assert len(rest) == 6
    finally:
        tx.shutdown()


async def test_take_batch_takes_what_waits_without_waiting() -> None:
    """The daemon's output cycle takes the frames queued since its last step, never waits,
    and leaves the rest (beyond ``max_frames``) in order for the next taker."""
    cfg = _cfg()
    tx = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    try:
        async with CanReader(cfg) as reader:
            assert reader.take_batch() == []  # nothing waits: at once, empty
            for i in range(10):
                tx.send(_msg(i))
            await wait_until(lambda: reader.counters()["frames"] >= 10)
            first = reader.take_batch(max_frames=3)
            rest = await reader.get_batch()
            assert [int.from_bytes(f.data[:4], "little") for f in first + rest] == list(range(10))
            assert len(first) == 3
            assert reader.take_batch() == []
            assert reader.counters()["queued"] == 0
    finally:
        tx.shutdown()


async def test_take_batch_raises_a_crash_of_the_thread() -> None:
    bus = ScriptedBus([], error=RuntimeError("driver bug"))
    async with CanReader(_cfg(), bus_factory=lambda _cfg: bus) as reader:

        def crashed() -> bool:
            try:
                reader.take_batch()
            except SourceError as exc:
                return "driver bug" in str(exc)
            return False

        await wait_until(crashed)


async def test_a_crash_of_the_thread_reaches_the_consumer() -> None:
    bus = ScriptedBus([_msg(1)], error=RuntimeError("driver bug"))
    async with CanReader(_cfg(), bus_factory=lambda _cfg: bus) as reader:
        frames = await reader.get_batch()
        assert len(frames) == 1
        async with asyncio.timeout(2):
            with pytest.raises(SourceError, match="driver bug") as info:
                await reader.get_batch()
        assert isinstance(info.value.__cause__, RuntimeError)
        assert not reader.connected
    assert bus.shut


async def test_a_lost_bus_is_reopened_with_backoff() -> None:
    cfg = _cfg()
    tx = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    lost = ScriptedBus([_msg(1), _msg(2)], error=can.CanOperationError("adapter unplugged"))
    calls: list[float] = []

    def factory(c: CanConfig) -> can.BusABC:
        calls.append(time.monotonic())
        if len(calls) == 1:
            return lost
        if len(calls) <= 3:
            raise SourceError("CAN virtual: no such device")
        return open_bus(c)

    try:
        async with CanReader(cfg, bus_factory=factory) as reader:
            assert len(await _collect(reader, 2)) == 2
            await wait_until(lambda: reader.connected and reader.counters()["reopens"] == 1)
            tx.send(_msg(3))
            (f,) = await _collect(reader, 1)
            assert int.from_bytes(f.data[:4], "little") == 3
            c = reader.counters()
            assert (c["bus_lost"], c["open_failures"], c["reopens"]) == (1, 2, 1)
            assert lost.shut
            gaps = [b - a for a, b in itertools.pairwise(calls)]
            # the backoff doubles: 0.01 s before attempt 2, then 0.02 s, then 0.04 s
            assert gaps[1] >= 0.02
            assert gaps[2] >= 0.04
    finally:
        tx.shutdown()


async def test_start_survives_a_missing_bus() -> None:
    cfg = _cfg()
    attempts = [0]

    def factory(c: CanConfig) -> can.BusABC:
        attempts[0] += 1
        if attempts[0] < 3:
            raise SourceError("not yet")
        return open_bus(c)

    tx = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    try:
        async with CanReader(cfg, bus_factory=factory) as reader:
            assert not reader.connected
            await wait_until(lambda: reader.connected)
            tx.send(_msg(7))
            assert len(await _collect(reader, 1)) == 1
    finally:
        tx.shutdown()


async def test_config_error_is_raised_at_start() -> None:
    with pytest.raises(ConfigError):
        async with CanReader(_cfg(interface="slcan", channel="/dev/null", bitrate=3)):
            pass


async def test_stop_does_not_block_the_loop_and_wakes_waiters() -> None:
    reader = CanReader(_cfg(), poll_s=1.0)  # a blocking join would stall the loop ~1 s
    await reader.start()
    waiter = asyncio.create_task(reader.get_batch())
    ticks: list[float] = []

    async def ticker() -> None:
        while True:
            ticks.append(time.monotonic())
            await asyncio.sleep(0.005)

    t = asyncio.create_task(ticker())
    await asyncio.sleep(0.05)
    await reader.aclose()
    await asyncio.sleep(0.02)
    t.cancel()
    with pytest.raises(asyncio.CancelledError):
        await t
    gaps = [b - a for a, b in itertools.pairwise(ticks)]
    assert max(gaps) < 0.5
    with pytest.raises(SourceError, match="closed"):
        await waiter
    with pytest.raises(SourceError, match="closed"):
        await reader.get_batch()
    await reader.aclose()  # idempotent


async def test_send_goes_out_on_the_reader_thread() -> None:
    cfg = _cfg()
    rx = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    try:
        async with CanReader(cfg) as reader:
            reader.send(0x320, bytes([100, 0, 1, 0, 5, 0, 0, 0]), False)
            got = await asyncio.to_thread(rx.recv, 2.0)
            assert got is not None
            assert got.arbitration_id == 0x320
            assert not got.is_extended_id
            assert bytes(got.data) == bytes([100, 0, 1, 0, 5, 0, 0, 0])
            await wait_until(lambda: reader.counters()["sent"] >= 1)
    finally:
        rx.shutdown()


def test_message_to_frame_keeps_the_flags() -> None:
    m = can.Message(
        arbitration_id=0x1ABCDE, data=b"\1\2", is_extended_id=True, is_error_frame=False
    )
    f = can_bus.message_to_frame(m, 42)
    assert (f.arbitration_id, f.data, f.is_extended_id, f.host_time_ns) == (
        0x1ABCDE,
        b"\1\2",
        True,
        42,
    )


async def test_error_frames_are_counted_by_class() -> None:
    cfg = _cfg()
    tx = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    try:
        async with CanReader(cfg) as reader:
            for cls in (0x040, 0x004, 0x100):
                tx.send(
                    can.Message(
                        arbitration_id=cls, is_error_frame=True, is_extended_id=True, data=bytes(8)
                    )
                )
            frames = await _collect(reader, 3)
            assert all(f.is_error_frame for f in frames)
            c = reader.counters()
            assert (c["error_frames"], c["error_bus_off"], c["error_controller"]) == (3, 1, 1)
            assert c["error_restarted"] == 1
    finally:
        tx.shutdown()


async def test_the_loop_is_woken_only_when_the_consumer_waits() -> None:
    """Frames that arrive while the consumer is busy wait for its next call: no wake-up (a
    syscall each) per delivery; a waiting consumer is woken by the next one."""
    cfg = _cfg()
    tx = VirtualBus(channel=cfg.channel, protocol=can.CanProtocol.CAN_FD)
    try:
        async with CanReader(cfg) as reader:
            wakes = [0]
            wake = reader._wake

            def counting_wake() -> None:
                wakes[0] += 1
                wake()

            reader._wake = counting_wake  # type: ignore[method-assign]
            tx.send(_msg(0))
            assert len(await _collect(reader, 1)) == 1
            await asyncio.sleep(0.05)  # a wake-up already scheduled has run
            woken = wakes[0]
            assert woken >= 1
            # busy (not in get_batch): deliveries queue up without waking the loop
            for i in range(1, 50):
                tx.send(_msg(i))
                if i % 10 == 0:
                    await asyncio.sleep(0.01)  # several deliveries, the loop runs meanwhile
            await wait_until(lambda: reader.counters()["frames"] >= 50)
            assert reader.counters()["batches"] >= 2
            assert wakes[0] == woken
            frames = await reader.get_batch()  # waiting frames: returned without a wake-up
            assert [int.from_bytes(f.data[:4], "little") for f in frames] == list(range(1, 50))
            # waiting again: the next delivery wakes it
            tx.send(_msg(50))
            assert len(await _collect(reader, 1)) == 1
            assert wakes[0] == woken + 1
    finally:
        tx.shutdown()


async def test_wait_open_returns_only_once_the_bus_is_open_and_says_why_not() -> None:
    cfg = _cfg()
    attempts = [0]

    def factory(c: CanConfig) -> can.BusABC:
        attempts[0] += 1
        if attempts[0] < 4:
            raise SourceError("CAN socketcan channel 'can0': cannot open the bus: No such device")
        return open_bus(c)

    async with CanReader(cfg, bus_factory=factory) as reader:
        assert "No such device" in reader.last_error  # not open yet, and why
        await asyncio.wait_for(reader.wait_open(), 5.0)
        assert reader.connected
        assert reader.last_error == ""
        assert attempts[0] == 4
        await reader.wait_open()  # at once while open


async def test_wait_open_says_a_lost_bus_and_raises_once_closed() -> None:
    cfg = _cfg(reopen_backoff_s=5.0, reopen_backoff_max_s=5.0)
    lost = ScriptedBus([], error=can.CanOperationError("adapter unplugged"))
    reader = CanReader(cfg, bus_factory=lambda _c: lost)
    await reader.start()
    await wait_until(lambda: not reader.connected)
    assert "adapter unplugged" in reader.last_error
    waiter = asyncio.create_task(reader.wait_open())
    await asyncio.sleep(0.02)
    assert not waiter.done()
    await reader.aclose()
    with pytest.raises(SourceError, match="closed"):
        await waiter
