"""The campaign's figures: one PNG per paper figure (7-11) and ours (tracker, swarm size).

Stage: the campaign command's output (matplotlib, Agg backend, imported only here and only
when a campaign is plotted: the ``[analysis]`` extra). Every function reads the campaign's
tables and writes one file into the output folder, returning its name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from uwb_companion.sim.campaign import CampaignPlan, CampaignTables
from uwb_companion.sim.campaign.tables import select

__all__ = ["plot_all"]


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
            idx = select(t, config=arch.name, solver=solver)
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
            idx = select(t, config=arch.name, solver=solver)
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
    solvers = [s for s in ("nelder-mead", "default") if select(t, solver=s).size]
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
                idx = select(t, point=p, solver=solver, plane=plane)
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
        packets = sorted({int(p) for p in t["packets"][select(t, config=arch.name)]})
        for si, n_pk in enumerate(packets):
            idx = select(t, config=arch.name, packets=n_pk)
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
        idx = select(swarm, limit=name)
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
