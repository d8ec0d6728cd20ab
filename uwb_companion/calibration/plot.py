"""The residual plot of a calibration: per receiver, residual against direction (PNG).

Stage: output helper (writes one file; matplotlib with the Agg backend, imported lazily).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from uwb_companion.calibration.types import CalibrationResult
from uwb_companion.geometry import azimuth_elevation_rad

__all__ = ["plot_residuals"]


def plot_residuals(result: CalibrationResult, path: str | Path, *, title: str = "") -> Path:
    """Residuals before (grey) and after (colour: elevation) calibration against the azimuth
    of the emitter in body FRD, one panel per receiver; rejected receptions are marked ×."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    s = result.offsets_ticks.shape[0]
    used = result.used
    az, el = azimuth_elevation_rad(np.nan_to_num(result.directions_body[used]))
    az_deg, el_deg = np.degrees(az), np.degrees(el)
    before = result.residuals_before_ticks[used]
    after = result.residuals_after_ticks[used]
    weights = result.weights[used]
    fig, axes = plt.subplots(s, 1, figsize=(9, 1.9 * s + 0.8), sharex=True, squeeze=False)
    finite_after = after[np.isfinite(after)]
    lim = float(np.percentile(np.abs(finite_after), 99.5)) * 1.6 if finite_after.size else 10.0
    finite_before = before[np.isfinite(before)]
    if finite_before.size:
        lim = max(lim, float(np.percentile(np.abs(finite_before), 99)) * 1.1)
    lim = max(lim, 5.0)
    sc = None
    for j in range(s):
        ax = axes[j, 0]
        ok = np.isfinite(after[:, j])
        rej = ok & (weights[:, j] <= 0.01)
        kept = ok & ~rej
        ax.scatter(az_deg[ok], before[ok, j], s=2, c="0.75", label="before", rasterized=True)
        sc = ax.scatter(
            az_deg[kept],
            after[kept, j],
            s=2,
            c=el_deg[kept],
            cmap="viridis",
            vmin=-45,
            vmax=45,
            label="after",
            rasterized=True,
        )
        if np.any(rej):
            ax.scatter(
                az_deg[rej],
                np.clip(after[rej, j], -lim, lim),
                s=8,
                c="red",
                marker="x",
                label="rejected",
            )
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylim(-lim, lim)
        ax.set_ylabel(f"rx {j}\nticks")
        ax.text(
            0.01,
            0.95,
            f"offset {result.offsets_ticks[j]:+.1f} ± {result.offsets_std_ticks[j]:.1f}  RMS "
            f"{result.residual_before_per_receiver_ticks[j]:.1f} → "
            f"{result.residual_after_per_receiver_ticks[j]:.1f}",
            transform=ax.transAxes,
            va="top",
            fontsize=8,
        )
    axes[0, 0].legend(loc="upper right", fontsize=7, markerscale=3)
    axes[-1, 0].set_xlabel("emitter azimuth in body FRD (deg, 0 = forward, + = right)")
    axes[-1, 0].set_xlim(-180, 180)
    fig.suptitle(
        title or f"calibration residuals ({result.mode}); colour = elevation (deg); gauge rx 0 = 0",
        fontsize=10,
    )
    if sc is not None:
        fig.colorbar(sc, ax=axes[:, 0].tolist(), shrink=0.6, label="elevation (deg)")
    out = Path(path)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
