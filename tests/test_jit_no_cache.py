"""Where numba finds no writable cache location (a service user without a home, a read-only
install), the package still imports and solves: the kernels are compiled in memory, logged."""

from __future__ import annotations

import subprocess
import sys

import pytest

_SCRIPT = """
import logging, numpy as np
import numba.core.caching as caching
def refuse(self):
    raise PermissionError("read-only")
for cls in caching.CacheImpl._locator_classes:
    cls.ensure_cache_path = refuse
logging.basicConfig(level=logging.WARNING)
logging.getLogger("numba").setLevel(logging.WARNING)
from uwb_companion.geometry import thomson_layout_m as thomson_layout
from uwb_companion.solver import solve
rx = thomson_layout(5, 0.25)
t = np.linalg.norm(rx - np.array([3.0, 1.0, -0.5]), axis=1)[None, :] / 299792458.0
sol = solve(t, rx, sigma_s=1e-10)
print("ok", bool(sol.ok[0]), float(sol.direction[0, 0]))
"""


@pytest.mark.slow
def test_imports_and_solves_without_a_writable_cache() -> None:
    r = subprocess.run(
        [sys.executable, "-c", _SCRIPT], capture_output=True, text=True, timeout=300, check=False
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout.startswith("ok True"), r.stdout
    assert "cannot cache the compiled kernels" in r.stderr
