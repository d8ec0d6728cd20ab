"""Tracker figures: simulator (arrival noise) + solver + tracker, on seeded flights.

    .venv/bin/python benchmarks/bench_tracker.py            # 60 flights per case (~3 min)
    .venv/bin/python benchmarks/bench_tracker.py --quick    # 8 flights per case
    .venv/bin/python benchmarks/bench_tracker.py --cost     # CPU cost only (20 neighbours)

Prints:
1. direction RMS (total angle between the fused and the true direction) after 1, 2 and 5 s for a
   hovering neighbour (5 cm random motion) at 3, 6, 10 m, against one packet, at 10 Hz;
2. range RMS (relative) after 2 and 5 s at 3, 6, 10 m with no own motion, 1 m of own lateral
   motion, and a known altitude difference (neighbour 30° above us);
3. the cost of one ``Tracker.update`` (one packet) and of ``tracks()`` per track;
4. with ``--cost`` (alone): the daemon's load, 20 neighbours at 250 Hz each (5,000 packets/s) with
   attitude at 50 Hz and our position at 10 Hz: CPU µs per packet of ``update`` called with one
   packet, and with batches of 20 / 100 / 300 packets across the 20 neighbours, and CPU µs of one
   ``tracks(now)`` with 20 live tracks (medians; ``time.process_time_ns``; BLAS/OpenMP threads
   pinned to 1 as in the daemon).

The flights are :mod:`tests.tracker.flights` (the same as the end-to-end NEES tests).
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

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
from uwb_companion.geometry import euler_to_quaternion, quaternion_to_matrix
from uwb_companion.model import AttitudeSample, OwnPositionSample, Solutions
from uwb_companion.tracker import Tracker, warm_up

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
        mix = trk.mixture(1)
        comps.append(0 if mix is None else mix.x.shape[0])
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


_SOL_FIELDS = (
    "position_m",
    "covariance_m2",
    "direction",
    "range_m",
    "range_std_m",
    "angle_std_rad",
    "range_valid",
    "ok",
    "residual_s",
    "receivers_used",
    "inverse_range_per_m",
    "inverse_range_std_per_m",
)


def _rows(sol: Solutions, lo: int, hi: int) -> Solutions:
    return Solutions(**{k: getattr(sol, k)[lo:hi] for k in _SOL_FIELDS})


def _q4(q: np.ndarray) -> tuple[float, float, float, float]:
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _load(
    rng: np.random.Generator, duration_s: float, neighbours: int = 20, rate_hz: float = 250.0
) -> tuple[list[int], list[int], Solutions, list[AttitudeSample], list[OwnPositionSample]]:
    """Interleaved packets of ``neighbours`` hovering neighbours (2-20 m, all around us), sorted
    by time, seen by a drone yawing at 20°/s with ±3° of tilt and 0.5 m of lateral sway."""
    from tests.tracker.synth import solutions

    p_ned = []
    for _ in range(neighbours):
        r = rng.uniform(2.0, 20.0)
        az, el = rng.uniform(-math.pi, math.pi), rng.uniform(-0.4, 0.4)
        p_ned.append(
            r * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), -math.sin(el)])
        )
    period_ns = int(1e9 / rate_hz)
    ev: list[tuple[int, int]] = []
    for k in range(neighbours):
        phase = int(rng.integers(0, period_ns))
        ev += [(phase + j * period_ns, k) for j in range(int(duration_s * rate_hz))]
    ev.sort()

    def att(t_ns: int) -> np.ndarray:
        t = t_ns * 1e-9
        return euler_to_quaternion(0.05 * math.sin(2.1 * t), 0.05 * math.cos(1.7 * t), 0.35 * t)

    def own(t_ns: int) -> np.ndarray:
        return np.array([0.0, 0.25 * math.sin(2 * math.pi * t_ns * 1e-9 / 2.5), 0.0])

    p_body = np.array([quaternion_to_matrix(att(t)).T @ (p_ned[k] - own(t)) for t, k in ev])
    sol = solutions(p_body, rng, angle_std_rad=0.1)
    # every packet's inverse range, as the solver gives it at dw1000-measured noise
    n_ev = p_body.shape[0]
    sol = dataclasses.replace(
        sol,
        inverse_range_per_m=1.0 / np.linalg.norm(p_body, axis=1) + rng.normal(0.0, 1.85, n_ev),
        inverse_range_std_per_m=np.full(n_ev, 1.85),
    )
    atts = [
        AttitudeSample(host_time_ns=t, q_body_to_ned=_q4(att(t)))
        for t in range(0, int(duration_s * 1e9) + 40_000_000, 20_000_000)
    ]
    poss = [
        OwnPositionSample(
            host_time_ns=t,
            position_ned_m=(0.0, float(own(t)[1]), 0.0),
            velocity_ned_m_s=(0.0, 0.0, 0.0),
        )
        for t in range(0, int(duration_s * 1e9) + 200_000_000, 100_000_000)
    ]
    return [100 + k for _, k in ev], [t for t, _ in ev], sol, atts, poss


def _run_load(
    cfg: TrackerConfig,
    load: tuple[list[int], list[int], Solutions, list[AttitudeSample], list[OwnPositionSample]],
    batch: int,
) -> tuple[list[float], Tracker, int]:
    """CPU µs per packet of each ``update`` call; own-state samples pushed 50 ms ahead."""
    ids, times, sol, atts, poss = load
    trk = Tracker(cfg)
    chunks = [_rows(sol, i, min(i + batch, len(ids))) for i in range(0, len(ids), batch)]
    ia = ip = 0
    out: list[float] = []
    for c, i in enumerate(range(0, len(ids), batch)):
        horizon = times[min(i + batch, len(ids)) - 1] + 50_000_000
        while ia < len(atts) and atts[ia].host_time_ns <= horizon:
            trk.push_attitude(atts[ia])
            ia += 1
        while ip < len(poss) and poss[ip].host_time_ns <= horizon:
            trk.push_position(poss[ip])
            ip += 1
        n = len(chunks[c])
        t0 = time.process_time_ns()
        trk.update(ids[i : i + n], times[i : i + n], chunks[c])
        out.append((time.process_time_ns() - t0) / 1000 / n)
    return out, trk, times[-1]


def cost_load(rng: np.random.Generator, cfg: TrackerConfig, duration_s: float) -> None:
    """Section 4 of the module docstring."""
    print(
        f"\n## Cost under the daemon's load: 20 neighbours x 250 Hz, {duration_s:.0f} s, "
        "CPU time (process_time), threads = 1"
    )
    load = _load(rng, duration_s)
    print(f"{'update':>28} {'median µs/packet':>17} {'mean µs/packet':>15} {'calls':>7}")
    trk: Tracker | None = None
    end_ns = 0
    for batch in (1, 20, 100, 300):
        per, trk, end_ns = _run_load(cfg, load, batch)
        label = "1 packet per call" if batch == 1 else f"batches of {batch}"
        print(
            f"{label:>28} {statistics.median(per):>17.1f} {statistics.fmean(per):>15.1f} "
            f"{len(per):>7}"
        )
    assert trk is not None
    c = trk.counters()
    print(
        f"(last run: {c['packets']} packets, {c['fused']} fused, {c['gated']} gated, "
        f"{c['tracks']} tracks, {c['created']} created)"
    )
    walk: list[float] = []
    same: list[float] = []
    live = trk.tracks(end_ns)
    for k in range(300):
        now = end_ns + k * 1_000_000
        t0 = time.process_time_ns()
        live = trk.tracks(now)
        walk.append((time.process_time_ns() - t0) / 1000)
        t0 = time.process_time_ns()
        trk.tracks(now)
        same.append((time.process_time_ns() - t0) / 1000)
    print(
        f"tracks(now) with {len(live)} tracks: {statistics.median(walk):.0f} µs per call "
        f"(new now_ns each call), {statistics.median(same):.0f} µs (same now_ns again)"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="8 flights per case")
    ap.add_argument("--runs", type=int, default=60, help="flights per case")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cost", action="store_true", help="only the CPU cost under the daemon's load")
    ap.add_argument("--cost-seconds", type=float, default=2.0, help="simulated time for --cost")
    args = ap.parse_args()
    t0 = time.perf_counter()
    warm_up()  # numba: compile (first run) or load the kernels, outside every timed call
    print(f"(tracker kernels ready in {time.perf_counter() - t0:.1f} s)")
    if args.cost:
        cost_load(np.random.default_rng(args.seed), TrackerConfig(), args.cost_seconds)
        return 0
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
