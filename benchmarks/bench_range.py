"""Range figures of the tracker (issue 13): the conservative distance ``range_lower_m`` and the
range per source, on seeded flights (simulator arrival noise + the real solver + tracker).

    .venv/bin/python benchmarks/bench_range.py            # 30 flights per row
    .venv/bin/python benchmarks/bench_range.py --runs 8   # rough

Per row: the share of all outputs (every packet, 0-3 s) whose ``range_lower_m`` exceeds the
true range (target ≤ 1.5 % at distance_probability 0.99); the median of range_lower / true
after 2 s and 3 s; the share of flights below 0.6 m at 2 s (static rows: the neighbours beyond
1.5 m must not block); the range RMS error (% of the truth) after 3 s; the share of flights
whose range is valid at 3 s. Flights: `tests/tracker/flights.py` (10 packets/s, we hover with
±3° of wobble, the neighbour with 5 cm RMS of motion), 3 s each.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from tests.tracker.flights import Flight, Sample, at_time, fly

NOISES = (("dw1000-measured", 5.0), ("gaussian", 2.0))


@dataclass(frozen=True, slots=True)
class Row:
    name: str
    ranges_m: tuple[float, float]
    payload: bool = False
    speed_m_s: tuple[float, float] = (0.0, 0.0)
    height_m: tuple[float, float] = (0.0, 0.0)


ROWS = (
    Row("static, one altitude, no payload", (1.5, 10.0)),
    Row("static at 3 m, no payload", (3.0, 3.0)),
    Row("static at 10 m, no payload", (10.0, 10.0)),
    Row("hover, 1-3 m above/below, payload, 3 m", (3.0, 3.0), True, height_m=(1.0, 3.0)),
    Row("hover, 1-3 m above/below, payload, 10 m", (10.0, 10.0), True, height_m=(1.0, 3.0)),
    Row("moving 1-3 m/s, payload, 3-10 m", (3.0, 10.0), True, (1.0, 3.0)),
    Row("moving 1-3 m/s, payload, 10 m", (10.0, 10.0), True, (1.0, 3.0)),
    Row("moving 1-3 m/s, no payload, 3-10 m", (3.0, 10.0), False, (1.0, 3.0)),
)


def _flight(row: Row, noise: tuple[str, float], rng: np.random.Generator) -> Flight:
    r = float(rng.uniform(*row.ranges_m))
    az = float(rng.uniform(-math.pi, math.pi))
    h = float(rng.uniform(*row.height_m)) * float(rng.choice([-1.0, 1.0]))
    horiz = math.sqrt(max(r * r - h * h, 0.01))
    p0 = (horiz * math.cos(az), horiz * math.sin(az), -h)
    sp = float(rng.uniform(*row.speed_m_s))
    hd = float(rng.uniform(-math.pi, math.pi))
    return Flight(
        p0_ned_m=p0,
        duration_s=3.0,
        noise=noise[0],
        noise_ticks=noise[1],
        velocity_m_s=(sp * math.cos(hd), sp * math.sin(hd), 0.0),
        payload=row.payload,
    )


def _stats(row: Row, noise: tuple[str, float], runs: int, seed: int) -> dict[str, float]:
    over = total = 0
    low2: list[float] = []
    low3: list[float] = []
    err3: list[float] = []
    block = valid = 0
    for k in range(runs):
        rng = np.random.default_rng(seed * 100_003 + k)
        f = _flight(row, noise, rng)
        ss: list[Sample] = fly(f, rng)
        for s in ss:
            if s.track is not None:
                total += 1
                over += s.track.range_lower_m > float(np.linalg.norm(s.truth_ned_m))
        for t_s, acc in ((2.0, low2), (3.0, low3)):
            s = at_time(ss, t_s)
            if s.track is None:
                continue
            truth = float(np.linalg.norm(s.truth_ned_m))
            acc.append(s.track.range_lower_m / truth)
            if t_s == 2.0 and truth > 1.5 and s.track.range_lower_m < 0.6:
                block += 1
            if t_s == 3.0:
                err3.append((s.track.range_m - truth) / truth)
                valid += s.track.range_valid
    return {
        "over": over / max(total, 1),
        "low2": float(np.median(low2)),
        "low3": float(np.median(low3)),
        "min2": float(np.min(low2)),
        "block": block / runs,
        "rms3": float(np.sqrt(np.mean(np.square(err3)))),
        "valid": valid / runs,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--seed", type=int, default=1)
    a = ap.parse_args()
    print(
        f"{a.runs} flights per row; lower = range_lower_m at distance_probability 0.99\n"
        "| noise | scenario | lower > truth (all outputs) | median lower/true 2 s | 3 s "
        "| min 2 s | < 0.6 m at 2 s | range RMS 3 s | valid 3 s |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    for noise in NOISES:
        label = f"{noise[0]}" if noise[0] != "gaussian" else f"Gaussian {noise[1]:g} ticks"
        for i, row in enumerate(ROWS):
            st = _stats(row, noise, a.runs, a.seed + 17 * i)
            print(
                f"| {label} | {row.name} | {100 * st['over']:.2f} % | {st['low2']:.2f} "
                f"| {st['low3']:.2f} | {st['min2']:.2f} | {100 * st['block']:.0f} % "
                f"| {100 * st['rms3']:.0f} % | {100 * st['valid']:.0f} % |",
                flush=True,
            )


if __name__ == "__main__":
    main()
