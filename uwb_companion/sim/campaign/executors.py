"""Campaign executors: run jobs in this process, a process pool or on a Dask cluster.

Stage: the simulation's shell (processes, Dask). Results come back **in job order**, not in
completion order, so a campaign's numbers do not depend on ``--workers`` or ``--cluster``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from multiprocessing import get_context
from typing import Any

from uwb_companion.sim.campaign.jobs import Job, JobResult, SearchJob
from uwb_companion.sim.campaign.plan import CampaignPlan, plan_campaign, plan_slices
from uwb_companion.sim.campaign.runners import run_job
from uwb_companion.sim.campaign.tables import CampaignTables, aggregate

__all__ = ["run_campaign", "run_jobs"]


def _run_job_pair(args: tuple[Job, int]) -> JobResult:
    return run_job(args[0], args[1])


def run_jobs(
    jobs: Sequence[Job],
    root_seed: int,
    *,
    workers: int = 1,
    client: Any = None,
    progress: Callable[[float], None] | None = None,
) -> list[JobResult]:
    """Run ``jobs`` and return their results **in job order**.

    - ``workers <= 1`` and no client: in this process, one after the other.
    - ``workers > 1``: a process pool (``spawn`` start method: no fork of a threaded parent),
      at most ``2 × workers`` jobs in flight so memory stays bounded for millions of packets.
    - ``client``: a ``dask.distributed.Client``; the same ``run_job`` calls run on its workers.

    ``progress(cost)`` is called as each job completes, with that job's cost estimate.
    """
    results: list[JobResult | None] = [None] * len(jobs)
    if client is not None:
        from distributed import as_completed

        futures = client.map(run_job, list(jobs), root_seed=root_seed, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        for fut in as_completed(futures):  # type: ignore[no-untyped-call,unused-ignore]  # typed only with dask installed
            i = index[fut.key]
            results[i] = fut.result()
            if progress is not None:
                progress(jobs[i].cost)
    elif workers <= 1:
        for i, job in enumerate(jobs):
            results[i] = run_job(job, root_seed)
            if progress is not None:
                progress(job.cost)
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
            pending: dict[Future[JobResult], int] = {}
            todo = iter(enumerate(jobs))
            exhausted = False
            while True:
                while not exhausted and len(pending) < 2 * workers:
                    nxt = next(todo, None)
                    if nxt is None:
                        exhausted = True
                        break
                    i, job = nxt
                    pending[pool.submit(_run_job_pair, (job, root_seed))] = i
                if not pending:
                    break
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    results[i] = fut.result()
                    if progress is not None:
                        progress(jobs[i].cost)
    out: list[JobResult] = []
    for i, r in enumerate(results):
        if r is None:  # pragma: no cover - every path fills every slot or raises
            raise RuntimeError(f"job {jobs[i].key} produced no result")
        out.append(r)
    return out


# ------------------------------------------------------------------------------------------
# Aggregation: job results -> tables (column name -> 1-D array), one per CSV


def run_campaign(
    plan: CampaignPlan,
    *,
    workers: int = 1,
    client: Any = None,
    progress: Callable[[float], None] | None = None,
    on_total: Callable[[float], None] | None = None,
) -> CampaignTables:
    """Plan, run (both phases) and aggregate a campaign.

    ``on_total(cost)`` is told the total cost of each phase before it starts (for a progress
    bar); ``progress(cost)`` as each job ends.
    """
    jobs = plan_campaign(plan)
    if on_total is not None:
        on_total(sum(j.cost for j in jobs))
    results = run_jobs(jobs, plan.seed, workers=workers, client=client, progress=progress)
    search = [r for j, r in zip(jobs, results, strict=True) if isinstance(j, SearchJob)]
    slice_jobs, centres, truly = plan_slices(plan, search)
    if on_total is not None and slice_jobs:
        on_total(sum(j.cost for j in slice_jobs))
    slice_results = run_jobs(
        slice_jobs, plan.seed, workers=workers, client=client, progress=progress
    )
    return aggregate(plan, jobs, results, slice_jobs, slice_results, centres, truly)
