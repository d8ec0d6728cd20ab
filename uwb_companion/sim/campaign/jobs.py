"""Campaign jobs: what one unit of work is (frozen, picklable), its key, seed and cost.

Stage: simulation (pure values). A job's numbers are a function of its fields and the campaign
seed only: :func:`job_seed` derives its generator from ``sha256(job.key)``, so a job gives the
same numbers whichever worker, process or Dask node runs it and in whatever order. What a job
computes is in :mod:`uwb_companion.sim.campaign.runners`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from uwb_companion.sim.campaign.architecture import Architecture
from uwb_companion.sim.campaign.solvers import SolverName, solver_weight

__all__ = [
    "AverageJob",
    "Job",
    "JobResult",
    "MaxMinJob",
    "SearchJob",
    "SliceJob",
    "TrackerJob",
    "job_seed",
]


def _arch_key(arch: Architecture) -> str:
    return (
        f"{arch.name}|{arch.noise}|{arch.noise_ticks:g}|{arch.nlos_fraction:g}|"
        f"{arch.miss_probability:g}|{arch.receivers_m!r}"
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class AverageJob:
    """Figure 11: ``packets`` packets at ``distance_m`` in random directions."""

    arch: Architecture
    solver: SolverName
    distance_index: int
    distance_m: float
    chunk: int
    packets: int

    @property
    def key(self) -> str:
        return f"average|{_arch_key(self.arch)}|{self.solver}|{self.distance_index}|{self.chunk}"

    @property
    def cost(self) -> float:
        return self.packets * solver_weight(self.solver)


@dataclass(frozen=True, slots=True, kw_only=True)
class MaxMinJob:
    """Figures 7/9: ``centres`` centres, ``samples`` packets per δ-ball per centre."""

    arch: Architecture
    solver: SolverName
    chunk: int
    centres: int
    samples: int
    deltas_m: tuple[float, ...]

    @property
    def key(self) -> str:
        return (
            f"maxmin|{_arch_key(self.arch)}|{self.solver}|{self.samples}|{self.deltas_m}|"
            f"{self.chunk}"
        )

    @property
    def cost(self) -> float:
        n = self.centres * (1 + self.samples * len(self.deltas_m))
        return n * solver_weight(self.solver)


@dataclass(frozen=True, slots=True, kw_only=True)
class SearchJob:
    """Figure 10, step 1: candidate centres solved by the paper's solver (quantised clock)."""

    arch: Architecture
    chunk: int
    candidates: int
    min_distance_m: float = 1.0

    @property
    def key(self) -> str:
        return f"search|{_arch_key(self.arch)}|{self.chunk}|{self.min_distance_m:g}"

    @property
    def cost(self) -> float:
        return self.candidates * solver_weight("nelder-mead")


@dataclass(frozen=True, slots=True, kw_only=True)
class SliceJob:
    """Figure 10, step 2: three orthogonal slices of the δ-ball around ``centre_m``."""

    arch: Architecture
    solver: SolverName
    point: int
    centre_m: tuple[float, float, float]
    delta_m: float
    grid: int

    @property
    def key(self) -> str:
        return (
            f"slice|{_arch_key(self.arch)}|{self.solver}|{self.point}|{self.centre_m!r}|{self.grid}"
        )

    @property
    def cost(self) -> float:
        return 3 * self.grid * self.grid * solver_weight(self.solver)


@dataclass(frozen=True, slots=True, kw_only=True)
class TrackerJob:
    """Beyond the paper: hovering neighbours, N packets each, solver + tracker."""

    arch: Architecture
    distance_index: int
    distance_m: float
    chunk: int
    positions: int
    checkpoints: tuple[int, ...]
    rate_hz: float
    hover_std_m: float

    @property
    def key(self) -> str:
        return (
            f"tracker|{_arch_key(self.arch)}|{self.distance_index}|{self.chunk}|"
            f"{self.checkpoints}|{self.rate_hz:g}|{self.hover_std_m:g}"
        )

    @property
    def cost(self) -> float:
        # The tracker fuses one packet at a time in Python: ~1 ms per packet, ~30 packets' cost.
        return self.positions * max(self.checkpoints) * 30.0


Job = AverageJob | MaxMinJob | SearchJob | SliceJob | TrackerJob


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class JobResult:
    """What one job returns: its key and named arrays (merged in job order)."""

    key: str
    arrays: dict[str, npt.NDArray[Any]] = field(default_factory=dict)
    elapsed_s: float = 0.0


def job_seed(root_seed: int, key: str) -> np.random.SeedSequence:
    """The job's seed: a function of the campaign seed and the job's key only."""
    digest = hashlib.sha256(key.encode("utf-8")).digest()
    words = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4)]
    return np.random.SeedSequence([int(root_seed), *words])
