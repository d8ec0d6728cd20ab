"""``uwb-companion campaign``: the paper's Figures 7-11 and ours, in one output folder.

Runs the jobs of :mod:`uwb_companion.sim.campaign` (in this process, a process pool, or a Dask
cluster), then writes into ``--out``:

- ``average_error.csv`` + ``fig11_average_error.png`` (Figure 11; ToA = Figure 8a);
- ``maxmin_error.csv`` + ``fig07_09_maxmin_<config>.png`` (Figures 7, 8b, 9) with the stability
  check (half the centres and half the samples) in the CSV columns ``stability_*_pct``;
- ``slices.csv`` + ``fig10_slices.png`` (Figure 10);
- ``tracker_error.csv`` + ``fig_tracker.png`` (beyond the paper: N packets, hover, tracker);
- ``solver_cost.csv``, ``swarm_size.csv`` + ``fig_swarm_size.png`` (capacity, measured cost);
- ``campaign.json`` (the parameters, seed, versions, wall time) and ``report.md``.

Everything but ``solver_cost.csv``, ``swarm_size.csv``, the swarm-size figure and the timings in
``campaign.json``/``report.md`` is a function of the seed and the parameters only.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from uwb_companion import __version__
from uwb_companion.errors import ConfigError
from uwb_companion.extras import ANALYSIS_MODULES, require_analysis
from uwb_companion.sim.campaign import (
    PAPER_CONFIGS,
    SCALES,
    SOLVERS,
    Architecture,
    CampaignPlan,
    CampaignTables,
    NoiseName,
    SolverName,
    iter_architectures,
    measure_solver_cost,
    run_campaign,
)
from uwb_companion.solver import capacity
from uwb_companion.timebase import TICK_S

__all__ = ["add_arguments", "run", "swarm_size_table", "write_outputs"]

_NOISES: Final = ("uniform", "dw1000-measured", "gaussian", "none")
CONTROL_HZ: Final = (1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0)
"""Control frequencies of the swarm-size figure (the paper's Table 1 is at 10 Hz)."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The ``campaign`` options."""
    parser.add_argument(
        "--configs",
        default=None,
        help="comma-separated aXsYSZ configurations: X ticks of uniform timestamping error, Y "
        "receivers, Z cm from the centre (the paper's S; wingspan 2Z). Default: the paper's "
        f"{','.join(PAPER_CONFIGS)} (unless --config is given)",
    )
    parser.add_argument(
        "--config",
        action="append",
        default=[],
        metavar="FILE",
        help="a uwb-companion TOML config: [receivers] gives the layout, [sim] the noise "
        "(noise, noise_ticks, nlos_fraction, miss_probability); may be repeated",
    )
    parser.add_argument("--out", default="campaign-out", help="output folder (created)")
    parser.add_argument("--seed", type=int, default=1, help="campaign seed (default 1)")
    parser.add_argument(
        "--workers",
        type=int,
        default=1,
        help="worker processes (default 1); with --cluster local, the number of Dask workers",
    )
    parser.add_argument(
        "--noise",
        choices=_NOISES,
        default=None,
        help="timestamping error model: 'uniform' (the paper's ±a ticks, default for aXsYSZ), "
        "'dw1000-measured' (our preset fitted on real DW1000 data; a is then ignored), ...",
    )
    parser.add_argument(
        "--scale",
        choices=sorted(SCALES),
        default="quick",
        help="sampling density: smoke (tests, seconds), quick (minutes), full (the measured "
        "campaign, ~10-15 min on 2 cores)",
    )
    parser.add_argument(
        "--solvers",
        default=",".join(SOLVERS),
        help=f"comma-separated subset of {','.join(SOLVERS)}",
    )
    parser.add_argument(
        "--no-tracker", action="store_true", help="skip the tracker figure (beyond the paper)"
    )
    parser.add_argument(
        "--cluster",
        default=None,
        metavar="ADDRESS",
        help="run the jobs on a Dask distributed scheduler (tcp://host:8786), or 'local' for "
        "a LocalCluster of --workers processes (needs the [cluster] extra)",
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _architectures(args: argparse.Namespace) -> list[Architecture]:
    names: list[str] = []
    if args.configs:
        names = [n.strip() for n in str(args.configs).split(",") if n.strip()]
    elif not args.config:
        names = list(PAPER_CONFIGS)
    noise: NoiseName | None = args.noise
    try:
        archs = iter_architectures(names, args.config, noise)
    except ValueError as exc:
        raise ConfigError(f"--configs: {exc}") from exc
    return archs


def _solvers(text: str) -> tuple[SolverName, ...]:
    out: list[SolverName] = []
    for s in (x.strip() for x in text.split(",")):
        if not s:
            continue
        match s:
            case "default" | "nelder-mead" | "toa":
                out.append(s)
            case _:
                raise ConfigError(f"--solvers: unknown solver {s!r}, expected some of {SOLVERS}")
    if not out:
        raise ConfigError("--solvers: at least one solver is needed")
    return tuple(out)


def run(args: argparse.Namespace) -> int:
    """Run the campaign and write the output folder."""
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    # before any work: the figures need matplotlib, the progress bar tqdm ([analysis] extra)
    require_analysis(
        "campaign (its figures and progress bar)",
        ("matplotlib",) if args.no_progress else ANALYSIS_MODULES,
    )
    archs = _architectures(args)
    try:
        plan = CampaignPlan(
            architectures=tuple(archs),
            scale=SCALES[args.scale],
            seed=int(args.seed),
            solvers=_solvers(args.solvers),
            tracker=not args.no_tracker,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from exc
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    client, cluster = _dask_client(args.cluster, args.workers)
    bar = _progress_bar(disabled=bool(args.no_progress))
    start = time.perf_counter()
    try:
        tables = run_campaign(
            plan,
            workers=args.workers,
            client=client,
            progress=bar.advance,
            on_total=bar.extend,
        )
    finally:
        bar.close()
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
    wall_s = time.perf_counter() - start
    t_cost = time.perf_counter()
    cost = measure_solver_cost(
        archs[0], batch=plan.scale.cost_batch, single=plan.scale.cost_single, nm=plan.scale.cost_nm
    )
    cost_s = time.perf_counter() - t_cost
    argv = list(sys.argv[1:]) if sys.argv else []
    write_outputs(
        out,
        plan,
        tables,
        cost,
        wall_s=wall_s,
        cost_wall_s=cost_s,
        workers=args.workers,
        cluster=args.cluster,
        command=" ".join(["uwb-companion", *argv]) if argv else "uwb-companion campaign",
    )
    print(
        f"campaign: {tables.jobs} jobs, {tables.packets:,} packets in {wall_s:.1f} s "
        f"(workers={args.workers}{', cluster=' + args.cluster if args.cluster else ''}); "
        f"wrote {out}/report.md"
    )
    return 0


# ------------------------------------------------------------------------------------------
# Progress bar and Dask


class _Bar:
    """A tqdm bar on stderr counting estimated work (packets weighted by solver cost)."""

    def __init__(self, disabled: bool) -> None:
        self._bar: Any = None
        if disabled:  # --no-progress: tqdm ([analysis] extra) is not needed
            return
        from tqdm import tqdm

        self._bar = tqdm(
            total=0,
            unit="work",
            unit_scale=True,
            file=sys.stderr,
            desc="campaign",
            dynamic_ncols=True,
            bar_format="{l_bar}{bar}| {percentage:3.0f}% [{elapsed}<{remaining}]",
        )

    def extend(self, total: float) -> None:
        if self._bar is not None:
            self._bar.total = (self._bar.total or 0) + total
            self._bar.refresh()

    def advance(self, cost: float) -> None:
        if self._bar is not None:
            self._bar.update(cost)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _progress_bar(*, disabled: bool) -> _Bar:
    return _Bar(disabled)


def _dask_client(address: str | None, workers: int) -> tuple[Any, Any]:
    if not address:
        return None, None
    try:
        from distributed import Client, LocalCluster
    except ImportError as exc:
        raise ConfigError(
            "--cluster needs dask.distributed: pip install 'uwb-companion[cluster]'"
        ) from exc
    if address == "local":
        cluster = LocalCluster(  # type: ignore[no-untyped-call,unused-ignore]  # typed only with dask installed
            n_workers=workers, threads_per_worker=1, processes=True
        )
        return Client(cluster), cluster  # type: ignore[no-untyped-call,unused-ignore]  # typed only with dask installed
    try:
        return Client(address, timeout="10s"), None  # type: ignore[no-untyped-call,unused-ignore]  # typed only with dask installed
    except OSError as exc:
        raise ConfigError(f"--cluster {address}: cannot reach the Dask scheduler: {exc}") from exc


# ------------------------------------------------------------------------------------------
# Outputs


def _write_csv(path: Path, table: dict[str, npt.NDArray[Any]]) -> None:
    names = list(table)
    n = len(next(iter(table.values()))) if table else 0
    with path.open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(names)
        for i in range(n):
            w.writerow([_fmt(table[c][i]) for c in names])


def _fmt(v: Any) -> str:
    if isinstance(v, np.bool_ | bool):
        return "1" if bool(v) else "0"
    if isinstance(v, np.floating | float):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return f"{f:.9g}"
    if isinstance(v, np.integer):
        return str(int(v))
    return str(v)


def swarm_size_table(
    cost: dict[str, float], receivers: int
) -> tuple[dict[str, npt.NDArray[Any]], dict[str, float]]:
    """Swarm-size limits S(f) = packets/s / (transmissions × f) for each limit, f in CONTROL_HZ.

    Limits (packets per second our drone can take):
    - UWB channel: the paper's 1/τ_frame (τ = 137.4 µs) and pure ALOHA at 1/(2e) of it;
    - CAN: one ARRIVAL_FD frame per packet, or 1 HEAD + ⌈(s-1)/3⌉ DELTA classic frames;
    - CPU: 1 / (measured solver seconds per packet) on one core of this machine.
    TDoA needs one transmission per position (the paper's section 2.2), and the formula is
    :func:`uwb_companion.solver.capacity.swarm_size` with the limit's period as frame time.
    """
    limits = _packet_limits(cost, receivers)
    rows: dict[str, list[Any]] = {"limit": [], "packets_per_s": [], "control_hz": [], "swarm": []}
    for name, pps in limits.items():
        for f in CONTROL_HZ:
            rows["limit"].append(name)
            rows["packets_per_s"].append(pps)
            rows["control_hz"].append(f)
            rows["swarm"].append(capacity.swarm_size(1.0 / pps, 1, f, aloha=False))
    table = {k: np.asarray(v) for k, v in rows.items()}
    return table, limits


def can_fd_frame_s(payload_bytes: int, bitrate: float, data_bitrate: float) -> float:
    """Duration of one CAN FD frame (11-bit id, bit-rate switch), worst-case bit stuffing.

    Nominal phase: SOF, 11-bit id, RRS, IDE, FDF, res, BRS (17 bits, stuffed ≤ 1 per 4) and
    CRC delimiter, ACK, ACK delimiter, EOF (7), IFS (3) (13 bits). Data phase: ESI, DLC (4),
    the payload (dynamic stuffing ≤ 1 per 4 bits), stuff count (4) and CRC-17/21 with fixed
    stuff bits (one per 4).
    """
    crc = 17 if payload_bytes <= 16 else 21
    nominal = 17 + (17 - 1) // 4 + 13
    dyn = 1 + 4 + 8 * payload_bytes
    data = dyn + (dyn - 1) // 4 + (4 + crc) + math.ceil((4 + crc) / 4)
    return nominal / bitrate + data / data_bitrate


def can_classic_frame_s(payload_bytes: int, bitrate: float) -> float:
    """Duration of one classic CAN frame (11-bit id), worst-case bit stuffing."""
    stuffed = 34 + 8 * payload_bytes  # SOF .. CRC: the stuffed part
    return (stuffed + (stuffed - 1) // 4 + 13) / bitrate


def _packet_limits(cost: dict[str, float], receivers: int) -> dict[str, float]:
    """Packets per second each stage can take (see :func:`swarm_size_table`)."""
    frame_s = capacity.PAPER_FRAME_S
    limits: dict[str, float] = {
        "UWB channel, max (1/τ_frame)": 1.0 / frame_s,
        "UWB channel, pure ALOHA (1/(2e τ))": capacity.ALOHA_EFFICIENCY / frame_s,
        "CAN FD 1/5 Mbit/s (1 ARRIVAL_FD)": 1.0 / can_fd_frame_s(64, 1e6, 5e6),
        f"CAN classic 1 Mbit/s ({1 + math.ceil((receivers - 1) / 3)} frames)": 1.0
        / ((1 + math.ceil((receivers - 1) / 3)) * can_classic_frame_s(8, 1e6)),
    }
    labels = {
        "default_batched_s": "CPU: default solver, batched (1 core)",
        "default_single_s": "CPU: default solver, one packet per call",
        "nelder_mead_s": "CPU: nelder-mead (1 core)",
    }
    for key, label in labels.items():
        v = cost.get(key, math.nan)
        if math.isfinite(v) and v > 0:
            limits[label] = 1.0 / v
    return limits


def write_outputs(
    out: Path,
    plan: CampaignPlan,
    tables: CampaignTables,
    cost: dict[str, float],
    *,
    wall_s: float,
    cost_wall_s: float,
    workers: int,
    cluster: str | None,
    command: str,
) -> None:
    """Write every CSV, PNG, ``campaign.json`` and ``report.md`` into ``out``."""
    _write_csv(out / "average_error.csv", tables.average)
    _write_csv(out / "maxmin_error.csv", tables.maxmin)
    _write_csv(out / "slices.csv", tables.slices)
    if tables.tracker:
        _write_csv(out / "tracker_error.csv", tables.tracker)
    cost_table = {
        "quantity": np.asarray(list(cost)),
        "seconds_per_packet": np.asarray(list(cost.values())),
    }
    _write_csv(out / "solver_cost.csv", cost_table)
    swarm, limits = swarm_size_table(cost, len(plan.architectures[0].receivers_m))
    _write_csv(out / "swarm_size.csv", swarm)
    figures = plot_all(out, plan, tables, swarm)
    meta = {
        "uwb_companion": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "command": command,
        "seed": plan.seed,
        "scale": plan.scale.name,
        "solvers": list(plan.solvers),
        "configs": [
            {
                "name": a.name,
                "receivers": len(a.receivers_m),
                "radius_m": a.radius_m,
                "noise": a.noise,
                "noise_ticks": a.noise_ticks,
                "sigma_ticks": a.sigma_s() / TICK_S,
            }
            for a in plan.architectures
        ],
        "jobs": tables.jobs,
        "packets": tables.packets,
        "wall_s": wall_s,
        "cost_measurement_s": cost_wall_s,
        "workers": workers,
        "cluster": cluster,
        "solver_cost_s_per_packet": cost,
        "packet_limits_per_s": limits,
        "figures": figures,
    }
    (out / "campaign.json").write_text(json.dumps(meta, indent=2) + "\n", encoding="utf-8")
    (out / "report.md").write_text(
        report_markdown(plan, tables, cost, limits, meta, figures), encoding="utf-8"
    )


# ------------------------------------------------------------------------------------------
# Figures


def _select(table: dict[str, npt.NDArray[Any]], **where: Any) -> npt.NDArray[np.intp]:
    """Row indices of ``table`` where every column named in ``where`` equals the value."""
    if not table:
        return np.zeros(0, dtype=np.intp)
    n = len(next(iter(table.values())))
    mask = np.ones(n, dtype=bool)
    for k, v in where.items():
        mask &= table[k] == v
    idx: npt.NDArray[np.intp] = np.flatnonzero(mask)
    return idx


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


_SOLVER_LABEL: Final = {
    "nelder-mead": "nelder-mead (the paper's TDoA)",
    "default": "default (ours)",
    "toa": "ToA baseline (Figure 8)",
}


def plot_all(
    out: Path,
    plan: CampaignPlan,
    tables: CampaignTables,
    swarm: dict[str, npt.NDArray[Any]],
) -> list[str]:
    """Every PNG of the campaign; returns the file names written."""
    plt = _pyplot()
    names: list[str] = []
    names.append(_plot_average(plt, out, plan, tables))
    names.extend(_plot_maxmin(plt, out, plan, tables))
    if tables.slices:
        names.append(_plot_slices(plt, out, plan, tables))
    if tables.tracker:
        names.append(_plot_tracker(plt, out, plan, tables))
    names.append(_plot_swarm(plt, out, swarm))
    return names


def _positive(y: npt.NDArray[Any]) -> npt.NDArray[np.float64]:
    v = np.asarray(y, dtype=np.float64)
    out: npt.NDArray[np.float64] = np.where(np.isfinite(v) & (v > 0), v, np.nan)
    return out


def _plot_average(plt: Any, out: Path, plan: CampaignPlan, tables: CampaignTables) -> str:
    t = tables.average
    solvers = list(plan.solvers)
    fig, axes = plt.subplots(
        3, len(solvers), figsize=(5.0 * len(solvers), 10.5), squeeze=False, sharex=True
    )
    noise = plan.architectures[0].noise
    for c, solver in enumerate(solvers):
        for arch in plan.architectures:
            idx = _select(t, config=arch.name, solver=solver)
            if idx.size == 0:
                continue
            d = t["distance_m"][idx].astype(float)
            (line,) = axes[0, c].plot(
                d, _positive(t["angle_mean_deg"][idx]), "o-", ms=3, label=arch.name
            )
            axes[1, c].plot(
                d,
                _positive(t["distance_mean_m"][idx]),
                "o-",
                ms=3,
                color=line.get_color(),
                label=arch.name,
            )
            axes[2, c].plot(
                d,
                t["nonconvergence_pct"][idx].astype(float),
                "o-",
                ms=3,
                color=line.get_color(),
                label=arch.name,
            )
            axes[2, c].plot(
                d,
                t["distance_nonconvergence_pct"][idx].astype(float),
                "x--",
                ms=3,
                color=line.get_color(),
                alpha=0.7,
            )
        axes[0, c].set_title(_SOLVER_LABEL.get(solver, solver))
        axes[0, c].set_yscale("log")
        axes[1, c].set_yscale("log")
        axes[0, c].set_ylabel("average angle error (°)")
        axes[1, c].set_ylabel("average distance error (m)")
        axes[2, c].set_ylabel("non-convergence (% of packets)")
        axes[2, c].set_ylim(bottom=0.0, top=max(1.0, axes[2, c].get_ylim()[1]))
        axes[2, c].text(
            0.02,
            0.97,
            "solid: no solution; dashed: absurd distance (> 20 m)",
            transform=axes[2, c].transAxes,
            fontsize=7,
            va="top",
        )
        axes[2, c].set_xlabel("distance to the emitter (m)")
        for r in range(3):
            axes[r, c].grid(True, which="both", alpha=0.3)
        axes[0, c].legend(fontsize=8)
    fig.suptitle(f"Figure 11: average errors over ]0, 10] m ({noise} noise, seed {plan.seed})")
    fig.tight_layout()
    name = "fig11_average_error.png"
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


def _plot_maxmin(plt: Any, out: Path, plan: CampaignPlan, tables: CampaignTables) -> list[str]:
    t = tables.maxmin
    names = []
    for arch in plan.architectures:
        fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
        for solver in plan.solvers:
            idx = _select(t, config=arch.name, solver=solver)
            idx = idx[t["delta_m"][idx].astype(float) > 0]
            if idx.size == 0:
                continue
            dcm = t["delta_m"][idx].astype(float) * 100
            label = _SOLVER_LABEL.get(solver, solver)
            for ax, col in ((axes[0], "angle_deg"), (axes[1], "distance_m")):
                (line,) = ax.plot(dcm, _positive(t[f"maxmin_{col}"][idx]), "o-", label=label)
                lo = _positive(t[f"half_centres_maxmin_{col}"][idx])
                hi = _positive(t[f"half_samples_maxmin_{col}"][idx])
                ax.fill_between(dcm, lo, hi, color=line.get_color(), alpha=0.15, lw=0)
        for ax in axes:
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("exploration radius δ (cm)")
            ax.grid(True, which="both", alpha=0.3)
            ax.legend(fontsize=8)
        axes[0].set_ylabel("maximum minimal angle error (°)")
        axes[1].set_ylabel("maximum minimal distance error (m)")
        axes[1].axhline(4.0, color="grey", lw=0.8, ls="--")
        fig.suptitle(
            f"Figures 7/9: worst case over p0 in the 10 m ball of the best error within δ "
            f"({arch.name}, {arch.noise})\nband: half the centres (lower) to half the samples per "
            "ball (upper), the stability check"
        )
        fig.tight_layout()
        name = f"fig07_09_maxmin_{arch.name}.png"
        fig.savefig(out / name, dpi=110)
        plt.close(fig)
        names.append(name)
    return names


def _plot_slices(plt: Any, out: Path, plan: CampaignPlan, tables: CampaignTables) -> str:
    import matplotlib.colors as mcolors

    t = tables.slices
    points = sorted({int(p) for p in t["point"]})
    solvers = [s for s in ("nelder-mead", "default") if _select(t, solver=s).size]
    planes = ("xy", "xz", "yz")
    ncol = len(planes) * len(solvers)
    fig, axes = plt.subplots(
        len(points),
        ncol,
        figsize=(2.6 * ncol + 1.2, 2.6 * len(points) + 0.9),
        squeeze=False,
        layout="constrained",
    )
    ang = t["angle_deg"].astype(float)
    fin = ang[np.isfinite(ang) & (ang > 0)]
    vmin = float(np.min(fin)) if fin.size else 1e-3
    vmax = float(np.max(fin)) if fin.size else 1.0
    vmax = max(vmax, vmin * 10)
    # masked = no convergence: transparent, so the yellow layer underneath shows
    cmap = plt.get_cmap("coolwarm").with_extremes(bad=(0.0, 0.0, 0.0, 0.0))
    norm = mcolors.LogNorm(vmin=vmin, vmax=vmax)
    delta_cm = plan.scale.slice_delta_m * 100
    image = None
    for r, p in enumerate(points):
        for si, solver in enumerate(solvers):
            for pi, plane in enumerate(planes):
                ax = axes[r, si * len(planes) + pi]
                idx = _select(t, point=p, solver=solver, plane=plane)
                u = t["u_m"][idx].astype(float) * 100
                v = t["v_m"][idx].astype(float) * 100
                a = t["angle_deg"][idx].astype(float)
                conv = t["converged"][idx].astype(bool)
                g = plan.scale.slice_grid
                grid = np.full((g, g), np.nan)
                valid = np.zeros((g, g), dtype=bool)
                iu = np.rint((u / delta_cm + 1) * (g - 1) / 2).astype(int)
                iv = np.rint((v / delta_cm + 1) * (g - 1) / 2).astype(int)
                grid[iv, iu] = np.where(conv, np.maximum(a, vmin), np.nan)
                valid[iv, iu] = True
                masked = np.ma.masked_where(~np.isfinite(grid) & valid, grid)
                shown = np.ma.masked_invalid(masked)
                ext = (-delta_cm, delta_cm, -delta_cm, delta_cm)
                # Non-converging cells: yellow (the colormap's "bad" colour); outside: white.
                bg = np.where(valid, 1.0, np.nan)
                ax.imshow(bg, extent=ext, origin="lower", cmap=mcolors.ListedColormap(["yellow"]))
                image = ax.imshow(shown, extent=ext, origin="lower", cmap=cmap, norm=norm)
                c = tables.slice_centres_m[p] if p < len(tables.slice_centres_m) else None
                if r == 0:
                    ax.set_title(f"{solver}: {plane} plane", fontsize=9)
                if c is not None and pi == 0 and si == 0:
                    rng = float(np.linalg.norm(c))
                    ax.set_ylabel(f"p0 #{p} ({rng:.1f} m)\n{plane[1]} offset (cm)", fontsize=8)
                else:
                    ax.set_ylabel(f"{plane[1]} offset (cm)", fontsize=7)
                ax.set_xlabel(f"{plane[0]} offset (cm)", fontsize=7)
                ax.tick_params(labelsize=7)
    if image is not None:
        cb = fig.colorbar(image, ax=axes.ravel().tolist(), shrink=0.8)
        cb.set_label("angle error (°); yellow = no convergence")
    what = "non-converging" if tables.slice_truly_nonconverging else "worst-angle (none failed)"
    fig.suptitle(
        f"Figure 10: slices through the δ = {delta_cm:g} cm ball around {what} points of "
        f"nelder-mead ({plan.fig10_arch.name}, quantised clock)",
        fontsize=10,
    )
    name = "fig10_slices.png"
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


def _plot_tracker(plt: Any, out: Path, plan: CampaignPlan, tables: CampaignTables) -> str:
    t = tables.tracker
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.8))
    styles = ["o-", "s--", "^-.", "v:", "d-"]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for ai, arch in enumerate(plan.architectures):
        color = colors[ai % len(colors)]
        packets = sorted({int(p) for p in t["packets"][_select(t, config=arch.name)]})
        for si, n_pk in enumerate(packets):
            idx = _select(t, config=arch.name, packets=n_pk)
            d = t["distance_m"][idx].astype(float)
            label = f"{arch.name}: {t['estimator'][idx][0]}"
            style = styles[si % len(styles)]
            axes[0].plot(
                d, _positive(t["angle_mean_deg"][idx]), style, color=color, ms=3, label=label
            )
            axes[1].plot(
                d, _positive(t["distance_median_m"][idx]), style, color=color, ms=3, label=label
            )
    for ax in axes:
        ax.set_yscale("log")
        ax.set_xlabel("distance to the hovering neighbour (m)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("average angle error (°)")
    axes[1].set_ylabel("median distance error (m)")
    axes[1].legend(fontsize=6, ncol=2)
    sc = plan.scale
    fig.suptitle(
        f"Beyond the paper: tracker over N packets at {sc.tracker_rate_hz:g} Hz, neighbour "
        f"hovering ({sc.hover_std_m * 100:g} cm std), vs one packet"
    )
    fig.tight_layout()
    name = "fig_tracker.png"
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


def _plot_swarm(plt: Any, out: Path, swarm: dict[str, npt.NDArray[Any]]) -> str:
    fig, ax = plt.subplots(figsize=(8, 5))
    for name in dict.fromkeys(swarm["limit"].tolist()):
        idx = _select(swarm, limit=name)
        style = "--" if name.startswith("CPU") else "-"
        ax.plot(
            swarm["control_hz"][idx].astype(float),
            np.maximum(swarm["swarm"][idx].astype(float), 0.5),
            style,
            marker="o",
            ms=3,
            label=f"{name} ({float(swarm['packets_per_s'][idx][0]):,.0f} packets/s)",
        )
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.axvline(10.0, color="grey", lw=0.8, ls=":")
    ax.set_xlabel("control frequency per neighbour (Hz)")
    ax.set_ylabel("maximum swarm size (neighbours)")
    ax.set_title("Swarm size: S ≤ packets/s / (1 transmission × f) for TDoA")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    name = "fig_swarm_size.png"
    fig.savefig(out / name, dpi=110)
    plt.close(fig)
    return name


# ------------------------------------------------------------------------------------------
# report.md


def _val(table: dict[str, npt.NDArray[Any]], col: str, **where: Any) -> float:
    idx = _select(table, **where)
    if idx.size == 0:
        return math.nan
    return float(table[col][idx][0])


def _mean_over(
    table: dict[str, npt.NDArray[Any]], col: str, lo_m: float, hi_m: float, **where: Any
) -> float:
    idx = _select(table, **where)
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


def report_markdown(
    plan: CampaignPlan,
    tables: CampaignTables,
    cost: dict[str, float],
    limits: dict[str, float],
    meta: dict[str, Any],
    figures: Sequence[str],
) -> str:
    """The campaign's ``report.md``: the paper's statements against our numbers, the figures."""
    avg, mm, tr = tables.average, tables.maxmin, tables.tracker
    names = [a.name for a in plan.architectures]
    noise = plan.architectures[0].noise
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
    s.append("## Configurations\n")
    rows = [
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

    # --- the paper's statements ---
    s.append("## The paper's statements against our figures\n")
    rows = []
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

    # --- Figure 11 table ---
    s.append("## Figure 11: average errors\n")
    s.append("![Figure 11](fig11_average_error.png)\n")
    rows = []
    for name in names:
        for solver in plan.solvers:
            rows.append(
                [
                    name,
                    solver,
                    _f(_mean_over(avg, "angle_mean_deg", 0.0, 1.0, config=name, solver=solver), 2),
                    _f(_mean_over(avg, "angle_mean_deg", 5.0, 10.0, config=name, solver=solver), 2),
                    _f(_mean_over(avg, "distance_mean_m", 0.0, 1.0, config=name, solver=solver), 2),
                    _f(
                        _mean_over(avg, "distance_mean_m", 5.0, 10.0, config=name, solver=solver), 2
                    ),
                    _f(
                        _mean_over(
                            avg, "nonconvergence_pct", 0.0, 10.0, config=name, solver=solver
                        ),
                        1,
                    ),
                    _f(
                        _mean_over(avg, "range_valid_pct", 0.0, 10.0, config=name, solver=solver), 1
                    ),
                ]
            )
    s.append(
        _md_table(
            [
                "config",
                "solver",
                "angle ≤ 1 m (°)",
                "angle 5-10 m (°)",
                "distance ≤ 1 m (m)",
                "distance 5-10 m (m)",
                "no solution (%)",
                "range_valid (%)",
            ],
            rows,
        )
    )
    s.append(
        f"\n{plan.scale.average_packets:,} packets per distance for default/toa and "
        f"{plan.scale.average_packets_nm:,} for nelder-mead, at {len(plan.scale.distances_m)} "
        "distances, random directions; every point in `average_error.csv`. `range_valid` is "
        "our solver's own claim that its range is usable (its std well below the range): the "
        "honest answer to the paper's distance problem is to say when the range is unknown.\n"
    )

    # --- Figures 7/9 ---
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
    rows = []
    for name in names:
        for solver in plan.solvers:
            for d in shown_deltas:
                idx = _select(mm, config=name, solver=solver, delta_m=d)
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

    # --- Figure 10 ---
    s.append("## Figure 10: slices through the δ-ball around non-converging points\n")
    if tables.slices:
        s.append("![Figure 10](fig10_slices.png)\n")
        sl = tables.slices
        what = (
            "non-converging points of nelder-mead"
            if tables.slice_truly_nonconverging
            else "the worst-angle points of nelder-mead (it converged at every searched point)"
        )
        rows = []
        for p in sorted({int(x) for x in sl["point"]}):
            p0 = np.asarray(tables.slice_centres_m[p], dtype=np.float64)
            for solver in ("nelder-mead", "default"):
                idx = _select(sl, point=p, solver=solver)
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

    # --- tracker ---
    s.append("## Beyond the paper: the tracker over N packets (local exploration)\n")
    if tr:
        s.append("![tracker](fig_tracker.png)\n")
        rows = []
        for name in names:
            packets = sorted({int(x) for x in tr["packets"][_select(tr, config=name)]})
            for n_pk in packets:
                rows.append(
                    [
                        name,
                        "1 packet" if n_pk == 1 else f"tracker, {n_pk} packets",
                        _f(_mean_over(tr, "angle_mean_deg", 0, 2, config=name, packets=n_pk), 3),
                        _f(_mean_over(tr, "angle_mean_deg", 5, 10, config=name, packets=n_pk), 3),
                        _f(_mean_over(tr, "distance_median_m", 0, 2, config=name, packets=n_pk)),
                        _f(_mean_over(tr, "distance_median_m", 5, 10, config=name, packets=n_pk)),
                        _f(_mean_over(tr, "range_valid_pct", 5, 10, config=name, packets=n_pk), 1),
                        _f(
                            _mean_over(
                                tr, "distance_mean_valid_m", 5, 10, config=name, packets=n_pk
                            )
                        ),
                    ]
                )
        s.append(
            f"A neighbour hovers around p0 (3-axis Ornstein-Uhlenbeck motion, "
            f"{plan.scale.hover_std_m * 100:g} cm std, 1 s time constant) and sends packets at "
            f"{plan.scale.tracker_rate_hz:g} Hz; each packet is solved by the default solver and "
            f"fused by `uwb_companion.tracker.Tracker` (default `[tracker]` config, our drone "
            f"static and level). {plan.scale.tracker_positions} positions per distance; errors "
            "of the fused track against the neighbour's true position at that packet.\n"
        )
        s.append(
            _md_table(
                [
                    "config",
                    "estimate",
                    "angle ≤ 2 m (°)",
                    "angle 5-10 m (°)",
                    "median distance error ≤ 2 m (m)",
                    "median distance error 5-10 m (m)",
                    "range_valid 5-10 m (%)",
                    "distance error where range_valid, 5-10 m (m)",
                ],
                rows,
            )
        )
    else:
        s.append("Not run (`--no-tracker`).\n")

    # --- swarm size ---
    s.append("\n## Beyond the paper: swarm size with the solver's real cost\n")
    s.append("![swarm size](fig_swarm_size.png)\n")
    labels = {
        "default_batched_s": "default, batched (N = " + f"{plan.scale.cost_batch:,})",
        "default_single_s": "default, one packet per call (median)",
        "nelder_mead_s": "nelder-mead, one packet per call (median)",
    }
    rows = [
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
    s.append("\n## Files\n")
    s.append(
        "- `average_error.csv`, `maxmin_error.csv`, `slices.csv`, `tracker_error.csv`: every "
        "plotted point (reproducible from the seed);\n"
        "- `solver_cost.csv`, `swarm_size.csv`: timings of this machine (not reproducible);\n"
        "- `campaign.json`: parameters, versions, wall time.\n"
    )
    return "\n".join(s)
