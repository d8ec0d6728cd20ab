"""What each campaign job computes: simulate its packets, solve them, measure the errors.

Stage: simulation (pure): :func:`run_job` draws all its randomness from the job's own seed, so
its result depends only on the job and the campaign seed. Errors are per packet: the angle
between the estimated and the true direction (radians, seen from the centre of the receiver
sphere) and the distance error ``|r_hat - r|`` (metres), ``inf`` where the solver failed.
"""

from __future__ import annotations

import math
import time
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from uwb_companion.config import TrackerConfig
from uwb_companion.model import Solutions
from uwb_companion.sim.campaign.architecture import (
    SPACE_RADIUS_M,
    Architecture,
    BoolArray,
    Float64Array,
)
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
from uwb_companion.sim.campaign.solvers import solve_arch
from uwb_companion.sim.noise import simulate_arrivals_s, simulate_ticks
from uwb_companion.timebase import TICK_S, wrap_diff_ticks_array

__all__ = ["PLANES", "in_ball", "run_job", "simulate", "slice_grid_offsets"]


def _unit_vectors(rng: np.random.Generator, n: int) -> Float64Array:  # (n, 3)
    v: Float64Array = rng.standard_normal((n, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    return v


def in_ball(rng: np.random.Generator, n: int, radius: float) -> Float64Array:  # (n, 3)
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


def simulate(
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


def _run_average(job: AverageJob, rng: np.random.Generator) -> dict[str, npt.NDArray[Any]]:
    truth = _unit_vectors(rng, job.packets) * job.distance_m
    arr = simulate(job.arch, truth, rng, toa=job.solver == "toa")
    sol = solve_arch(job.arch, job.solver, arr)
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
    centres = in_ball(rng, m, SPACE_RADIUS_M)
    r = np.linalg.norm(centres, axis=1)
    small = r < 0.01
    centres[small] *= (0.01 / np.maximum(r[small], 1e-12))[:, None]
    deltas = np.asarray(job.deltas_m, dtype=np.float64)
    offsets = in_ball(rng, m * nd * k, 1.0).reshape(m, nd, k, 3) * deltas[None, :, None, None]
    pts = np.concatenate(
        [centres[:, None, :], (centres[:, None, None, :] + offsets).reshape(m, nd * k, 3)], axis=1
    )
    flat = pts.reshape(-1, 3)
    # A sample closer to the centre of our drone than 1 cm is moved out to 1 cm.
    rr = np.linalg.norm(flat, axis=1)
    tiny = rr < 0.01
    flat[tiny] *= (0.01 / np.maximum(rr[tiny], 1e-12))[:, None]
    arr = simulate(job.arch, flat, rng, toa=job.solver == "toa")
    sol = solve_arch(job.arch, job.solver, arr)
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
    sol = solve_arch(job.arch, "nelder-mead", arr)
    angle, dist, ok = _errors(sol, centres)
    return {"centre_m": centres, "ok": ok, "angle_rad": angle, "distance_err_m": dist}


PLANES: Final = ("xy", "xz", "yz")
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
    for p, name in enumerate(PLANES):
        i, j = _PLANE_AXES[name]
        pts[p] = centre
        pts[p, :, :, i] += job.delta_m * uu
        pts[p, :, :, j] += job.delta_m * vv
    flat = pts.reshape(-1, 3)
    arr = _simulate_quantised(job.arch, flat, rng)
    sol = solve_arch(job.arch, job.solver, arr)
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
        arr = simulate(job.arch, truth, rng, toa=False)
        sol = solve_arch(job.arch, "default", arr)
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
