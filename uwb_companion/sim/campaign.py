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
"""

from __future__ import annotations

import hashlib
import math
import re
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path
from typing import Any, Final, Literal

import numpy as np
import numpy.typing as npt

from uwb_companion.config import TrackerConfig, load_config
from uwb_companion.geometry import receivers_from_config, thomson_layout_m
from uwb_companion.model import Solutions
from uwb_companion.sim.noise import NoiseModel, noise_model, simulate_arrivals_s, simulate_ticks
from uwb_companion.solver import solve
from uwb_companion.timebase import TICK_S, wrap_diff_ticks_array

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

Float64Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

SolverName = Literal["default", "nelder-mead", "toa"]
NoiseName = Literal["uniform", "dw1000-measured", "gaussian", "none"]

SOLVERS: Final[tuple[SolverName, ...]] = ("nelder-mead", "default", "toa")
"""The solvers of Figure 11: the paper's, ours, and the paper's ToA baseline (Figure 8)."""
PAPER_CONFIGS: Final = ("a0s5S25", "a4s4S25", "a2s6S25", "a5s5S40")
"""The configurations the paper reports (section 4, 'Architecture parameters')."""
SPACE_RADIUS_M: Final = 10.0
"""The paper's indoor space: the 10 m ball around UAV A."""
ABSURD_RANGE_M: Final = 2.0 * SPACE_RADIUS_M
"""An estimated range beyond twice the studied space counts as 'converged to an absurd
distance' (the paper's distance-only non-convergence)."""
MAX_RANGE_M: Final = 50.0
"""Solver range clamp used in the campaign (the solver's default)."""

_ARCH_RE: Final = re.compile(r"^a(\d+(?:\.\d+)?)s(\d+)S(\d+(?:\.\d+)?)$", re.IGNORECASE)


# ------------------------------------------------------------------------------------------
# Architectures (the paper's aXsYSZ) and scales


@dataclass(frozen=True, slots=True, kw_only=True)
class Architecture:
    """One receiver architecture and its timestamping error model.

    ``receivers_m`` is the body-FRD layout (one row per receiver). ``noise`` and
    ``noise_ticks`` select :func:`uwb_companion.sim.noise.noise_model`; for the paper's
    ``uniform`` model the error is an integer uniform in ``[-noise_ticks, noise_ticks]``.
    """

    name: str
    receivers_m: tuple[tuple[float, float, float], ...]
    noise: NoiseName = "uniform"
    noise_ticks: float = 0.0
    nlos_fraction: float = 0.0
    miss_probability: float = 0.0

    def __post_init__(self) -> None:
        if not 4 <= len(self.receivers_m) <= 8:
            raise ValueError(
                f"{self.name}: receivers_m must list 4 to 8 receivers, got {len(self.receivers_m)}"
            )
        if self.noise_ticks < 0:
            raise ValueError(f"{self.name}: noise_ticks must be >= 0, got {self.noise_ticks}")

    @property
    def receivers(self) -> Float64Array:  # (s, 3)
        """The layout as an array, metres."""
        out: Float64Array = np.asarray(self.receivers_m, dtype=np.float64)
        return out

    @property
    def radius_m(self) -> float:
        """Largest receiver distance from the body origin."""
        return float(np.max(np.linalg.norm(self.receivers, axis=1)))

    def model(self) -> NoiseModel:
        """The noise model of this architecture."""
        return noise_model(
            self.noise,
            noise_ticks=self.noise_ticks,
            nlos_fraction=self.nlos_fraction,
            miss_probability=self.miss_probability,
        )

    def sigma_s(self) -> float:
        """Standard deviation of one timestamp's error, seconds (the solver's ``sigma_s``)."""
        return sigma_ticks(self.model(), self.noise, self.noise_ticks) * TICK_S


def sigma_ticks(model: NoiseModel, noise: str, noise_ticks: float) -> float:
    """Timestamp error std, ticks: the model's own figure when it has one, else computed.

    Integer uniform in [-a, a] has σ = √(a(a+1)/3); pure quantisation σ = 1/√12 tick (the
    solver needs σ > 0, and quantisation is always there).
    """
    own = getattr(model, "sigma_ticks", None)
    if isinstance(own, int | float) and own > 0:
        return float(own)
    a = float(noise_ticks)
    if noise == "uniform":
        return max(math.sqrt(a * (a + 1.0) / 3.0), 1.0 / math.sqrt(12.0))
    if noise == "gaussian":
        return max(a, 1.0 / math.sqrt(12.0))
    return max(a, 1.0 / math.sqrt(12.0)) if noise != "dw1000-measured" else 10.0


