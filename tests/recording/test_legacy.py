"""Recordings of format 1 (JSON /uwb/arrivals, /uwb/solutions, /uwb/tracks) still read.

``data/format1-json.mcap`` was written by the recorder before the binary per-packet topics
(3 simulated neighbours, 1.5 s, the sim run of ``simrun.py``)."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.recording.simrun import record_sim_run, sim_config
from uwb_companion.commands.export import export_csv
from uwb_companion.commands.inspect import inspect_file
from uwb_companion.geometry import receivers_from_config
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
    # the same packets solved again (the solver may have moved in the last digits since),
    # except rows the old solver left pinned on the receivers' sphere (an alias): those may
    # move, off the sphere and nearer the recorded truth (the plane-wave retry of a pinned
    # exterior fit, docs/solver.md)
    moved = [
        i
        for i, (a, b) in enumerate(zip(new, old, strict=True))
        if np.max(np.abs(np.subtract(a["direction"], b["direction"]))) > 1e-6
    ]
    assert len(moved) <= 2, moved
    for i in moved:
        _assert_left_the_sphere(new[i], old[i])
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


def _assert_left_the_sphere(new: dict[str, Any], old: dict[str, Any]) -> None:
    """A row whose direction changed was recorded on the receivers' sphere (range = the
    farthest receiver's distance, not valid), is no longer there, and is nearer the truth."""
    cfg = resolve_config([LEGACY], None)
    sphere_m = float(np.max(np.linalg.norm(receivers_from_config(cfg.receivers), axis=1)))
    assert abs(old["range_m"] - sphere_m) < 1e-9, old
    assert not old["range_valid"], old
    assert new["range_m"] > 1.01 * sphere_m, new
    truth = {
        (d["emitter_id"], d["seq"]): np.asarray(d["position_body_m"])
        for _, d in read_topic(LEGACY, "/sim/truth")
    }
    u = truth[(old["emitter_id"], old["seq"])]
    u = u / np.linalg.norm(u)

    def off_rad(d: dict[str, Any]) -> float:
        return float(np.arccos(np.clip(np.dot(d["direction"], u), -1.0, 1.0)))

    assert off_rad(new) < off_rad(old), (off_rad(new), off_rad(old))
