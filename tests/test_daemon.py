"""The daemon in-process: lifecycle, supervision, systemd notify; and the CLI around it."""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from tests.sitl.harness import free_udp_port
from uwb_companion.config import Config
from uwb_companion.daemon import Daemon, sd_notify
from uwb_companion.io.mcap_source import read_topic

REPO = Path(__file__).resolve().parent.parent


def _cfg(tmp_path: Path, *, record: bool = True) -> Config:
    base = Config()
    return dataclasses.replace(
        base,
        can=dataclasses.replace(base.can, interface="virtual", channel=f"test-{tmp_path.name}"),
        mavlink=dataclasses.replace(base.mavlink, url=f"udpout:127.0.0.1:{free_udp_port()}"),
        recording=dataclasses.replace(base.recording, dir=str(tmp_path / "logs"), enabled=record),
        daemon=dataclasses.replace(base.daemon, stats_interval_s=0.1, shutdown_grace_s=1.0),
    )


async def test_request_stop_returns_zero_and_finalises_the_recording(tmp_path: Path) -> None:
    async def stopper(stop: asyncio.Event) -> None:
        await asyncio.sleep(0.5)
        daemon.request_stop("test")

    daemon = Daemon(_cfg(tmp_path), install_signals=False, extra_tasks=(stopper,))
    assert await asyncio.wait_for(daemon.run(), 10.0) == 0
    files = list((tmp_path / "logs").glob("*.mcap"))
    assert len(files) == 1
    assert not list((tmp_path / "logs").glob("*.part"))
    diags = list(read_topic(files[0], "/diagnostics"))
    assert len(diags) >= 2  # 0.1 s stats interval over 0.5 s


async def test_a_crashed_task_ends_the_service_nonzero(tmp_path: Path) -> None:
    async def crash(stop: asyncio.Event) -> None:
        await asyncio.sleep(0.2)
        raise RuntimeError("boom")

    daemon = Daemon(_cfg(tmp_path), install_signals=False, extra_tasks=(crash,))
    assert await asyncio.wait_for(daemon.run(), 10.0) == 1
    # Even then the recording is finalised.
    assert list((tmp_path / "logs").glob("*.mcap"))
    assert not list((tmp_path / "logs").glob("*.part"))


async def test_a_task_that_ignores_stop_is_cancelled_after_the_grace(tmp_path: Path) -> None:
    async def stubborn(stop: asyncio.Event) -> None:
        await asyncio.sleep(3600)

    async def stopper(stop: asyncio.Event) -> None:
        await asyncio.sleep(0.2)
        daemon.request_stop("test")

    daemon = Daemon(
        _cfg(tmp_path, record=False), install_signals=False, extra_tasks=(stubborn, stopper)
    )
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    assert await asyncio.wait_for(daemon.run(), 10.0) == 0
    assert loop.time() - t0 < 3.0  # grace 1 s


async def test_systemd_notify_ready_watchdog_stopping(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(path))
    sock.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", str(path))
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")  # WatchdogSec=1s: a ping every 0.5 s
    monkeypatch.delenv("WATCHDOG_PID", raising=False)

    async def stopper(stop: asyncio.Event) -> None:
        await asyncio.sleep(0.6)
        daemon.request_stop("test")

    daemon = Daemon(_cfg(tmp_path, record=False), install_signals=False, extra_tasks=(stopper,))
    try:
        assert await asyncio.wait_for(daemon.run(), 10.0) == 0
        got: list[str] = []
        while True:
            try:
                got.append(sock.recv(4096).decode())
            except BlockingIOError:
                break
    finally:
        sock.close()
    assert any(m.startswith("READY=1") for m in got)
    assert "WATCHDOG=1" in got
    assert "STOPPING=1" in got


def test_sd_notify_without_socket_is_a_no_op() -> None:
    assert sd_notify("READY=1", "") is False