def parse_architecture(name: str, *, noise: NoiseName = "uniform") -> Architecture:
    """``aXsYSZ`` -> an architecture, as in the paper's section 4.

    - X: timestamping error, ticks (uniform ±X; the noise flag may replace the model);
    - Y: number of receivers (4, 5, 6 or 8; Thomson layout, the paper's Figure 2);
    - Z: distance of the receivers to the centre of the UAV, centimetres (the paper's S;
      wingspan = 2 Z, so ``a0s5S25`` is the paper's 50 cm wingspan).
    """
    m = _ARCH_RE.match(name.strip())
    if m is None:
        raise ValueError(
            f"configuration {name!r} is not of the form aXsYSZ "
            "(X ticks of error, Y receivers, Z cm from the centre, e.g. a0s5S25)"
        )
    a, s, z = float(m.group(1)), int(m.group(2)), float(m.group(3))
    if z <= 0:
        raise ValueError(f"configuration {name!r}: S must be > 0 cm, got {z:g}")
    try:
        layout = thomson_layout_m(s, z / 100.0)
    except ValueError as exc:
        raise ValueError(f"configuration {name!r}: {exc}") from exc
    return Architecture(
        name=name.strip(),
        receivers_m=tuple(tuple(float(v) for v in row) for row in layout),  # type: ignore[misc]
        noise=noise,
        noise_ticks=a,
    )


