"""Campaign aggregation: job results -> tables (column name -> 1-D array), one per CSV.

Stage: simulation (pure). Results are merged in job order. One function per table: the
average errors (Figures 8a, 11), the max-min errors with their stability check (Figures 7, 8b,
9), the tracker's errors (beyond the paper) and the Figure 10 slices.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from uwb_companion.sim.campaign.architecture import ABSURD_RANGE_M, Float64Array
from uwb_companion.sim.campaign.jobs import (
    AverageJob,
    Job,
    JobResult,
    MaxMinJob,
    SearchJob,
    SliceJob,
    TrackerJob,
)
from uwb_companion.sim.campaign.plan import CampaignPlan
from uwb_companion.sim.campaign.runners import PLANES, slice_grid_offsets

__all__ = ["CampaignTables", "Table", "aggregate", "select"]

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


@dataclass(slots=True, kw_only=True)
class _Groups:
    """The first phase's results grouped by table row (in job order), and the packet count."""

    average: dict[tuple[str, str, int], list[JobResult]] = field(default_factory=dict)
    maxmin: dict[tuple[str, str], list[JobResult]] = field(default_factory=dict)
    tracker: dict[tuple[str, int], list[JobResult]] = field(default_factory=dict)
    search: list[JobResult] = field(default_factory=list)
    packets: int = 0


def _group(jobs: Sequence[Job], results: Sequence[JobResult]) -> _Groups:
    g = _Groups()
    for job, res in zip(jobs, results, strict=True):
        if isinstance(job, AverageJob):
            g.average.setdefault((job.arch.name, job.solver, job.distance_index), []).append(res)
            g.packets += job.packets
        elif isinstance(job, MaxMinJob):
            g.maxmin.setdefault((job.arch.name, job.solver), []).append(res)
            g.packets += job.centres * (1 + job.samples * len(job.deltas_m))
        elif isinstance(job, TrackerJob):
            g.tracker.setdefault((job.arch.name, job.distance_index), []).append(res)
            g.packets += job.positions * max(job.checkpoints)
        elif isinstance(job, SearchJob):
            g.search.append(res)
            g.packets += job.candidates
    return g


def _average_rows(
    plan: CampaignPlan, groups: dict[tuple[str, str, int], list[JobResult]]
) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for arch in plan.architectures:
        for solver in plan.solvers:
            for di, d in enumerate(plan.scale.distances_m):
                group = groups.get((arch.name, solver, di), [])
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
                rows.append(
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
    return rows


def _maxmin_rows(
    plan: CampaignPlan, jobs: Sequence[Job], groups: dict[tuple[str, str], list[JobResult]]
) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for arch in plan.architectures:
        for solver in plan.solvers:
            group = groups.get((arch.name, solver), [])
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
            deltas = (0.0, *plan.scale.deltas_m)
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
                rows.append(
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
    return rows


def _tracker_rows(
    plan: CampaignPlan, groups: dict[tuple[str, int], list[JobResult]]
) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    if not plan.tracker:
        return rows
    sc = plan.scale
    checkpoints = tuple(sorted(set(sc.tracker_packets)))
    for arch in plan.architectures:
        for di, d in enumerate(sc.tracker_distances_m):
            group = groups.get((arch.name, di), [])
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
                rows.append(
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
    return rows


def _slice_rows(
    slice_jobs: Sequence[Job], slice_results: Sequence[JobResult]
) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    for job, res in zip(slice_jobs, slice_results, strict=True):
        if not isinstance(job, SliceJob):
            continue
        uu, vv, _ = slice_grid_offsets(job.grid)
        for p, plane in enumerate(PLANES):
            inside = res.arrays["inside"][p]
            pts = res.arrays["points_m"][p]
            okp = res.arrays["ok"][p]
            ang = res.arrays["angle_rad"][p]
            de = res.arrays["distance_err_m"][p]
            for iy in range(job.grid):
                for ix in range(job.grid):
                    if not inside[iy, ix]:
                        continue
                    rows.append(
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
    return rows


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
    groups = _group(jobs, results)
    packets = groups.packets + sum(
        3 * job.grid * job.grid for job in slice_jobs if isinstance(job, SliceJob)
    )
    search = groups.search
    search_ok = np.concatenate([r.arrays["ok"] for r in search]) if search else np.ones(0, bool)
    return CampaignTables(
        average=_columns(_average_rows(plan, groups.average)),
        maxmin=_columns(_maxmin_rows(plan, jobs, groups.maxmin)),
        tracker=_columns(_tracker_rows(plan, groups.tracker)),
        slices=_columns(_slice_rows(slice_jobs, slice_results)),
        slice_centres_m=slice_centres_m,
        slice_truly_nonconverging=slice_truly,
        search_nonconvergence=float(np.mean(~search_ok)) if search_ok.size else math.nan,
        jobs=len(jobs) + len(slice_jobs),
        packets=packets,
    )


def select(table: Table, **where: Any) -> npt.NDArray[np.intp]:
    """Row indices of ``table`` where every column named in ``where`` equals the value."""
    if not table:
        return np.zeros(0, dtype=np.intp)
    n = len(next(iter(table.values())))
    mask = np.ones(n, dtype=bool)
    for k, v in where.items():
        mask &= table[k] == v
    idx: npt.NDArray[np.intp] = np.flatnonzero(mask)
    return idx