def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "uwb_companion", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def test_cli_bad_config_exits_2_naming_file_key_value(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[solver]\nmax_range_m = -3\n")
    r = _cli("run", "--config", str(bad))
    assert r.returncode == 2
    assert f"{bad}: [solver].max_range_m must be > 0, got -3" in r.stderr
    typo = tmp_path / "typo.toml"
    typo.write_text("[can]\ninterfce = 'virtual'\n")
    r = _cli("run", "--config", str(typo))
    assert r.returncode == 2
    assert "unknown key [can].interfce" in r.stderr
    # errors only the links can see still stop the start with exit 2 (not a crash, exit 1,
    # which systemd would restart forever), also under --check
    for text, expect in (
        ('[mavlink]\nallow_unsigned = ["HEARTBEET"]\n', "'HEARTBEET' is not a message"),
        ('[mavlink]\nsigning_key_file = "/nonexistent/key"\n', "signing"),
        ('[can]\ninterface = "slcan"\nchannel = "/dev/null"\nbitrate = 1234\n', "slcan rate"),
    ):
        bad.write_text(text)
        for extra in ((), ("--check",)):
            r = _cli("run", "--config", str(bad), *extra)
            assert r.returncode == 2, (text, r.stderr[-2000:])
            assert str(bad) in r.stderr, r.stderr[-2000:]
            assert expect in r.stderr, r.stderr[-2000:]


def test_cli_check_and_overrides(tmp_path: Path) -> None:
    r = _cli(
        "run",
        "--config",
        str(REPO / "config" / "default.toml"),
        "--can",
        "slcan:/dev/ttyACM0",
        "--mavlink",
        "udpout:127.0.0.1:14550",
        "--record-dir",
        str(tmp_path),
        "--check",
    )
    assert r.returncode == 0, r.stderr
    assert '"interface": "slcan"' in r.stdout
    assert '"channel": "/dev/ttyACM0"' in r.stdout
    assert '"url": "udpout:127.0.0.1:14550"' in r.stdout
    assert "OK" in r.stderr
    r = _cli("run", "--can", "pcan0", "--check")
    assert r.returncode == 2
    assert "--can must be INTERFACE:CHANNEL" in r.stderr


def test_cli_help_lists_every_command() -> None:
    r = _cli("--help")
    assert r.returncode == 0
    for name in ("run", "demo", "simulate", "replay", "inspect", "export", "calibrate"):
        assert name in r.stdout
    assert _cli().returncode == 2


@pytest.mark.slow
def test_demo_runs_and_prints_the_next_commands(tmp_path: Path) -> None:
    r = _cli("demo", "--duration-s", "4", "--no-table", "--record-dir", str(tmp_path), timeout=90)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "demo summary" in r.stdout
    assert "OBSTACLE_DISTANCE_3D accepted" in r.stdout
    assert " inspect " in r.stdout
    assert " replay " in r.stdout
    assert list(tmp_path.glob("*.mcap"))


async def test_beacon_config_at_start_and_protocol_mismatch_is_a_clear_error(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    import can
    from can.interfaces.virtual import VirtualBus

    from uwb_companion.board import codec
    from uwb_companion.model import BoardInfo

    base = _cfg(tmp_path, record=False)
    cfg = dataclasses.replace(
        base,
        board=dataclasses.replace(
            base.board, send_beacon_config=True, beacon_interval_ms=250, own_id=0x1234
        ),
    )
    board = VirtualBus(channel=cfg.can.channel)
    got: list[can.Message] = []

    async def board_side(stop: asyncio.Event) -> None:
        # the board answers nothing but a BOARD_INFO of another protocol version
        info = codec.encode_board_info(
            BoardInfo(
                host_time_ns=0, protocol_version=3, receiver_count=5, firmware=(2, 0, 0), own_id=1
            )
        )
        board.send(
            can.Message(
                arbitration_id=cfg.can.base_id + codec.BOARD_INFO_OFFSET,
                data=info,
                is_extended_id=False,
            )
        )
        for _ in range(40):
            msg = await asyncio.to_thread(board.recv, 0.05)
            if msg is not None:
                got.append(msg)
        daemon.request_stop("test")

    daemon = Daemon(cfg, install_signals=False, extra_tasks=(board_side,))
    try:
        assert await asyncio.wait_for(daemon.run(), 15.0) == 0
    finally:
        board.shutdown()
    beacons = [m for m in got if m.arbitration_id == cfg.can.base_id + codec.BEACON_CONFIG_OFFSET]
    assert len(beacons) == 1
    decoded = codec.decode_beacon_config(bytes(beacons[0].data))
    assert (decoded.interval_ms, decoded.own_id) == (250, 0x1234)
    assert any("speaks protocol version 3" in r.getMessage() for r in caplog.records)


async def test_a_due_output_waits_for_the_next_read_as_long_as_the_links_timer(
    tmp_path: Path,
) -> None:
    """Under load, an output that falls due waits for the next CAN read up to
    ``output_grace_s`` (the link's own timer), so it carries that read's packets; it used to
    give up after ``flush_period_s`` (5 ms) and send only what had been read before the gap."""
    import can
    from can.interfaces.virtual import VirtualBus

    from uwb_companion.outputs import _dialect as dialect

    port = free_udp_port()
    cfg = _cfg(tmp_path, record=False)
    m = cfg.mavlink
    # outputs at 2 Hz: a cycle is 500 ms away once one has gone, the link's timer 40 ms late
    m = dataclasses.replace(
        m,
        url=f"udpout:127.0.0.1:{port}",
        obstacle_distance_3d=dataclasses.replace(m.obstacle_distance_3d, rate_hz=2.0),
        uwb_neighbour=dataclasses.replace(m.uwb_neighbour, rate_hz=2.0),
    )
    cfg = dataclasses.replace(cfg, mavlink=m)
    board = VirtualBus(channel=cfg.can.channel)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", port))
    sock.setblocking(False)
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=1)
    heartbeat = mav.heartbeat_encode(
        dialect.MAV_TYPE_QUADROTOR,
        dialect.MAV_AUTOPILOT_ARDUPILOTMEGA,
        0,
        0,
        dialect.MAV_STATE_STANDBY,
    ).pack(mav)
    steps: list[list[int]] = []

    def observer(out: Any, _now_ns: int) -> None:
        steps.append([f.arbitration_id for f in out.frames])

    async def autopilot(stop: asyncio.Event) -> None:
        # answers the daemon's datagrams with a HEARTBEAT, so the link knows its autopilot
        while not stop.is_set():
            try:
                while True:
                    _data, addr = sock.recvfrom(4096)
                    sock.sendto(heartbeat, addr)
            except BlockingIOError:
                pass
            await asyncio.sleep(0.01)

    async def read_all(n: int) -> None:
        for _ in range(500):
            if daemon.counters().get("can.frames", 0) >= n:
                return
            await asyncio.sleep(0.005)

    async def board_side(stop: asyncio.Event) -> None:
        link = daemon.link
        for _ in range(500):  # up to 5 s for the link to hear its autopilot
            if link is not None and link.target_system is not None:
                break
            await asyncio.sleep(0.01)
            link = daemon.link
        assert link is not None
        assert link.target_system is not None
        loop_ns = time.monotonic_ns
        # right after a cycle: the next output is a whole period away
        due = link.next_output_due_ns()
        assert due is not None
        for _ in range(2000):  # up to 2 s for that cycle to go
            if link.next_output_due_ns() != due:
                break
            await asyncio.sleep(0.001)
        due = link.next_output_due_ns()
        assert due is not None
        for i in range(50):  # load: frames the assembler counts and ignores
            board.send(can.Message(arbitration_id=0x7F0, data=bytes([i]), is_extended_id=False))
        await read_all(50)
        await asyncio.sleep(max(due + 8_000_000 - loop_ns(), 0) * 1e-9)
        # 8 ms after the output fell due (the link's timer waits 40 ms)
        board.send(can.Message(arbitration_id=0x7F1, data=b"\x01", is_extended_id=False))
        await read_all(51)
        await asyncio.sleep(0.2)
        daemon.request_stop("test")

    daemon = Daemon(
        cfg,
        install_signals=False,
        extra_tasks=(autopilot, board_side),
        observer=observer,
        busy_step_s=60.0,
        pre_step_s=0.0,
        busy_sets=8,
        flush_period_s=0.005,
        output_grace_s=0.04,
    )
    try:
        assert await asyncio.wait_for(daemon.run(), 20.0) == 0
    finally:
        board.shutdown()
        sock.close()
    late = [s for s in steps if 0x7F1 in s]
    assert len(late) == 1
    assert late[0].count(0x7F0) == 50  # the cycle waited for the late read and carried it
