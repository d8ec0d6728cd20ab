from __future__ import annotations

import csv
import io
import json
import time
from pathlib import Path

import numpy as np
import pytest

from tests.recording import fakes
from uwb_companion.cli import main
from uwb_companion.commands.export import export_csv, flatten
from uwb_companion.commands.inspect import inspect_file
from uwb_companion.config import RecordingConfig
from uwb_companion.io import schemas as sc
from uwb_companion.io.recorder import Recorder


@pytest.fixture
def recording(tmp_path: Path) -> Path:
    cfg = RecordingConfig(dir=str(tmp_path), fsync=False, flush_interval_s=0.05, chunk_kib=8)
    rec = Recorder(cfg, {"software_version": "9.9", "dialect_version": "1"})
    rec.start()
    rng = np.random.default_rng(2)
    for k in range(50):
        t = 1_000_000_000 + k * 20_000_000
        rec.record_step(fakes.step(k, t, rng, packets=2), t)
        if k % 10 == 9:
            time.sleep(0.08)  # several periodic flushes: several chunks
    rec.record_diagnostics(
        {"board.head_timeout": 3, "pipeline.frames": 100, "x.ok": 0}, 2_000_000_000
    )
    rec.close()
    assert rec.path is not None
    return rec.path


def test_inspect_reports_channels_rates_duration_and_faults(recording: Path) -> None:
    rep = inspect_file(recording)
    assert rep.complete
    can = rep.channels[sc.TOPIC_CAN]
    assert can.count == 100
    assert can.rate_hz == pytest.approx(99 / (49 * 0.02 + 1e-9), rel=0.05)
    assert rep.duration_s == pytest.approx(1.0, abs=0.05)
    assert rep.faults == {"board.head_timeout": 3}
    text = rep.text()
    assert "/uwb/can" in text
    assert "software_version 9.9" in text


def test_inspect_cli_json_and_truncated_file(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cut = tmp_path / "cut.mcap.part"
    data = recording.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(SystemExit) as e:
        main(["inspect", str(recording), str(cut), "--json"])
    assert e.value.code == 0
    [full, part] = json.loads(capsys.readouterr().out)
    assert full["complete"]
    assert not part["complete"]
    assert part["truncated"]
    assert 0 < part["messages"] < full["messages"]
    with pytest.raises(SystemExit) as e:
        main(["inspect", str(cut)])
    assert "NOT CLOSED CLEANLY" in capsys.readouterr().out


def test_flatten_names() -> None:
    assert flatten({"a": {"b": 1}, "m": [[1, 2], [3, 4]], "n": None}) == {
        "a.b": 1,
        "m_0_0": 1,
        "m_0_1": 2,
        "m_1_0": 3,
        "m_1_1": 4,
        "n": None,
    }


def test_export_csv_flat_columns(recording: Path, tmp_path: Path) -> None:
    buf = io.StringIO()
    n = export_csv(recording, sc.TOPIC_SOLUTIONS, buf)
    assert n == 100
    rows = list(csv.DictReader(io.StringIO(buf.getvalue())))
    assert len(rows) == 100
    r = rows[0]
    assert {"log_time_ns", "emitter_id", "position_m_0", "covariance_m2_2_2", "range_valid"} <= set(
        r
    )
    assert r["residual_s"] == ""  # NaN -> null -> empty cell
    float(r["position_m_0"])
    out = tmp_path / "can.csv"
    with pytest.raises(SystemExit) as e:
        main(["export", str(recording), "--topic", "/uwb/can", "--csv", str(out)])
    assert e.value.code == 0
    with out.open() as f:
        can = list(csv.DictReader(f))
    assert len(can) == 100
    assert can[1]["is_fd"] == "True"
    assert len(bytes.fromhex(can[1]["data"])) == 64


def test_export_unknown_topic_is_an_error(
    recording: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(SystemExit) as e:
        main(["export", str(recording), "--topic", "/nope", "--csv", str(tmp_path / "x.csv")])
    assert e.value.code == 1
    assert "no topic '/nope'" in capsys.readouterr().err
