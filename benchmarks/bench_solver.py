"""Solver benchmark: accuracy against the Cramér-Rao bound, covariance checks, UTIL flights,
convergence, speed.

Run: ``.venv/bin/python benchmarks/bench_solver.py`` (``--quick`` for a short run; ``--old
/tmp/base-clone`` also measures the speed of the solver in that tree, in the same run).

- Accuracy: RMS direction error of the default method against the bound of a genie that
  knows the range (``uwb_companion.solver.bounds``), in range bands: inside the receivers'
  sphere (0.1 R-R), the near field (R-1 m), 1-3 m and 3-10 m, for the paper's
  configurations aXsYSZ (timestamp error uniform integer in ±X ticks on top of whole-tick
  quantisation, Y receivers, receivers at Z cm from the centre: the paper's table gives
  wingspan 50 cm for S25) and Gaussian noise of 3 and 10 ticks with 6 and 8 receivers.
  Target: ratio ≤ 1.2 in every band (issue 15). Emitters are uniform in direction and in
  range from 1.2 R to 10 m, plus a quarter as many from 0.1 R to 1.2 R. The bound uses the
  noise's σ (Gaussian-equivalent for the uniform cases).
- Covariance: on every configuration above and 4-8 receivers with and without 10 % missing
  receptions (Gaussian 2 ticks, 0.05-10 m): the rows whose covariance is not finite,
  symmetric PSD, whose ``angle_std_rad`` is not > 0 and the angular block's largest axis, or
  whose range std exceeds ``max_range_m / 2`` (target: none), and the tangent-plane NEES
  (target: mean 2 ± 0.3, ≤ 0.2 % of rows beyond 13.8, the χ²₂ 99.9 % quantile); with missing
  receptions also by the number of receivers that heard the packet (where the tail is).
  ``--only tails``: the Gaussian 2-tick rows on 4 × 40,000 packets (seeds 100-103, whatever
  ``--seed``), with the share of rows whose range is valid, by band (what a tight range
  costs); with ``--old`` the same for that tree.
- ``--only four-sweep`` (no target): the accuracy bands on the rows heard by exactly four for
  lone tetrahedra from low to high (radius / timing noise)² and five receivers with 10 %
  missing (its own seed): where the four-receiver root rule's threshold trades the near band
  against the far ones (docs/solver.md).
- ``--only miss-split`` (no target; slow: scan-lm on ~150 rows a class): the accuracy
  section's bands with 10 % missing, split by what heard the row (every receiver, one
  missed, four in one plane, four otherwise), the default beside the scan-lm oracle on the
  same rows: which part of a band's miss is the bound's and which the solver's.
- ``--only speed-ab --old TREE``: this tree's kernel and TREE's in one process, alternating on
  the same batches: their speed ratio (the rates of two processes on a shared machine differ
  by ±15 % from one run to the next).
- UTIL: the TDoA2 flights of ``../shared/data/util`` as a fixed-anchor user would solve them
  (``benchmarks/util_data.py``; skipped with the reason where absent): median / p90 3-D error
  on the all-8-anchor and the ≥ 5-anchor sets for default, nelder-mead, toa and scan-lm
  (targets: all-8 median ≤ 0.23 m const3, ≤ 0.34 m 0425).
- Convergence: the share of packets heard by ≥ 4 receivers with a finite direction (target
  100 %), including a case with 10 % missing receivers.
- Speed on one core (BLAS/OpenMP threads forced to 1 before numpy loads): batched solves/s at
  N = 20,000 (target ≥ 400,000), one-packet p50/p99 latency (target p99 ≤ 100 µs), and the
  Nelder-Mead baseline on a sample, as a speed ratio; and the CPU cost of one call by batch
  size N = 1 … 20,000 (targets: N = 1 ≤ 30 µs, N = 32 ≤ 300 µs, N = 256 ≤ 1.5 ms per call;
  the daemon solves ~20-40 packets every ~4 ms). The compiled kernel is loaded by
  ``warm_up()`` first, so no figure includes the compiler.
  Rates and latencies are measured in
  process CPU time (the wall rate is printed too): the development machine is shared by
  several jobs, and wall time there measures the neighbours.
- Inverse range (``--only inverse-range``; no target): ``inverse_range_per_m − 1/r`` and its
  z-score by direction sector, 3-10 m, Gaussian 2 ticks and DW1000 measured, default and the
  scan-lm oracle, and at fixed directions against Box's second-order bias (docs/solver.md).
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402 - the thread variables must be set before numpy loads
import math  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from collections.abc import Callable  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Final  # noqa: E402

import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402

_REPO = Path(__file__).resolve().parent.parent
# --repo PATH: solve with the package of another tree (the old code, for the speed section)
if "--repo" in sys.argv:
    sys.path.insert(0, sys.argv[sys.argv.index("--repo") + 1])
sys.path.insert(1 if "--repo" in sys.argv else 0, str(_REPO))

from tests.solver.simdata import Packets, simulate  # noqa: E402
from uwb_companion.geometry import thomson_layout_m  # noqa: E402
from uwb_companion.model import BoolArray, Float64Array, Solutions  # noqa: E402
from uwb_companion.solver import solve, warm_up  # noqa: E402
from uwb_companion.solver.bounds import (  # noqa: E402
    QUANTISATION_SIGMA_TICKS,
    angle_error_rad,
    direction_crlb_known_range_rad2,
    direction_fim_known_range,
    direction_genie_nees,
    direction_nees,
    position_crlb_m2,
    uniform_sigma_ticks,
)
from uwb_companion.timebase import TICK_M, TICK_S  # noqa: E402

# (lo, hi, target ratio); lo/hi < 0: units of the array radius R (inside: 0.1 R - R)
BANDS = ((-0.1, -1.0, 1.2), (-1.0, 1.0, 1.2), (1.0, 3.0, 1.2), (3.0, 10.0, 1.2))


def _band_m(case: Case, v: float) -> float:
    return -v * case.radius_m if v < 0 else v


def _band_name(lo: float, hi: float) -> str:
    if hi < 0:
        return "in " + f"{-lo:g}-{-hi:g}R"
    if lo < 0:
        return "R-" + f"{hi:g} m"
    return f"{lo:g}-{hi:g} m"


@dataclass(frozen=True, slots=True)
class Case:
    name: str
    receivers: int
    radius_m: float
    noise: str  # "uniform" (±a integer ticks + quantisation) or "gaussian"
    ticks: float

    @property
    def sigma_ticks(self) -> float:
        if self.noise == "uniform":
            a = round(self.ticks)
            return math.sqrt(uniform_sigma_ticks(a) ** 2 + QUANTISATION_SIGMA_TICKS**2)
        return self.ticks


CASES = (
    Case("a0s5S25", 5, 0.25, "uniform", 0),
    Case("a4s4S25", 4, 0.25, "uniform", 4),
    Case("a2s6S25", 6, 0.25, "uniform", 2),
    Case("a5s5S40", 5, 0.40, "uniform", 5),
    Case("gauss3 s6", 6, 0.25, "gaussian", 3.0),
    Case("gauss10 s6", 6, 0.25, "gaussian", 10.0),
    Case("gauss3 s8", 8, 0.25, "gaussian", 3.0),
    Case("gauss10 s8", 8, 0.25, "gaussian", 10.0),
)
# the default configuration (config/default.toml: 5 receivers at 0.25 m, sigma_ticks 10), in
# the accuracy section's run with missing receptions (a third of its rows are heard by four)
DEFAULT_CASE: Final = Case("gauss10 s5", 5, 0.25, "gaussian", 10.0)


def _packets(
    case: Case, n: int, rng: np.random.Generator, miss: float = 0.0, inner: float = 0.0
) -> tuple[Float64Array, Packets]:
    """``n`` packets from 1.2 R to 10 m, and ``inner × n`` more from 0.1 R to 1.2 R."""
    rec = thomson_layout_m(case.receivers, case.radius_m)
    parts = [
        simulate(
            rng,
            rec,
            k,
            range_m=span,
            noise=case.noise,
            noise_ticks=case.ticks,
            quantise=case.noise == "uniform",
            miss_probability=miss,
        )
        for k, span in (
            (n, (1.2 * case.radius_m, 10.0)),
            (int(inner * n), (0.1 * case.radius_m, 1.2 * case.radius_m)),
        )
        if k > 0
    ]
    p = Packets(
        emitters_m=np.concatenate([q.emitters_m for q in parts]),
        arrivals_s=np.concatenate([q.arrivals_s for q in parts]),
        directions=np.concatenate([q.directions for q in parts]),
        ranges_m=np.concatenate([q.ranges_m for q in parts]),
    )
    return rec, p


def _heard_coplanar(receivers_m: Float64Array, heard: npt.NDArray[np.bool_]) -> BoolArray:
    """Rows heard by four or more receivers that lie in one plane: the smallest axis of
    their centred spread below 1e-6 of the largest (the kernel's ``COPLANAR_REL``)."""
    out = np.zeros(heard.shape[0], dtype=bool)
    for pattern in np.unique(heard, axis=0):
        if pattern.sum() < 4:
            continue
        q = receivers_m[pattern] - receivers_m[pattern].mean(axis=0)
        ev = np.linalg.eigvalsh(q.T @ q)
        if ev[0] < 1e-6 * ev[-1]:
            out[(heard == pattern).all(axis=1)] = True
    return out


def accuracy(
    n: int, rng: np.random.Generator, miss: float = 0.0, names: tuple[str, ...] = ()
) -> list[str]:
    """RMS direction error / the genie bound by band (``names``: only those cases; ``miss``:
    that share of receptions missing, the bound then of the receivers that heard each row,
    and each band also on the rows heard by exactly four, where the four-receiver rule
    applies). ``±``: the ratio's standard error (delta method on the mean squared error).

    Beside the ratio (no target of their own; docs/solver.md, "The seventh session"):
    ``med``, the median ratio ``sqrt(median(eᵀFe) / (2 ln 2))`` (``F`` the genie's 2×2
    information: 1 for an efficient estimator, whatever the bound's conditioning), and
    ``no-copl``, the ratio over the rows not heard by four receivers in one plane (their
    bound is near-singular and ignores the mirror ambiguity: a few of them dominate the
    band's mean bound and squared error alike); ``copl`` their count."""
    misses: list[str] = []
    label = f", {100 * miss:.0f} % of receptions missing" if miss else ""
    print(f"\n## Direction accuracy vs the genie (known-range) Cramér-Rao bound{label}")
    print(
        f"{'config':<11} {'band':>11} {'N':>6} {'RMS deg':>8} {'CRLB deg':>8} {'ratio':>6}"
        f" {'+-':>5} {'target':>6} {'NEES':>5} {'range ok %':>10} {'vs full CRLB':>12}"
        f" {'med':>5} {'no-copl':>7} {'copl':>5}"
    )
    for case in CASES + ((DEFAULT_CASE,) if miss else ()):
        if names and case.name not in names:
            continue
        rec, p = _packets(case, n, rng, miss=miss, inner=0.25)
        sigma_s = case.sigma_ticks * TICK_S
        sol = solve(p.arrivals_s, rec, sigma_s=sigma_s)
        heard_mask = np.isfinite(p.arrivals_s)
        heard = heard_mask.sum(axis=1)
        keep = heard >= 4  # fewer: not ok, and no bound
        err = angle_error_rad(sol.direction, p.directions)
        bound = np.full(err.shape, np.nan)
        bound_full = np.full(err.shape, np.nan)
        bound[keep] = direction_crlb_known_range_rad2(
            p.emitters_m[keep], rec, sigma_s, heard_mask[keep]
        )
        # the bound without the genie (range unknown too): the tangential part of the
        # position bound, over r²; an unbiased estimator cannot beat it
        full = position_crlb_m2(p.emitters_m[keep], rec, sigma_s, heard_mask[keep])
        u = p.directions[keep]
        proj = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
        bound_full[keep] = np.trace(proj @ full @ proj, axis1=1, axis2=2) / p.ranges_m[keep] ** 2
        nees = direction_nees(sol, p.directions)
        genie = np.full(err.shape, np.nan)
        genie[keep] = direction_genie_nees(
            sol.direction[keep], p.emitters_m[keep], rec, sigma_s, heard_mask[keep]
        )
        coplanar = _heard_coplanar(rec, heard_mask) & keep
        subsets = [("", keep)]
        if miss and case.receivers > 4:
            subsets.append(("  heard by 4", heard == 4))
        for lo_b, hi_b, target in BANDS:
            lo, hi = _band_m(case, lo_b), _band_m(case, hi_b)
            for sub_name, sub in subsets:
                sel = sub & (p.ranges_m >= lo) & (p.ranges_m < hi)
                if not sel.any():
                    continue
                e2 = err[sel] ** 2
                rms = math.sqrt(float(np.mean(e2)))
                crlb = math.sqrt(float(np.mean(bound[sel])))
                ratio = rms / crlb
                # se(√m) = se(m) / (2√m), se(m) = std(e²)/√N; the bound's mean is exact
                se = float(np.std(e2)) / math.sqrt(e2.size) / (2.0 * rms) / crlb
                ratio_full = rms / math.sqrt(float(np.mean(bound_full[sel])))
                med = math.sqrt(float(np.median(genie[sel])) / (2.0 * math.log(2.0)))
                nc = sel & ~coplanar
                ratio_nc = (
                    math.sqrt(float(np.mean(err[nc] ** 2)) / float(np.mean(bound[nc])))
                    if nc.any()
                    else math.nan
                )
                flag = "" if (ratio <= target or sub_name) else "  MISS"
                if flag:
                    why = (
                        f"; {ratio_full:.2f}x the bound without the genie, which no unbiased"
                        " estimator beats: range and direction are coupled in this geometry"
                        if 0.5 <= ratio_full <= 1.05
                        else (
                            f"; {ratio_full:.2f}x the bound without the genie (range"
                            " unobservable: that bound says nothing here)"
                            if ratio_full < 0.5
                            else ""
                        )
                    )
                    misses.append(
                        f"{case.name}{label} {_band_name(lo_b, hi_b)}: ratio {ratio:.3f}"
                        f" > {target}{why}"
                    )
                print(
                    f"{case.name:<11} {_band_name(lo_b, hi_b):>11} {int(sel.sum()):>6}"
                    f" {math.degrees(rms):>8.3f} {math.degrees(crlb):>8.3f} {ratio:>6.3f}"
                    f" {se:>5.3f} {target:>6.1f} {float(np.mean(nees[sel])):>5.2f}"
                    f" {100 * float(np.mean(sol.range_valid[sel])):>10.1f}"
                    f" {ratio_full:>12.2f} {med:>5.2f} {ratio_nc:>7.3f}"
                    f" {int(np.sum(sel & coplanar)):>5}{flag}{sub_name}"
                )
    return misses


def _broken_rows(sol: Solutions, max_range_m: float) -> dict[str, int]:
    """Rows (``ok`` ones) whose covariance fails a check, by check."""
    ok = sol.ok
    cov = sol.covariance_m2[ok]
    u = sol.direction[ok]
    r = sol.range_m[ok]
    finite: npt.NDArray[np.bool_] = np.asarray(np.isfinite(cov).all(axis=(1, 2)), dtype=bool)
    safe = np.where(finite[:, None, None], cov, 0.0)
    symmetric = np.all(cov == np.swapaxes(cov, 1, 2), axis=(1, 2))
    eig = np.linalg.eigvalsh(safe)
    psd = eig[:, 0] >= -1e-9 * np.abs(eig[:, -1])
    proj = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
    block = proj @ safe @ proj / (r * r)[:, None, None]
    largest = np.sqrt(np.maximum(np.linalg.eigvalsh(block)[:, -1], 0.0))
    a = sol.angle_std_rad[ok]
    agrees = (a > 0.0) & (np.abs(largest - a) <= 1e-6 * a + 1e-12)
    bounded = sol.range_std_m[ok] <= 0.5 * max_range_m * (1.0 + 1e-9)
    return {
        "not finite": int((~finite).sum()),
        "not symmetric": int((~symmetric).sum()),
        "not PSD": int((~psd).sum()),
        "angle_std": int((~agrees).sum()),
        "range_std > R/2": int((~bounded).sum()),
    }


def covariance(n: int, rng: np.random.Generator) -> list[str]:
    """Broken rows and the tangent-plane NEES (see the module docstring)."""
    misses: list[str] = []
    print("\n## Covariance: broken rows (finite, symmetric PSD, angle_std = largest axis > 0,")
    print("##   range std <= max_range_m / 2) and the tangent-plane NEES (chi2, 2 dof)")
    print(
        f"{'configuration':<26} {'ok rows':>7} {'broken':>6} {'NEES mean':>9} {'> 13.8':>7}"
        "  targets: 0 broken; NEES 2 +- 0.3, <= 0.2 % > 13.8"
    )
    max_range_m = 50.0
    configs: list[tuple[Case, float, tuple[float, float] | None]] = [(c, 0.0, None) for c in CASES]
    configs += [
        (Case(f"gauss2 s{s}", s, 0.25, "gaussian", 2.0), miss, (0.05, 10.0))
        for s in (4, 5, 6, 8)
        for miss in (0.0, 0.1)
    ]
    for case, miss, span in configs:
        if span is None:
            rec, p = _packets(case, n, rng, inner=0.25)
            nees_checked = False
        else:
            rec = thomson_layout_m(case.receivers, case.radius_m)
            p = simulate(rng, rec, n, range_m=span, noise_ticks=case.ticks, miss_probability=miss)
            nees_checked = True
        sol = solve(p.arrivals_s, rec, sigma_s=case.sigma_ticks * TICK_S, max_range_m=max_range_m)
        broken = _broken_rows(sol, max_range_m)
        n_broken = sum(broken.values())
        nees = direction_nees(sol, p.directions)[sol.ok]
        mean = float(np.mean(nees))
        tail = 100.0 * float(np.mean(nees > 13.8))
        name = case.name + (f" {100 * miss:.0f}% missing" if miss else "")
        flags = []
        if n_broken:
            flags.append("broken: " + ", ".join(f"{k} {v}" for k, v in broken.items() if v))
        if nees_checked and not (1.7 <= mean <= 2.3):
            flags.append(f"NEES mean {mean:.2f}")
        if nees_checked and tail > 0.2:
            flags.append(f"{tail:.3f} % > 13.8")
        misses += [f"{name}: {f}" for f in flags]
        print(
            f"{name:<26} {int(sol.ok.sum()):>7} {n_broken:>6} {mean:>9.2f} {tail:>6.3f}%"
            + ("" if nees_checked else "  (NEES: accuracy sample, not a target row)")
            + ("  MISS" if flags else "")
        )
        if miss:
            # where the tail is: by the receivers that heard the packet (no target per line)
            heard = np.isfinite(p.arrivals_s).sum(axis=1)[sol.ok]
            for h in range(4, case.receivers + 1):
                sel = heard == h
                if sel.any():
                    print(
                        f"{'  heard by ' + str(h):<26} {int(sel.sum()):>7} {'':>6}"
                        f" {float(np.mean(nees[sel])):>9.2f}"
                        f" {100.0 * float(np.mean(nees[sel] > 13.8)):>6.3f}%"
                    )
    return misses


TAIL_SEEDS: Final = (100, 101, 102, 103)
TAIL_BANDS_M: Final = ((0.05, 0.3), (0.3, 1.0), (1.0, 3.0), (3.0, 10.0))


def tails(n: int) -> list[str]:
    """The covariance section's Gaussian 2-tick rows on a larger sample (``n`` packets for
    each of TAIL_SEEDS, their own generators: the same packets whatever the solver or the
    other parts): the NEES mean and the tail beyond 13.8 (target ≤ 0.2 %), and by range band
    the share of rows with ``range_valid`` (what a tight range costs: no target) and of
    valid rows below half the true range."""
    misses: list[str] = []
    print(f"\n## NEES tails, Gaussian 2 ticks, 0.05-10 m, {len(TAIL_SEEDS)} x {n} packets")
    bands = " ".join(f"{f'{lo:g}-{hi:g} m':>9}" for lo, hi in TAIL_BANDS_M)
    print(f"{'configuration':<22} {'rows':>7} {'NEES':>5} {'> 13.8':>13}   valid %: {bands}")
    for s in (4, 5, 6, 8):
        for miss in (0.0, 0.1):
            rec = thomson_layout_m(s, 0.25)
            rows = over = 0
            nees_sum = 0.0
            valid = np.zeros((3, len(TAIL_BANDS_M)))  # rows, valid, valid below half
            for seed in TAIL_SEEDS:
                p = simulate(
                    np.random.default_rng(seed),
                    rec,
                    n,
                    range_m=(0.05, 10.0),
                    noise_ticks=2.0,
                    miss_probability=miss,
                )
                sol = solve(p.arrivals_s, rec, sigma_s=2.0 * TICK_S, max_range_m=50.0)
                nees = direction_nees(sol, p.directions)[sol.ok]
                rows += int(sol.ok.sum())
                over += int((nees > 13.8).sum())
                nees_sum += float(nees.sum())
                for k, (lo, hi) in enumerate(TAIL_BANDS_M):
                    sel = sol.ok & (p.ranges_m >= lo) & (p.ranges_m < hi)
                    good = sel & sol.range_valid
                    valid[0, k] += sel.sum()
                    valid[1, k] += good.sum()
                    valid[2, k] += (good & (sol.range_m < 0.5 * p.ranges_m)).sum()
            name = f"gauss2 s{s}" + (f" {100 * miss:.0f}% missing" if miss else "")
            tail = 100.0 * over / rows
            share = " ".join(
                f"{100 * v / t:>9.1f}" for v, t in zip(valid[1], valid[0], strict=True)
            )
            half = " ".join(f"{100 * v / t:>9.2f}" for v, t in zip(valid[2], valid[0], strict=True))
            flag = "  MISS" if tail > 0.2 else ""
            print(
                f"{name:<22} {rows:>7} {nees_sum / rows:>5.2f} {over:>5} {tail:>6.3f}%"
                f"   valid %: {share}{flag}"
            )
            print(f"{'':<22} {'':>7} {'':>5} {'':>13}   < r/2 %: {half}")
            if flag:
                misses.append(f"{name}: {tail:.3f} % > 13.8 ({len(TAIL_SEEDS)} x {n} packets)")
    return misses


# the four-receiver root rule across geometries and noise (no target; docs/solver.md): lone
# tetrahedra from low to high aperture / noise, and five receivers with 10 % missing
FOUR_SWEEP: Final = (
    (Case("gauss6 s4", 4, 0.25, "gaussian", 6.0), 0.0),
    (Case("a4s4S25", 4, 0.25, "uniform", 4), 0.0),
    (Case("gauss2 s4", 4, 0.25, "gaussian", 2.0), 0.0),
    (Case("a5s4S40", 4, 0.40, "uniform", 5), 0.0),
    (Case("a2s4S25", 4, 0.25, "uniform", 2), 0.0),
    (DEFAULT_CASE, 0.1),
    (Case("a8s5S40", 5, 0.40, "uniform", 8), 0.1),
    (Case("a5s5S40", 5, 0.40, "uniform", 5), 0.1),
)
FOUR_SWEEP_SEED: Final = 15


def miss_split(n: int, seed: int, k_lm: int, names: tuple[str, ...]) -> list[str]:
    """The accuracy section's bands with missing receptions (the same packets as
    ``--only accuracy --accuracy-miss 0.1`` with this seed: the full run's packets are drawn
    first), split by what heard each row: every receiver, one missed, four in one plane, four
    otherwise, other counts. Per class: its share of the band's squared error, the ratio and
    the median ratio; then on up to ``k_lm`` of its rows (a seeded sample) the default and
    the ``scan-lm`` oracle side by side: ratio, median ratio, rows beyond 3 × the bound's
    std, rows where one is beyond 3 and the other within 2 (docs/solver.md, "The seventh
    session"). No target."""
    rng = np.random.default_rng(seed)
    for case in CASES:
        _packets(case, n, rng, miss=0.0, inner=0.25)
    print(f"\n## Missing receptions (10 %) by what heard the row; default vs scan-lm on {k_lm}")
    print(
        f"{'config':<11} {'band':>11} {'class':>9} {'N':>6} {'e2 %':>5} {'ratio':>6} {'med':>5}"
        f" {'cond':>5} {'>100':>5} |"
        f" {'k':>4} {'def':>6} {'lm':>6} {'def med':>7} {'lm med':>6} {'def>3':>5}"
        f" {'lm>3':>5} {'def worse':>9} {'lm worse':>8}"
    )
    ln4 = 2.0 * math.log(2.0)
    for ci, case in enumerate((*CASES, DEFAULT_CASE)):
        rec, p = _packets(case, n, rng, miss=0.1, inner=0.25)
        if (names and case.name not in names) or case.receivers == 4:
            continue
        sigma_s = case.sigma_ticks * TICK_S
        sol = solve(p.arrivals_s, rec, sigma_s=sigma_s)
        hm = np.isfinite(p.arrivals_s)
        heard = hm.sum(axis=1)
        keep = heard >= 4
        err = angle_error_rad(sol.direction, p.directions)
        bound = np.full(err.shape, np.nan)
        genie = np.full(err.shape, np.nan)
        bound[keep] = direction_crlb_known_range_rad2(p.emitters_m[keep], rec, sigma_s, hm[keep])
        genie[keep] = direction_genie_nees(
            sol.direction[keep], p.emitters_m[keep], rec, sigma_s, hm[keep]
        )
        copl = _heard_coplanar(rec, hm) & keep
        # the bound's conditioning: the genie information's eigenvalue ratio
        cond = np.full(err.shape, np.nan)
        ev = np.linalg.eigvalsh(
            direction_fim_known_range(p.emitters_m[keep], rec, sigma_s, hm[keep])
        )
        cond[keep] = ev[:, 1] / np.maximum(ev[:, 0], 1e-300)
        s = case.receivers
        classes = [("all", heard == s)] + [(f"{h}", heard == h) for h in range(s - 1, 4, -1)]
        classes += [("4", (heard == 4) & ~copl), ("4 plane", copl)]
        for bi, (lo_b, hi_b, _target) in enumerate(BANDS):
            lo, hi = _band_m(case, lo_b), _band_m(case, hi_b)
            band = keep & (p.ranges_m >= lo) & (p.ranges_m < hi)
            total = float(np.sum(err[band] ** 2))
            for ki, (cname, cmask) in enumerate(classes):
                sel = band & cmask
                if not sel.any():
                    continue
                e2 = err[sel] ** 2
                line = (
                    f"{case.name:<11} {_band_name(lo_b, hi_b):>11} {cname:>9} {int(sel.sum()):>6}"
                    f" {100 * float(e2.sum()) / total:>5.1f}"
                    f" {math.sqrt(float(e2.mean()) / float(np.mean(bound[sel]))):>6.2f}"
                    f" {math.sqrt(float(np.median(genie[sel])) / ln4):>5.2f}"
                    f" {float(np.median(cond[sel])):>5.1f}"
                    f" {100 * float(np.mean(cond[sel] > 100)):>4.0f}% |"
                )
                if cname != "all" and k_lm > 0:
                    idx = np.nonzero(sel)[0]
                    if idx.size > k_lm:
                        # a sample of its own per (case, band, class): independent of the others
                        pick = np.random.default_rng([7, ci, bi, ki])
                        idx = np.sort(pick.choice(idx, k_lm, replace=False))
                    lm = solve(p.arrivals_s[idx], rec, sigma_s=sigma_s, method="scan-lm")
                    el = angle_error_rad(lm.direction, p.directions[idx])
                    gl = direction_genie_nees(
                        lm.direction, p.emitters_m[idx], rec, sigma_s, hm[idx]
                    )
                    ed, bb = err[idx], bound[idx]
                    sb = np.sqrt(bb)
                    mb = float(bb.mean())
                    line += (
                        f" {idx.size:>4} {math.sqrt(float(np.mean(ed**2)) / mb):>6.2f}"
                        f" {math.sqrt(float(np.mean(el**2)) / mb):>6.2f}"
                        f" {math.sqrt(float(np.median(genie[idx])) / ln4):>7.2f}"
                        f" {math.sqrt(float(np.median(gl)) / ln4):>6.2f}"
                        f" {int(np.sum(ed > 3 * sb)):>5} {int(np.sum(el > 3 * sb)):>5}"
                        f" {int(np.sum((ed > 3 * sb) & (el < 2 * sb))):>9}"
                        f" {int(np.sum((el > 3 * sb) & (ed < 2 * sb))):>8}"
                    )
                print(line, flush=True)
    return []


def four_sweep(n: int) -> list[str]:
    """RMS direction error / the genie bound by band on the rows heard by exactly four (the
    four-receiver rule's rows), for FOUR_SWEEP (its own generator, seed FOUR_SWEEP_SEED:
    the same packets whatever the solver or ``--seed``). ``(R/σ)²``: the array's radius over
    the timing noise (metres), squared: the scale of the plane wave's χ² against an emitter on
    the receivers' sphere."""
    rng = np.random.default_rng(FOUR_SWEEP_SEED)
    print(f"\n## The four-receiver rule across geometries: rows heard by 4, {n} packets a case")
    print(
        f"{'config':<11} {'miss':>4} {'(R/s)^2':>7} {'rows':>6}"
        + "".join(f" {_band_name(lo, hi):>15}" for lo, hi, _ in BANDS)
    )
    for case, miss in FOUR_SWEEP:
        rec, p = _packets(case, n, rng, miss=miss, inner=0.25)
        sigma_s = case.sigma_ticks * TICK_S
        sol = solve(p.arrivals_s, rec, sigma_s=sigma_s)
        heard_mask = np.isfinite(p.arrivals_s)
        four = heard_mask.sum(axis=1) == 4
        err = angle_error_rad(sol.direction, p.directions)
        bound = np.full(err.shape, np.nan)
        bound[four] = direction_crlb_known_range_rad2(
            p.emitters_m[four], rec, sigma_s, heard_mask[four]
        )
        cells = []
        for lo_b, hi_b, _ in BANDS:
            lo, hi = _band_m(case, lo_b), _band_m(case, hi_b)
            sel = four & (p.ranges_m >= lo) & (p.ranges_m < hi)
            e2 = err[sel] ** 2
            rms = math.sqrt(float(np.mean(e2)))
            crlb = math.sqrt(float(np.mean(bound[sel])))
            se = float(np.std(e2)) / math.sqrt(e2.size) / (2.0 * rms) / crlb
            cells.append(f" {rms / crlb:>8.3f} +-{se:.3f}")
        aperture = (case.radius_m / (case.sigma_ticks * TICK_M)) ** 2
        print(
            f"{case.name:<11} {miss:>4.2f} {aperture:>7.0f} {int(four.sum()):>6}" + "".join(cells)
        )
    return []


def util_flights(stride: int) -> list[str]:
    """The UTIL TDoA2 flights (benchmarks/util_data.py), as a fixed-anchor user would."""
    from benchmarks import util_data  # only this section needs it

    misses: list[str] = []
    print("\n## UTIL TDoA2 flights (anchors fixed around a room; sets chained as issue 15 says)")
    reason = util_data.absent_reason()
    if reason is not None:
        print(reason)
        return misses
    print(
        f"{'flight':<16} {'method':<12} {'n8':>5} {'med8 m':>7} {'p90_8 m':>7} {'n>=5':>5}"
        f" {'med5 m':>7} {'p90_5 m':>7} {'ok %':>6} {'us/set':>7}"
    )
    methods = ("default", "scan-lm", "nelder-mead", "toa")
    fns = util_data.solvers(methods)
    for flight in util_data.FLIGHTS:
        sets = util_data.load_flight(flight.name)
        for name, fn in fns.items():
            # the slow methods on every STRIDE-th set
            step = 1 if name in ("default", "toa") else stride
            sub = sets.take(np.arange(0, len(sets), step, dtype=np.int64))
            r = util_data.evaluate(fn, sub)
            flag = ""
            if name == "default" and not r["median_all8_m"] <= flight.target_median_all8_m:
                flag = "  MISS"
                misses.append(
                    f"UTIL {flight.name}: all-8 median {r['median_all8_m']:.3f} m"
                    f" > {flight.target_median_all8_m} m"
                )
            print(
                f"{flight.name:<16} {name + ('' if step == 1 else f'/{step}'):<12}"
                f" {r['n_all8']:>5.0f} {r['median_all8_m']:>7.3f} {r['p90_all8_m']:>7.3f}"
                f" {r['n_ge5']:>5.0f} {r['median_ge5_m']:>7.3f} {r['p90_ge5_m']:>7.3f}"
                f" {100 * r['ok_fraction']:>6.1f} {r['us_per_set']:>7.0f}{flag}"
            )
        print(f"{'':<16} target: default all-8 median <= {flight.target_median_all8_m} m")
    print("(toa takes times of flight: on TDoA sets it is no estimator, shown as the issue asks)")
    return misses


def convergence(n: int, rng: np.random.Generator) -> list[str]:
    misses: list[str] = []
    print("\n## Convergence: finite direction for every packet heard by >= 4 receivers")
    extra = (
        (Case("gauss5 s8 10% missing", 8, 0.25, "gaussian", 5.0), 0.10),
        (Case("gauss5 s6 10% missing", 6, 0.25, "gaussian", 5.0), 0.10),
    )
    for case, miss in [(c, 0.0) for c in CASES] + list(extra):
        rec, p = _packets(case, n, rng, miss)
        sol = solve(p.arrivals_s, rec, sigma_s=case.sigma_ticks * TICK_S)
        heard = np.isfinite(p.arrivals_s).sum(axis=1) >= 4
        finite = np.all(np.isfinite(sol.direction), axis=1)
        share = float(np.mean(finite[heard]))
        flag = "" if share == 1.0 else "  MISS"
        if flag:
            misses.append(f"{case.name}: {100 * share:.3f} % finite")
        print(
            f"{case.name:<24} heard>=4: {int(heard.sum()):>6}  finite: {100 * share:8.3f} %"
            f"  (ok=False for {int((~heard).sum())} packets with < 4 receivers){flag}"
        )
    return misses


def speed(n_batch: int, n_single: int, n_nm: int, rng: np.random.Generator) -> list[str]:
    misses: list[str] = []
    print("\n## Speed (one core)")
    for case in (CASES[0], CASES[4], CASES[6], CASES[1]):
        rec, p = _packets(case, n_batch, rng)
        sigma_s = case.sigma_ticks * TICK_S
        solve(p.arrivals_s[:2000], rec, sigma_s=sigma_s)  # warm-up
        rates, cpu_rates = [], []
        for _ in range(3):
            t0, c0 = time.perf_counter(), time.process_time()
            solve(p.arrivals_s, rec, sigma_s=sigma_s)
            rates.append(n_batch / (time.perf_counter() - t0))
            cpu_rates.append(n_batch / (time.process_time() - c0))
        rate, cpu_rate = float(np.median(rates)), float(np.median(cpu_rates))
        # one packet at a time, each solved 3 times: p99 of the per-packet minimum filters out
        # preemption by other processes (this machine is shared); the raw p99 is printed too
        lat = np.empty((n_single, 3))
        for i in range(n_single):
            row = p.arrivals_s[i : i + 1]
            for j in range(3):
                c0 = time.process_time()
                solve(row, rec, sigma_s=sigma_s)
                lat[i, j] = time.process_time() - c0
        p50, p99 = np.percentile(lat.min(axis=1), [50, 99]) * 1e6
        raw99 = float(np.percentile(lat[:, 0], 99)) * 1e6
        t0 = time.process_time()
        nm = solve(p.arrivals_s[:n_nm], rec, sigma_s=sigma_s, method="nelder-mead")
        nm_rate = n_nm / (time.process_time() - t0)
        nm_conv = float(np.mean(nm.ok))
        flags = []
        if cpu_rate < 400_000:
            flags.append("batch")
            misses.append(f"{case.name}: {cpu_rate:,.0f} solves/s (CPU time) < 400,000")
        if p99 > 100:
            flags.append("p99")
            misses.append(f"{case.name}: one-packet p99 {p99:.0f} us > 100")
        print(
            f"{case.name:<11} batched N={n_batch}: {cpu_rate:>9,.0f} solves/s CPU time"
            f" ({rate:,.0f}/s wall), median of 3 | one packet (CPU): p50 {p50:4.0f} us"
            f" p99 {p99:4.0f} us (raw p99 {raw99:4.0f} us) | nelder-mead: {nm_rate:5.1f}/s,"
            f" x{cpu_rate / nm_rate:,.0f} slower than batched, x{1e6 / p50 / nm_rate:,.0f}"
            f" slower than one packet, converged {100 * nm_conv:.1f} %"
            + ("  MISS " + ",".join(flags) if flags else "")
        )
    return misses


PER_CALL_N = (1, 4, 8, 16, 32, 64, 128, 256, 1024, 20_000)


def per_call(quick: bool, rng: np.random.Generator) -> list[str]:
    """CPU time of one ``solve`` call by batch size (the daemon and replay solve whatever
    queued since their last step: batches of ~10-100 packets)."""
    misses: list[str] = []
    targets = {1: 30e-6, 32: 300e-6, 256: 1.5e-3}  # median per call
    print("\n## Cost per call by batch size N (CPU time, median over calls on distinct rows)")
    print(f"{'config':<11} " + " ".join(f"{f'N={n}':>10}" for n in PER_CALL_N))
    for case in (CASES[0], CASES[4], CASES[6], CASES[1]):
        rec, p = _packets(case, 40_000, rng)
        sigma_s = case.sigma_ticks * TICK_S
        solve(p.arrivals_s[:300], rec, sigma_s=sigma_s)  # warm-up
        cells, per_pkt = [], []
        for n in PER_CALL_N:
            calls = 3 if n >= 20_000 else max(5, min(100 if quick else 300, 20_000 // n))
            times = []
            for j in range(calls):
                i0 = (j * n) % (p.arrivals_s.shape[0] - n + 1)
                c0 = time.process_time()
                solve(p.arrivals_s[i0 : i0 + n], rec, sigma_s=sigma_s)
                times.append(time.process_time() - c0)
            med = float(np.median(times))
            cells.append(f"{med * 1e3:>8.3f}ms" if med >= 1e-3 else f"{med * 1e6:>8.0f}us")
            per_pkt.append(f"{med / n * 1e6:>8.1f}us")
            if n in targets and med > targets[n]:
                misses.append(
                    f"{case.name}: N={n} {med * 1e3:.3f} ms per call > {targets[n] * 1e3:g} ms"
                )
        print(f"{case.name:<11} " + " ".join(f"{c:>10}" for c in cells))
        print(f"{'  per pkt':<11} " + " ".join(f"{c:>10}" for c in per_pkt))
    return misses


def _box_bias_w(rx: Float64Array, u: Float64Array, w: float, var_m2: float) -> float:
    """Box's (1971) second-order bias of the least-squares inverse range at (u, w):
    ``b = −(σ²/2) C Jᵀ h``, ``h_i = tr(C ∇²f_i)``, ``C = (JᵀJ)⁻¹``, with ``f`` the centred
    model of eq. 1 (docs/solver.md) over (δ1, δ2, w), by finite differences."""
    a = np.array([1.0, 0.0, 0.0]) if abs(u[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(u, a)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)

    def f(th: Float64Array) -> Float64Array:
        v = u + th[0] * e1 + th[1] * e2
        v = v / np.linalg.norm(v)
        s_i = np.linalg.norm(v[None, :] - th[2] * rx, axis=1)
        d: Float64Array = (s_i - 1.0) / th[2] if abs(th[2]) > 1e-9 else -(rx @ v)
        out: Float64Array = d - d.mean()
        return out

    th0 = np.array([0.0, 0.0, w])
    eye = np.eye(3)
    h = 1e-4
    jac = np.stack([(f(th0 + h * eye[k]) - f(th0 - h * eye[k])) / (2 * h) for k in range(3)], 1)
    c = np.linalg.inv(jac.T @ jac)
    hh = 1e-3
    hess = np.zeros((rx.shape[0], 3, 3))
    for k in range(3):
        for j in range(3):
            ek, ej = hh * eye[k], hh * eye[j]
            hess[:, k, j] = (
                f(th0 + ek + ej) - f(th0 + ek - ej) - f(th0 - ek + ej) + f(th0 - ek - ej)
            ) / (4 * hh * hh)
    b = -0.5 * var_m2 * c @ jac.T @ np.einsum("kl,ikl->i", c, hess)
    return float(b[2])


def inverse_range(n: int, rng: np.random.Generator) -> list[str]:
    """The inverse range's bias and z-score by direction sector (3-10 m, the default array).

    No target (a measurement, issue 13): per sector, ``inverse_range_per_m - 1/r`` (mean,
    median) and ``z = (ρ̂ - 1/r) / σ_w`` (mean, std), for the default method and the
    scan+LM oracle (its ``1/r`` of a range bounded by ``max_range_m``: censored at 0.02 /m,
    and its std the delta method of a prior-bounded range std, so its z is not comparable).
    Sectors: the receiver whose direction is nearest the emitter's (the 5-receiver
    bipyramid: rx0/rx1 the poles -z/+z, rx2-4 the ring). Emitters uniform in direction, range
    uniform 3-10 m; Gaussian 2 ticks and the measured DW1000 model (σ 7.19 + 2.5 % late tail,
    solved with σ = 10 ticks, config/default.toml [receivers] sigma_ticks).
    """
    from uwb_companion.sim.noise import noise_model, simulate_arrivals_s
    from uwb_companion.solver.reference import solve_scan_lm

    rx = thomson_layout_m(5, 0.25)
    ux = rx / np.linalg.norm(rx, axis=1)[:, None]
    print("\n## Inverse range by direction sector (5 receivers, 0.25 m, 3-10 m; no target)")
    for label, model, sigma_ticks in (
        ("gaussian 2 ticks", noise_model("gaussian", 2.0), 2.0),
        ("dw1000-measured", noise_model("dw1000-measured"), 10.0),
    ):
        u = rng.normal(size=(n, 3))
        u /= np.linalg.norm(u, axis=1)[:, None]
        r_m = rng.uniform(3.0, 10.0, n)
        arr = simulate_arrivals_s(u * r_m[:, None], rx, model, rng)
        sector = np.argmax(u @ ux.T, axis=1)
        n_ref = max(n // 10, 1)  # the oracle is pure Python: a tenth of the packets
        sols = (
            ("default", solve(arr, rx, sigma_s=sigma_ticks * TICK_S), n),
            ("scan-lm", solve_scan_lm(arr[:n_ref], rx, sigma_s=sigma_ticks * TICK_S), n_ref),
        )
        print(f"\n{label} (σ_s {sigma_ticks:g} ticks)")
        print(
            f"{'sector':<8} {'method':<8} {'rows':>6} {'mean':>7} {'median':>7} {'z mean':>7}"
            f" {'z std':>6} {'σ_w med':>8}"
        )
        for k in range(rx.shape[0]):
            for name, sol, m in sols:
                sel = (sector[:m] == k) & sol.ok & np.isfinite(sol.inverse_range_per_m)
                d = sol.inverse_range_per_m[sel] - 1.0 / r_m[:m][sel]
                z = d / sol.inverse_range_std_per_m[sel]
                sw = float(np.median(sol.inverse_range_std_per_m[sel]))
                print(
                    f"{'rx' + str(k):<8} {name:<8} {d.size:>6} {d.mean():>+7.3f}"
                    f" {np.median(d):>+7.3f} {z.mean():>+7.2f} {z.std():>6.2f} {sw:>8.3f}"
                )
        # fixed directions at 9 m: the measured bias against Box's second-order bias at the
        # truth, and what subtracting it at each packet's estimate (a plug-in) would leave
        print("fixed directions, 9 m (default): ρ̂ − 1/r mean / median; Box b at the truth;")
        print("  after subtracting b at each estimate (w clipped to [0, 1/R]): mean / median")
        var_m2 = (model.sigma_ticks * TICK_M) ** 2
        n_fix = max(n // 40, 50)
        for dname, v in (("rx0", rx[0]), ("rx2", rx[2]), ("rx3+rx4", rx[3] + rx[4])):
            v = v / np.linalg.norm(v)
            a_fix = simulate_arrivals_s(np.repeat(9.0 * v[None, :], n_fix, 0), rx, model, rng)
            sol = solve(a_fix, rx, sigma_s=sigma_ticks * TICK_S)
            sel = sol.ok & np.isfinite(sol.inverse_range_per_m)
            w_hat = sol.inverse_range_per_m[sel]
            b_hat = np.array(
                [
                    _box_bias_w(rx, du, float(np.clip(wk, 0.0, 4.0)), var_m2)
                    for du, wk in zip(sol.direction[sel], w_hat, strict=True)
                ]
            )
            d, dc = w_hat - 1.0 / 9.0, w_hat - b_hat - 1.0 / 9.0
            b_true = _box_bias_w(rx, v, 1.0 / 9.0, var_m2)
            print(
                f"  {dname:<8} {d.mean():+.3f} / {np.median(d):+.3f}   b {b_true:+.3f}"
                f"   after {dc.mean():+.3f} / {np.median(dc):+.3f}   ({d.size} rows)"
            )
    return []


def tree_kernel(tree: Path) -> Callable[..., object]:
    """``solve_rows`` of the tree ``tree`` (this one: the kernel already imported).

    Another tree's ``_compiled.py`` is copied to ``/tmp/uwb-bench-kernels/<digest>/`` and
    loaded from there under a module name of its own (its callees from this tree's package,
    as before: ``_jit``, ``model``, ``timebase``), with numba's cache beside the copy. Loaded
    under its own package name beside this tree's, the two kernels' cached symbols clash
    (a segfault); loaded from the tree itself under another name, numba writes, where its
    cache misses, entries naming that module into the tree's cache, and the tree's normal
    import then fails (``No module named '<dynamic>'``)."""
    import hashlib
    import importlib.util
    import shutil

    from uwb_companion.solver import _compiled

    if tree.resolve() == _REPO.resolve():
        return _compiled.solve_rows
    source = tree / "uwb_companion" / "solver" / "_compiled.py"
    if not source.is_file():
        raise SystemExit(f"{tree}: no uwb_companion/solver/_compiled.py")
    digest = hashlib.sha1(source.read_bytes()).hexdigest()[:12]
    name = f"_bench_kernel_{digest}"
    where = Path("/tmp/uwb-bench-kernels") / digest
    where.mkdir(parents=True, exist_ok=True)
    copy = where / f"{name}.py"
    if not copy.is_file():
        shutil.copyfile(source, copy)
    spec = importlib.util.spec_from_file_location(name, copy)
    if spec is None or spec.loader is None:
        raise SystemExit(f"{copy}: cannot load")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module  # numba's cache names the module: keep it importable
    spec.loader.exec_module(module)
    print(f"(kernel of {tree}: {source} as {copy}; compiled on first use, then cached)")
    kernel: Callable[..., object] = module.solve_rows
    return kernel


def speed_ab(old: Path, rounds: int, rng: np.random.Generator) -> list[str]:
    """This tree's compiled kernel and ``old``'s in one process, alternating on the same
    batches (N = 20,000, ``rounds`` rounds, the order rotated): the CPU-time ratio, which the
    machine's load and clock move far less than the rates of two processes (no target)."""
    from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

    kernels = [tree_kernel(_REPO), tree_kernel(old)]
    print(f"\n## Speed, one process: this tree and {old} alternating ({rounds} rounds)")
    for case in (CASES[0], CASES[4], CASES[6], CASES[1]):
        rec, p = _packets(case, 20_000, rng)
        arr, rec = np.ascontiguousarray(p.arrivals_s), np.ascontiguousarray(rec)
        sigma_m = SPEED_OF_LIGHT_M_S * case.sigma_ticks * TICK_S
        for kernel in kernels:
            kernel(arr[:2000], rec, sigma_m, 50.0, 0.3, True)  # warm-up
        cpu: list[list[float]] = [[], []]
        for r in range(rounds):
            for i in (0, 1) if r % 2 == 0 else (1, 0):
                c0 = time.process_time()
                kernels[i](arr, rec, sigma_m, 50.0, 0.3, True)
                cpu[i].append(time.process_time() - c0)
        new_s, old_s = float(np.median(cpu[0])), float(np.median(cpu[1]))
        print(
            f"{case.name:<11} this tree {20_000 / new_s:>9,.0f} solves/s,"
            f" old {20_000 / old_s:>9,.0f} solves/s: new/old speed {old_s / new_s:.3f}"
        )
    return []


def _old(args: argparse.Namespace, part: str) -> None:
    """The same part with the solver of ``args.old``, in a subprocess (its output inline)."""
    print(f"\n### the same, with the solver of {args.old} (its own process, same seed)")
    cmd = [sys.executable, __file__, "--only", part, "--repo", str(args.old)]
    cmd += ["--seed", str(args.seed)] + (["--quick"] if args.quick else [])
    sys.stdout.flush()
    subprocess.run(cmd, check=False)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer packets (a rough run)")
    ap.add_argument("--seed", type=int, default=2023)
    ap.add_argument(
        "--only",
        choices=(
            "accuracy",
            "covariance",
            "util",
            "convergence",
            "speed",
            "per-call",
            "inverse-range",
            "tails",
            "speed-ab",
            "four-sweep",
            "miss-split",
        ),
        default=None,
        help="one part",
    )
    ap.add_argument(
        "--old",
        type=Path,
        default=None,
        metavar="TREE",
        help="also measure the speed (and per-call cost) of the solver in TREE (e.g. a clone of"
        " an older commit), in a subprocess of this run",
    )
    ap.add_argument("--repo", type=Path, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--util-stride", type=int, default=10, help="slow methods: every n-th set")
    ap.add_argument(
        "--accuracy-n", type=int, default=None, help="accuracy: packets per case (40,000)"
    )
    ap.add_argument(
        "--accuracy-miss",
        type=float,
        default=None,
        help="accuracy: also with this share of receptions missing (e.g. 0.1)",
    )
    ap.add_argument(
        "--cases", default="", help="accuracy: only these cases (comma-separated names)"
    )
    args = ap.parse_args()
    warm_up()
    rng = np.random.default_rng(args.seed)
    n_acc = 4000 if args.quick else 40_000
    n_conv = 2000 if args.quick else 20_000
    misses: list[str] = []
    if args.accuracy_n is not None:
        n_acc = args.accuracy_n
    if args.only in (None, "accuracy"):
        names = tuple(c for c in args.cases.split(",") if c)
        misses += accuracy(n_acc, rng, 0.0, names)
        if args.accuracy_miss:
            misses += accuracy(n_acc, rng, args.accuracy_miss, names)
    if args.only in (None, "covariance"):
        misses += covariance(n_conv, rng)
    if args.only in (None, "util"):
        misses += util_flights(args.util_stride)
    if args.only in (None, "convergence"):
        misses += convergence(n_conv, rng)
    if args.only in (None, "speed"):
        misses += speed(20_000, 300 if args.quick else 3000, 30 if args.quick else 200, rng)
        if args.old is not None:
            _old(args, "speed")
    if args.only in (None, "per-call"):
        misses += per_call(args.quick, rng)
        if args.old is not None:
            _old(args, "per-call")
    if args.only in (None, "inverse-range"):
        misses += inverse_range(3000 if args.quick else 30_000, rng)
    if args.only == "four-sweep":
        misses += four_sweep(n_acc)
    if args.only == "miss-split":
        names = tuple(c for c in args.cases.split(",") if c)
        misses += miss_split(n_acc, args.seed, 30 if args.quick else 150, names)
    if args.only == "speed-ab":
        if args.old is None:
            ap.error("--only speed-ab needs --old TREE")
        misses += speed_ab(args.old, 30 if args.quick else 60, rng)
    if args.only in (None, "tails"):
        misses += tails(10_000 if args.quick else 40_000)
        if args.old is not None:
            _old(args, "tails")
    print("\n## Targets missed" if misses else "\n## All targets met")
    for m in misses:
        print(" -", m)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
