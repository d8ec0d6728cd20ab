"""Replay speed (issue 5: >= 20,000 packets/s through the full pipeline, exact).

The recordings replayed are the daemon's own, made as in flight: ``bench_daemon``'s three
processes (``simulate --slcan-pty`` with 20 neighbours on CAN FD -> ``run`` recording ->
a UDP autopilot streaming attitude and position) at each rate for ``--seconds``. Each is then
replayed ``--repeats`` times with ``uwb-companion replay FILE --out OUT`` (a fresh process each
time, as a user runs it); the figure is the summary's packets/s (the clock starts once the
kernels are loaded), median of the repeats. A simulated recording with ``/sim/truth``
(``tests/recording/simrun.py``, 20 neighbours at 100 Hz each) is replayed too.

Run: ``.venv/bin/python benchmarks/bench_replay.py [--rates 2000,5500] [--seconds 10]
[--repeats 3]``.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # run as a script: benchmarks/ is a namespace package of the repo

from benchmarks import bench_daemon  # noqa: E402


def _replay(path: Path, out: Path) -> tuple[float, int, int]:
    """(packets/s, packets, steps) from one ``replay`` run."""
    r = subprocess.run(
        [sys.executable, "-m", "uwb_companion", "replay", str(path), "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=600, check=True,
    )  # fmt: skip
    speed = re.search(r"speed: ([\d,]+) packets/s", r.stdout)
    packets = re.search(r"packets \(arrival sets\) (\d+)", r.stdout)
    steps = re.search(r"steps (\d+)", r.stdout)
    if speed is None or packets is None or steps is None:
        raise SystemExit(f"unexpected replay output:\n{r.stdout}\n{r.stderr[-2000:]}")
    return float(speed.group(1).replace(",", "")), int(packets.group(1)), int(steps.group(1))


def _row(name: str, path: Path, repeats: int, work: Path) -> None:
    runs = [_replay(path, work / "out.mcap") for _ in range(repeats)]
    speeds = [r[0] for r in runs]
    _, packets, steps = runs[0]
    print(
        f"{name:<44} {packets:>8} {packets / max(steps, 1):>8.1f} "
        f"{statistics.median(speeds):>10,.0f} {min(speeds):>10,.0f} {max(speeds):>10,.0f}",
        flush=True,
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rates", default="2000,5500")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args()
    print(f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}")
    print(
        f"{'recording':<44} {'packets':>8} {'pkt/step':>8} {'median/s':>10} "
        f"{'min/s':>10} {'max/s':>10}"
    )
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        for rate in (float(r) for r in args.rates.split(",")):
            bench_daemon.run_rate(rate, args.seconds, work, None, True)
            rec = sorted((work / f"logs-{int(rate)}").glob("*.mcap"))[-1]
            _row(f"daemon, 20 neighbours at {rate:,.0f} packets/s", rec, args.repeats, work)
        sys.path.insert(0, str(REPO))
        from tests.recording.simrun import record_sim_run, sim_config

        sim_dir = work / "sim"
        sim_dir.mkdir()
        rec, _ = record_sim_run(
            sim_dir, sim_config(neighbours=20, rate_hz=100.0), duration_s=args.seconds
        )
        _row("simulated with /sim/truth, 20 x 100 Hz", rec, args.repeats, work)


if __name__ == "__main__":
    main()
