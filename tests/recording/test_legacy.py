"""Recordings of format 1 (JSON /uwb/arrivals, /uwb/solutions, /uwb/tracks) still read.

``data/format1-json.mcap`` was written by the recorder before the binary per-packet topics
(3 simulated neighbours, 1.5 s, the sim run of ``simrun.py``)."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest

from tests.recording.simrun import record_sim_run, sim_config
from uwb_companion.commands.export import export_csv
from uwb_companion.commands.inspect import inspect_file
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile, read_can_frames, read_topic
from uwb_companion.replay import replay, resolve_config

LEGACY = Path(__file__).parent / "data" / "format1-json.mcap"
PER_PACKET = (sc.TOPIC_ARRIVALS, sc.TOPIC_SOLUTIONS, sc.TOPIC_TRACKS)


@pytest.fixture(scope="module")
def current(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path, _ = record_sim_run(
        tmp_path_factory.mktemp("cur"), sim_config(neighbours=3, rate_hz=20.0), duration_s=1.5
    )
    return path


def test_the_legacy_file_is_json_and_the_current_one_binary(current: Path) -> None:
    old = McapFile(LEGACY)
    old.scan()
    new = McapFile(current)
    new.scan()
    enc_old = {c.topic: c.message_encoding for c in old.channels.values()}
    enc_new = {c.topic: c.message_encoding for c in new.channels.values()}
    for topic in PER_PACKET:
        assert enc_old[topic] == "json"
        assert enc_new[topic] == "ros1"


def test_read_topic_gives_the_same_dicts_from_both_formats(current: Path) -> None:
    for topic in PER_PACKET:
        old = [d for _, d in read_topic(LEGACY, topic)]
        new = [d for _, d in read_topic(current, topic)]
        assert len(old) > 20
        assert len(new) > 20
        assert list(old[0]) == list(new[0]), topic  # same keys, same order
        for key, value in old[0].items():
            assert type(value) is type(new[0][key]) or value is None or new[0][key] is None


def test_replay_inspect_and_export_take_a_legacy_recording(tmp_path: Path) -> None:
    frames = list(read_can_frames(LEGACY))
    assert len(frames) > 80
    out = tmp_path / "out.mcap"
    summary = replay([LEGACY], resolve_config([LEGACY], None), out=out)
    assert summary.frames == len(frames)
    old = [d for _, d in read_topic(LEGACY, sc.TOPIC_SOLUTIONS)]
    new = [d for _, d in read_topic(out, sc.TOPIC_SOLUTIONS)]
    key = ("emitter_id", "seq", "host_time_ns", "ok")
    assert [tuple(d[k] for k in key) for d in new] == [tuple(d[k] for k in key) for d in old]
    # the same packets solved again (the solver may have moved in the last digits since)
    np.testing.assert_allclose(
        [d["direction"] for d in new], [d["direction"] for d in old], rtol=0, atol=1e-6
    )
    mf = McapFile(out)
    mf.scan()
    assert mf.complete
    assert {c.message_encoding for c in mf.channels.values() if c.topic in PER_PACKET} == {"ros1"}
    rep = inspect_file(LEGACY)
    assert rep.complete
    assert rep.channels[sc.TOPIC_SOLUTIONS].count == len(old)
    for path in (LEGACY, out):
        buf = io.StringIO()
        n = export_csv(path, sc.TOPIC_SOLUTIONS, buf)
        assert n == len(old)
        header = next(csv.reader(io.StringIO(buf.getvalue())))
        assert "covariance_m2_2_2" in header
        assert "direction_0" in header
