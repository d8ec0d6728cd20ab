"""The paper's baseline: Nelder-Mead on the TDoA residuals, one packet at a time.

Stage: pure core. Kept to reproduce the paper (D'Alu et al. 2023, §3.2 and §4.1) and to
compare against; not for flight.

What the paper did, as we reproduce it: minimise, over the emitter position ``x`` (metres, body
FRD), the sum of squared TDoA residuals against the first receiver that heard the packet,

    F(x) = Σ_i ((|x - p_i| - |x - p_0|) - c (t_i - t_0))²,

with ``scipy.optimize.minimize(method="Nelder-Mead")`` and its default tolerances, from a
fixed start: the centre of the array (our drone), which knows nothing about the packet.
``ok`` = scipy reports convergence (and the result is finite); a run that exhausts its
iteration budget is "non-converging" as in the paper's Figure 11. A converged run may still
sit at an absurd range (the paper's "distance only" failures): the range is clamped to
``max_range_m`` (pass ``inf`` to see the raw value) and ``range_valid`` is judged by the same
covariance as the default method, evaluated at the Nelder-Mead solution
(:func:`uwb_companion.solver._compiled.describe_rows`).
"""

from __future__ import annotations

from typing import Final

import numpy as np

from uwb_companion.model import Float64Array, Solutions
from uwb_companion.solver._compiled import describe_rows
from uwb_companion.solver.default import c_array, solutions_from
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

__all__ = ["START_M", "solve_nelder_mead"]

START_M: Final = (0.0, 0.0, 0.0)
"""The fixed start: the centre of the receiver sphere."""


def _objective(x: Float64Array, p: Float64Array, dy: Float64Array) -> float:
    d = np.sqrt(((x[None, :] - p) ** 2).sum(axis=1))
    r = (d[1:] - d[0]) - dy
    return float(r @ r)


def solve_nelder_mead(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    *,
    sigma_s: float,
    max_range_m: float,
    range_valid_max_rel_std: float = 0.3,
) -> Solutions:
    """Solve N packets one by one with Nelder-Mead (see the module docstring)."""
    # imported here: scipy.optimize is ~46 MB of resident memory, and the daemon's default
    # method does not need it (docs/deployment.md, memory)
    from scipy.optimize import minimize

    c = SPEED_OF_LIGHT_M_S
    n_rows = arrivals_s.shape[0]
    finite = np.isfinite(arrivals_s)
    positions = np.full((n_rows, 3), np.nan)
    for row in np.flatnonzero(finite.sum(axis=1) >= 4):
        idx = np.flatnonzero(finite[row])
        t = arrivals_s[row, idx]
        dy = (t[1:] - t[0]) * c
        res = minimize(
            _objective, np.array(START_M), args=(receivers_m[idx], dy), method="Nelder-Mead"
        )
        if res.success:
            positions[row] = np.asarray(res.x, dtype=np.float64)
    return solutions_from(
        describe_rows(
            c_array(arrivals_s),
            c_array(receivers_m),
            positions,
            float(c * sigma_s),
            float(max_range_m),
            float(range_valid_max_rel_std),
        )
    )
