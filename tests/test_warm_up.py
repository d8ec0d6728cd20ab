"""``uwb-companion warm-up`` (the setup scripts run it once after an install)."""

from __future__ import annotations

import subprocess
import sys

import pytest


@pytest.mark.slow
def test_warm_up_command_exits_0() -> None:
    # the session fixture has compiled the kernels: the command only loads the cache
    r = subprocess.run(
        [sys.executable, "-m", "uwb_companion", "warm-up"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert r.returncode == 0, r.stderr
