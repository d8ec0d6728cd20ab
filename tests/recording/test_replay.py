from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest

from tests.recording.simrun import record_sim_run, sim_config
from uwb_companion.cli import main
from uwb_companion.commands.replay import replay, resolve_config
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile, read_topic


def _raw(path: Path, topic: str) -> list[tuple[int, int, bytes]]:
    return [(m.log_time_ns, m.publish_time_ns, m.data) for m in McapFile(path).messages([topic])]


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, int]]:
    d = tmp_path_factory.mktemp("rec")
    path, pipe = record_sim_run(d, sim_config(neighbours=4, rate_hz=20.0), duration_s=3.0)
    return path, pipe.counters()


def test_golden_replay_reproduces_solutions_exactly(
    recorded: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    path, live = recorded
    out = tmp_path / "out.mcap"
    cfg = resolve_config([path], None)
    assert "recorded config" in cfg.source
    summary = replay([path], cfg, out=out)
    live_sol = _raw(path, sc.TOPIC_SOLUTIONS)
    assert len(live_sol) > 100
    assert _raw(out, sc.TOPIC_SOLUTIONS) == live_sol
    assert _raw(out, sc.TOPIC_ARRIVALS) == _raw(path, sc.TOPIC_ARRIVALS)
    assert _raw(out, sc.TOPIC_CAN) == _raw(path, sc.TOPIC_CAN)
    assert _raw(out, sc.TOPIC_BOARD) == _raw(path, sc.TOPIC_BOARD)
    assert _raw(out, sc.TOPIC_TRACKS) == _raw(path, sc.TOPIC_TRACKS)
    assert summary.frames == live["pipeline.frames"]
    assert summary.solved == live["pipeline.solved"]
    assert summary.counters["pipeline.solved"] == live["pipeline.solved"]
    assert summary.truth is not None
    assert summary.truth.matched == summary.solved_ok
    assert summary.truth.direction_rms_deg < 20.0  # CRB at sigma 10 ticks, R 0.25 m: ~8 deg/axis
    # OUT is itself a complete recording: every derived channel, scene and diagnostics too.
    mf = McapFile(out)
    topics = {m.topic for m in mf.messages()}
    assert mf.complete
    assert {sc.TOPIC_SCENE, sc.TOPIC_DIAGNOSTICS, sc.TOPIC_TRUTH, sc.TOPIC_MAVLINK_RX} <= topics


def test_replay_of_a_truncated_part_file(
    recorded: tuple[Path, dict[str, int]], tmp_path: Path
) -> None:
    path, _ = recorded
    part = tmp_path / "cut.mcap.part"
    data = path.read_bytes()
    part.write_bytes(data[: len(data) * 2 // 3])
    summary = replay([part], resolve_config([part], None))
    assert summary.truncated_inputs == [str(part)]
    full = sum(1 for _ in read_topic(path, sc.TOPIC_CAN))
    assert 0 < summary.frames < full


def test_replay_cli_prints_a_summary(
    recorded: tuple[Path, dict[str, int]], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _ = recorded
    out = tmp_path / "o.mcap"
    short = tmp_path / "short.mcap.part"  # nelder-mead is slow: a sixth of the recording
    data = path.read_bytes()
    short.write_bytes(data[: len(data) // 6])
    with pytest.raises(SystemExit) as e:
        main(["replay", str(short), "--out", str(out), "--solver", "nelder-mead"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    assert "solver: nelder-mead" in text
    assert "truncated" in text
    assert "vs /sim/truth" in text
    assert "packets/s" in text
    assert out.exists()
    with pytest.raises(SystemExit) as e:
        main(["replay", str(path), "--json"])
    assert e.value.code == 0
    d = json.loads(capsys.readouterr().out)
    assert d["solved"] > 0
    assert d["truth"]["matched"] > 0


def test_replay_missing_file_is_an_error(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        main(["replay", str(tmp_path / "none.mcap")])
    assert e.value.code == 1
    assert "no such file" in capsys.readouterr().err


def test_replay_with_config_file(recorded: tuple[Path, dict[str, int]], tmp_path: Path) -> None:
    path, _ = recorded
    cfgfile = tmp_path / "c.toml"
    shutil.copy(Path(__file__).resolve().parents[2] / "config" / "default.toml", cfgfile)
    cfg = resolve_config([path], cfgfile)
    assert cfg.source == str(cfgfile)


def test_replay_of_a_rotated_series_matches_the_live_run(tmp_path: Path) -> None:
    _, _ = record_sim_run(
        tmp_path, sim_config(neighbours=3, rate_hz=20.0), duration_s=1.5, max_file_mb=0.04
    )
    files = sorted(tmp_path.glob("uwb-*.mcap"))
    assert len(files) >= 2
    out = tmp_path / "out" / "all.mcap"
    replay(files, resolve_config(files, None), out=out)
    live = [r for f in files for r in _raw(f, sc.TOPIC_SOLUTIONS)]
    assert len(live) > 50
    assert _raw(out, sc.TOPIC_SOLUTIONS) == live
    assert _raw(out, sc.TOPIC_TRACKS) == [r for f in files for r in _raw(f, sc.TOPIC_TRACKS)]


def test_recorded_config_this_version_rejects_names_the_fix(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from uwb_companion.config import RecordingConfig
    from uwb_companion.io.recorder import Recorder

    rec = Recorder(
        RecordingConfig(dir=str(tmp_path), fsync=False),
        {"config": json.dumps({"can": {"bogus": 1}}), "software_version": "0.0.1"},
    )
    rec.start()
    rec.close()
    assert rec.path is not None
    with pytest.raises(SystemExit) as e:
        main(["replay", str(rec.path)])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "unknown key [can].bogus" in err
    assert "--config FILE" in err
