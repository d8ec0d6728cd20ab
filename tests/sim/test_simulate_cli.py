"""Cross-process: ``uwb-companion simulate --slcan-pty`` plays a USB-CAN adapter; this process
reads it as the daemon would (slcan through a pty), answers nothing, sends BEACON_CONFIG."""

from __future__ import annotations

import argparse
import csv
import os
import re
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import can
import pytest

from uwb_companion.board import Assembler, codec
from uwb_companion.board.codec import BeaconConfig
from uwb_companion.commands import simulate
from uwb_companion.config import CanConfig
from uwb_companion.errors import ConfigError
from uwb_companion.io.can_bus import message_to_frame, open_bus
from uwb_companion.model import ArrivalSet, BoardInfo, BoardStatus

BASE = 0x300


def _first_line(proc: subprocess.Popen[bytes], timeout_s: float) -> str:
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    buf = b""
    end = time.monotonic() + timeout_s
    while b"\n" not in buf and time.monotonic() < end:
        r, _, _ = select.select([fd], [], [], 0.1)
        if r:
            chunk = os.read(fd, 4096)
            if not chunk:
                break
            buf += chunk
    return buf.split(b"\n", 1)[0].decode()


def _read_as_the_daemon(path: str, fd: bool) -> list[object]:
    bus = open_bus(CanConfig(interface="slcan", channel=path, fd=fd))
    asm = Assembler(base_id=BASE, head_timeout_ns=20_000_000)
    events: list[object] = []
    try:
        payload = codec.encode_beacon_config(
            BeaconConfig(interval_ms=100, own_id=0x0ABC, tx_power=4)
        )
        bus.send(can.Message(arbitration_id=BASE + 0x20, data=payload, is_extended_id=False))
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            m = bus.recv(0.05)
            if m is not None:
                events += asm.push(message_to_frame(m, time.monotonic_ns()))
    finally:
        bus.shutdown()
    events.append(asm.counters())
    return events


@pytest.mark.slow
@pytest.mark.parametrize(("fd", "sig"), [(True, signal.SIGTERM), (False, signal.SIGINT)])
def test_simulate_on_an_slcan_pty_reaches_another_process(
    tmp_path: Path, fd: bool, sig: signal.Signals
) -> None:
    truth = tmp_path / "truth.csv"
    cmd = [
        sys.executable, "-m", "uwb_companion", "simulate", "--slcan-pty", "--neighbours", "4",
        "--rate-hz", "50", "--seed", "3", "--truth-csv", str(truth),
        "--classic" if not fd else "--fd",
    ]  # fmt: skip
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE) as proc:
        try:
            line = _first_line(proc, 20.0)
            assert line.startswith("slcan pty: /dev/"), line
            path = line.split(": ", 1)[1]
            events = _read_as_the_daemon(path, fd)
            proc.send_signal(sig)
            _, err_b = proc.communicate(timeout=5.0)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    err = err_b.decode()
    assert proc.returncode == 0, err
    assert "done:" in err
    sets = [e for e in events if isinstance(e, ArrivalSet)]
    assert len(sets) > 100, events[-1]
    infos = [e for e in events if isinstance(e, BoardInfo)]
    assert any(i.own_id == 0x0ABC for i in infos)
    # the board booted when we opened the adapter: its boot INFO and first status reached us
    assert infos[0].own_id == 0
    status = [e for e in events if isinstance(e, BoardStatus)]
    assert status[0].first_after_boot
    with truth.open() as f:
        rows = {
            (int(r["emitter_id"]), int(r["seq"]), int(r["time_ns"])): r for r in csv.DictReader(f)
        }
    by_key = {(k[0], k[1]): v for k, v in rows.items()}
    for s in sets:
        r = by_key[(s.emitter_id, s.seq)]
        assert int(r["rx_mask"]) == s.rx_mask
        assert r["lost"] == "0"
    c = events[-1]
    assert isinstance(c, dict)
    assert c["decode_errors"] == c["wrong_length"] == c["other_id"] == 0
    assert c["sets_fd" if fd else "sets_classic"] == len(sets)


def _args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    simulate.add_arguments(parser)
    return parser.parse_args(argv)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--nlos-fraction", "2"], "command line: [sim].nlos_fraction must be <= 1"),
        (["--rate-hz", "0"], "[sim].rate_hz must be > 0"),
        (["--neighbours", "5000"], "[sim].neighbours must be <= 1000"),
        (["--motion", "static", "--seed", "-1"], "[sim].seed must be >= 0"),
        (["--duration-s", "-1"], "duration-s must be > 0"),
        (["--slcan-link", "/tmp/x"], "--slcan-link needs --slcan-pty"),
    ],
)
def test_bad_options_are_configuration_errors(argv: list[str], message: str) -> None:
    with pytest.raises(ConfigError, match=re.escape(message)):
        simulate.run(_args(argv))


def test_simulate_on_a_virtual_bus_with_truth(tmp_path: Path) -> None:
    truth = tmp_path / "t.csv"
    rx = can.Bus(
        interface="virtual", channel="sim-cli", receive_own_messages=False,
        protocol=can.CanProtocol.CAN_FD,
    )  # fmt: skip
    try:
        code = simulate.run(_args([
            "--interface", "virtual", "--channel", "sim-cli", "--duration-s", "0.4",
            "--neighbours", "3", "--rate-hz", "50", "--noise", "uniform", "--noise-ticks", "4",
            "--truth-csv", str(truth),
        ]))  # fmt: skip
        n = 0
        while rx.recv(0) is not None:
            n += 1
    finally:
        rx.shutdown()
    assert code == 0
    with truth.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == pytest.approx(3 * 50 * 0.4, rel=0.25)
    assert n >= len(rows)  # one ARRIVAL_FD per heard packet, plus status and info
