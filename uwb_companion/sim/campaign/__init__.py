"""The simulation campaign: the paper's Figures 7-11, and ours (tracker, swarm size).

Stage: simulation (pure jobs) plus the executors that run them. No file I/O here: the
``campaign`` command writes the CSV, PNG and ``report.md`` from the tables this module returns.

A campaign is a list of independent **jobs** (frozen dataclasses, picklable). Each job is a pure
function of its fields: it draws all its randomness from a generator seeded by
``SeedSequence([root_seed, *sha256(job.key)])``, so a job gives the same numbers whichever
worker, process or Dask node runs it and in whatever order. The results are merged in job order
(not completion order). Hence ``--seed`` reproduces a campaign exactly, independent of
``--workers`` or ``--cluster``.

Jobs (each vectorised over its packets; chunked so no job holds more than ``chunk_packets``):

- ``AverageJob`` (Figure 11, Figure 8a): packets at distance d in uniformly random directions;
  per packet the angle error (between the estimated direction and the true one, seen from the
  centre of the receiver sphere) and the distance error ``|r_hat - r|``.
- ``MaxMinJob`` (Figures 7, 8b, 9): centres p0 uniform in the volume of the 10 m ball; for each
  δ, K points uniform in the ball of radius δ around p0, one packet each. ``E_min(p0, δ)`` is the
  smallest error over the samples within δ (the balls are nested, so every sample of a smaller
  ball counts for the larger ones); the figure is the maximum over p0. The job also returns the
  same statistic over the first half of the samples, so the stability check (half the centres;
  half the samples per ball) costs nothing extra.
- ``SearchJob`` + ``SliceJob`` (Figure 10): find positions where the paper's solver
  (``nelder-mead``) does not converge, then solve a grid on three orthogonal planes through the
  δ-ball around each. These use timestamps quantised on a board clock with the emission at
  tick 0 (``simulate_ticks(t0_ticks=0)``), so that a noise-free configuration shows the
  deterministic layered structure the paper reports (the layers are the tick quantisation).
- ``TrackerJob`` (beyond the paper): a hovering neighbour (bounded random motion around p0)
  sends N packets at ``rate_hz``; the default solver feeds the tracker; the errors of the fused
  track are compared with single-packet errors at the same positions.

Units: metres, seconds, radians inside; the tables carry degrees where the column says ``_deg``.

The package, one concept a module: ``architecture`` (the aXsYSZ layouts and their noise),
``scales`` (sampling densities), ``solvers`` (the solvers compared), ``jobs`` (the units of work,
their keys and seeds), ``runners`` (what a job computes), ``plan`` (plan -> jobs),
``executors`` (serial, process pool, Dask; the whole campaign), ``tables`` (results -> tables)
and ``cost`` (the measured solver cost).
"""

from __future__ import annotations

from uwb_companion.sim.campaign.architecture import (
    PAPER_CONFIGS,
    Architecture,
    NoiseName,
    architecture_from_file,
    iter_architectures,
    parse_architecture,
)
from uwb_companion.sim.campaign.cost import measure_solver_cost
from uwb_companion.sim.campaign.executors import run_campaign, run_jobs
from uwb_companion.sim.campaign.jobs import (
    AverageJob,
    Job,
    JobResult,
    MaxMinJob,
    SearchJob,
    SliceJob,
    TrackerJob,
    job_seed,
)
from uwb_companion.sim.campaign.plan import CampaignPlan, plan_campaign, plan_slices
from uwb_companion.sim.campaign.runners import run_job
from uwb_companion.sim.campaign.scales import SCALES, CampaignScale
from uwb_companion.sim.campaign.solvers import SOLVERS, SolverName
from uwb_companion.sim.campaign.tables import CampaignTables, aggregate

__all__ = [
    "PAPER_CONFIGS",
    "SCALES",
    "SOLVERS",
    "Architecture",
    "AverageJob",
    "CampaignPlan",
    "CampaignScale",
    "CampaignTables",
    "Job",
    "JobResult",
    "MaxMinJob",
    "NoiseName",
    "SearchJob",
    "SliceJob",
    "SolverName",
    "TrackerJob",
    "aggregate",
    "architecture_from_file",
    "iter_architectures",
    "job_seed",
    "measure_solver_cost",
    "parse_architecture",
    "plan_campaign",
    "plan_slices",
    "run_campaign",
    "run_job",
    "run_jobs",
]
