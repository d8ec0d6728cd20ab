"""``uwb-companion warm-up``: compile (or load) the solver, tracker and MCAP kernels.

numba caches the compiled kernels on disk (beside the sources, or in ``NUMBA_CACHE_DIR``); the
first process after an install or an upgrade compiles them (25-40 s on a 2-core x86 VM; more on
a Pi, not measured). The setup scripts run this once, so the demo, the tests and the service
start at once; after installing the service, run it as the service user (README,
"Deployment"). ``run`` warms up too before it reports READY.
"""

from __future__ import annotations

import argparse
import time


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """No options."""
    del parser


def run(args: argparse.Namespace) -> int:
    """Warm the kernels up; says how long it took when it had to compile."""
    del args
    t0 = time.perf_counter()
    from uwb_companion.io import mcap_source, recorder
    from uwb_companion.pipeline import Pipeline

    Pipeline.warm_up()
    recorder.warm_up()
    mcap_source.warm_up()
    dt = time.perf_counter() - t0
    if dt > 10.0:  # loading the cache takes 0.2-2 s
        print(
            f"uwb-companion: compiled the solver, tracker and MCAP kernels in {dt:.0f} s (cached)"
        )
    return 0
