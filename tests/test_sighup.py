"""SIGHUP is a clean stop like SIGTERM: the recording is finalised, exit 0 (issue 14)."""

from __future__ import annotations

import signal
import time
from pathlib import Path

from tests.sitl.harness import free_udp_port, reaped, start_daemon
from uwb_companion.io.mcap_source import McapFile


def test_sighup_finalises_the_recording_and_exits_0(tmp_path: Path) -> None:
    record_dir = tmp_path / "logs"
    config = tmp_path / "c.toml"
    config.write_text(
        f"""
[can]
interface = "virtual"
channel = "sighup-{tmp_path.name}"

[mavlink]
url = "udpout:127.0.0.1:{free_udp_port()}"

[recording]
dir = "{record_dir}"
flush_interval_s = 0.1
"""
    )
    daemon = start_daemon(config, tmp_path / "daemon.log")
    with reaped(daemon):
        deadline = time.monotonic() + 60  # the first start may load the compiled kernels
        while not list(record_dir.glob("*.part")) and time.monotonic() < deadline:
            assert daemon.popen.poll() is None, daemon.log()[-3000:]
            time.sleep(0.05)
        assert list(record_dir.glob("*.part")), daemon.log()[-3000:]
        time.sleep(0.3)
        daemon.signal(signal.SIGHUP)
        code = daemon.wait(10.0)
    assert code == 0, daemon.log()[-3000:]
    assert not list(record_dir.glob("*.part"))
    [done] = record_dir.glob("*.mcap")
    mf = McapFile(done)
    mf.scan()
    assert mf.complete
    assert "SIGHUP" in daemon.log()
