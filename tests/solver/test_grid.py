"""Differential check: the default solution is the global TDoA least-squares minimum.

A brute-force grid over directions (Fibonacci sphere) and ranges (geometric) finds the best
cost at a fixed resolution; our refined solution must fit at least as well.
"""

from __future__ import annotations

import numpy as np

from tests.solver.simdata import simulate
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import Float64Array
from uwb_companion.solver import solve
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S, TICK_S


def _grid(n_dir: int, ranges_m: Float64Array) -> Float64Array:
    k = np.arange(n_dir) + 0.5
    z = 1 - 2 * k / n_dir
    phi = np.pi * (1 + 5**0.5) * k
    rho = np.sqrt(1 - z * z)
    u = np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)
    out: Float64Array = (u[None, :, :] * ranges_m[:, None, None]).reshape(-1, 3)
    return out


def _cost_m2(points_m: Float64Array, rec: Float64Array, y_m: Float64Array) -> Float64Array:
    d = np.linalg.norm(points_m[:, None, :] - rec[None], axis=2)
    r = y_m[None, :] - d
    r -= r.mean(axis=1, keepdims=True)
    out: Float64Array = (r * r).sum(axis=1)
    return out


def test_default_solution_beats_a_brute_force_grid() -> None:
    rng = np.random.default_rng(21)
    rec = thomson_layout_m(6, 0.25)
    p = simulate(rng, rec, 15, range_m=(0.5, 8.0), noise_ticks=4.0)
    sol = solve(p.arrivals_s, rec, sigma_s=4.0 * TICK_S)
    grid = _grid(4000, np.geomspace(0.3, 50.0, 30))
    checked = 0
    for i in range(15):
        if sol.receivers_used[i] != 6:
            continue
        y = (p.arrivals_s[i] - np.min(p.arrivals_s[i])) * SPEED_OF_LIGHT_M_S
        grid_best = float(np.min(_cost_m2(grid, rec, y)))
        ours = float(_cost_m2(sol.position_m[i : i + 1], rec, y)[0])
        assert ours <= grid_best * (1 + 1e-9) + 1e-15, (i, ours, grid_best)
        checked += 1
    assert checked >= 12
