"""The campaign's ``report.md``: the paper's statements against our numbers, and the figures.

Stage: pure formatting (no I/O): :func:`report_markdown` maps a campaign's tables, the measured
solver cost and the run's metadata to Markdown. The report is one function per section, in the
order of :data:`_SECTIONS`; the sections are joined by a blank line.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from uwb_companion.sim.campaign import CampaignPlan, CampaignTables
from uwb_companion.sim.campaign.tables import select
from uwb_companion.solver import capacity
from uwb_companion.timebase import TICK_S

__all__ = ["report_markdown"]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class _Report:
    """What every section reads: the plan, its tables, the measured cost and the metadata."""

    plan: CampaignPlan
    tables: CampaignTables
    cost: dict[str, float]
    limits: dict[str, float]
    meta: dict[str, Any]
    figures: Sequence[str]

    @property
    def names(self) -> list[str]:
        return [a.name for a in self.plan.architectures]


def _val(table: dict[str, npt.NDArray[Any]], col: str, **where: Any) -> float:
    idx = select(table, **where)
    if idx.size == 0:
        return math.nan
    return float(table[col][idx][0])


def _mean_over(
    table: dict[str, npt.NDArray[Any]], col: str, lo_m: float, hi_m: float, **where: Any
) -> float:
    idx = select(table, **where)
    if idx.size == 0:
        return math.nan
    d = table["distance_m"][idx].astype(float)
    v = table[col][idx].astype(float)
    sel = (d >= lo_m) & (d <= hi_m) & np.isfinite(v)
    return float(np.mean(v[sel])) if sel.any() else math.nan


def _f(x: float, digits: int = 2, unit: str = "") -> str:
    if not math.isfinite(x):
        return "n/a"
    if x != 0 and abs(x) < 10.0**-digits:
        return f"{x:.2g}{unit}"
    return f"{x:.{digits}f}{unit}"


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines.extend("| " + " | ".join(r) + " |" for r in rows)
    return "\n".join(lines) + "\n"


def _verdict(solver: str, holds: bool) -> str:
    word = "holds" if holds else "does not hold"
    return f"({word}: ToA baseline, not TDoA)" if solver == "toa" else word


def _nearest_delta(plan: CampaignPlan, target_m: float) -> float:
    return min(plan.scale.deltas_m, key=lambda d: abs(d - target_m))


@dataclass(frozen=True, slots=True, kw_only=True)
class _MeanColumn:
    """A report column: the mean of a table column over the rows at ``lo_m``..``hi_m``."""

    header: str
    column: str
    lo_m: float
    hi_m: float
    digits: int = 2


_FIG11_COLUMNS: Final = (
    _MeanColumn(header="angle ≤ 1 m (°)", column="angle_mean_deg", lo_m=0.0, hi_m=1.0),
    _MeanColumn(header="angle 5-10 m (°)", column="angle_mean_deg", lo_m=5.0, hi_m=10.0),
    _MeanColumn(header="distance ≤ 1 m (m)", column="distance_mean_m", lo_m=0.0, hi_m=1.0),
    _MeanColumn(header="distance 5-10 m (m)", column="distance_mean_m", lo_m=5.0, hi_m=10.0),
    _MeanColumn(
        header="no solution (%)", column="nonconvergence_pct", lo_m=0.0, hi_m=10.0, digits=1
    ),
    _MeanColumn(header="range_valid (%)", column="range_valid_pct", lo_m=0.0, hi_m=10.0, digits=1),
)
_TRACKER_COLUMNS: Final = (
    _MeanColumn(header="angle ≤ 2 m (°)", column="angle_mean_deg", lo_m=0, hi_m=2, digits=3),
    _MeanColumn(header="angle 5-10 m (°)", column="angle_mean_deg", lo_m=5, hi_m=10, digits=3),
    _MeanColumn(
        header="median distance error ≤ 2 m (m)", column="distance_median_m", lo_m=0, hi_m=2
    ),
    _MeanColumn(
        header="median distance error 5-10 m (m)", column="distance_median_m", lo_m=5, hi_m=10
    ),
    _MeanColumn(
        header="range_valid 5-10 m (%)", column="range_valid_pct", lo_m=5, hi_m=10, digits=1
    ),
    _MeanColumn(
        header="distance error where range_valid, 5-10 m (m)",
        column="distance_mean_valid_m",
        lo_m=5,
        hi_m=10,
    ),
)


def _mean_cells(
    table: dict[str, npt.NDArray[Any]], columns: Sequence[_MeanColumn], **where: Any
) -> list[str]:
    return [_f(_mean_over(table, c.column, c.lo_m, c.hi_m, **where), c.digits) for c in columns]


def _header(r: _Report) -> list[str]:
    """The title, the command, the seed and the run's size and machine."""
    plan = r.plan
    tables = r.tables
    noise = r.plan.architectures[0].noise
    meta = r.meta
    s: list[str] = []
    s.append("# Simulation campaign: the paper's figures and ours\n")
    s.append(
        f"Command: `{meta['command']}`  \n"
        f"Seed {plan.seed}, scale `{plan.scale.name}`, noise model `{noise}`, "
        f"solvers {', '.join(plan.solvers)}.  \n"
        f"{tables.jobs} jobs, {tables.packets:,} simulated packets, wall time "
        f"**{meta['wall_s']:.1f} s** with {meta['workers']} worker(s)"
        f"{' on Dask ' + str(meta['cluster']) if meta['cluster'] else ''} on "
        f"{meta['cpus']} CPU(s), Python {meta['python']}, numpy {meta['numpy']}.\n"
    )
    s.append(
        "Paper: S. D'Alu, H. Rivano, O. Simonin, *TDoA for In-Flight Relative Localization in "
        "UAV Swarm using Ultra-Wide Band*, IPIN-WiP 2023, section 4.\n"
    )
    return s


