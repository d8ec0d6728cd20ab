"""The solver's real cost on this machine (the swarm-size figure).

Not seeded-reproducible by nature: it is a timing, and the ``campaign`` command writes it to its
own CSV (``solver_cost.csv``), apart from the seeded tables.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from uwb_companion.sim.campaign.architecture import SPACE_RADIUS_M, Architecture
from uwb_companion.sim.campaign.runners import in_ball, simulate
from uwb_companion.sim.campaign.solvers import solve_arch

__all__ = ["measure_solver_cost"]


def measure_solver_cost(
    arch: Architecture, *, batch: int, single: int, nm: int, seed: int = 0
) -> dict[str, float]:
    """Seconds per packet: default batched (N = ``batch``), default one packet at a time
    (median of ``single`` calls), and ``nelder-mead`` (median of ``nm`` calls)."""
    rng = np.random.default_rng(seed)
    pos = in_ball(rng, max(batch, single, nm), SPACE_RADIUS_M)
    pos[np.linalg.norm(pos, axis=1) < 0.5] *= 4.0
    arr = simulate(arch, pos, rng, toa=False)
    out: dict[str, float] = {}
    solve_arch(arch, "default", arr[:64])  # warm-up (imports, caches)
    t = time.perf_counter()
    solve_arch(arch, "default", arr[:batch])
    out["default_batched_s"] = (time.perf_counter() - t) / batch
    out["default_single_s"] = _median_call_s(
        lambda i: solve_arch(arch, "default", arr[i : i + 1]), single
    )
    out["nelder_mead_s"] = _median_call_s(
        lambda i: solve_arch(arch, "nelder-mead", arr[i : i + 1]), nm
    )
    return out


def _median_call_s(fn: Callable[[int], object], n: int) -> float:
    times = []
    for i in range(max(1, n)):
        t = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t)
    return float(np.median(times))
