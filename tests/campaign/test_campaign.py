"""The campaign: architectures, seeding, executors (serial, processes, Dask) and one smoke run."""

from __future__ import annotations

import csv
import itertools
import math
from pathlib import Path

import numpy as np
import pytest

from uwb_companion.cli import main
from uwb_companion.sim.campaign import (
    SCALES,
    AverageJob,
    CampaignPlan,
    Job,
    JobResult,
    MaxMinJob,
    SearchJob,
    TrackerJob,
    architecture_from_file,
    job_seed,
    parse_architecture,
    plan_campaign,
    run_jobs,
)


def _read_csv(path: Path) -> list[dict[str, str]]:
    with path.open(encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def test_parse_architecture_paper_names() -> None:
    a = parse_architecture("a0s5S25")
    assert len(a.receivers_m) == 5
    assert a.radius_m == pytest.approx(0.25)
    assert a.noise == "uniform"
    assert a.noise_ticks == 0
    b = parse_architecture("a5s5S40", noise="dw1000-measured")
    assert b.radius_m == pytest.approx(0.40)
    assert b.noise == "dw1000-measured"
    assert len(parse_architecture("a2s6S25").receivers_m) == 6
    assert len(parse_architecture("a4s4S25").receivers_m) == 4
    # σ: uniform integer in [-a, a] has √(a(a+1)/3); a0 keeps the quantisation's 1/√12 tick.
    assert parse_architecture("a4s4S25").sigma_s() == pytest.approx(
        math.sqrt(4 * 5 / 3) * 15.650040064e-12
    )
    assert parse_architecture("a0s5S25").sigma_s() == pytest.approx(
        15.650040064e-12 / math.sqrt(12)
    )


@pytest.mark.parametrize("bad", ["a0s5", "s5S25", "a0s7S25", "a0s5S0", "x", "a-1s5S25"])
def test_parse_architecture_rejects(bad: str) -> None:
    with pytest.raises(ValueError, match=r"aXsYSZ|receiver count|S must be"):
        parse_architecture(bad)


def test_architecture_from_config_file(tmp_path: Path) -> None:
    f = tmp_path / "wide.toml"
    f.write_text(
        "[receivers]\ncount = 6\nradius_m = 0.3\n[sim]\nnoise = 'gaussian'\nnoise_ticks = 7.0\n",
        encoding="utf-8",
    )
    a = architecture_from_file(f)
    assert a.name == "wide"
    assert len(a.receivers_m) == 6
    assert a.radius_m == pytest.approx(0.3)
    assert (a.noise, a.noise_ticks) == ("gaussian", 7.0)
    assert architecture_from_file(f, noise="uniform").noise == "uniform"


def test_job_seed_depends_on_key_and_seed_only() -> None:
    a = job_seed(7, "average|x|1").generate_state(4)
    assert np.array_equal(a, job_seed(7, "average|x|1").generate_state(4))
    assert not np.array_equal(a, job_seed(8, "average|x|1").generate_state(4))
    assert not np.array_equal(a, job_seed(7, "average|x|2").generate_state(4))


def test_plan_takes_any_method_of_the_table() -> None:
    """Any row of ``solver.METHODS`` runs in a campaign (scan-lm was refused: the plan checked
    Figure 11's list); the slow ones get the slow packet counts; Figure 11's stay the default."""
    arch = (parse_architecture("a4s4S25"),)
    scale = SCALES["smoke"]
    assert CampaignPlan(architectures=arch, scale=scale, seed=1).solvers == (
        "nelder-mead",
        "default",
        "toa",
    )
    plan = CampaignPlan(architectures=arch, scale=scale, seed=1, solvers=("scan-lm", "default"))
    jobs = [j for j in plan_campaign(plan) if isinstance(j, AverageJob)]
    per_solver = {s: sum(j.packets for j in jobs if j.solver == s) for s in plan.solvers}
    n_d = len(scale.distances_m)
    assert per_solver == {
        "scan-lm": n_d * scale.average_packets_nm,
        "default": n_d * scale.average_packets,
    }
    with pytest.raises(ValueError, match="unknown solver"):
        CampaignPlan(architectures=arch, scale=scale, seed=1, solvers=("simplex",))  # type: ignore[arg-type]


def _sample_jobs() -> list[Job]:
    """A few jobs of every first-phase kind from the smoke plan (small, seconds in all)."""
    plan = CampaignPlan(
        architectures=(parse_architecture("a4s4S25"), parse_architecture("a0s5S25")),
        scale=SCALES["smoke"],
        seed=11,
    )
    jobs = plan_campaign(plan)
    picked: list[Job] = []
    for kind in (AverageJob, MaxMinJob, TrackerJob, SearchJob):
        of_kind = [j for j in jobs if isinstance(j, kind)]
        picked.extend(of_kind[:2] + of_kind[-1:])
    return picked


def _same(a: list[JobResult], b: list[JobResult]) -> None:
    assert [r.key for r in a] == [r.key for r in b]
    for ra, rb in zip(a, b, strict=True):
        assert ra.arrays.keys() == rb.arrays.keys()
        for k in ra.arrays:
            np.testing.assert_array_equal(ra.arrays[k], rb.arrays[k], err_msg=f"{ra.key}: {k}")


@pytest.mark.slow
def test_results_do_not_depend_on_workers_or_order() -> None:
    jobs = _sample_jobs()
    serial = run_jobs(jobs, 5)
    # Two processes, jobs submitted in the reverse order: the same numbers, in the order asked.
    pooled = run_jobs(jobs[::-1], 5, workers=2)
    _same(serial, pooled[::-1])
    other = run_jobs(jobs[:1], 6)
    assert not np.array_equal(other[0].arrays["angle_rad"], serial[0].arrays["angle_rad"])


def test_dask_runs_the_same_jobs() -> None:
    distributed = pytest.importorskip("distributed")
    jobs = _sample_jobs()[:4]
    serial = run_jobs(jobs, 3)
    with distributed.Client(processes=False, n_workers=1, threads_per_worker=2) as client:
        on_dask = run_jobs(jobs, 3, client=client)
    _same(serial, on_dask)


@pytest.mark.slow
def test_smoke_campaign_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "camp"
    args = ["campaign", "--scale", "smoke", "--out", str(out), "--seed", "4", "--workers", "2"]
    with pytest.raises(SystemExit) as exit_info:
        main([*args, "--no-progress"])
    assert exit_info.value.code == 0
    for name in (
        "average_error.csv",
        "maxmin_error.csv",
        "slices.csv",
        "tracker_error.csv",
        "solver_cost.csv",
        "swarm_size.csv",
        "campaign.json",
        "report.md",
        "fig11_average_error.png",
        "fig07_09_maxmin_a0s5S25.png",
        "fig07_09_maxmin_a5s5S40.png",
        "fig10_slices.png",
        "fig_tracker.png",
        "fig_swarm_size.png",
    ):
        p = out / name
        assert p.is_file(), name
        assert p.stat().st_size > 0, name
        if name.endswith(".png"):
            assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    avg = _read_csv(out / "average_error.csv")
    configs = {r["config"] for r in avg}
    assert configs == {"a0s5S25", "a4s4S25", "a2s6S25", "a5s5S40"}
    assert {r["solver"] for r in avg} == {"nelder-mead", "default", "toa"}
    for r in avg:
        if r["solver"] == "default":
            # Ours: a direction for every packet with >= 4 receivers.
            assert float(r["nonconvergence_pct"]) == 0.0, r
        angle = float(r["angle_mean_deg"])
        assert math.isfinite(angle), r
        assert 0 <= angle < 30, r
    # a0s5S25 beyond 5 m: the direction is well below a degree (the paper: 0.5° worst case).
    far = [
        float(r["angle_mean_deg"])
        for r in avg
        if r["config"] == "a0s5S25" and r["solver"] == "default" and float(r["distance_m"]) >= 5
    ]
    assert far
    assert max(far) < 1.0
    # ToA knows the emission time: its distance error stays small at every distance.
    toa = [float(r["distance_mean_m"]) for r in avg if r["solver"] == "toa"]
    assert max(toa) < 0.5

    mm = _read_csv(out / "maxmin_error.csv")
    for cfg in configs:
        for solver in ("default", "toa"):
            rows = sorted(
                (r for r in mm if r["config"] == cfg and r["solver"] == solver),
                key=lambda r: float(r["delta_m"]),
            )
            assert [float(r["delta_m"]) for r in rows] == [0.0, *SCALES["smoke"].deltas_m]
            vals = [float(r["maxmin_angle_deg"]) for r in rows]
            # A larger ball contains the smaller one: the minimal error cannot grow with δ.
            assert all(b <= a + 1e-12 for a, b in itertools.pairwise(vals)), vals
            for r in rows:
                full = float(r["maxmin_angle_deg"])
                # Fewer centres can only lower a maximum; fewer samples only raise a minimum.
                assert float(r["half_centres_maxmin_angle_deg"]) <= full + 1e-12
                assert float(r["half_samples_maxmin_angle_deg"]) >= full - 1e-12

    sl = _read_csv(out / "slices.csv")
    assert sl
    assert {r["plane"] for r in sl} == {"xy", "xz", "yz"}
    tr = _read_csv(out / "tracker_error.csv")
    assert {int(r["packets"]) for r in tr} == {1, *SCALES["smoke"].tracker_packets}
    report = (out / "report.md").read_text(encoding="utf-8")
    for needle in ("0.5°", "> 4 m", "15 %", "Stability check", "fig10_slices.png", "Swarm"):
        assert needle in report, needle


@pytest.mark.slow
def test_cli_same_seed_same_files_whatever_the_workers(tmp_path: Path) -> None:
    base = [
        "campaign",
        "--scale",
        "smoke",
        "--configs",
        "a2s6S25",
        "--solvers",
        "default,toa",
        "--no-tracker",
        "--no-progress",
        "--seed",
        "9",
    ]
    for workers, name in ((1, "w1"), (2, "w2")):
        with pytest.raises(SystemExit) as exit_info:
            main([*base, "--workers", str(workers), "--out", str(tmp_path / name)])
        assert exit_info.value.code == 0
    # Everything but the machine's timings is a function of the seed.
    for csv_name in ("average_error.csv", "maxmin_error.csv"):
        a = (tmp_path / "w1" / csv_name).read_bytes()
        assert a == (tmp_path / "w2" / csv_name).read_bytes(), csv_name
        assert len(a.splitlines()) > 2, csv_name
