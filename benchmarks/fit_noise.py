"""Fit the simulator's ``dw1000-measured`` noise preset from the UTIL static tests.

Reads the real DW1000 data where it lives (``../shared/data/util/util_static`` beside the
repository, or ``--data DIR``); nothing is copied into the repository. Prints the fitted
figures and the constants to paste into ``uwb_companion/sim/presets.py``.

The UTIL static tests are one-receiver TDoA (a tag hears two anchors): ``tdoa12 = |tag-an2| -
|tag-an1|``, in metres, integer DW1000 ticks. Our board is the dual (one emitter, receivers on
one clock); what carries over is the per-reception error statistics. A TDoA is the difference
of two receptions, so with independent receptions the per-reception figures are the TDoA ones
divided by √2 (scatter) or halved (tail fraction, shared by the two receptions).

Model fitted (per reception, ticks): ``e = N(0, σ²) + B(q)·Exp(mean τ)`` (LOS: a Gaussian core
and a late-detection tail), plus, on NLOS receptions, an excess delay ``Gamma(k, θ)`` and, with
probability ``p_gross``, a gross error ``U(0, max)``. The per-test median (the geometry and
orientation dependent bias) is removed before fitting the core and reported separately.

Tests used:
- LOS: angleT1, distT1, distT6, distT12 (clear line of sight between the tag and both anchors).
- NLOS: metal-anTag-data1, a metal plate between anchor 1 and the tag: the an1 reception is
  NLOS, so ``-(tdoa12 - true)`` is the NLOS excess delay plus LOS noise.
- metal-anAn-data1 (plate between the two anchors) only degrades the anchor-to-anchor clock
  link, which a wired shared clock does not have: reported, not fitted.

Run: ``.venv/bin/python benchmarks/fit_noise.py [--data DIR]``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy import optimize, stats

from uwb_companion.timebase import TICK_M

LOS_TESTS = ("angleT1", "distT1", "distT6", "distT12")
NLOS_TEST = "metal-anTag-data1"
ANAN_TEST = "metal-anAn-data1"
GROSS_MADS = 8.0  # an NLOS sample this many robust sigmas from the median is a gross error

DEFAULT_DATA = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "util"


def _pose(path: Path) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for line in path.read_text().splitlines():
        if line.strip():
            key, *vals = line.strip().split(",")
            out[key] = np.array([float(v) for v in vals])
    return out


def load_test(static_dir: Path, name: str) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """TDoA errors (ticks) of one static test, and its data columns (NaN where empty)."""
    data = np.genfromtxt(static_dir / f"{name}_data.csv", delimiter=",", names=True)
    pose = _pose(static_dir / f"{name}_pose.txt")
    a1, a2, tag = pose["an1_p"], pose["an2_p"], pose["tag_p"]
    true_m = float(np.linalg.norm(tag - a2) - np.linalg.norm(tag - a1))
    x = data["tdoa12"]
    x = x[np.isfinite(x)]
    err_ticks = (x - true_m) / TICK_M
    cols = {k: np.asarray(data[k], dtype=np.float64) for k in data.dtype.names or ()}
    return err_ticks, cols


def robust_sigma(x: np.ndarray) -> float:
    """1.4826 × the median absolute deviation."""
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def fit_los_mixture(r: np.ndarray) -> tuple[float, float, float]:
    """ML fit of ``(1-p)·N(0, s²) + p·EMG(s, tail mean t)`` on TDoA residuals ``r``.

    The tail is fitted on whichever side is heavier (the data's late receptions are those of
    the weaker link). Returns ``(s, p, t)`` in ticks (TDoA level).
    """
    side = -1.0 if stats.skew(r) < 0 else 1.0
    y = side * r

    def nll(theta: np.ndarray) -> float:
        s, logit_p, log_t = theta
        s = abs(s) + 1e-6
        p = 1.0 / (1.0 + math.exp(-logit_p))
        t = math.exp(log_t)
        core = stats.norm.pdf(y, scale=s)
        tail = stats.exponnorm.pdf(y, t / s, loc=0.0, scale=s)
        return -float(np.sum(np.log((1 - p) * core + p * tail + 1e-300)))

    s0 = robust_sigma(y)
    res = optimize.minimize(nll, np.array([s0, -3.0, math.log(2 * s0)]), method="Nelder-Mead")
    s, logit_p, log_t = res.x
    return abs(float(s)), float(1.0 / (1.0 + math.exp(-logit_p))), float(math.exp(log_t))


def _summary_table(path: Path) -> list[list[str]]:
    out = []
    for line in path.read_text().splitlines():
        parts = line.split()
        if len(parts) == 7 and (parts[0].startswith(("angleT", "distT"))):
            out.append(parts)
    return out


def _summary_names(path: Path) -> list[str]:
    return [p[0] for p in _summary_table(path)]


def _summary_rows(path: Path) -> list[tuple[float, float]]:
    """(bias cm, std cm) per test of the repository's SUMMARY.txt."""
    return [(float(p[3]), float(p[4])) for p in _summary_table(path)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA, help="the UTIL data folder")
    args = ap.parse_args(argv)
    static_dir = args.data / "util_static"
    if not static_dir.is_dir():
        print(f"fit_noise: no UTIL static data at {static_dir}", file=sys.stderr)
        return 2

    print(f"UTIL static tests from {static_dir} (1 tick = {TICK_M * 100:.4f} cm)")
    print(
        f"{'test':<20}{'n':>6}{'median':>9}{'robustσ':>9}{'std':>8}{'skew':>7}"
        f"{'>3σ':>7}{'pdif1':>7}{'pdif2':>7}   (TDoA ticks, power dif dB)"
    )
    residuals: list[np.ndarray] = []
    medians: list[float] = []
    pdif_los: list[np.ndarray] = []
    for name in (*LOS_TESTS, ANAN_TEST, NLOS_TEST):
        e, cols = load_test(static_dir, name)
        med = float(np.median(e))
        r = e - med
        s = robust_sigma(r)
        p1, p2 = cols["power_dif_an1"], cols["power_dif_an2"]
        print(
            f"{name:<20}{e.size:>6}{med:>9.1f}{s:>9.2f}{np.std(r):>8.1f}{stats.skew(r):>7.2f}"
            f"{np.mean(np.abs(r) > 3 * s):>7.3f}{np.nanmean(p1):>7.1f}{np.nanmean(p2):>7.1f}"
        )
        if name in LOS_TESTS:
            residuals.append(r)
            medians.append(med)
            pdif_los.extend([p1[np.isfinite(p1)], p2[np.isfinite(p2)]])

    r_los = np.concatenate(residuals)
    s_tdoa, p_tdoa, t_tail = fit_los_mixture(r_los)
    sigma_rx = s_tdoa / math.sqrt(2.0)
    tail_q = p_tdoa / 2.0
    bias_rms = float(np.sqrt(np.mean(np.square(medians))))
    print()
    print("LOS (pooled, per-test median removed):")
    print(
        f"  n = {r_los.size}, robust σ_TDoA = {robust_sigma(r_los):.2f} ticks, "
        f"std = {np.std(r_los):.2f}, P(|r| > 3 robust σ) = "
        f"{np.mean(np.abs(r_los) > 3 * robust_sigma(r_los)):.4f}"
    )
    print(
        f"  mixture fit (TDoA): core σ = {s_tdoa:.2f} ticks, tail fraction = {p_tdoa:.4f}, "
        f"tail mean = {t_tail:.1f} ticks"
    )
    print(
        f"  => per reception: σ = {sigma_rx:.2f} ticks ({sigma_rx * TICK_M * 100:.2f} cm), "
        f"late tail q = {tail_q:.4f} with mean {t_tail:.1f} ticks"
    )
    print(
        f"  per-test bias (median): {', '.join(f'{m:+.1f}' for m in medians)} ticks; "
        f"RMS {bias_rms:.1f} ticks => per reception {bias_rms / math.sqrt(2):.1f} ticks "
        f"({bias_rms / math.sqrt(2) * TICK_M * 100:.1f} cm)"
    )
    pd = np.concatenate(pdif_los)
    print(f"  RX - first-path power (LOS): mean {pd.mean():.1f} dB, std {pd.std():.1f} dB")

    e_nlos, cols = load_test(static_dir, NLOS_TEST)
    x = -e_nlos  # the an1 reception is late: tdoa12 = d2 - d1 comes out short
    s_x = robust_sigma(x)
    gross = np.abs(x - np.median(x)) > GROSS_MADS * s_x
    xc = x[~gross]
    mean_ex = float(np.mean(xc))
    var_ex = max(float(np.var(xc)) - s_tdoa**2, 1.0)  # remove the LOS TDoA core
    k = mean_ex**2 / var_ex
    theta = var_ex / mean_ex
    pd1 = cols["power_dif_an1"]
    pd1 = pd1[np.isfinite(pd1)]
    print()
    print(f"NLOS ({NLOS_TEST}, an1 blocked; excess = -(tdoa12 - true)):")
    print(
        f"  n = {x.size}, median = {np.median(x):.1f} ticks ({np.median(x) * TICK_M * 100:.1f}"
        f" cm), robust σ = {s_x:.2f}, 5/95 % = {np.percentile(xc, 5):.1f}/"
        f"{np.percentile(xc, 95):.1f} ticks"
    )
    print(
        f"  gross errors (> {GROSS_MADS:g} robust σ): fraction {gross.mean():.4f}, "
        f"up to {x[gross].max() if gross.any() else 0.0:.0f} ticks"
    )
    print(
        f"  excess delay Gamma by moments (LOS core removed): mean {mean_ex:.1f} ticks, "
        f"std {math.sqrt(var_ex):.1f}, shape k = {k:.2f}, scale θ = {theta:.2f} ticks"
    )
    print(
        f"  fraction of receptions on the blocked link showing NLOS excess (> 3 LOS σ_TDoA): "
        f"{np.mean(x > 3 * s_tdoa):.3f}"
    )
    print(f"  RX - first-path power (NLOS link): mean {pd1.mean():.1f} dB, std {pd1.std():.1f} dB")

    summary = static_dir / "SUMMARY.txt"
    if summary.is_file():
        rows = _summary_rows(summary)
        if rows:
            bias = np.array([r[0] for r in rows])
            std = np.array([r[1] for r in rows])
            heavy = [n for n, (_, sd) in zip(_summary_names(summary), rows, strict=True) if sd > 15]
            print()
            print(f"SUMMARY.txt ({len(rows)} LOS tests, of which only 4 have CSVs here):")
            print(
                f"  per-test bias RMS {np.sqrt(np.mean(bias**2)):.1f} cm "
                f"({np.sqrt(np.mean(bias**2)) / TICK_M / 100:.1f} ticks TDoA, "
                f"{np.sqrt(np.mean(bias**2)) / TICK_M / 100 / math.sqrt(2):.1f} per reception)"
            )
            print(
                f"  per-test std: median {np.median(std):.1f} cm; tests with std > 15 cm "
                f"(gross outliers the 4 CSVs do not show): {', '.join(heavy) or 'none'}"
            )

    print()
    print("# constants for uwb_companion/sim/presets.py")
    print(f"SIGMA_TICKS = {sigma_rx:.2f}")
    print(f"TAIL_FRACTION = {tail_q:.4f}")
    print(f"TAIL_MEAN_TICKS = {t_tail:.1f}")
    print(f"LINK_BIAS_TICKS = {bias_rms / math.sqrt(2):.1f}")
    print(f"NLOS_SHAPE = {k:.2f}")
    print(f"NLOS_SCALE_TICKS = {theta:.2f}")
    print(f"NLOS_GROSS_FRACTION = {gross.mean():.4f}")
    print(f"NLOS_GROSS_MAX_TICKS = {x[gross].max() if gross.any() else 0.0:.0f}")
    print(f"FP_DIFF_LOS_DB = ({pd.mean():.1f}, {pd.std():.1f})")
    print(f"FP_DIFF_NLOS_DB = ({pd1.mean():.1f}, {pd1.std():.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