def _configurations(r: _Report) -> list[str]:
    """The configurations and their timestamp errors."""
    plan = r.plan
    s: list[str] = []
    s.append("## Configurations\n")
    rows: list[list[str]] = [
        [
            a.name,
            str(len(a.receivers_m)),
            f"{a.radius_m * 100:.1f} cm (wingspan {a.radius_m * 200:.0f} cm)",
            a.noise + (f" ±{a.noise_ticks:g} ticks" if a.noise == "uniform" else ""),
            f"{a.sigma_s() / TICK_S:.2f}",
        ]
        for a in plan.architectures
    ]
    s.append(_md_table(["config", "receivers", "radius S", "timestamp error", "σ (ticks)"], rows))
    s.append(
        "\naXsYSZ: X = uniform integer timestamping error in [-X, X] ticks (1 tick = 15.65 ps "
        "≈ 4.69 mm), Y receivers on a Thomson layout, Z = distance of the receivers to the "
        "centre in cm (the paper's S: a0s5S25 is its 50 cm wingspan). All timestamps are "
        "quantised to whole ticks, so a0 still has ±0.5 tick of quantisation error.\n"
    )
    return s


def _paper_statements(r: _Report) -> list[str]:
    """The paper's statements against our figures, with a verdict each."""
    plan = r.plan
    avg = r.tables.average
    mm = r.tables.maxmin
    names = r.names
    s: list[str] = []
    s.append("## The paper's statements against our figures\n")
    rows: list[list[str]] = []
    d10 = _nearest_delta(plan, 0.10)
    d_small = plan.scale.deltas_m[0]
    ref = "a0s5S25" if "a0s5S25" in names else names[0]
    for solver in plan.solvers:
        worst_angle = max(
            (
                _val(mm, "maxmin_angle_deg", config=ref, solver=solver, delta_m=d)
                for d in plan.scale.deltas_m
            ),
            default=math.nan,
        )
        a_small = _val(mm, "maxmin_angle_deg", config=ref, solver=solver, delta_m=d_small)
        verdict = _verdict(solver, math.isfinite(worst_angle) and worst_angle <= 0.5)
        rows.append(
            [
                f"{ref}: angle well constrained to 0.5° (Fig. 9a)",
                solver,
                f"max-min angle {_f(a_small, 3, '°')} at δ = {d_small * 100:g} cm; worst over "
                f"δ {_f(worst_angle, 3, '°')}",
                verdict,
            ]
        )
    for solver in plan.solvers:
        dist = _val(mm, "maxmin_distance_m", config=ref, solver=solver, delta_m=d10)
        verdict = _verdict(solver, math.isfinite(dist) and dist > 4.0)
        rows.append(
            [
                f"{ref}: worst-case distance > 4 m even for δ = 10 cm (Fig. 9a)",
                solver,
                f"max-min distance {_f(dist, 2, ' m')} at δ = {d10 * 100:g} cm",
                verdict,
            ]
        )
    for name in names:
        for solver in plan.solvers:
            ang = _mean_over(avg, "angle_mean_deg", 5.0, 10.0, config=name, solver=solver)
            nc = _mean_over(avg, "nonconvergence_pct", 5.0, 10.0, config=name, solver=solver)
            ncd = _mean_over(
                avg, "distance_nonconvergence_pct", 5.0, 10.0, config=name, solver=solver
            )
            verdict = "angle < 5°" if math.isfinite(ang) and ang < 5 else "angle ≥ 5°"
            rows.append(
                [
                    f"{name}: average angle < 5° at larger distances with ~15 % "
                    "non-convergence (Fig. 11)",
                    solver,
                    f"5-10 m: mean angle {_f(ang, 2, '°')}, no solution {_f(nc, 1, ' %')}, "
                    f"absurd distance {_f(ncd, 1, ' %')} (total {_f(nc + ncd, 1, ' %')})",
                    verdict,
                ]
            )
    if "a5s5S40" in names:
        for solver in plan.solvers:
            d5 = _nearest_delta(plan, 0.05)
            a = _val(mm, "maxmin_angle_deg", config="a5s5S40", solver=solver, delta_m=d5)
            dd = _val(mm, "maxmin_distance_m", config="a5s5S40", solver=solver, delta_m=d5)
            rows.append(
                [
                    "a5s5S40: max-min error practical when δ > 5 cm (Fig. 9b)",
                    solver,
                    f"δ = {d5 * 100:g} cm: angle {_f(a, 2, '°')}, distance {_f(dd, 2, ' m')}",
                    "see figure",
                ]
            )
    if "a5s5S40" in names and "a0s5S25" in names and "nelder-mead" in plan.solvers:
        x = _mean_over(avg, "distance_mean_m", 0.0, 10.0, config="a5s5S40", solver="nelder-mead")
        y = _mean_over(avg, "distance_mean_m", 0.0, 10.0, config="a0s5S25", solver="nelder-mead")
        rows.append(
            [
                "average distance error of a5s5S40 worse than a0s5S25 (Fig. 11)",
                "nelder-mead",
                f"mean over ]0, 10] m: {_f(x, 2, ' m')} vs {_f(y, 2, ' m')}",
                "holds" if x > y else "does not hold",
            ]
        )
    s.append(_md_table(["paper", "solver", "this campaign", "verdict"], rows))
    s.append(
        "\nNon-convergence: *no solution* = the solver reports failure (`ok` false; for "
        "nelder-mead, scipy did not converge); *absurd distance* = a solution whose range is "
        "beyond 20 m (twice the studied space), the paper's 'converge to absurd distance "
        "values while providing a correct angle'. Averages are over the packets with a "
        "solution; distance averages also exclude absurd distances "
        "(`distance_mean_all_m` in the CSV includes them).\n"
    )
    return s


