"""``uwb-companion warm-up``: compile (or load) the solver, tracker and MCAP kernels.

numba caches the compiled kernels on disk (beside the sources, or in ``NUMBA_CACHE_DIR``); the
first process after an install or an upgrade compiles them (25-40 s on a 2-core x86 VM; 468 s
on an emulated arm64 Pi OS root, not measured on a real Pi). The setup scripts run this once, so
the demo, the tests and the service start at once; after installing the service, run it as the
service user with the unit's ``NUMBA_CACHE_DIR`` (docs/deployment.md). ``run`` warms the same
kernels before it reports READY.

It says which it did, from numba's own per-kernel cache statistics (not from the time taken):
``compiled N kernels`` (and that they are now cached, or that nothing could be cached),
``loaded N kernels from the cache``, or both when an upgrade changed some of them.

It also writes the package's bytecode (``.pyc``) where it is missing or stale, whatever
``PYTHONDONTWRITEBYTECODE`` says: a process that finds no bytecode compiles every source it
imports, which costs the daemon 45-66 MB of RSS on every start (docs/deployment.md §7; an
editable install, ``pip install --no-compile`` or a read-only tree under the hardened unit
never writes it otherwise). Where the tree is not writable it is skipped silently.
"""

from __future__ import annotations

import argparse
import compileall
import sys
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True, slots=True, kw_only=True)
class WarmUpReport:
    """What the warm-up did: kernels (signatures) loaded from numba's cache, compiled, and how
    long it took."""

    loaded: int
    compiled: int
    seconds: float

    def message(self) -> str:
        """One line for the user."""
        if self.compiled and self.loaded:
            return (
                f"uwb-companion: compiled {self.compiled} kernels (changed since they were "
                f"cached) and loaded {self.loaded} from the cache in {self.seconds:.1f} s"
            )
        if self.compiled:
            return f"uwb-companion: compiled {self.compiled} kernels in {self.seconds:.1f} s"
        if self.loaded:
            return (
                f"uwb-companion: loaded {self.loaded} compiled kernels from the cache in "
                f"{self.seconds:.1f} s (nothing to compile)"
            )
        return f"uwb-companion: kernels ready in {self.seconds:.1f} s"


def _cache_counts() -> tuple[int, int]:
    """(cache hits, cache misses) summed over the package's numba kernels (signatures)."""
    from uwb_companion._jit import dispatchers

    hits = misses = 0
    for k in dispatchers():
        stats = k.stats
        hits += sum(stats.cache_hits.values())
        misses += sum(stats.cache_misses.values())
    return hits, misses


def write_bytecode(root: Path) -> bool:
    """Byte-compile every module under ``root`` whose ``.pyc`` is missing or stale (as
    ``python -m compileall``, at this interpreter's optimisation level); True if all could be
    written. Never raises for an unwritable tree."""
    if not root.is_dir():
        return False
    try:
        return bool(compileall.compile_dir(root, quiet=2, optimize=sys.flags.optimize))
    except OSError:
        return False


def warm_up() -> WarmUpReport:
    """Compile or load every kernel a packet or a recording meets (says which), and write the
    package's bytecode."""
    t0 = time.perf_counter()
    import uwb_companion

    write_bytecode(Path(uwb_companion.__file__).parent)
    from uwb_companion import _jit
    from uwb_companion.io import mcap_source, recorder
    from uwb_companion.pipeline import Pipeline

    # numba's target as the daemon initialises it (no scipy BLAS): a kernel that needed one
    # fails here, compiling, as it would in the daemon
    _jit.init_target()
    hits0, misses0 = _cache_counts()
    Pipeline.warm_up()
    recorder.warm_up()
    mcap_source.warm_up()
    hits, misses = _cache_counts()
    return WarmUpReport(
        loaded=hits - hits0, compiled=misses - misses0, seconds=time.perf_counter() - t0
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """No options."""
    del parser


def run(args: argparse.Namespace) -> int:
    """Warm the kernels up; says whether it compiled them or loaded them from the cache."""
    del args
    report = warm_up()
    print(report.message())
    return 0
