"""Campaign throughput: packets per second of each job kind, serial and with 2 processes.

Run: ``.venv/bin/python benchmarks/bench_campaign.py [--quick]``. Prints, per job kind and
solver, the packets simulated and solved per second of job time (one core), and the wall time
of the same job list on 1 and 2 worker processes (the speed-up the ``--workers`` flag gives).
The numbers are noisy on a shared machine; quote medians of a quiet run.
"""

from __future__ import annotations

import argparse
import collections
import time

from uwb_companion.sim.campaign import (
    SCALES,
    AverageJob,
    CampaignPlan,
    Job,
    MaxMinJob,
    SearchJob,
    TrackerJob,
    parse_architecture,
    plan_campaign,
    run_jobs,
)


def _packets(job: Job) -> int:
    if isinstance(job, AverageJob):
        return job.packets
    if isinstance(job, MaxMinJob):
        return job.centres * (1 + job.samples * len(job.deltas_m))
    if isinstance(job, TrackerJob):
        return job.positions * max(job.checkpoints)
    if isinstance(job, SearchJob):
        return job.candidates
    return 3 * job.grid * job.grid  # SliceJob


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="the smoke scale (seconds)")
    args = ap.parse_args()
    scale = SCALES["smoke" if args.quick else "quick"]
    plan = CampaignPlan(
        architectures=(parse_architecture("a0s5S25"), parse_architecture("a5s5S40")),
        scale=scale,
        seed=1,
    )
    jobs = plan_campaign(plan)
    t = time.perf_counter()
    results = run_jobs(jobs, plan.seed)
    serial_s = time.perf_counter() - t
    per: dict[tuple[str, str], list[float]] = collections.defaultdict(lambda: [0.0, 0.0, 0.0])
    for job, res in zip(jobs, results, strict=True):
        key = (type(job).__name__, getattr(job, "solver", "default"))
        per[key][0] += 1
        per[key][1] += res.elapsed_s
        per[key][2] += _packets(job)
    print(f"scale {scale.name}: {len(jobs)} jobs, {sum(_packets(j) for j in jobs):,} packets")
    print(f"{'job kind':<12} {'solver':<12} {'jobs':>5} {'packets':>10} {'job s':>8} {'pkt/s':>10}")
    for (kind, solver), (n, sec, pk) in sorted(per.items()):
        rate = pk / sec if sec > 0 else float("nan")
        print(f"{kind:<12} {solver:<12} {int(n):>5} {int(pk):>10,} {sec:>8.2f} {rate:>10,.0f}")
    t = time.perf_counter()
    run_jobs(jobs, plan.seed, workers=2)
    pooled_s = time.perf_counter() - t
    print(
        f"wall: 1 process {serial_s:.1f} s, 2 processes {pooled_s:.1f} s "
        f"(speed-up {serial_s / pooled_s:.2f}x, process start-up included)"
    )


if __name__ == "__main__":
    main()
