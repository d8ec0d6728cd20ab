"""What ArduPilot's proximity library adds to our OBSTACLE_DISTANCE_3D stream: lag and linger.

Run:  .venv/bin/python benchmarks/bench_autopilot_lag.py [--quick] [--json]

Our real scheduler and builders (default config: OBSTACLE_DISTANCE_3D at 20 Hz) feed the model of
ArduPilot master in ``tests/ardupilot_proximity.py`` (the scan committed when the next one starts,
PRX_FILT's per-face low-pass, the 1 s face timeout checked every 750 ms). The neighbour is sent
at its **true** distance (a perfect estimate), so every figure is the autopilot's own doing; the
link's latency (a few ms on a 921,600-baud serial port) is not included.

1. Closing: a neighbour straight ahead closes from 10 m at 1, 2 and 3 m/s. For each PRX_FILT
   (0.25 Hz default, 1, 2, 5 Hz, 0 = off) we report the distance simple avoidance reads (the
   face's filtered distance) when the truth is 2 m, its excess over the truth, and how late the
   avoidance distance crosses 2 m after the truth did (at 3 m/s the truth reaches contact
   0.67 s after 2 m). Medians (and max) over 25 start phases (0-48 ms of travel) against the
   20 Hz cycle.
2. Leaving: a neighbour in view until ``t_leave``, then only keepalives; the time from the last
   cycle that carried it to its face's invalidation, over 150 departure times spread over the
   750 ms check cadence (min, median, max).
3. PX4 for comparison (``tests/px4_collision.py``, OBSTACLE_DISTANCE at its default 10 Hz): the
   bin's distance when the truth is 2 m, and the same less the data's age times the speed
   (what ``_getVelocityCompensationAcceleration`` brakes for), over 25 phases (0-96 ms) of the
   10 Hz cycle.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import sys
from collections.abc import Callable
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.ardupilot_proximity import ProximityMav, ProximityParams
from tests.outputs.helpers import make_track
from tests.px4_collision import CollisionPrevention
from uwb_companion.config import MavlinkConfig, ObstacleDistanceConfig, UwbNeighbourConfig
from uwb_companion.model import Track
from uwb_companion.outputs import OutputKind, OutputScheduler

MS = 1_000_000
THRESHOLD_M = 2.0
START_M = 10.0
FACE_AHEAD = (2, 0)


def _config() -> MavlinkConfig:
    return dataclasses.replace(MavlinkConfig(), uwb_neighbour=UwbNeighbourConfig(enabled=False))


def _drive(
    ap: ProximityMav,
    tracks_at: Callable[[int], list[Track]],
    t0_ms: int,
    t1_ms: int,
    on_step: Callable[[int], None],
) -> None:
    """Our scheduler feeding ``ap`` from t0 to t1 (ms); ``on_step(t_ms)`` after every ms."""
    sched = OutputScheduler(_config(), start_ns=t0_ms * MS)
    for t_ms in range(t0_ms, t1_ms + 1):
        t = t_ms * MS
        if t >= sched.next_due_ns():
            live = [
                dataclasses.replace(x, host_time_ns=t, last_update_ns=t) for x in tracks_at(t_ms)
            ]
            for item in sched.poll(t, live, time_boot_ms=t_ms, time_usec=0, autopilot_time=True):
                if item.kind is OutputKind.OBSTACLE_DISTANCE_3D:
                    ap.handle_obstacle_distance_3d(item.message.to_dict(), now_ms=t_ms)
        on_step(t_ms)


def closing(speed_m_s: float, filt_hz: float, phase_ms: int) -> tuple[float, float]:
    """(avoidance distance when the truth is 2 m, how late it crosses 2 m in s).

    ``phase_ms`` moves the start point back by that much travel, so the moment the truth
    crosses 2 m falls at a different place in the 20 Hz cycle. Past contact the neighbour stays
    touching us (sent at the floor, min + 1 cm).
    """
    t0 = 1000
    start_m = START_M + speed_m_s * phase_ms * 1e-3
    t_truth_ms = t0 + round((start_m - THRESHOLD_M) / speed_m_s * 1000.0)
    ap = ProximityMav(params=ProximityParams(filt_hz=filt_hz))
    seen_at_truth: list[float] = []
    crossed: list[int] = []

    def at(t_ms: int) -> list[Track]:
        d = max(start_m - speed_m_s * (t_ms - t0) * 1e-3, 0.0)
        return [make_track(7, (max(d, 0.05), 0.0, 0.0), range_lower_m=d)]

    def step(t_ms: int) -> None:
        seen = ap.avoidance_distances(t_ms).get(FACE_AHEAD)
        if t_ms == t_truth_ms:
            seen_at_truth.append(seen if seen is not None else float("nan"))
        if t_ms >= t_truth_ms and not crossed and seen is not None and seen <= THRESHOLD_M:
            crossed.append(t_ms)

    _drive(ap, at, t0, t_truth_ms + 3000, step)
    late_s = (crossed[0] - t_truth_ms) * 1e-3 if crossed else float("inf")
    return seen_at_truth[0], late_s


def leaving(leave_ms: int) -> float:
    """Seconds from the last cycle that carried the neighbour to its face's invalidation."""
    ap = ProximityMav()
    present = make_track(3, (4.0, 0.0, 0.0), range_lower_m=4.0)
    last_sent: list[int] = []
    gone: list[int] = []

    def at(t_ms: int) -> list[Track]:
        return [present] if t_ms < leave_ms else []

    def step(t_ms: int) -> None:
        if t_ms < leave_ms and ap.last_3d_msg_time_boot_ms == t_ms:
            last_sent[:] = [t_ms]
        if t_ms >= leave_ms and not gone and FACE_AHEAD not in ap.avoidance_distances(t_ms):
            gone.append(t_ms)

    _drive(ap, at, 1000, leave_ms + 3000, step)
    return (gone[0] - last_sent[0]) * 1e-3