def architecture_from_file(path: str | Path, *, noise: NoiseName | None = None) -> Architecture:
    """An architecture from a uwb-companion TOML config: ``[receivers]`` and ``[sim]``.

    The layout (or explicit ``positions_m``) comes from ``[receivers]``; the error model from
    ``[sim].noise``, ``noise_ticks``, ``nlos_fraction`` and ``miss_probability`` (``noise``
    overrides the model when given). Raises ``ConfigError`` for a bad file.
    """
    cfg = load_config(path)
    rx = receivers_from_config(cfg.receivers)
    model_name: NoiseName = noise if noise is not None else cfg.sim.noise
    return Architecture(
        name=Path(path).stem,
        receivers_m=tuple(tuple(float(v) for v in row) for row in rx),  # type: ignore[misc]
        noise=model_name,
        noise_ticks=cfg.sim.noise_ticks,
        nlos_fraction=cfg.sim.nlos_fraction,
        miss_probability=cfg.sim.miss_probability,
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class CampaignScale:
    """How densely a campaign samples. ``*_nm`` counts apply to the per-packet Nelder-Mead."""

    name: str
    distances_m: tuple[float, ...]
    average_packets: int
    average_packets_nm: int
    deltas_m: tuple[float, ...]
    maxmin_centres: int
    maxmin_samples: int
    maxmin_centres_nm: int
    maxmin_samples_nm: int
    slice_points: int
    slice_grid: int
    slice_delta_m: float
    slice_search: int
    tracker_distances_m: tuple[float, ...]
    tracker_positions: int
    tracker_packets: tuple[int, ...]
    tracker_rate_hz: float = 10.0
    hover_std_m: float = 0.05
    chunk_packets: int = 50_000
    chunk_packets_nm: int = 1_000
    cost_batch: int = 20_000
    cost_single: int = 300
    cost_nm: int = 100

    def __post_init__(self) -> None:
        if not self.distances_m or min(self.distances_m) <= 0:
            raise ValueError(f"scale {self.name}: distances_m must be > 0, got {self.distances_m}")
        if any(d <= 0 for d in self.deltas_m):
            raise ValueError(f"scale {self.name}: deltas_m must be > 0, got {self.deltas_m}")
        if list(self.deltas_m) != sorted(self.deltas_m):
            raise ValueError(f"scale {self.name}: deltas_m must increase, got {self.deltas_m}")
        for f in ("maxmin_samples", "maxmin_samples_nm"):
            if getattr(self, f) < 2:
                raise ValueError(f"scale {self.name}: {f} must be >= 2, got {getattr(self, f)}")
        if not self.tracker_packets or min(self.tracker_packets) < 1:
            raise ValueError(f"scale {self.name}: tracker_packets must be >= 1")


_FIG11_D: Final = tuple(round(0.25 * k, 2) for k in range(1, 41))  # ]0, 10] m, 0.25 m steps
_DELTAS: Final = (0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5)

SCALES: Final[dict[str, CampaignScale]] = {
    # For the tests: a few thousand packets in all, under a minute on one core.
    "smoke": CampaignScale(
        name="smoke",
        distances_m=(0.5, 2.0, 5.0, 10.0),
        average_packets=200,
        average_packets_nm=15,
        deltas_m=(0.01, 0.1),
        maxmin_centres=40,
        maxmin_samples=8,
        maxmin_centres_nm=6,
        maxmin_samples_nm=4,
        slice_points=1,
        slice_grid=5,
        slice_delta_m=0.005,
        slice_search=40,
        tracker_distances_m=(2.0, 8.0),
        tracker_positions=10,
        tracker_packets=(5, 10),
        chunk_packets=2_000,
        chunk_packets_nm=100,
        cost_batch=2_000,
        cost_single=30,
        cost_nm=10,
    ),
    # A look in a couple of minutes.
    "quick": CampaignScale(
        name="quick",
        distances_m=tuple(round(0.5 * k, 2) for k in range(1, 21)),
        average_packets=1_000,
        average_packets_nm=30,
        deltas_m=_DELTAS,
        maxmin_centres=500,
        maxmin_samples=16,
        maxmin_centres_nm=20,
        maxmin_samples_nm=6,
        slice_points=2,
        slice_grid=15,
        slice_delta_m=0.005,
        slice_search=300,
        tracker_distances_m=(1.0, 2.0, 4.0, 6.0, 8.0, 10.0),
        tracker_positions=40,
        tracker_packets=(10, 20, 50),
    ),
    # The measured campaign, sized to finish in ~10-15 min on the 2 cores of the development
    # machine: Nelder-Mead costs ~7 ms per packet there (scipy, one packet at a time), the
    # default solver ~30 µs batched, so the Nelder-Mead counts are the smaller ones.
    "full": CampaignScale(
        name="full",
        distances_m=_FIG11_D,
        average_packets=5_000,
        average_packets_nm=200,
        deltas_m=_DELTAS,
        maxmin_centres=4_000,
        maxmin_samples=24,
        maxmin_centres_nm=150,
        maxmin_samples_nm=8,
        slice_points=4,
        slice_grid=25,
        slice_delta_m=0.005,
        slice_search=1_500,
        tracker_distances_m=(0.5, 1.0, 2.0, 3.0, 4.0, 6.0, 8.0, 10.0),
        tracker_positions=50,
        tracker_packets=(10, 20, 50),
    ),
}


# ------------------------------------------------------------------------------------------
# Jobs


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
        return self.packets * _solver_weight(self.solver)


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
        return n * _solver_weight(self.solver)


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
        return self.candidates * _solver_weight("nelder-mead")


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
        return 3 * self.grid * self.grid * _solver_weight(self.solver)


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


def _solver_weight(solver: str) -> float:
    """Rough relative cost per packet (for chunking and the progress bar only)."""
    return {"nelder-mead": 250.0, "toa": 3.0}.get(solver, 1.0)


def job_seed(root_seed: int, key: str) -> np.random.SeedSequence:
    """The job's seed: a function of the campaign seed and the job's key only."""
    digest = hashlib.sha256(key.encode("utf-8")).digest()
    words = [int.from_bytes(digest[i : i + 4], "little") for i in range(0, 16, 4)]
    return np.random.SeedSequence([int(root_seed), *words])


def _unit_vectors(rng: np.random.Generator, n: int) -> Float64Array:  # (n, 3)
    v: Float64Array = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v


def _in_ball(rng: np.random.Generator, n: int, radius: float) -> Float64Array:  # (n, 3)
    """Points uniform in the volume of a ball of ``radius`` around the origin."""
    r = radius * np.cbrt(rng.random(n))
    out: Float64Array = _unit_vectors(rng, n) * r[:, None]
    return out


def _errors(sol: Solutions, truth_m: Float64Array) -> tuple[Float64Array, Float64Array, BoolArray]:
    """Angle error (rad) and distance error (m) per row, inf where the solver failed."""
    r_true = np.linalg.norm(truth_m, axis=1)
    u = truth_m / r_true[:, None]
    d = np.asarray(sol.direction, dtype=np.float64)
    cross = np.linalg.norm(np.cross(d, u), axis=1)
    dot = np.sum(d * u, axis=1)
    ok = np.asarray(sol.ok, dtype=bool) & np.isfinite(dot)
    angle: Float64Array = np.where(ok, np.arctan2(cross, dot), np.inf)
    dist: Float64Array = np.where(ok, np.abs(np.asarray(sol.range_m) - r_true), np.inf)
    dist = np.where(np.isfinite(dist), dist, np.inf)
    return angle, dist, ok


def _simulate(
    arch: Architecture, emitters_m: Float64Array, rng: np.random.Generator, *, toa: bool
) -> Float64Array:
    return simulate_arrivals_s(emitters_m, arch.receivers, arch.model(), rng, toa=toa)


def _simulate_quantised(
    arch: Architecture, emitters_m: Float64Array, rng: np.random.Generator
) -> Float64Array:
    """Arrivals from board ticks with the emission at tick 0 (deterministic quantisation)."""
    n = emitters_m.shape[0]
    ticks, received = simulate_ticks(
        emitters_m, arch.receivers, arch.model(), rng, t0_ticks=np.zeros(n, dtype=np.int64)
    )
    ticks = np.asarray(ticks, dtype=np.int64)
    received = np.asarray(received, dtype=bool)
    first = np.argmax(received, axis=1)
    ref = ticks[np.arange(n), first]
    diff = wrap_diff_ticks_array(ticks, ref[:, None]).astype(np.float64) * TICK_S
    out: Float64Array = np.where(received, diff, np.nan)
    return out


def _solve(arch: Architecture, solver: SolverName, arrivals_s: Float64Array) -> Solutions:
    return solve(
        arrivals_s, arch.receivers, sigma_s=arch.sigma_s(), method=solver, max_range_m=MAX_RANGE_M
    )


def _run_average(job: AverageJob, rng: np.random.Generator) -> dict[str, npt.NDArray[Any]]:
    truth = _unit_vectors(rng, job.packets) * job.distance_m
    arr = _simulate(job.arch, truth, rng, toa=job.solver == "toa")
    sol = _solve(job.arch, job.solver, arr)
    angle, dist, ok = _errors(sol, truth)
    return {
        "angle_rad": angle,
        "distance_err_m": dist,
        "ok": ok,
        "range_m": np.asarray(sol.range_m, dtype=np.float64),
        "range_valid": np.asarray(sol.range_valid, dtype=bool) & ok,
    }


def _run_maxmin(job: MaxMinJob, rng: np.random.Generator) -> dict[str, npt.NDArray[Any]]:
    m, k, nd = job.centres, job.samples, len(job.deltas_m)
    # Centres uniform in the 10 m ball, at least 1 cm out (the paper's ]0, 10] m).
    centres = _in_ball(rng, m, SPACE_RADIUS_M)
    r = np.linalg.norm(centres, axis=1)
    small = r < 0.01
    centres[small] *= (0.01 / np.maximum(r[small], 1e-12))[:, None]
    deltas = np.asarray(job.deltas_m, dtype=np.float64)
    offsets = _in_ball(rng, m * nd * k, 1.0).reshape(m, nd, k, 3) * deltas[None, :, None, None]
    pts = np.concatenate(
        [centres[:, None, :], (centres[:, None, None, :] + offsets).reshape(m, nd * k, 3)], axis=1
    )
    flat = pts.reshape(-1, 3)
    # A sample closer to the centre of our drone than 1 cm is moved out to 1 cm.
    rr = np.linalg.norm(flat, axis=1)
    tiny = rr < 0.01
    flat[tiny] *= (0.01 / np.maximum(rr[tiny], 1e-12))[:, None]
    arr = _simulate(job.arch, flat, rng, toa=job.solver == "toa")
    sol = _solve(job.arch, job.solver, arr)
    angle, dist, _ = _errors(sol, flat)
    angle = angle.reshape(m, 1 + nd * k)
    dist = dist.reshape(m, 1 + nd * k)
    a0, d0 = angle[:, 0], dist[:, 0]
    a_s = angle[:, 1:].reshape(m, nd, k)
    d_s = dist[:, 1:].reshape(m, nd, k)

    def nested_min(x: Float64Array, x0: Float64Array, upto: int) -> Float64Array:
        per_ball = np.min(x[:, :, :upto], axis=2)  # (m, nd)
        out: Float64Array = np.minimum(np.minimum.accumulate(per_ball, axis=1), x0[:, None])
        return out

    half = max(1, k // 2)
    return {
        "centre_m": centres,
        "angle0_rad": a0,
        "distance0_m": d0,
        "emin_angle_rad": nested_min(a_s, a0, k),
        "emin_distance_m": nested_min(d_s, d0, k),
        "emin_angle_half_rad": nested_min(a_s, a0, half),
        "emin_distance_half_m": nested_min(d_s, d0, half),
    }


def _run_search(job: SearchJob, rng: np.random.Generator) -> dict[str, npt.NDArray[Any]]:
    u = _unit_vectors(rng, job.candidates)
    r = job.min_distance_m + (SPACE_RADIUS_M - job.min_distance_m) * rng.random(job.candidates)
    centres = u * r[:, None]
    arr = _simulate_quantised(job.arch, centres, rng)
    sol = _solve(job.arch, "nelder-mead", arr)
    angle, dist, ok = _errors(sol, centres)
    return {"centre_m": centres, "ok": ok, "angle_rad": angle, "distance_err_m": dist}


_PLANES: Final = ("xy", "xz", "yz")
_PLANE_AXES: Final = {"xy": (0, 1), "xz": (0, 2), "yz": (1, 2)}


def slice_grid_offsets(grid: int) -> tuple[Float64Array, Float64Array, BoolArray]:
    """Grid coordinates in [-1, 1]² (u, v) and the mask of the unit disc, each (grid, grid)."""
    g = np.linspace(-1.0, 1.0, grid)
    uu, vv = np.meshgrid(g, g, indexing="xy")
    inside: BoolArray = uu * uu + vv * vv <= 1.0 + 1e-12
    return uu, vv, inside


def _run_slice(job: SliceJob, rng: np.random.Generator) -> dict[str, npt.NDArray[Any]]:
    uu, vv, inside = slice_grid_offsets(job.grid)
    centre = np.asarray(job.centre_m, dtype=np.float64)
    pts = np.empty((3, job.grid, job.grid, 3))
    for p, name in enumerate(_PLANES):
        i, j = _PLANE_AXES[name]
        pts[p] = centre
        pts[p, :, :, i] += job.delta_m * uu
        pts[p, :, :, j] += job.delta_m * vv
    flat = pts.reshape(-1, 3)
    arr = _simulate_quantised(job.arch, flat, rng)
    sol = _solve(job.arch, job.solver, arr)
    angle, dist, ok = _errors(sol, flat)
    shape = (3, job.grid, job.grid)
    return {
        "points_m": pts,
        "inside": np.broadcast_to(inside, shape).copy(),
        "ok": ok.reshape(shape),
        "angle_rad": angle.reshape(shape),
        "distance_err_m": dist.reshape(shape),
    }


def _hover_paths(
    rng: np.random.Generator, centres: Float64Array, steps: int, dt_s: float, std_m: float
) -> Float64Array:  # (steps, n, 3)
    """Bounded random hover: a 3-axis Ornstein-Uhlenbeck process of stationary std ``std_m``.

    Time constant 1 s (a drone holding position drifts and is pulled back).
    """
    n = centres.shape[0]
    tau_s = 1.0
    phi = math.exp(-dt_s / tau_s)
    q = std_m * math.sqrt(1.0 - phi * phi)
    x = rng.standard_normal((n, 3)) * std_m
    out = np.empty((steps, n, 3))
    for t in range(steps):
        out[t] = centres + x
        x = phi * x + q * rng.standard_normal((n, 3))
    return out


def _run_tracker(job: TrackerJob, rng: np.random.Generator) -> dict[str, npt.NDArray[Any]]:
    from uwb_companion.tracker import Tracker

    n = job.positions
    steps = max(job.checkpoints)
    dt_s = 1.0 / job.rate_hz
    centres = _unit_vectors(rng, n) * job.distance_m
    paths = _hover_paths(rng, centres, steps, dt_s, job.hover_std_m)
    trk = Tracker(TrackerConfig())
    ids = [1 + i for i in range(n)]
    nc = len(job.checkpoints)
    tr_angle = np.full((nc, n), np.inf)
    tr_dist = np.full((nc, n), np.inf)
    tr_valid = np.zeros((nc, n), dtype=bool)
    single_angle = np.empty((steps, n))
    single_dist = np.empty((steps, n))
    single_valid = np.zeros((steps, n), dtype=bool)
    t0_ns = 1_000_000_000
    for t in range(steps):
        truth = paths[t]
        arr = _simulate(job.arch, truth, rng, toa=False)
        sol = _solve(job.arch, "default", arr)
        a, d, _ = _errors(sol, truth)
        single_angle[t], single_dist[t] = a, d
        single_valid[t] = np.asarray(sol.range_valid, dtype=bool) & np.isfinite(a)
        now_ns = t0_ns + round(t * dt_s * 1e9)
        trk.update(ids, [now_ns] * n, sol)
        if (t + 1) in job.checkpoints:
            c = job.checkpoints.index(t + 1)
            for track in trk.tracks(now_ns):
                i = int(track.emitter_id) - 1
                if not 0 <= i < n:
                    continue
                p_hat = np.asarray(track.position_body_m, dtype=np.float64)
                truth_i = truth[i]
                r_hat, r_true = float(np.linalg.norm(p_hat)), float(np.linalg.norm(truth_i))
                if r_hat > 0 and np.all(np.isfinite(p_hat)):
                    cosang = float(np.dot(p_hat, truth_i)) / (r_hat * r_true)
                    sinang = float(np.linalg.norm(np.cross(p_hat, truth_i))) / (r_hat * r_true)
                    tr_angle[c, i] = math.atan2(sinang, cosang)
                    tr_dist[c, i] = abs(r_hat - r_true)
                    tr_valid[c, i] = bool(track.range_valid)
    return {
        "track_angle_rad": tr_angle,
        "track_distance_err_m": tr_dist,
        "track_range_valid": tr_valid,
        "single_angle_rad": single_angle,
        "single_distance_err_m": single_dist,
        "single_range_valid": single_valid,
    }


def run_job(job: Job, root_seed: int) -> JobResult:
    """Run one job (pure: the result depends only on ``job`` and ``root_seed``)."""
    rng = np.random.default_rng(job_seed(root_seed, job.key))
    start = time.perf_counter()
    if isinstance(job, AverageJob):
        arrays = _run_average(job, rng)
    elif isinstance(job, MaxMinJob):
        arrays = _run_maxmin(job, rng)
    elif isinstance(job, SearchJob):
        arrays = _run_search(job, rng)
    elif isinstance(job, SliceJob):
        arrays = _run_slice(job, rng)
    else:
        arrays = _run_tracker(job, rng)
    return JobResult(key=job.key, arrays=arrays, elapsed_s=time.perf_counter() - start)


def _run_job_pair(args: tuple[Job, int]) -> JobResult:
    return run_job(args[0], args[1])


# ------------------------------------------------------------------------------------------
# Planning


@dataclass(frozen=True, slots=True, kw_only=True)
class CampaignPlan:
    """Everything that defines a campaign's numbers (with the seed)."""

    architectures: tuple[Architecture, ...]
    scale: CampaignScale
    seed: int
    solvers: tuple[SolverName, ...] = SOLVERS
    slice_arch: str = ""
    """Configuration explored for Figure 10 (default: a0s5S25 if present, else the first)."""
    tracker: bool = True

    def __post_init__(self) -> None:
        if not self.architectures:
            raise ValueError("a campaign needs at least one configuration")
        names = [a.name for a in self.architectures]
        if len(set(names)) != len(names):
            raise ValueError(f"configuration names must be unique, got {names}")
        bad = [s for s in self.solvers if s not in SOLVERS]
        if bad:
            raise ValueError(f"unknown solver(s) {bad}; expected some of {SOLVERS}")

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
            nm = solver == "nelder-mead"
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


# ------------------------------------------------------------------------------------------
# Executors


def run_jobs(
    jobs: Sequence[Job],
    root_seed: int,
    *,
    workers: int = 1,
    client: Any = None,
    progress: Callable[[float], None] | None = None,
) -> list[JobResult]:
    """Run ``jobs`` and return their results **in job order**.

    - ``workers <= 1`` and no client: in this process, one after the other.
    - ``workers > 1``: a process pool (``spawn`` start method: no fork of a threaded parent),
      at most ``2 × workers`` jobs in flight so memory stays bounded for millions of packets.
    - ``client``: a ``dask.distributed.Client``; the same ``run_job`` calls run on its workers.

    ``progress(cost)`` is called as each job completes, with that job's cost estimate.
    """
    results: list[JobResult | None] = [None] * len(jobs)
    if client is not None:
        from distributed import as_completed

        futures = client.map(run_job, list(jobs), root_seed=root_seed, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in as_completed(futures):  # type: ignore[no-untyped-call,unused-ignore]  # typed only with dask installed
            i = index[fut.key]
            results[i] = fut.result()
            if progress is not None:
                progress(jobs[i].cost)
    elif workers <= 1:
        for i, job in enumerate(jobs):
            results[i] = run_job(job, root_seed)
            if progress is not None:
                progress(job.cost)
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            pending: dict[Future[JobResult], int] = {}
            todo = iter(enumerate(jobs))
            exhausted = False
            while True:
                while not exhausted and len(pending) < 2 * workers:
                    nxt = next(todo, None)
                    if nxt is None:
                        exhausted = True
                        break
                    i, job = nxt
                    pending[pool.submit(_run_job_pair, (job, root_seed))] = i
                if not pending:
                    break
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    results[i] = fut.result()
                    if progress is not None:
                        progress(jobs[i].cost)
    out: list[JobResult] = []
    for i, r in enumerate(results):
        if r is None:  # pragma: no cover - every path fills every slot or raises
            raise RuntimeError(f"job {jobs[i].key} produced no result")
        out.append(r)
    return out


# ------------------------------------------------------------------------------------------
# Aggregation: job results -> tables (column name -> 1-D array), one per CSV


Table = dict[str, npt.NDArray[Any]]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class CampaignTables:
    """Every number of a campaign, as tables of columns (one CSV each), plus the slices."""

    average: Table
    maxmin: Table
    tracker: Table
    slices: Table
    slice_centres_m: Float64Array  # (k, 3)
    slice_truly_nonconverging: bool
    search_nonconvergence: float
    """Fraction of the Figure 10 search positions where the paper's solver failed."""
    jobs: int
    packets: int


def _mean_finite(x: Float64Array) -> float:
    f = x[np.isfinite(x)]
    return float(np.mean(f)) if f.size else math.nan


def _pct(x: Float64Array, q: float) -> float:
    f = x[np.isfinite(x)]
    return float(np.percentile(f, q)) if f.size else math.nan


def _columns(rows: list[dict[str, Any]]) -> Table:
    if not rows:
        return {}
    out: Table = {}
    for name in rows[0]:
        vals = [r[name] for r in rows]
        out[name] = np.asarray(vals)
    return out


def aggregate(
    plan: CampaignPlan,
    jobs: Sequence[Job],
    results: Sequence[JobResult],
    slice_jobs: Sequence[Job],
    slice_results: Sequence[JobResult],
    slice_centres_m: Float64Array,
    slice_truly: bool,
) -> CampaignTables:
    """Merge job results (in job order) into the campaign's tables."""
    sc = plan.scale
    avg_groups: dict[tuple[str, str, int], list[JobResult]] = {}
    mm_groups: dict[tuple[str, str], list[JobResult]] = {}
    tr_groups: dict[tuple[str, int], list[JobResult]] = {}
    search: list[JobResult] = []
    packets = 0
    for job, res in zip(jobs, results, strict=True):
        if isinstance(job, AverageJob):
            avg_groups.setdefault((job.arch.name, job.solver, job.distance_index), []).append(res)
            packets += job.packets
        elif isinstance(job, MaxMinJob):
            mm_groups.setdefault((job.arch.name, job.solver), []).append(res)
            packets += job.centres * (1 + job.samples * len(job.deltas_m))
        elif isinstance(job, TrackerJob):
            tr_groups.setdefault((job.arch.name, job.distance_index), []).append(res)
            packets += job.positions * max(job.checkpoints)
        elif isinstance(job, SearchJob):
            search.append(res)
            packets += job.candidates
    for job in slice_jobs:
        if isinstance(job, SliceJob):
            packets += 3 * job.grid * job.grid

    avg_rows: list[dict[str, Any]] = []
    for arch in plan.architectures:
        for solver in plan.solvers:
            for di, d in enumerate(sc.distances_m):
                group = avg_groups.get((arch.name, solver, di), [])
                if not group:
                    continue
                a = np.concatenate([g.arrays["angle_rad"] for g in group])
                de = np.concatenate([g.arrays["distance_err_m"] for g in group])
                ok = np.concatenate([g.arrays["ok"] for g in group])
                rng_m = np.concatenate([g.arrays["range_m"] for g in group])
                valid = np.concatenate([g.arrays["range_valid"] for g in group])
                absurd = ok & ~(rng_m <= ABSURD_RANGE_M)
                good = ok & ~absurd
                n = a.size
                avg_rows.append(
                    {
                        "config": arch.name,
                        "noise": arch.noise,
                        "solver": solver,
                        "distance_m": d,
                        "packets": n,
                        "angle_mean_deg": math.degrees(_mean_finite(a)),
                        "angle_median_deg": math.degrees(_pct(a, 50)),
                        "angle_p95_deg": math.degrees(_pct(a, 95)),
                        "distance_mean_m": _mean_finite(np.where(good, de, np.inf)),
                        "distance_median_m": _pct(np.where(good, de, np.inf), 50),
                        "distance_mean_all_m": _mean_finite(de),
                        "nonconvergence_pct": 100.0 * float(np.mean(~ok)),
                        "distance_nonconvergence_pct": 100.0 * float(np.mean(absurd)),
                        "range_valid_pct": 100.0 * float(np.mean(valid)),
                        "distance_mean_valid_m": _mean_finite(np.where(valid, de, np.inf)),
                    }
                )

    mm_rows: list[dict[str, Any]] = []
    for arch in plan.architectures:
        for solver in plan.solvers:
            group = mm_groups.get((arch.name, solver), [])
            if not group:
                continue
            ea = np.concatenate([g.arrays["emin_angle_rad"] for g in group])
            ed = np.concatenate([g.arrays["emin_distance_m"] for g in group])
            eah = np.concatenate([g.arrays["emin_angle_half_rad"] for g in group])
            edh = np.concatenate([g.arrays["emin_distance_half_m"] for g in group])
            a0 = np.concatenate([g.arrays["angle0_rad"] for g in group])
            d0 = np.concatenate([g.arrays["distance0_m"] for g in group])
            m = ea.shape[0]
            half_m = max(1, m // 2)
            k = next(j.samples for j in jobs if isinstance(j, MaxMinJob) and j.solver == solver)
            deltas = (0.0, *sc.deltas_m)
            for j, delta in enumerate(deltas):
                if j == 0:
                    cols_a, cols_d, cols_ah, cols_dh = a0, d0, a0, d0
                else:
                    cols_a, cols_d = ea[:, j - 1], ed[:, j - 1]
                    cols_ah, cols_dh = eah[:, j - 1], edh[:, j - 1]
                worst_a = _max_finite(cols_a)
                worst_d = _max_finite(cols_d)
                # Stability: half the centres (same samples) can only lower the maximum; half
                # the samples per ball (same centres) can only raise it. Both are free.
                hc_a = _max_finite(cols_a[:half_m])
                hc_d = _max_finite(cols_d[:half_m])
                hs_a = _max_finite(cols_ah)
                hs_d = _max_finite(cols_dh)
                mm_rows.append(
                    {
                        "config": arch.name,
                        "noise": arch.noise,
                        "solver": solver,
                        "delta_m": delta,
                        "centres": m,
                        "samples_per_ball": 0 if j == 0 else k,
                        "maxmin_angle_deg": math.degrees(worst_a),
                        "maxmin_distance_m": worst_d,
                        "p99_min_angle_deg": math.degrees(_pct(cols_a, 99)),
                        "p99_min_distance_m": _pct(cols_d, 99),
                        "nonconverging_centres_pct": 100.0 * float(np.mean(~np.isfinite(cols_a))),
                        "half_centres_maxmin_angle_deg": math.degrees(hc_a),
                        "half_centres_maxmin_distance_m": hc_d,
                        "half_samples_maxmin_angle_deg": math.degrees(hs_a),
                        "half_samples_maxmin_distance_m": hs_d,
                        "stability_centres_angle_pct": _rel_change(worst_a, hc_a),
                        "stability_centres_distance_pct": _rel_change(worst_d, hc_d),
                        "stability_samples_angle_pct": _rel_change(worst_a, hs_a),
                        "stability_samples_distance_pct": _rel_change(worst_d, hs_d),
                    }
                )

    tr_rows: list[dict[str, Any]] = []
    if plan.tracker:
        checkpoints = tuple(sorted(set(sc.tracker_packets)))
        for arch in plan.architectures:
            for di, d in enumerate(sc.tracker_distances_m):
                group = tr_groups.get((arch.name, di), [])
                if not group:
                    continue
                ta = np.concatenate([g.arrays["track_angle_rad"] for g in group], axis=1)
                td = np.concatenate([g.arrays["track_distance_err_m"] for g in group], axis=1)
                tv = np.concatenate([g.arrays["track_range_valid"] for g in group], axis=1)
                sa = np.concatenate([g.arrays["single_angle_rad"] for g in group], axis=1)
                sd = np.concatenate([g.arrays["single_distance_err_m"] for g in group], axis=1)
                sv = np.concatenate([g.arrays["single_range_valid"] for g in group], axis=1)
                estimates = [("single packet (default)", 1, sa.ravel(), sd.ravel(), sv.ravel())]
                estimates.extend(
                    (f"tracker after {n_pk} packets", n_pk, ta[c], td[c], tv[c])
                    for c, n_pk in enumerate(checkpoints)
                )
                for label, n_pk, ang, dist, valid in estimates:
                    tr_rows.append(
                        {
                            "config": arch.name,
                            "noise": arch.noise,
                            "distance_m": d,
                            "packets": n_pk,
                            "positions": sa.shape[1],
                            "estimator": label,
                            "angle_mean_deg": math.degrees(_mean_finite(ang)),
                            "angle_rms_deg": math.degrees(_rms_finite(ang)),
                            "distance_mean_m": _mean_finite(dist),
                            "distance_median_m": _pct(dist, 50),
                            "range_valid_pct": 100.0 * float(np.mean(valid)),
                            "distance_mean_valid_m": _mean_finite(np.where(valid, dist, np.inf)),
                            "lost_pct": 100.0 * float(np.mean(~np.isfinite(ang))),
                        }
                    )

    sl_rows: list[dict[str, Any]] = []
    for job, res in zip(slice_jobs, slice_results, strict=True):
        if not isinstance(job, SliceJob):
            continue
        uu, vv, _ = slice_grid_offsets(job.grid)
        for p, plane in enumerate(_PLANES):
            inside = res.arrays["inside"][p]
            pts = res.arrays["points_m"][p]
            okp = res.arrays["ok"][p]
            ang = res.arrays["angle_rad"][p]
            de = res.arrays["distance_err_m"][p]
            for iy in range(job.grid):
                for ix in range(job.grid):
                    if not inside[iy, ix]:
                        continue
                    sl_rows.append(
                        {
                            "config": job.arch.name,
                            "solver": job.solver,
                            "point": job.point,
                            "plane": plane,
                            "u_m": float(uu[iy, ix]) * job.delta_m,
                            "v_m": float(vv[iy, ix]) * job.delta_m,
                            "x_m": float(pts[iy, ix, 0]),
                            "y_m": float(pts[iy, ix, 1]),
                            "z_m": float(pts[iy, ix, 2]),
                            "converged": bool(okp[iy, ix]),
                            "angle_deg": math.degrees(float(ang[iy, ix])),
                            "distance_err_m": float(de[iy, ix]),
                        }
                    )
    search_ok = np.concatenate([r.arrays["ok"] for r in search]) if search else np.ones(0, bool)
    return CampaignTables(
        average=_columns(avg_rows),
        maxmin=_columns(mm_rows),
        tracker=_columns(tr_rows),
        slices=_columns(sl_rows),
        slice_centres_m=slice_centres_m,
        slice_truly_nonconverging=slice_truly,
        search_nonconvergence=float(np.mean(~search_ok)) if search_ok.size else math.nan,
        jobs=len(jobs) + len(slice_jobs),
        packets=packets,
    )


def _max_finite(x: Float64Array) -> float:
    f = x[np.isfinite(x)]
    return float(np.max(f)) if f.size else math.nan


def _rms_finite(x: Float64Array) -> float:
    f = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(f * f))) if f.size else math.nan


def _rel_change(full: float, half: float) -> float:
    """100 × |full - half| / full: how much the figure moved when the sampling was halved."""
    if math.isnan(full) and math.isnan(half):
        return 0.0
    if not (math.isfinite(full) and math.isfinite(half)):
        return math.nan
    if full == 0:
        return 0.0 if half == 0 else math.inf
    return 100.0 * abs(full - half) / abs(full)


# ------------------------------------------------------------------------------------------
# The whole campaign


def run_campaign(
    plan: CampaignPlan,
    *,
    workers: int = 1,
    client: Any = None,
    progress: Callable[[float], None] | None = None,
    on_total: Callable[[float], None] | None = None,
) -> CampaignTables:
    """Plan, run (both phases) and aggregate a campaign.

    ``on_total(cost)`` is told the total cost of each phase before it starts (for a progress
    bar); ``progress(cost)`` as each job ends.
    """
    jobs = plan_campaign(plan)
    if on_total is not None:
        on_total(sum(j.cost for j in jobs))
    results = run_jobs(jobs, plan.seed, workers=workers, client=client, progress=progress)
    search = [r for j, r in zip(jobs, results, strict=True) if isinstance(j, SearchJob)]
    slice_jobs, centres, truly = plan_slices(plan, search)
    if on_total is not None and slice_jobs:
        on_total(sum(j.cost for j in slice_jobs))
    slice_results = run_jobs(
        slice_jobs, plan.seed, workers=workers, client=client, progress=progress
    )
    return aggregate(plan, jobs, results, slice_jobs, slice_results, centres, truly)


# ------------------------------------------------------------------------------------------
# The solver's real cost on this machine (the swarm-size figure). Not seeded-reproducible by
# nature: it is a timing; the command writes it to its own CSV.


def measure_solver_cost(
    arch: Architecture, *, batch: int, single: int, nm: int, seed: int = 0
) -> dict[str, float]:
    """Seconds per packet: default batched (N = ``batch``), default one packet at a time
    (median of ``single`` calls), and ``nelder-mead`` (median of ``nm`` calls)."""
    rng = np.random.default_rng(seed)
    pos = _in_ball(rng, max(batch, single, nm), SPACE_RADIUS_M)
    pos[np.linalg.norm(pos, axis=1) < 0.5] *= 4.0
    arr = _simulate(arch, pos, rng, toa=False)
    out: dict[str, float] = {}
    _solve(arch, "default", arr[:64])  # warm-up (imports, caches)
    t = time.perf_counter()
    _solve(arch, "default", arr[:batch])
    out["default_batched_s"] = (time.perf_counter() - t) / batch
    out["default_single_s"] = _median_call_s(
        lambda i: _solve(arch, "default", arr[i : i + 1]), single
    )
    out["nelder_mead_s"] = _median_call_s(lambda i: _solve(arch, "nelder-mead", arr[i : i + 1]), nm)
    return out


def _median_call_s(fn: Callable[[int], object], n: int) -> float:
    times = []
    for i in range(max(1, n)):
        t = time.perf_counter()
        fn(i)
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def iter_architectures(
    names: Iterable[str], files: Iterable[str | Path], noise: NoiseName | None
) -> list[Architecture]:
    """Architectures from ``aXsYSZ`` names and config files, in the order given."""
    out = [parse_architecture(n, noise=noise or "uniform") for n in names]
    out.extend(architecture_from_file(f, noise=noise) for f in files)
    return out
