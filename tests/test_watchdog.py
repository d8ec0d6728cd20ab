"""The daemon under systemd, with a fake ``$NOTIFY_SOCKET`` (a unix datagram socket here):
READY only once the bus is open, STATUS= says why not and whether the board is heard, the
watchdog follows ``$WATCHDOG_USEC`` whatever the stats interval, the stop timeout follows
``shutdown_grace_s``."""

from __future__ import annotations

import asyncio
import dataclasses
import os
import socket
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest
from can.interfaces.virtual import VirtualBus

from tests.sitl.harness import free_udp_port
from uwb_companion.config import Config, parse_config, watchdog_usec
from uwb_companion.daemon import Daemon
from uwb_companion.errors import ConfigError
from uwb_companion.sim.slcan_pty import SlcanPtyPeer


class NotifySocket:
    """systemd's side of ``sd_notify``: collects the datagrams."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._sock.bind(str(path))
        self._sock.setblocking(False)
        self.messages: list[str] = []

    def drain(self) -> list[str]:
        while True:
            try:
                self.messages.append(self._sock.recv(4096).decode())
            except BlockingIOError:
                return self.messages

    def lines(self) -> list[str]:
        return [line for m in self.drain() for line in m.split("\n")]

    def close(self) -> None:
        self._sock.close()


@pytest.fixture
def notify(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[NotifySocket]:
    sock = NotifySocket(tmp_path / "notify.sock")
    monkeypatch.setenv("NOTIFY_SOCKET", str(sock.path))
    monkeypatch.setenv("WATCHDOG_USEC", "200000")  # WatchdogSec=0.2s: a ping every 0.1 s
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    try:
        yield sock
    finally:
        sock.close()


def _cfg(tmp_path: Path, *, shutdown_grace_s: float = 1.0, stats_interval_s: float = 1.0) -> Config:
    base = Config()
    return dataclasses.replace(
        base,
        can=dataclasses.replace(base.can, interface="virtual", channel=f"wd-{tmp_path.name}"),
        mavlink=dataclasses.replace(base.mavlink, url=f"udpout:127.0.0.1:{free_udp_port()}"),
        recording=dataclasses.replace(base.recording, dir=str(tmp_path / "logs"), enabled=False),
        daemon=dataclasses.replace(
            base.daemon, shutdown_grace_s=shutdown_grace_s, stats_interval_s=stats_interval_s
        ),
    )


async def _run_until(
    cfg: Config, predicate: Callable[[], bool], *, limit_s: float = 20.0
) -> tuple[Daemon, int]:
    """Run the daemon until ``predicate`` holds (checked every 20 ms), then stop it."""
    holder: list[Daemon] = []

    async def stopper(stop: asyncio.Event) -> None:
        async with asyncio.timeout(limit_s):
            while True:  # the predicate reads the notify socket: there is no event to await
                if predicate() or stop.is_set():
                    break
                await asyncio.sleep(0.02)
        holder[0].request_stop("test")

    daemon = Daemon(cfg, install_signals=False, extra_tasks=(stopper,))
    holder.append(daemon)
    code = await asyncio.wait_for(daemon.run(), limit_s + 10)
    return daemon, code


async def test_the_watchdog_follows_watchdog_usec_whatever_the_stats_interval(
    tmp_path: Path, notify: NotifySocket
) -> None:
    # stats every 30 s: the old daemon pinged only then, and WatchdogSec=0.2s would restart it
    cfg = _cfg(tmp_path, stats_interval_s=30.0)
    _daemon, code = await _run_until(
        cfg, lambda: notify.lines().count("WATCHDOG=1") >= 6, limit_s=10.0
    )
    assert code == 0
    lines = notify.lines()
    assert lines.count("WATCHDOG=1") >= 6
    assert "READY=1" in lines


async def test_the_stop_timeout_follows_the_grace(tmp_path: Path, notify: NotifySocket) -> None:
    cfg = _cfg(tmp_path, shutdown_grace_s=25.0)  # beyond TimeoutStopSec=10 of the unit
    _daemon, code = await _run_until(cfg, lambda: "READY=1" in notify.lines())
    assert code == 0
    stopping = [m for m in notify.drain() if m.startswith("STOPPING=1")]
    assert stopping
    extend = [
        int(line.split("=", 1)[1])
        for line in stopping[0].split("\n")
        if line.startswith("EXTEND_TIMEOUT_USEC=")
    ]
    assert extend
    assert extend[0] >= 25_000_000  # the grace, and room to finalise the recording


async def test_no_ready_while_the_bus_is_down_then_ready_once_it_opens(
    tmp_path: Path, notify: NotifySocket
) -> None:
    with SlcanPtyPeer(link_path=tmp_path / "ttyUWB0", write_timeout_s=2.0) as peer:
        peer.unplug()  # the adapter is not there when the service starts
        base = _cfg(tmp_path, stats_interval_s=0.1)
        cfg = dataclasses.replace(
            base,
            can=dataclasses.replace(
                base.can,
                interface="slcan",
                channel=str(tmp_path / "ttyUWB0"),
                reopen_backoff_s=0.05,
                reopen_backoff_max_s=0.1,
            ),
        )
        seen_waiting: list[list[str]] = []

        def plug_when_waiting() -> bool:
            lines = notify.lines()
            if not seen_waiting and lines.count("WATCHDOG=1") >= 4:
                seen_waiting.append(list(lines))
                peer.replug()
            return "READY=1" in lines

        _daemon, code = await _run_until(cfg, plug_when_waiting)
    assert code == 0
    (before,) = seen_waiting
    assert "READY=1" not in before  # never while the bus is down
    status = [line for line in before if line.startswith("STATUS=not ready: waiting for CAN")]
    assert status, before
    assert str(tmp_path / "ttyUWB0") in status[-1]
    # the start timeout is extended while it waits (a live daemon is not killed)
    assert any(line.startswith("EXTEND_TIMEOUT_USEC=") for line in before)
    lines = notify.lines()
    ready = next(m for m in notify.messages if m.startswith("READY=1"))
    assert "STATUS=running: CAN" in ready
    assert "board not heard yet" in ready
    assert lines.index("READY=1") > len(before) - 1


async def test_status_says_whether_the_board_is_heard(tmp_path: Path, notify: NotifySocket) -> None:
    cfg = _cfg(tmp_path, stats_interval_s=0.05)
    tx = VirtualBus(channel=cfg.can.channel, protocol=can.CanProtocol.CAN_FD)
    sent = [False]

    def heard() -> bool:
        lines = notify.lines()
        if "READY=1" in lines and not sent[0]:
            sent[0] = True
            tx.send(can.Message(arbitration_id=0x7F0, data=b"\0" * 8, is_extended_id=False))
        return any("board heard" in line for line in lines)

    try:
        _daemon, code = await _run_until(cfg, heard)
    finally:
        tx.shutdown()
    assert code == 0
    status = [line for line in notify.lines() if line.startswith("STATUS=running")]
    assert "board not heard yet" in status[0]
    assert any("board heard" in s for s in status)


def test_watchdog_usec_is_this_process_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WATCHDOG_USEC", "10000000")
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid()))
    assert watchdog_usec() == 10_000_000
    monkeypatch.setenv("WATCHDOG_PID", str(os.getpid() + 1))  # meant for another process
    assert watchdog_usec() == 0
    monkeypatch.delenv("WATCHDOG_PID")
    monkeypatch.setenv("WATCHDOG_USEC", "garbage")
    assert watchdog_usec() == 0
    monkeypatch.delenv("WATCHDOG_USEC")
    assert watchdog_usec() == 0


def test_stats_interval_is_bounded() -> None:
    with pytest.raises(ConfigError, match="stats_interval_s"):
        parse_config({"daemon": {"stats_interval_s": 61.0}})
    assert parse_config({"daemon": {"stats_interval_s": 60.0}}).daemon.stats_interval_s == 60.0


async def test_a_full_notify_socket_never_blocks_the_daemon(
    tmp_path: Path, notify: NotifySocket
) -> None:
    # nobody drains the socket: its queue fills after a few pings (net.unix.max_dgram_qlen);
    # a blocking send would stall the event loop, and the stop below would never come
    cfg = _cfg(tmp_path, stats_interval_s=0.02)
    holder: list[Daemon] = []

    async def stopper(stop: asyncio.Event) -> None:
        del stop
        await asyncio.sleep(3.0)  # 30 pings into a queue of 10
        holder[0].request_stop("test")

    daemon = Daemon(cfg, install_signals=False, extra_tasks=(stopper,))
    holder.append(daemon)
    assert await asyncio.wait_for(daemon.run(), 15.0) == 0


async def test_status_says_a_bus_lost_after_ready(tmp_path: Path, notify: NotifySocket) -> None:
    with SlcanPtyPeer(link_path=tmp_path / "ttyUWB0", write_timeout_s=2.0) as peer:
        base = _cfg(tmp_path, stats_interval_s=0.05)
        cfg = dataclasses.replace(
            base,
            can=dataclasses.replace(
                base.can,
                interface="slcan",
                channel=str(tmp_path / "ttyUWB0"),
                reopen_backoff_s=0.05,
                reopen_backoff_max_s=0.1,
            ),
        )
        unplugged = [False]

        def down_after_ready() -> bool:
            lines = notify.lines()
            if "READY=1" in lines and not unplugged[0]:
                unplugged[0] = True
                peer.unplug()  # the USB adapter pulled while running
            return any("DOWN (bus lost" in line for line in lines)

        _daemon, code = await _run_until(cfg, down_after_ready)
    assert code == 0
    down = [line for line in notify.lines() if "DOWN (bus lost" in line]
    assert down[0].startswith("STATUS=running: CAN ")
