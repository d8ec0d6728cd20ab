from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest


def _bench(repo_root: Path) -> ModuleType:
    path = repo_root / "benchmarks" / "bench_recorder.py"
    spec = importlib.util.spec_from_file_location("bench_recorder", path)
    assert spec is not None
    assert spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules["bench_recorder"] = mod
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_sigkill_at_full_rate_loses_at_most_the_last_second(repo_root: Path) -> None:
    """A child records at 30,000 msgs/s and is killed with SIGKILL; recovery of its .part gives
    back >= 95 % of what it handed to the recorder up to one second before the kill."""
    bench = _bench(repo_root)
    got, due, ratio = bench.bench_sigkill(3.0)
    assert due > 0
    assert ratio >= 0.95, (got, due)
