"""The daemon in-process: lifecycle, supervision, systemd notify; and the CLI around it."""

from __future__ import annotations

import asyncio
import dataclasses
import socket
import subprocess
import sys
from pathlib import Path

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