def _figure11(r: _Report) -> list[str]:
    """Figure 11: average errors."""
    plan = r.plan
    avg = r.tables.average
    names = r.names
    s: list[str] = []
    s.append("## Figure 11: average errors\n")
    s.append("![Figure 11](fig11_average_error.png)\n")
    rows = [
        [name, solver, *_mean_cells(avg, _FIG11_COLUMNS, config=name, solver=solver)]
        for name in names
        for solver in plan.solvers
    ]
    s.append(_md_table(["config", "solver", *(c.header for c in _FIG11_COLUMNS)], rows))
    s.append(
        f"\n{plan.scale.average_packets:,} packets per distance for default/toa and "
        f"{plan.scale.average_packets_nm:,} for nelder-mead, at {len(plan.scale.distances_m)} "
        "distances, random directions; every point in `average_error.csv`. `range_valid` is "
        "our solver's own claim that its range is usable (its std well below the range): the "
        "honest answer to the paper's distance problem is to say when the range is unknown.\n"
    )
    return s


def _figures_7_9(r: _Report) -> list[str]:
    """Figures 7, 8b and 9: the maximum minimal achievable error and its stability."""
    plan = r.plan
    mm = r.tables.maxmin
    names = r.names
    figures = r.figures
    s: list[str] = []
    s.append("## Figures 7, 8b and 9: maximum minimal achievable error\n")
    s.append(
        "E_min(p0, δ) = min over ‖p − p0‖ < δ of E(p): the best error a UAV exploring a ball of "
        "radius δ can get; the figure is the maximum over p0 in the 10 m ball. Sampled with "
        "centres p0 uniform in the ball's volume and, for each δ, K points uniform in the "
        "δ-ball (nested: a point of a smaller ball counts for the larger ones), one noisy "
        "packet per point. "
        f"default/toa: {plan.scale.maxmin_centres:,} centres × K = {plan.scale.maxmin_samples}; "
        f"nelder-mead: {plan.scale.maxmin_centres_nm:,} centres × K = "
        f"{plan.scale.maxmin_samples_nm} (it costs ~100× more per packet).\n"
    )
    s.extend(f"![{f}]({f})\n" for f in figures if f.startswith("fig07_09_"))
    shown_deltas = sorted({_nearest_delta(plan, x) for x in (0.005, 0.01, 0.05, 0.1, 0.5)})
    rows: list[list[str]] = []
    for name in names:
        for solver in plan.solvers:
            for d in shown_deltas:
                idx = select(mm, config=name, solver=solver, delta_m=d)
                if idx.size == 0:
                    continue
                i = int(idx[0])
                rows.append(
                    [
                        name,
                        solver,
                        f"{d * 100:g}",
                        _f(float(mm["maxmin_angle_deg"][i]), 3),
                        _f(float(mm["maxmin_distance_m"][i]), 2),
                        _f(float(mm["nonconverging_centres_pct"][i]), 1),
                        _f(float(mm["stability_centres_angle_pct"][i]), 0),
                        _f(float(mm["stability_samples_angle_pct"][i]), 0),
                        _f(float(mm["stability_centres_distance_pct"][i]), 0),
                        _f(float(mm["stability_samples_distance_pct"][i]), 0),
                    ]
                )
    s.append(
        _md_table(
            [
                "config",
                "solver",
                "δ (cm)",
                "max-min angle (°)",
                "max-min distance (m)",
                "centres without solution (%)",
                "angle Δ, ½ centres (%)",
                "angle Δ, ½ samples (%)",
                "distance Δ, ½ centres (%)",
                "distance Δ, ½ samples (%)",
            ],
            rows,
        )
    )
    s.append(
        "\n**Stability check.** Two halvings cost nothing extra. *½ centres*: the same "
        "statistic over the first half of the centres (all samples); it can only lower the "
        "maximum, and its change says whether the worst case over p0 is found. *½ samples*: "
        "all centres, the first half of the samples per ball; it can only raise the minimum. "
        "(`half_centres_*`, `half_samples_*`, `stability_*_pct` in `maxmin_error.csv`; the "
        "band in the figures.) A few per cent means the density is enough. Two caveats a "
        "reader of the paper's Figures 7/9 should know. (1) With timestamping noise each "
        "packet is an independent draw, so the minimum over K packets keeps falling as K "
        "grows: the noisy statistic is a function of K, not a limit, and the ½-samples "
        "change measures that dependence rather than a sampling defect (the table states K). "
        "(2) The maximum over p0 is an extreme-value statistic, driven by the rare positions "
        "where the solver fails over a whole δ-ball (for nelder-mead, the layered failure "
        "regions of Figure 10): it converges slowly, so read large ½-centres changes as "
        "lower bounds and the 99th percentile (`p99_min_*`) as the robust figure.\n"
    )
    return s


