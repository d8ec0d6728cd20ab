"""Solver benchmark: accuracy against the Cramér-Rao bound, convergence, speed.

Run: ``.venv/bin/python benchmarks/bench_solver.py`` (``--quick`` for a short run).

- Accuracy: RMS direction error of the default method against the bound of a genie that
  knows the range (``uwb_companion.solver.bounds``), in range bands < 1 m, 1-3 m, 3-10 m, for
  the paper's configurations aXsYSZ (timestamp error uniform integer in ±X ticks on top of
  whole-tick quantisation, Y receivers, receivers at Z cm from the centre: the paper's table
  gives wingspan 50 cm for S25) and Gaussian noise of 3 and 10 ticks with 6 and 8 receivers.
  Targets: ratio ≤ 1.2 (1-3 m, 3-10 m), ≤ 2 below 1 m. Emitters are uniform in direction and
  in range from just outside the array (1.2 R) to 10 m. The bound uses the noise's σ
  (Gaussian-equivalent for the uniform cases).
- Convergence: the share of packets heard by ≥ 4 receivers with a finite direction (target
  100 %), including a case with 10 % missing receivers; Nelder-Mead's share for comparison.
- Speed on one core (BLAS/OpenMP threads forced to 1 before numpy loads): batched solves/s at
  N = 20,000 (target ≥ 100,000), one-packet p50/p99 latency (target p99 ≤ 500 µs), and the
  Nelder-Mead baseline on a sample, as a speed ratio; and the CPU cost of one call by batch
  size N = 1 … 20,000 (targets: N = 1 ≤ 30 µs, N = 32 ≤ 300 µs, N = 256 ≤ 1.5 ms per call;
  the daemon solves ~20-40 packets every ~4 ms). The compiled kernel is loaded by
  ``warm_up()`` first, so no figure includes the compiler.
  Rates and latencies are measured in
  process CPU time (the wall rate is printed too): the development machine is shared by
  several jobs, and wall time there measures the neighbours.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402 - the thread variables must be set before numpy loads
import math  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.solver.simdata import Packets, simulate  # noqa: E402
from uwb_companion.geometry import thomson_layout_m  # noqa: E402
from uwb_companion.model import Float64Array  # noqa: E402
from uwb_companion.solver import solve, warm_up  # noqa: E402
from uwb_companion.solver.bounds import (  # noqa: E402
    QUANTISATION_SIGMA_TICKS,
    angle_error_rad,
    direction_crlb_known_range_rad2,
    direction_nees,
    position_crlb_m2,
    uniform_sigma_ticks,
)
from uwb_companion.timebase import TICK_S  # noqa: E402

BANDS = ((0.0, 1.0, 2.0), (1.0, 3.0, 1.2), (3.0, 10.0, 1.2))  # (lo, hi, target ratio)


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


def _packets(
    case: Case, n: int, rng: np.random.Generator, miss: float = 0.0
) -> tuple[Float64Array, Packets]:
    rec = thomson_layout_m(case.receivers, case.radius_m)
    p = simulate(
        rng,
        rec,
        n,
        range_m=(1.2 * case.radius_m, 10.0),
        noise=case.noise,
        noise_ticks=case.ticks,
        quantise=case.noise == "uniform",
        miss_probability=miss,
    )
    return rec, p


def accuracy(n: int, rng: np.random.Generator) -> list[str]:
    misses: list[str] = []
    print("\n## Direction accuracy vs the genie (known-range) Cramér-Rao bound")
    print(
        f"{'config':<11} {'band':>8} {'N':>6} {'RMS deg':>8} {'CRLB deg':>8} {'ratio':>6}"
        f" {'target':>6} {'NEES':>5} {'range ok %':>10} {'vs full CRLB':>12}"
    )
    for case in CASES:
        rec, p = _packets(case, n, rng)
        sigma_s = case.sigma_ticks * TICK_S
        sol = solve(p.arrivals_s, rec, sigma_s=sigma_s)
        err = angle_error_rad(sol.direction, p.directions)
        bound = direction_crlb_known_range_rad2(p.emitters_m, rec, sigma_s)
        # the bound without the genie (range unknown too): the tangential part of the
        # position bound, over r²; an unbiased estimator cannot beat it
        full = position_crlb_m2(p.emitters_m, rec, sigma_s)
        u = p.directions
        proj = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
        bound_full = np.trace(proj @ full @ proj, axis1=1, axis2=2) / p.ranges_m**2
        nees = direction_nees(sol, p.directions)
        for lo, hi, target in BANDS:
            sel = (p.ranges_m >= lo) & (p.ranges_m < hi)
            if not sel.any():
                continue
            rms = math.sqrt(float(np.mean(err[sel] ** 2)))
            crlb = math.sqrt(float(np.mean(bound[sel])))
            ratio = rms / crlb
            ratio_full = rms / math.sqrt(float(np.mean(bound_full[sel])))
            flag = "" if ratio <= target else "  MISS"
            if flag:
                why = (
                    f"; {ratio_full:.2f}x the bound without the genie, which no unbiased"
                    " estimator beats: range and direction are coupled in this geometry"
                    if ratio_full <= 1.05
                    else ""
                )
                misses.append(f"{case.name} {lo:g}-{hi:g} m: ratio {ratio:.2f} > {target}{why}")
            print(
                f"{case.name:<11} {f'{lo:g}-{hi:g} m':>8} {int(sel.sum()):>6}"
                f" {math.degrees(rms):>8.3f} {math.degrees(crlb):>8.3f} {ratio:>6.2f}"
                f" {target:>6.1f} {float(np.mean(nees[sel])):>5.2f}"
                f" {100 * float(np.mean(sol.range_valid[sel])):>10.1f} {ratio_full:>12.2f}{flag}"
            )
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
        if cpu_rate < 100_000:
            flags.append("batch")
            misses.append(f"{case.name}: {cpu_rate:,.0f} solves/s (CPU time) < 100,000")
        if p99 > 500:
            flags.append("p99")
            misses.append(f"{case.name}: one-packet p99 {p99:.0f} us > 500")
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


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer packets (a rough run)")
    ap.add_argument("--seed", type=int, default=2023)
    ap.add_argument(
        "--only",
        choices=("accuracy", "convergence", "speed", "per-call"),
        default=None,
        help="one part",
    )
    args = ap.parse_args()
    warm_up()
    rng = np.random.default_rng(args.seed)
    n_acc = 4000 if args.quick else 40_000
    n_conv = 2000 if args.quick else 20_000
    misses: list[str] = []
    if args.only in (None, "accuracy"):
        misses += accuracy(n_acc, rng)
    if args.only in (None, "convergence"):
        misses += convergence(n_conv, rng)
    if args.only in (None, "speed"):
        misses += speed(20_000, 300 if args.quick else 3000, 30 if args.quick else 200, rng)
    if args.only in (None, "per-call"):
        misses += per_call(args.quick, rng)
    print("\n## Targets missed" if misses else "\n## All targets met")
    for m in misses:
        print(" -", m)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
