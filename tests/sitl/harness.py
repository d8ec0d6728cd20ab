"""Helpers for the SITL end-to-end tests: processes, configs, free ports, bounded waits.

The daemon runs as a separate process (``python -m uwb_companion run``), the board simulator as
another (``python -m uwb_companion simulate --slcan-pty`` or ``board_process.py`` when a test
needs to inject faults at run time), talking over a real pty with the slcan protocol; the mock
autopilot (mavsdk) runs in the test's event loop on UDP loopback.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

REPO_ROOT = Path(__file__).resolve().parents[2]
BOARD_PROCESS = Path(__file__).with_name("board_process.py")


def free_udp_port() -> int:
    """A UDP port free on 127.0.0.1 right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.pop("PYTHONASYNCIODEBUG", None)  # the processes under test run as in production
    env["PYTHONUNBUFFERED"] = "1"
    return env


@dataclass
class Proc:
    """A child process with its stderr in a file (read it when an assertion fails).

    A thread collects its stdout lines into ``lines``.
    """

    popen: subprocess.Popen[str]
    log_path: Path
    log_file: IO[str]
    lines: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))

    def log(self) -> str:
        """Its stderr so far."""
        if not self.log_file.closed:
            self.log_file.flush()
        return self.log_path.read_text(errors="replace")

    @property
    def pid(self) -> int:
        return self.popen.pid

    def signal(self, sig: int) -> None:
        if self.popen.poll() is None:
            self.popen.send_signal(sig)

    def wait(self, timeout_s: float) -> int | None:
        try:
            return self.popen.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def kill(self) -> None:
        """Kill it if still running, reap it, close its pipes and log."""
        if self.popen.poll() is None:
            self.popen.kill()
        self.popen.wait(timeout=5)
        for pipe in (self.popen.stdin, self.popen.stdout):
            if pipe is not None:
                with contextlib.suppress(OSError):
                    pipe.close()
        self.log_file.close()


def spawn(args: Sequence[str], log_path: Path, *, stdin: bool = False) -> Proc:
    """Start ``python args...`` in the repository, stderr to ``log_path``."""
    log_file = log_path.open("w")
    popen = subprocess.Popen(
        [sys.executable, *args],
        cwd=REPO_ROOT,
        env=_env(),
        stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=log_file,
        text=True,
    )
    return Proc(popen=popen, log_path=log_path, log_file=log_file)


def read_line_with(proc: Proc, prefix: str, timeout_s: float = 20.0) -> str:
    """Wait for a stdout line starting with ``prefix``; returns the rest of it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for line in list(proc.lines):
            if line.startswith(prefix):
                return line[len(prefix) :].strip()
        if proc.popen.poll() is not None:
            break
        time.sleep(0.02)
    raise AssertionError(f"no {prefix!r} line from pid {proc.pid}; its log:\n{proc.log()}")


def write_config(
    path: Path,
    *,
    link: Path,
    fd: bool,
    mavlink_port: int,
    record_dir: Path,
    extra: str = "",
    neighbours_altitude: str = "",
) -> Path:
    """A daemon config for the SITL tests: slcan on the simulator's pty, udpin for the mock."""
    path.write_text(
        f"""
[can]
interface = "slcan"
channel = "{link}"
fd = {"true" if fd else "false"}
reopen_backoff_s = 0.1
reopen_backoff_max_s = 0.5

[board]
lost_after_s = 1.0

[mavlink]
url = "udpin:127.0.0.1:{mavlink_port}"
heartbeat_timeout_s = 1.5

[mavlink.obstacle_distance_3d]
rate_hz = 20.0

[mavlink.obstacle_distance]
enabled = true
rate_hz = 10.0

[mavlink.statustext]
min_interval_s = 0.5

[recording]
dir = "{record_dir}"

[daemon]
stats_interval_s = 0.5
{extra}
"""
    )
    return path


def start_daemon(config: Path, log_path: Path, *extra: str) -> Proc:
    """``python -m uwb_companion run --config CONFIG``."""
    return spawn(["-m", "uwb_companion", "run", "--config", str(config), *extra], log_path)


def start_simulate(link: Path, log_path: Path, *args: str) -> tuple[Proc, str]:
    """``simulate --slcan-pty --slcan-link LINK ...``; returns the process and the pty path."""
    proc = spawn(
        ["-m", "uwb_companion", "simulate", "--slcan-pty", "--slcan-link", str(link), *args],
        log_path,
    )
    path = read_line_with(proc, "slcan pty:")
    return proc, path


def start_board_process(link: Path, log_path: Path, *args: str) -> Proc:
    """``tests/sitl/board_process.py``: the simulator on a pty, driven by stdin commands."""
    proc = spawn([str(BOARD_PROCESS), "--link", str(link), *args], log_path, stdin=True)
    read_line_with(proc, "ready")
    return proc


def command(proc: Proc, line: str) -> None:
    """Send one control line to ``board_process.py``."""
    assert proc.popen.stdin is not None
    proc.popen.stdin.write(line + "\n")
    proc.popen.stdin.flush()


async def wait_for(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    """Poll ``cond`` every 50 ms until true, or fail naming ``what``."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


@contextlib.contextmanager
def reaped(*procs: Proc) -> Iterator[None]:
    """Kill whatever is still running at the end (only our own children, by PID)."""
    try:
        yield
    finally:
        for p in procs:
            with contextlib.suppress(ProcessLookupError, OSError):
                p.signal(signal.SIGKILL)
            with contextlib.suppress(Exception):
                p.kill()
