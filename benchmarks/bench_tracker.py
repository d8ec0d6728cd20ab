"""Tracker figures: simulator (arrival noise) + solver + tracker, on seeded flights.

    .venv/bin/python benchmarks/bench_tracker.py            # 60 flights per case (~3 min)
    .venv/bin/python benchmarks/bench_tracker.py --quick    # 8 flights per case

Prints:
1. direction RMS (total angle between the fused and the true direction) after 1, 2 and 5 s for a
   hovering neighbour (5 cm random motion) at 3, 6, 10 m, against one packet, at 10 Hz;
2. range RMS (relative) after 2 and 5 s at 3, 6, 10 m with no own motion, 1 m of own lateral
   motion, and a known altitude difference (neighbour 30° above us);
3. the cost of one ``Tracker.update`` (one packet) and of ``tracks()`` per track.

The flights are :mod:`tests.tracker.flights` (the same as the end-to-end NEES tests).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.tracker.flights import Flight, Sample, angle_between_rad, at_time, fly
from uwb_companion.config import TrackerConfig
from uwb_companion.tracker import Tracker

RANGES_M = (3.0, 6.0, 10.0)


def _rms(x: list[float]) -> float:
    return math.sqrt(float(np.mean(np.square(x)))) if x else math.nan


def direction_table(
    runs: int,
    rng: np.random.Generator,
    cfg: TrackerConfig,
    label: str,
    noise: str = "dw1000-measured",
    noise_ticks: float = 5.0,
) -> None:
    print(f"\n## Direction, hovering neighbour (5 cm), 10 Hz, {label}: RMS total angle")
    print(f"{'range':>6} {'1 packet':>9} {'1 s':>7} {'2 s':>7} {'5 s':>7} {'ideal 2 s':>10}")
    for r in RANGES_M:
        fused: dict[float, list[float]] = {1.0: [], 2.0: [], 5.0: []}
        single: list[float] = []
        for _ in range(runs):
            f = Flight(p0_ned_m=(r, 0.0, 0.0), tracker=cfg, noise=noise, noise_ticks=noise_ticks)
            ss = fly(f, rng)
            for t in fused:
                s = at_time(ss, t)
                assert s.track is not None
                fused[t].append(
                    math.degrees(angle_between_rad(s.track.direction_body, s.truth_body_m))
                )
            single += [
                math.degrees(angle_between_rad(x.single_direction_body, x.truth_body_m))
                for x in ss
                if x.single_ok
            ]
        one = _rms(single)
        print(
            f"{r:>5.0f}m {one:>8.2f}° {_rms(fused[1.0]):>6.2f}° {_rms(fused[2.0]):>6.2f}° "
            f"{_rms(fused[5.0]):>6.2f}° {one / math.sqrt(21):>9.2f}°"
        )
    print("ideal = one packet / sqrt(21 packets): white-noise averaging, no motion model")


def _flight(kind: str, r: float, cfg: TrackerConfig) -> Flight:
    if kind == "altitude":
        el = math.radians(30.0)
        return Flight(
            p0_ned_m=(r * math.cos(el), 0.0, -r * math.sin(el)), tracker=cfg, use_altitude=True
        )
    return Flight(p0_ned_m=(r, 0.0, 0.0), tracker=cfg, lateral_m=1.0 if kind == "lateral" else 0.0)


def range_table(runs: int, rng: np.random.Generator, cfg: TrackerConfig, label: str) -> None:
    print(f"\n## Range, hovering neighbour, 10 Hz, dw1000-measured, tracker {label}")
    print("rms / bias / mean reported std, all % of the range; valid = range_valid share")
    print(
        f"{'case':>9} {'range':>6} | {'2 s: rms':>9} {'bias':>6} {'std':>6} {'valid':>6} |"
        f" {'5 s: rms':>9} {'bias':>6} {'std':>6} {'valid':>6}"
    )
    for kind in ("none", "lateral", "altitude"):
        for r in RANGES_M:
            err: dict[float, list[float]] = {2.0: [], 5.0: []}
            std: dict[float, list[float]] = {2.0: [], 5.0: []}
            valid: dict[float, list[bool]] = {2.0: [], 5.0: []}
            for _ in range(runs):
                ss: list[Sample] = fly(_flight(kind, r, cfg), rng)
                for t in err:
                    s = at_time(ss, t)
                    assert s.track is not None
                    true_r = float(np.linalg.norm(s.truth_ned_m))
                    err[t].append((s.track.range_m - true_r) / true_r * 100)
                    std[t].append(s.track.range_std_m / true_r * 100)
                    valid[t].append(s.track.range_valid)
            cells = [
                f"{_rms(err[t]):>8.0f}% {np.mean(err[t]):>5.0f}% {np.mean(std[t]):>5.0f}% "
                f"{100 * np.mean(valid[t]):>5.0f}%"
                for t in (2.0, 5.0)
            ]
            print(f"{kind:>9} {r:>5.0f}m | {cells[0]} | {cells[1]}")
    print("lateral: y(t) = 0.5 m sin(2π t / 2.5 s) across the line of sight (1 m peak to peak)")
    print("valid 0 %: the track reports its prior range (≈ 11 m ± 12.7 m for 0.5-50 m), so a")
    print("small rms there (10 m) is the prior's mean, not a measurement")
    print(
        "altitude: neighbour 30° above, its altitude known (altitude_std_m = "
        f"{cfg.altitude_std_m} m), our altitude noise 5 cm"
    )


def cost(rng: np.random.Generator, cfg: TrackerConfig, n: int) -> None:
    print("\n## Cost (median of single calls; 2 cores shared: noisy)")
    from tests.tracker.synth import solutions

    trk = Tracker(cfg)
    target = np.array([6.0, 2.0, -1.0])
    sols = [solutions(target[None, :], rng, angle_std_rad=0.1) for _ in range(n)]
    times: list[float] = []
    comps: list[int] = []
    for k, sol in enumerate(sols):
        t0 = time.perf_counter_ns()
        trk.update([1], [k * 100_000_000], sol)
        times.append((time.perf_counter_ns() - t0) / 1000)
        comps.append(trk._tracks[1].mix.x.shape[0])  # noqa: SLF001 (a benchmark's peek)
    early = statistics.median(times[: n // 10])
    late = statistics.median(times[-n // 10 :])
    print(
        f"update, 1 packet, bearing only: {early:.0f} µs with {comps[0]} range components, "
        f"{late:.0f} µs with {comps[-1]} at the end"
    )
    trk2 = Tracker(cfg)
    for k, sol in enumerate(sols[:50]):
        valid = dataclasses.replace(sol, range_valid=np.ones(1, dtype=bool))
        trk2.update([1], [k * 100_000_000], valid)
    t2: list[float] = []
    for k, sol in enumerate(sols[50:]):
        valid = dataclasses.replace(sol, range_valid=np.ones(1, dtype=bool))
        t0 = time.perf_counter_ns()
        trk2.update([1], [(50 + k) * 100_000_000], valid)
        t2.append((time.perf_counter_ns() - t0) / 1000)
    print(f"update, 1 packet, valid range (1 component): {statistics.median(t2):.0f} µs")
    t3: list[float] = []
    for k in range(200):
        t0 = time.perf_counter_ns()
        trk.tracks(n * 100_000_000 + k * 1_000_000)
        t3.append((time.perf_counter_ns() - t0) / 1000)
    print(f"tracks(now), per track: {statistics.median(t3):.0f} µs")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="8 flights per case")
    ap.add_argument("--runs", type=int, default=60, help="flights per case")
    ap.add_argument("--seed", type=int, default=1)
    args = ap.parse_args()
    runs = 8 if args.quick else args.runs
    rng = np.random.default_rng(args.seed)
    cfg = TrackerConfig()
    print(f"# Tracker benchmark: {runs} flights per case, seed {args.seed}, defaults of [tracker]")
    t0 = time.perf_counter()
    direction_table(runs, rng, cfg, "dw1000-measured, defaults")
    range_table(runs, rng, cfg, "defaults")
    hover = dataclasses.replace(cfg, accel_noise_m_s2=0.02, initial_speed_std_m_s=0.05)
    range_table(
        runs, rng, hover, "hover-tuned: accel_noise_m_s2 = 0.02, initial_speed_std_m_s = 0.05"
    )
    direction_table(runs, rng, hover, "dw1000-measured, hover-tuned")
    direction_table(runs, rng, cfg, "uniform ±2 ticks (paper a2), defaults", "uniform", 2.0)
    cost(rng, cfg, 300 if args.quick else 2000)
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
