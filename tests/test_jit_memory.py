"""``_jit.init_target`` and ``_jit.release_compile_memory``: the daemon's kernels loaded from
numba's cache without scipy.linalg, then the compile-time memory released, with the kernels
giving the same results and a kernel compiled afterwards still able to call them."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from uwb_companion._jit import _llvm_read_only_mappings

_SMAPS = """\
7f0000000000-7f0000100000 r--p 00000000 08:01 42    /venv/llvmlite/binding/libllvmlite.so
Rss:                 400 kB
Anonymous:             0 kB
7f0000100000-7f0004000000 r-xp 00100000 08:01 42    /my venv/llvmlite/binding/libllvmlite.so
Rss:               60000 kB
Anonymous:             0 kB
7f0004000000-7f0004400000 r--p 04000000 08:01 42    /venv/llvmlite/binding/libllvmlite.so
Rss:                4096 kB
Anonymous:          4000 kB
7f0004400000-7f0004500000 rw-p 04400000 08:01 42    /venv/llvmlite/binding/libllvmlite.so
Rss:                 100 kB
Anonymous:           100 kB
7f0005000000-7f0005100000 r-xp 00000000 08:01 43    /usr/lib/libpython3.11.so.1.0
Rss:                5000 kB
Anonymous:             0 kB
7f0006000000-7f0006100000 rw-p 00000000 00:00 0
Rss:                1000 kB
Anonymous:          1000 kB
"""


def test_only_llvms_never_written_read_only_mappings_are_dropped() -> None:
    # the relocated (RELRO: read-only now, anonymous pages) and writable mappings are kept,
    # and so is every other library
    assert _llvm_read_only_mappings(_SMAPS.splitlines()) == [
        (0x7F0000000000, 0x100000),
        (0x7F0000100000, 0x7F0004000000 - 0x7F0000100000),
    ]


_SCRIPT = r"""
import json, sys
import numpy as np
from uwb_companion import _jit

def llvm_rss_kb():
    total, llvm = 0, False
    for line in open("/proc/self/smaps"):
        f = line.split()
        if "-" in f[0] and not f[0].endswith(":"):
            llvm = len(f) >= 6 and "libllvmlite" in f[5]
        elif f[0] == "Rss:" and llvm:
            total += int(f[1])
    return total

_jit.init_target()
from uwb_companion.io import mcap_wire
mcap_wire.warm_up()
rec = mcap_wire.message_record(7, 3, 5, 6, b"xy") * 3
buf = np.frombuffer(bytearray(rec), dtype=np.uint8)
before = [np.asarray(v).tolist() for v in mcap_wire.chunk_index(buf)]
hits = sum(sum(d.stats.cache_hits.values()) for d in _jit.dispatchers())
llvm_before = llvm_rss_kb()
released = _jit.release_compile_memory()
llvm_after = llvm_rss_kb()
after = [np.asarray(v).tolist() for v in mcap_wire.chunk_index(buf)]

import numba

@numba.njit
def caller(b):  # links the released kernel's module into a new one
    return mcap_wire.chunk_index(b)[1].sum()

print(json.dumps({
    "hits": hits,
    "scipy_linalg": "scipy.linalg" in sys.modules,
    "modules": released.linking_modules,
    "llvm_pages": released.llvm_pages_bytes,
    "llvm_before_kb": llvm_before,
    "llvm_after_kb": llvm_after,
    "same": before == after,
    "caller": int(caller(buf)),
    "counts": before[1],
}))
"""


def _run(cache: Path) -> dict[str, object]:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache))
    r = subprocess.run(
        [sys.executable, "-c", _SCRIPT],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
        env=env,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    out: dict[str, object] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/smaps").exists(), reason="Linux /proc")
def test_release_after_loading_from_the_cache(tmp_path: Path) -> None:
    _run(tmp_path)  # compiles into the empty cache
    r = _run(tmp_path)  # loads from it, as the daemon does
    assert r["hits"] == 2  # chunk_index, scan_chunk: loaded, not compiled
    assert r["scipy_linalg"] is False
    assert r["modules"] == 2
    assert r["same"] is True
    # a kernel compiled after the release links the released one (its IR parsed again)
    assert r["caller"] == sum(r["counts"])  # type: ignore[call-overload]
    assert isinstance(r["llvm_pages"], int)
    assert r["llvm_pages"] > 0
    assert isinstance(r["llvm_before_kb"], int)
    assert isinstance(r["llvm_after_kb"], int)
    assert r["llvm_before_kb"] > 20_000  # LLVM's library, mapped while it loaded the kernels
    assert r["llvm_after_kb"] < 2_000


_DAEMON_SCRIPT = r"""
import gc, logging, sys
logging.basicConfig(level=logging.INFO, stream=sys.stderr)
from uwb_companion.config import Config
from uwb_companion.daemon import Daemon
Daemon(Config(), install_signals=False)._warm_up()
print("scipy.linalg" in sys.modules, gc.get_freeze_count() > 50_000)
"""


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/smaps").exists(), reason="Linux /proc")
def test_the_daemon_releases_the_compile_memory_and_freezes_after_its_warm_up() -> None:
    # the session fixture has cached the kernels: the daemon's warm-up loads them
    r = subprocess.run(
        [sys.executable, "-c", _DAEMON_SCRIPT],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert r.returncode == 0, r.stderr[-3000:]
    # numba's target came up without scipy.linalg; the objects of the imports and of numba's
    # registries are frozen out of the collector's full passes
    assert r.stdout.strip() == "False True"
    m = re.search(r"compile-time memory released: RSS (\d+) -> (\d+) MB", r.stderr)
    assert m is not None, r.stderr[-3000:]
    before_mb, after_mb = int(m.group(1)), int(m.group(2))
    assert after_mb < before_mb - 40  # ~180 -> ~100 MB measured
