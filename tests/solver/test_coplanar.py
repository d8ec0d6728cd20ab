"""Four receivers heard in one plane (the octahedron's square, its poles missed).

The emitter and its mirror image in the receivers' plane fit alike (no estimator tells them
apart), so the direction is compared with the nearer of the two. Before the plane-wave start
handled a singular receiver spread (docs/solver.md, "The seventh session"), every start fell
back to the direction (1, 0, 0) and two of the three squares of the octahedron left the fit
in the wrong basin: mirror-free median genie NEES ~39, RMS ~46°.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.solver.simdata import simulate
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.solver import solve
from uwb_companion.solver.bounds import angle_error_rad, direction_crlb_known_range_rad2
from uwb_companion.timebase import TICK_S


@pytest.mark.parametrize("missed", [(0, 1), (2, 3), (4, 5)])
def test_square_of_the_octahedron_finds_the_basin(missed: tuple[int, int]) -> None:
    rng = np.random.default_rng(5)
    rec = thomson_layout_m(6, 0.25)
    p = simulate(rng, rec, 600, range_m=(1.0, 10.0), noise="gaussian", noise_ticks=3.0)
    arrivals = p.arrivals_s.copy()
    arrivals[:, list(missed)] = np.nan
    sigma_s = 3.0 * TICK_S
    sol = solve(arrivals, rec, sigma_s=sigma_s)
    assert sol.ok.all()
    normal = np.zeros(3)
    normal[missed[0] // 2] = 1.0  # the missed pair's axis is the square's normal
    mirror = p.directions - 2.0 * (p.directions @ normal)[:, None] * normal
    err = np.minimum(
        angle_error_rad(sol.direction, p.directions), angle_error_rad(sol.direction, mirror)
    )
    bound = direction_crlb_known_range_rad2(p.emitters_m, rec, sigma_s, np.isfinite(arrivals))
    # an efficient estimator: e²/bound about Exp(1) (median 0.69); the wrong basin gave ~39
    assert float(np.median(err**2 / bound)) < 1.0
    assert float(np.sqrt(np.mean(err**2))) < np.radians(15.0)
