"""Simulator throughput: vectorised arrivals for campaigns, and the swarm + board frame path.

Run: ``.venv/bin/python benchmarks/bench_sim.py [--quick]``. Prints the median CPU time of 3
runs (single-threaded numpy; the machine is shared: re-run near a target).
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from functools import partial

import numpy as np

from uwb_companion.config import SimConfig
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.sim.board import SimBoard, iter_sim_frames
from uwb_companion.sim.noise import noise_model, simulate_arrivals_s
from uwb_companion.sim.swarm import Swarm


def _median_s(fn: Callable[[], object], runs: int = 3) -> float:
    """Median CPU time of this process (``time.process_time``): on a shared, loaded machine
    the wall time mostly measures the other processes."""
    times = []
    for _ in range(runs):
        t = time.process_time()
        fn()
        times.append(time.process_time() - t)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="smaller sizes")
    args = ap.parse_args()
    n = 200_000 if args.quick else 1_000_000
    rx = thomson_layout_m(5, 0.25)
    rng = np.random.default_rng(1)
    e = rng.normal(size=(n, 3)) * 5.0
    models = {
        "uniform a=5": noise_model("uniform", 5),
        "gaussian 10": noise_model("gaussian", 10),
        "dw1000-measured nlos 0.1 miss 0.05": noise_model(
            "dw1000-measured", nlos_fraction=0.1, miss_probability=0.05
        ),
        "measured + orientation bias 9": noise_model("dw1000-measured", orientation_bias_ticks=9.0),
    }
    print(f"simulate_arrivals_s, {n} packets x 5 receivers (median CPU time of 3):")
    for name, m in models.items():
        dt = _median_s(partial(simulate_arrivals_s, e, rx, m, rng))
        print(f"  {name:<38} {dt:6.3f} s  = {n / dt / 1e6:5.2f} M packets/s")

    seconds = 10.0 if args.quick else 30.0
    for fd in (True, False):
        cfg = SimConfig(neighbours=50, rate_hz=20, collisions=True, fd=fd)

        def play(cfg: SimConfig = cfg) -> int:
            sw = Swarm(cfg, rx, rng=np.random.default_rng(2))
            board = SimBoard(0x300, cfg.fd, 5, 0, np.random.default_rng(3), clock=sw.clock)
            return sum(len(s.packets) for s in iter_sim_frames(sw, board, seconds, step_s=0.01))

        packets = play()
        dt = _median_s(play)
        print(
            f"swarm + board ({'FD' if fd else 'classic'}), 50 neighbours x 20 Hz, {seconds:g} s "
            f"sim, 10 ms steps: {packets} packets in {dt:.2f} s = {packets / dt:,.0f} packets/s "
            f"({seconds / dt:.1f}x real time, CPU)"
        )


if __name__ == "__main__":
    main()
