"""Protocol 2 in recordings: the payload is part of /uwb/arrivals; steps that only released sets
are on /uwb/steps; recordings from before (format 2, no payload field) still read and replay."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

from tests.recording import fakes
from tests.recording.simrun import record_sim_run, sim_config
from uwb_companion.board.payload import decode_neighbour_state
from uwb_companion.commands.export import export_csv
from uwb_companion.commands.inspect import inspect_file
from uwb_companion.config import Config, RecordingConfig, parse_config
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile, read_metadata, read_topic
from uwb_companion.io.recorder import Recorder, build_metadata
from uwb_companion.replay import replay

FORMAT2 = Path(__file__).parent / "data" / "format2-ros1.mcap"
"""Written by the recorder before protocol 2 (3 simulated neighbours, 1.5 s, simrun.py):
/uwb/arrivals records end after fp_power_dbm, the config has [board].expected_protocol_version."""


@pytest.fixture(scope="module")
def current(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path, _ = record_sim_run(
        tmp_path_factory.mktemp("p2"), sim_config(neighbours=3, rate_hz=20.0), duration_s=1.5
    )
    return path


def test_a_protocol_2_run_records_the_payloads(current: Path) -> None:
    arrivals = [d for _, d in read_topic(current, sc.TOPIC_ARRIVALS)]
    with_payload = [d for d in arrivals if d["payload"] is not None]
    assert len(with_payload) > len(arrivals) // 2
    for d in with_payload:
        state = decode_neighbour_state(bytes.fromhex(d["payload"]))
        assert np.isfinite(state.altitude_m)


def test_format_2_recordings_read_inspect_export_and_replay(tmp_path: Path) -> None:
    arrivals = [d for _, d in read_topic(FORMAT2, sc.TOPIC_ARRIVALS)]
    assert len(arrivals) > 50
    assert all(d["payload"] is None for d in arrivals)
    rep = inspect_file(FORMAT2)
    assert rep.complete
    assert "payloads" not in rep.to_dict()  # no payload seen: nothing to say
    buf = io.StringIO()
    assert export_csv(FORMAT2, sc.TOPIC_ARRIVALS, buf) == len(arrivals)
    header = next(csv.reader(io.StringIO(buf.getvalue())))
    assert "payload" in header
    # the recorded config names [board].expected_protocol_version: today's name is taken
    recorded = json.loads(read_metadata(FORMAT2)["run"]["config"])
    assert recorded["board"]["expected_protocol_version"] == 1
    assert parse_config({"board": recorded["board"]}).board.protocol_versions == (1,)
    out = tmp_path / "out.mcap"
    summary = replay([FORMAT2], Config(), out=out)
    assert summary.arrival_sets == len(arrivals)
    again = [d for _, d in read_topic(out, sc.TOPIC_ARRIVALS)]
    assert [{k: v for k, v in d.items() if k != "payload"} for d in again] == [
        {k: v for k, v in d.items() if k != "payload"} for d in arrivals
    ]


def test_inspect_and_export_show_the_payloads(current: Path) -> None:
    rep = inspect_file(current).to_dict()
    p = rep["payloads"]
    assert p["arrivals"] > 0
    assert 0 < p["with_payload"] <= p["arrivals"]
    assert p["formats"].get("1", 0) == p["with_payload"]
    assert "payload" in inspect_file(current).text()
    buf = io.StringIO()
    n = export_csv(current, sc.TOPIC_ARRIVALS, buf)
    rows = list(csv.DictReader(io.StringIO(buf.getvalue())))
    assert len(rows) == n
    decoded = [r for r in rows if r["payload"]]
    assert decoded
    for r in decoded:
        assert r["payload_format"] == "1"
        state = decode_neighbour_state(bytes.fromhex(r["payload"]))
        assert float(r["payload_state.altitude_m"]) == state.altitude_m
        assert float(r["payload_state.velocity_ned_m_s_2"]) == state.velocity_ned_m_s[2]
        assert int(r["payload_state.age_ms"]) == state.age_ms
    assert all(r["payload_state.altitude_m"] == "" for r in rows if not r["payload"])


def test_a_step_that_only_releases_sets_is_recorded_on_steps(tmp_path: Path) -> None:
    rec = Recorder(
        RecordingConfig(dir=str(tmp_path), fsync=False, flush_interval_s=0.05),
        build_metadata(Config()),
    )
    rec.start()
    rng = np.random.default_rng(3)
    s = fakes.step(0, 1_000_000_000, rng)
    rec.record_step(s, 1_000_000_005)
    # no frame read, one set released (it waited for its payload): /uwb/steps says so
    released = fakes.FakeStep(arrival_sets=[fakes.arrival(9, 1_000_000_000)])
    rec.record_step(released, 1_005_000_000)
    rec.close()
    assert rec.path is not None
    steps = [(m.log_time_ns, m.publish_time_ns, m.decode()) for m in McapFile(rec.path).messages()
             if m.topic == sc.TOPIC_STEPS]  # fmt: skip
    assert steps == [(1_005_000_000, 1_005_000_000, {"arrival_sets": 1})]
