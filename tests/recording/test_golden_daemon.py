from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile
from uwb_companion.replay import replay, resolve_config


def _raw(path: Path, topic: str) -> list[tuple[int, int, bytes]]:
    return [(m.log_time_ns, m.publish_time_ns, m.data) for m in McapFile(path).messages([topic])]


@pytest.mark.slow
def test_replay_of_a_real_daemon_recording_reproduces_solutions_and_tracks(
    tmp_path: Path, repo_root: Path
) -> None:
    """The real daemon (``demo``: simulated board on a CAN bus, simulated autopilot on UDP
    loopback, TIMESYNC, attitude stream) records; replay with the recorded config gives the same
    bytes on /uwb/solutions, /uwb/arrivals and /uwb/tracks."""
    logs = tmp_path / "logs"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "uwb_companion",
            "demo",
            "--duration-s",
            "4",
            "--no-table",
            "--record-dir",
            str(logs),
        ],
        cwd=repo_root,
        capture_output=True,
        text=True,
        timeout=90,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    [rec] = sorted(logs.glob("uwb-*.mcap"))
    out = tmp_path / "replayed.mcap"
    summary = replay([rec], resolve_config([rec], None), out=out)
    assert summary.solved > 50
    for topic in (sc.TOPIC_SOLUTIONS, sc.TOPIC_ARRIVALS, sc.TOPIC_TRACKS):
        assert _raw(out, topic) == _raw(rec, topic), topic
    assert summary.counters.get("mavlink.rx_attitude_samples", 0) > 0