def _figure10(r: _Report) -> list[str]:
    """Figure 10: the slices through the δ-ball around non-converging points."""
    plan = r.plan
    tables = r.tables
    s: list[str] = []
    s.append("## Figure 10: slices through the δ-ball around non-converging points\n")
    if tables.slices:
        s.append("![Figure 10](fig10_slices.png)\n")
        sl = tables.slices
        what = (
            "non-converging points of nelder-mead"
            if tables.slice_truly_nonconverging
            else "the worst-angle points of nelder-mead (it converged at every searched point)"
        )
        rows: list[list[str]] = []
        for p in sorted({int(x) for x in sl["point"]}):
            p0 = np.asarray(tables.slice_centres_m[p], dtype=np.float64)
            for solver in ("nelder-mead", "default"):
                idx = select(sl, point=p, solver=solver)
                if idx.size == 0:
                    continue
                conv = sl["converged"][idx].astype(bool)
                angs = sl["angle_deg"][idx].astype(float)
                rows.append(
                    [
                        str(p),
                        f"({p0[0]:.2f}, {p0[1]:.2f}, {p0[2]:.2f}) m, {np.linalg.norm(p0):.2f} m",
                        solver,
                        f"{100 * (1 - conv.mean()):.1f}",
                        _f(float(np.min(angs[conv])) if conv.any() else math.nan, 3),
                        _f(float(np.median(angs[conv])) if conv.any() else math.nan, 3),
                    ]
                )
        s.append(
            f"Centres: {what}, found among {plan.scale.slice_search:,} random positions of "
            f"{plan.fig10_arch.name} (1-10 m) of which "
            f"{100 * tables.search_nonconvergence:.1f} % failed. Each panel is a plane "
            f"through p0 (xy, xz, yz), {plan.scale.slice_grid}² grid over the δ = "
            f"{plan.scale.slice_delta_m * 100:g} cm disc; timestamps quantised on a board "
            "clock with the emission at tick 0 (so a noise-free configuration is "
            "deterministic and the tick quantisation shows as layers). Yellow = no "
            "convergence.\n"
        )
        s.append(
            _md_table(
                [
                    "point",
                    "p0 (FRD)",
                    "solver",
                    "no convergence in the slices (%)",
                    "best angle (°)",
                    "median angle (°)",
                ],
                rows,
            )
        )
    else:
        s.append("Not run (needs nelder-mead among the solvers and slice_points > 0).\n")
    return s


