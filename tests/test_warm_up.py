"""``uwb-companion warm-up`` (the setup scripts run it once after an install): it says whether
it compiled the kernels or loaded them from numba's cache."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from uwb_companion.commands.warm_up import WarmUpReport, write_bytecode


@pytest.mark.slow
def test_warm_up_command_says_it_loaded_the_cache() -> None:
    # the session fixture has compiled the kernels: the command only loads the cache (it used
    # to say nothing then, and "compiled" whenever loading took over 10 s)
    r = subprocess.run(
        [sys.executable, "-m", "uwb_companion", "warm-up"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("uwb-companion: loaded "), r.stdout
    assert "from the cache" in r.stdout
    assert "nothing to compile" in r.stdout


def test_the_report_tells_compiling_from_loading() -> None:
    assert "compiled 9 kernels" in WarmUpReport(loaded=0, compiled=9, seconds=30.0).message()
    loaded = WarmUpReport(loaded=9, compiled=0, seconds=0.4).message()
    assert "loaded 9 compiled kernels from the cache" in loaded
    assert "nothing to compile" in loaded
    both = WarmUpReport(loaded=7, compiled=2, seconds=8.0).message()
    assert "compiled 2 kernels" in both
    assert "loaded 7 from the cache" in both


def test_warm_up_writes_bytecode_even_when_the_environment_says_not_to(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A daemon that finds no .pyc compiles every source it imports (+45-66 MB of RSS a start):
    warm-up writes them whatever PYTHONDONTWRITEBYTECODE says."""
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "a.py").write_text("X = 1\n")
    (pkg / "sub" / "b.py").write_text("Y = 2\n")
    monkeypatch.setattr(sys, "dont_write_bytecode", True)
    assert write_bytecode(pkg)
    for src in (pkg / "a.py", pkg / "sub" / "b.py"):
        assert Path(importlib.util.cache_from_source(str(src))).is_file()
    assert not write_bytecode(tmp_path / "absent")  # nothing to compile: False, no raise
