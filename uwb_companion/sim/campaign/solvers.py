"""The solvers a campaign compares, and how a job calls one.

Stage: simulation (pure). ``SOLVERS`` is the list ``CampaignPlan.solvers`` and ``--solvers``
are checked against; :func:`solve_arch` solves a batch of arrivals for one architecture.
"""

from __future__ import annotations

from typing import Final

from uwb_companion.model import Solutions
from uwb_companion.sim.campaign.architecture import Architecture, Float64Array
from uwb_companion.solver import METHODS, Method, solve

__all__ = ["MAX_RANGE_M", "SOLVERS", "SolverName", "solve_arch", "solver_weight"]

SolverName = Method
"""A name of the solver methods table ``uwb_companion.solver.METHODS``."""

SOLVERS: Final[tuple[SolverName, ...]] = tuple(
    m for m in ("nelder-mead", "default", "toa") if m in METHODS
)
"""The solvers of Figure 11 (the paper's, ours, and the paper's ToA baseline, Figure 8): rows
of the methods table."""
MAX_RANGE_M: Final = 50.0
"""Solver range clamp used in the campaign (the solver's default)."""


def solver_weight(solver: str) -> float:
    """Rough relative cost per packet (for chunking and the progress bar only)."""
    return {"nelder-mead": 250.0, "toa": 3.0}.get(solver, 1.0)


def solve_arch(arch: Architecture, solver: SolverName, arrivals_s: Float64Array) -> Solutions:
    """``solve`` with the architecture's layout and σ, clamped at :data:`MAX_RANGE_M`."""
    return solve(
        arrivals_s, arch.receivers, sigma_s=arch.sigma_s(), method=solver, max_range_m=MAX_RANGE_M
    )
