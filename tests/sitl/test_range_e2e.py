"""End to end, protocol 2: ranges for moving neighbours, and distances that never block.

Three separate processes, nothing of ours mocked: ``simulate --slcan-pty --protocol 2`` (the
board and a swarm whose packets carry each neighbour's state), the daemon (``run``), and the mock
autopilot on mavsdk, which decodes what the daemon sends. The simulator's truth CSV says where
each neighbour was; every distance the autopilot received is checked against it.
"""

from __future__ import annotations

import asyncio
import csv
import math
import signal
from collections import defaultdict
from pathlib import Path

import pytest

from tests.mock_autopilot import MockAutopilot
from tests.sitl.harness import (
    free_udp_port,
    reaped,
    start_daemon,
    start_simulate,
    wait_for,
    write_config,
)
from uwb_companion.io.mcap_source import read_topic

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120), pytest.mark.xdist_group("sitl")]

NEIGHBOURS = 3


def _truth_ranges(path: Path) -> dict[int, list[float]]:
    out: dict[int, list[float]] = defaultdict(list)
    with path.open() as f:
        for row in csv.DictReader(f):
            out[int(row["emitter_id"])].append(float(row["range_m"]))
    return out


@pytest.mark.parametrize("fd", [True, False], ids=["fd", "classic"])
async def test_moving_neighbours_get_ranges_and_distances_never_block(
    tmp_path: Path, fd: bool
) -> None:
    link = tmp_path / "uwb-tty"
    truth_csv = tmp_path / "truth.csv"
    sim_cfg = tmp_path / "sim.toml"
    # neighbours circling at 1.7-2.6 m/s (4 m circles around points 8 m away: 4-12 m from
    # us), every one with a payload
    sim_cfg.write_text(
        """
[sim]
motion = "circle"
circle_radius_m = 4.0
circle_period_s = 12.0
distance_min_m = 4.0
distance_max_m = 8.0
payload_absent_neighbours = 0
own_motion = "static"
"""
    )
    port = free_udp_port()
    record_dir = tmp_path / "logs"
    sim_args = ["--config", str(sim_cfg), "--neighbours", str(NEIGHBOURS), "--rate-hz", "10"]
    sim_args += ["--seed", "5", "--protocol", "2", "--truth-csv", str(truth_csv)]
    sim_args += ["--fd"] if fd else ["--classic"]
    sim, _pty = start_simulate(link, tmp_path / "sim.log", *sim_args)
    cfg = write_config(
        tmp_path / "cfg.toml", link=link, fd=fd, mavlink_port=port, record_dir=record_dir
    )
    daemon = start_daemon(cfg, tmp_path / "daemon.log")
    with reaped(sim, daemon):
        async with MockAutopilot(link_port=port) as mock:

            def ids() -> set[int]:
                return {
                    int(r.fields["obstacle_id"])
                    for r in mock.of("OBSTACLE_DISTANCE_3D")
                    if float(r.fields["x"]) != 0.0
                }

            try:
                await wait_for(lambda: len(ids()) == NEIGHBOURS, 30.0, "all neighbours out")
            except AssertionError:
                raise AssertionError(daemon.log()[-4000:]) from None
            t0 = mock.boot_ms()
            await asyncio.sleep(10.0)
            # from 4 s after the first output on: what a swarm that has flown for a moment gets
            obstacles = [r for r in mock.of("OBSTACLE_DISTANCE_3D") if r.boot_ms >= t0 + 4000]
            neighbours = [r for r in mock.of("UWB_NEIGHBOUR") if r.boot_ms >= t0 + 5000]
        daemon.signal(signal.SIGTERM)
        assert await asyncio.to_thread(daemon.wait, 10.0) == 0, daemon.log()[-3000:]
        sim.signal(signal.SIGTERM)
        assert await asyncio.to_thread(sim.wait, 10.0) == 0
    truth = _truth_ranges(truth_csv)
    assert set(truth) == set(range(1, NEIGHBOURS + 1))
    # Distances that never block: every neighbour is > 2.5 m away all the time, and no
    # OBSTACLE_DISTANCE_3D from 4 s on says closer than ArduPilot's 0.6 m pre-arm distance
    # (before, with curvature only, the bound may sit at 0.5 m: docs/tracker.md); and none says
    # farther than the neighbour ever was (the lower bound holds).
    sent: dict[int, list[float]] = defaultdict(list)
    for r in obstacles:
        f = r.fields
        if float(f["x"]) == 0.0 and float(f["y"]) == 0.0 and float(f["z"]) == 0.0:
            continue  # keepalive
        d = math.sqrt(float(f["x"]) ** 2 + float(f["y"]) ** 2 + float(f["z"]) ** 2)
        sent[int(f["obstacle_id"])].append(d)
    for nid, ds in sent.items():
        assert min(truth[nid]) > 2.5
        assert min(ds) >= 0.6, (nid, min(ds))
        assert max(ds) <= max(truth[nid]), (nid, max(ds), max(truth[nid]))
        # usable: not pinned far below the truth either
        ds_sorted = sorted(ds)
        median = ds_sorted[len(ds_sorted) // 2]
        assert median >= 0.4 * min(truth[nid]), (nid, median, min(truth[nid]))
    # Ranges for moving neighbours: UWB_NEIGHBOUR carries a valid range for each of them,
    # within the band their truth covers (± 30 %).
    flag_valid = 1  # UWB_NEIGHBOUR_FLAGS_RANGE_VALID
    for nid in truth:
        mine = [r.fields for r in neighbours if int(r.fields["neighbour_id"]) == nid]
        valid = [float(f["range"]) for f in mine if int(f["flags"]) & flag_valid]
        assert len(valid) >= 0.5 * len(mine), (nid, len(valid), len(mine))
        lo, hi = min(truth[nid]), max(truth[nid])
        assert all(0.7 * lo <= r <= 1.3 * hi for r in valid), (nid, lo, hi, valid[-5:])
    # Both directions of the payload: the neighbours' states reached the pipeline, ours the board.
    files = sorted(record_dir.glob("*.mcap"))
    assert len(files) == 1
    diag = [m for _t, m in read_topic(files[0], "/diagnostics")]
    last = diag[-1]["stats"]
    assert last["pipeline.payloads"] > 100
    assert last.get("pipeline.payload_invalid", 0) == 0
    assert last["beacon.frames_sent"] > 0
    assert last["beacon.sent"] > 0
    assert "first BEACON_PAYLOAD taken" in sim.log()  # the board got our state
