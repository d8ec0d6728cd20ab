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
covariance as the default method, evaluated at the Nelder-Mead solution.
"""

from __future__ import annotations

import math
from typing import Final

import numpy as np

from uwb_companion.model import Float64Array, Solutions
from uwb_companion.solver._kernel import Geometry, ScalarOps
from uwb_companion.solver.default import Row, build_solutions, describe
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
    n_rows, s = arrivals_s.shape
    finite = np.isfinite(arrivals_s)
    used = finite.sum(axis=1)
    rows = np.flatnonzero(used >= 4)
    g = Geometry(receivers_m)
    sigma_m = c * sigma_s
    w_min = 0.0 if math.isinf(max_range_m) else 1.0 / max_range_m
    results: list[tuple[float, ...]] = []
    converged = np.zeros(rows.size, dtype=bool)
    for k, row in enumerate(rows):
        f = finite[row]
        idx = np.flatnonzero(f)
        t = arrivals_s[row, idx]
        p = receivers_m[idx]
        dy = (t[1:] - t[0]) * c
        res = minimize(_objective, np.array(START_M), args=(p, dy), method="Nelder-Mead")
        x = np.asarray(res.x, dtype=np.float64)
        r_raw = float(np.linalg.norm(x))
        converged[k] = bool(res.success) and math.isfinite(r_raw) and r_raw > 0.0
        u = x / r_raw if r_raw > 0.0 and math.isfinite(r_raw) else np.array([1.0, 0.0, 0.0])
        st = Row(
            float(u[0]),
            float(u[1]),
            float(u[2]),
            1.0 / r_raw if r_raw > 0.0 else 0.0,
            float(res.fun),
            [1.0 if f[i] else 0.0 for i in range(s)],
            float(idx.size),
        )
        t_ref = float(np.min(t))
        y = [(float(arrivals_s[row, i]) - t_ref) * c if f[i] else 0.0 for i in range(s)]
        out = describe(ScalarOps, g, y, st, sigma_m, w_min)
        r_out = min(r_raw, max_range_m) if math.isfinite(r_raw) else max_range_m
        results.append((*out[:3], r_out, *out[4:]))
    cols = np.array(results, dtype=np.float64) if results else None
    return build_solutions(
        n_rows,
        rows,
        cols,
        used,
        max_range_m=max_range_m,
        rel_std=range_valid_max_rel_std,
        ok_rows=converged,
    )