def _tracker(r: _Report) -> list[str]:
    """Beyond the paper: the tracker over N packets."""
    plan = r.plan
    tr = r.tables.tracker
    names = r.names
    s: list[str] = []
    s.append("## Beyond the paper: the tracker over N packets (local exploration)\n")
    if tr:
        s.append("![tracker](fig_tracker.png)\n")

        rows = [
            [
                name,
                "1 packet" if n_pk == 1 else f"tracker, {n_pk} packets",
                *_mean_cells(tr, _TRACKER_COLUMNS, config=name, packets=n_pk),
            ]
            for name in names
            for n_pk in sorted({int(x) for x in tr["packets"][select(tr, config=name)]})
        ]
        s.append(
            f"A neighbour hovers around p0 (3-axis Ornstein-Uhlenbeck motion, "
            f"{plan.scale.hover_std_m * 100:g} cm std, 1 s time constant) and sends packets at "
            f"{plan.scale.tracker_rate_hz:g} Hz; each packet is solved by the default solver and "
            f"fused by `uwb_companion.tracker.Tracker` (default `[tracker]` config, our drone "
            f"static and level). {plan.scale.tracker_positions} positions per distance; errors "
            "of the fused track against the neighbour's true position at that packet.\n"
        )
        s.append(_md_table(["config", "estimate", *(c.header for c in _TRACKER_COLUMNS)], rows))
    else:
        s.append("Not run (`--no-tracker`).\n")
    return s


