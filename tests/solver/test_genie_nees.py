"""``bounds.direction_genie_nees``: a direction error against the genie's 2×2 information."""

from __future__ import annotations

import math

import numpy as np

from tests.solver.simdata import simulate
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.solver import solve
from uwb_companion.solver.bounds import direction_crlb_known_range_rad2, direction_genie_nees
from uwb_companion.timebase import TICK_S


def test_genie_nees_is_chi2_2_for_an_efficient_fit() -> None:
    """Eight receivers at 3-10 m meet the genie bound (docs/solver.md): e^T F e ~ chi2_2, so
    its median is 2 ln 2 and its mean 2; the truth itself gives 0."""
    rng = np.random.default_rng(3)
    rec = thomson_layout_m(8, 0.25)
    p = simulate(rng, rec, 4000, range_m=(3.0, 10.0), noise_ticks=3.0)
    sigma_s = 3.0 * TICK_S
    sol = solve(p.arrivals_s, rec, sigma_s=sigma_s)
    z = direction_genie_nees(sol.direction, p.emitters_m, rec, sigma_s)
    assert abs(float(np.median(z)) / (2.0 * math.log(2.0)) - 1.0) < 0.1
    assert abs(float(np.mean(z)) - 2.0) < 0.2
    assert np.all(direction_genie_nees(p.directions, p.emitters_m, rec, sigma_s) < 1e-20)
    # a fixed angle a: e^T F e = a² × (the information along that axis) ≥ a² / bound
    bound = direction_crlb_known_range_rad2(p.emitters_m, rec, sigma_s)
    u = p.directions
    t = np.cross(u, np.array([0.0, 0.0, 1.0]))
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    a = 1e-4
    z_a = direction_genie_nees(u + a * t, p.emitters_m, rec, sigma_s)
    assert np.all(z_a >= a * a / bound * (1.0 - 1e-6))
