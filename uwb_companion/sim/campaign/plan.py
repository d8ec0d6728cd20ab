"""Campaign planning: the plan (architectures, scale, seed, solvers) -> the list of jobs.

Stage: simulation (pure). :func:`plan_campaign` gives the first-phase jobs, chunked so that no
job holds more than the scale's ``chunk_packets``; :func:`plan_slices` the Figure 10 jobs around
the non-converging points the search jobs found.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from uwb_companion.sim.campaign.architecture import Architecture, Float64Array
from uwb_companion.sim.campaign.jobs import (
    AverageJob,
    Job,
    JobResult,
    MaxMinJob,
    SearchJob,
    SliceJob,
    TrackerJob,
)
from uwb_companion.sim.campaign.scales import CampaignScale
from uwb_companion.sim.campaign.solvers import SOLVERS, SolverName
from uwb_companion.solver import METHODS

__all__ = ["CampaignPlan", "plan_campaign", "plan_slices"]


@dataclass(frozen=True, slots=True, kw_only=True)
class CampaignPlan:
    """Everything that defines a campaign's numbers (with the seed)."""

    architectures: tuple[Architecture, ...]
    scale: CampaignScale
    seed: int
    solvers: tuple[SolverName, ...] = SOLVERS
    """Any methods of the table ``uwb_companion.solver.METHODS`` (default: Figure 11's)."""
    slice_arch: str = ""
    """Configuration explored for Figure 10 (default: a0s5S25 if present, else the first)."""
    tracker: bool = True

    def __post_init__(self) -> None:
        if not self.architectures:
            raise ValueError("a campaign needs at least one configuration")
        names = [a.name for a in self.architectures]
        if len(set(names)) != len(names):
            raise ValueError(f"configuration names must be unique, got {names}")
        bad = [s for s in self.solvers if s not in METHODS]
        if bad:
            raise ValueError(f"unknown solver(s) {bad}; expected some of {tuple(METHODS)}")

    @property
    def fig10_arch(self) -> Architecture:
        by_name = {a.name: a for a in self.architectures}
        if self.slice_arch:
            if self.slice_arch not in by_name:
                raise ValueError(f"slice configuration {self.slice_arch!r} is not in the campaign")
            return by_name[self.slice_arch]
        return by_name.get("a0s5S25", self.architectures[0])


def _chunks(total: int, size: int) -> list[int]:
    size = max(1, size)
    out = [size] * (total // size)
    if total % size:
        out.append(total % size)
    return out


def plan_campaign(plan: CampaignPlan) -> list[Job]:
    """The first-phase jobs (everything but the slices, which need the search results)."""
    sc = plan.scale
    jobs: list[Job] = []
    for arch in plan.architectures:
        for solver in plan.solvers:
            nm = METHODS[solver].slow  # the slow methods' packet counts
            per_d = sc.average_packets_nm if nm else sc.average_packets
            chunk = sc.chunk_packets_nm if nm else sc.chunk_packets
            for di, d in enumerate(sc.distances_m):
                for ci, n in enumerate(_chunks(per_d, chunk)):
                    jobs.append(
                        AverageJob(
                            arch=arch,
                            solver=solver,
                            distance_index=di,
                            distance_m=d,
                            chunk=ci,
                            packets=n,
                        )
                    )
            centres = sc.maxmin_centres_nm if nm else sc.maxmin_centres
            k = sc.maxmin_samples_nm if nm else sc.maxmin_samples
            per_centre = 1 + k * len(sc.deltas_m)
            centres_per_job = max(1, chunk // per_centre)
            for ci, n in enumerate(_chunks(centres, centres_per_job)):
                jobs.append(
                    MaxMinJob(
                        arch=arch,
                        solver=solver,
                        chunk=ci,
                        centres=n,
                        samples=k,
                        deltas_m=sc.deltas_m,
                    )
                )
        if plan.tracker:
            per_job = max(1, min(2_000, sc.chunk_packets // max(sc.tracker_packets)))
            for di, d in enumerate(sc.tracker_distances_m):
                for ci, n in enumerate(_chunks(sc.tracker_positions, per_job)):
                    jobs.append(
                        TrackerJob(
                            arch=arch,
                            distance_index=di,
                            distance_m=d,
                            chunk=ci,
                            positions=n,
                            checkpoints=tuple(sorted(set(sc.tracker_packets))),
                            rate_hz=sc.tracker_rate_hz,
                            hover_std_m=sc.hover_std_m,
                        )
                    )
    if sc.slice_points > 0 and "nelder-mead" in plan.solvers:
        for ci, n in enumerate(_chunks(sc.slice_search, sc.chunk_packets_nm)):
            jobs.append(SearchJob(arch=plan.fig10_arch, chunk=ci, candidates=n))
    return jobs


def plan_slices(
    plan: CampaignPlan, search: Sequence[JobResult]
) -> tuple[list[Job], Float64Array, bool]:
    """Figure 10 jobs around the non-converging points the search found.

    Returns the jobs, the chosen centres (k, 3) and whether they are truly non-converging
    (``False``: the paper's solver converged everywhere in the search, so the centres are its
    worst-angle points instead, and the report says so).
    """
    sc = plan.scale
    if not search:
        return [], np.zeros((0, 3)), False
    centres = np.concatenate([r.arrays["centre_m"] for r in search])
    ok = np.concatenate([r.arrays["ok"] for r in search])
    angle = np.concatenate([r.arrays["angle_rad"] for r in search])
    failing = np.flatnonzero(~ok)
    truly = failing.size > 0
    if truly:
        # Spread the picks over distance: sort the failures by range, take evenly spaced ones.
        order = failing[np.argsort(np.linalg.norm(centres[failing], axis=1), kind="stable")]
    else:
        order = np.argsort(-angle, kind="stable")
    k = min(sc.slice_points, order.size)
    picks = (
        order[np.unique(np.linspace(0, order.size - 1, k).round().astype(int))] if k else order[:0]
    )
    chosen: Float64Array = centres[picks]
    jobs: list[Job] = []
    solvers: list[SolverName] = ["nelder-mead", "default"]
    for p, c in enumerate(chosen):
        ctuple = (float(c[0]), float(c[1]), float(c[2]))
        jobs.extend(
            SliceJob(
                arch=plan.fig10_arch,
                solver=s,
                point=p,
                centre_m=ctuple,
                delta_m=sc.slice_delta_m,
                grid=sc.slice_grid,
            )
            for s in solvers
        )
    return jobs, chosen, truly