def _swarm_size(r: _Report) -> list[str]:
    """Beyond the paper: the swarm size with the solver's measured cost."""
    plan = r.plan
    cost = r.cost
    limits = r.limits
    s: list[str] = []
    s.append("\n## Beyond the paper: swarm size with the solver's real cost\n")
    s.append("![swarm size](fig_swarm_size.png)\n")
    labels = {
        "default_batched_s": "default, batched (N = " + f"{plan.scale.cost_batch:,})",
        "default_single_s": "default, one packet per call (median)",
        "nelder_mead_s": "nelder-mead, one packet per call (median)",
    }
    rows: list[list[str]] = [
        [labels.get(k, k), f"{v * 1e6:,.1f} µs", f"{1.0 / v:,.0f}"]
        for k, v in cost.items()
        if v > 0
    ]
    s.append(
        f"Solver cost per packet measured on this machine ({plan.architectures[0].name}, one "
        "core, after the campaign):\n"
    )
    s.append(_md_table(["solver path", "time per packet", "packets/s"], rows))
    rows = [[k, f"{v:,.0f}", f"{math.floor(v / 10.0):,}"] for k, v in limits.items()]
    s.append("\nPackets per second each stage can take, and the swarm size at 10 Hz:\n")
    s.append(_md_table(["limit", "packets/s", "swarm at 10 Hz"], rows))
    tdoa = next(r for r in capacity.table1() if r.method == "TDoA")
    s.append(
        f"\n`uwb_companion.solver.capacity.table1()` reproduces the paper's Table 1 for TDoA at "
        f"10 Hz: {tdoa.aloha} (ALOHA) to {tdoa.max} (max) neighbours; the paper prints 133 to "
        "727. "
        "The CPU limit is one core; the daemon batches the packets that queue up "
        "(`[solver].max_batch`), so under load it moves towards the batched figure. "
        "Nelder-Mead, the paper's solver, would be the bottleneck of the whole system "
        "(see `swarm_size.csv`).\n"
    )
    return s


def _files(_r: _Report) -> list[str]:
    """The files of the output folder."""
    s: list[str] = []
    s.append("\n## Files\n")
    s.append(
        "- `average_error.csv`, `maxmin_error.csv`, `slices.csv`, `tracker_error.csv`: every "
        "plotted point (reproducible from the seed);\n"
        "- `solver_cost.csv`, `swarm_size.csv`: timings of this machine (not reproducible);\n"
        "- `campaign.json`: parameters, versions, wall time.\n"
    )
    return s


_SECTIONS: Final[tuple[Callable[[_Report], list[str]], ...]] = (
    _header,
    _configurations,
    _paper_statements,
    _figure11,
    _figures_7_9,
    _figure10,
    _tracker,
    _swarm_size,
    _files,
)


def report_markdown(
    plan: CampaignPlan,
    tables: CampaignTables,
    cost: dict[str, float],
    limits: dict[str, float],
    meta: dict[str, Any],
    figures: Sequence[str],
) -> str:
    """The campaign's ``report.md``: the paper's statements against our numbers, the figures."""
    r = _Report(plan=plan, tables=tables, cost=cost, limits=limits, meta=meta, figures=figures)
    return "\n".join(part for section in _SECTIONS for part in section(r))