def px4_closing(speed_m_s: float, phase_ms: int) -> tuple[float, float]:
    """PX4: (bin distance when the truth is 2 m, the same less data age x speed)."""
    cfg = dataclasses.replace(
        _config(),
        obstacle_distance_3d=dataclasses.replace(
            MavlinkConfig().obstacle_distance_3d, enabled=False
        ),
        obstacle_distance=ObstacleDistanceConfig(enabled=True),
    )
    t0 = 1000
    start_m = START_M + speed_m_s * phase_ms * 1e-3
    t_truth_ms = t0 + round((start_m - THRESHOLD_M) / speed_m_s * 1000.0)
    sched = OutputScheduler(cfg, start_ns=t0 * MS)
    px4 = CollisionPrevention()
    for t_ms in range(t0, t_truth_ms + 1):
        t = t_ms * MS
        if t < sched.next_due_ns():
            continue
        d = start_m - speed_m_s * (t_ms - t0) * 1e-3
        live = [make_track(7, (d, 0.0, 0.0), range_lower_m=d, host_time_ns=t)]
        for item in sched.poll(t, live, time_boot_ms=t_ms, time_usec=0, autopilot_time=True):
            px4.handle_obstacle_distance(item.message.to_dict(), now_us=t_ms * 1000)
    now_us = t_truth_ms * 1000
    seen = px4.distances_cm[0] * 0.01
    age_s = (now_us - px4.data_timestamps_us[0]) * 1e-6
    return seen, seen - speed_m_s * age_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer phases and departures")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON")
    args = ap.parse_args()
    phases = range(0, 50, 10 if args.quick else 2)
    departures = range(3000, 3750, 25 if args.quick else 5)
    results: dict[str, object] = {}
    rows = []
    for speed in (1.0, 2.0, 3.0):
        for filt in (0.25, 1.0, 2.0, 5.0, 0.0):
            runs = [closing(speed, filt, p) for p in phases]
            seen = [r[0] for r in runs]
            late = [r[1] for r in runs]
            rows.append(
                {
                    "speed_m_s": speed,
                    "prx_filt_hz": filt,
                    "seen_at_2m_median_m": round(statistics.median(seen), 3),
                    "excess_median_m": round(statistics.median(seen) - THRESHOLD_M, 3),
                    "excess_max_m": round(max(seen) - THRESHOLD_M, 3),
                    "late_median_s": round(statistics.median(late), 3),
                    "late_max_s": round(max(late), 3),
                }
            )
    results["closing"] = rows
    px4_rows = []
    for speed in (1.0, 2.0, 3.0):
        runs = [px4_closing(speed, p) for p in range(0, 100, 20 if args.quick else 4)]
        px4_rows.append(
            {
                "speed_m_s": speed,
                "seen_at_2m_median_m": round(statistics.median(r[0] for r in runs), 3),
                "seen_at_2m_max_m": round(max(r[0] for r in runs), 3),
                "braked_for_median_m": round(statistics.median(r[1] for r in runs), 3),
            }
        )
    results["px4_closing"] = px4_rows
    linger = [leaving(t) for t in departures]
    results["linger_s"] = {
        "min": round(min(linger), 3),
        "median": round(statistics.median(linger), 3),
        "max": round(max(linger), 3),
        "departures": len(linger),
    }
    if args.json:
        print(json.dumps(results, indent=2))
        return
    print(f"closing from {START_M:.0f} m, sent at the true distance, OBSTACLE_DISTANCE_3D 20 Hz")
    print("speed  PRX_FILT  seen when true=2 m  excess (max)     crosses 2 m late by (max)")
    for r in rows:
        print(
            f"{r['speed_m_s']:4.1f}   {r['prx_filt_hz']:5.2f} Hz  {r['seen_at_2m_median_m']:6.2f} m"
            f"          {r['excess_median_m']:5.2f} m ({r['excess_max_m']:4.2f})"
            f"   {r['late_median_s']:5.3f} s ({r['late_max_s']:5.3f})"
        )
    print("PX4, OBSTACLE_DISTANCE 10 Hz: bin when true=2 m (max), less data age x speed")
    for r in px4_rows:
        print(
            f"{r['speed_m_s']:4.1f}   {r['seen_at_2m_median_m']:6.2f} m"
            f" ({r['seen_at_2m_max_m']:4.2f})   {r['braked_for_median_m']:6.2f} m"
        )
    li = results["linger_s"]
    assert isinstance(li, dict)
    print(
        f"a departed neighbour stays in the boundary {li['min']:.3f} to {li['max']:.3f} s "
        f"(median {li['median']:.3f}) after the last cycle that carried it "
        f"({li['departures']} departure times)"
    )


if __name__ == "__main__":
    main()
