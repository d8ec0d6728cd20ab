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
from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from uwb_companion import __version__
from uwb_companion.board import bustime
from uwb_companion.commands.campaign_figures import plot_all
from uwb_companion.commands.campaign_report import report_markdown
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
from uwb_companion.sim.noise import NOISE_KINDS
from uwb_companion.solver import METHODS, capacity
from uwb_companion.timebase import TICK_S

__all__ = ["add_arguments", "run", "swarm_size_table", "write_outputs"]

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
        choices=NOISE_KINDS,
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
        help=f"comma-separated solver methods, of {','.join(METHODS)} (default: Figure 11's)",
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
        known = next((name for name in METHODS if name == s), None)
        if known is None:
            raise ConfigError(
                f"--solvers: unknown solver {s!r}, expected some of {', '.join(METHODS)}"
            )
        out.append(known)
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


def _packet_limits(cost: dict[str, float], receivers: int) -> dict[str, float]:
    """Packets per second each stage can take (see :func:`swarm_size_table`)."""
    frame_s = capacity.PAPER_FRAME_S
    limits: dict[str, float] = {
        "UWB channel, max (1/τ_frame)": 1.0 / frame_s,
        "UWB channel, pure ALOHA (1/(2e τ))": capacity.ALOHA_EFFICIENCY / frame_s,
        "CAN FD 1/5 Mbit/s (1 ARRIVAL_FD)": 1.0 / bustime.can_fd_frame_s(64, 1e6, 5e6),
        f"CAN classic 1 Mbit/s ({1 + math.ceil((receivers - 1) / 3)} frames)": 1.0
        / ((1 + math.ceil((receivers - 1) / 3)) * bustime.can_classic_frame_s(8, 1e6)),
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
