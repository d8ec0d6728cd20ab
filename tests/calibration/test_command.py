"""``uwb-companion calibrate`` end to end: simulator -> CAN frames -> MCAP -> offsets."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from tests.calibration.recording import record_sweep, sweep_config
from uwb_companion.cli import main
from uwb_companion.config import load_config

OFFSETS = np.array([-31.0, 55.0, 12.0, -58.0, 40.0])
TRUE_REL = OFFSETS - OFFSETS[0]


def _run(argv: list[str]) -> int:
    with pytest.raises(SystemExit) as info:
        main(argv)
    return int(info.value.code or 0)


@pytest.fixture(scope="module")
def sweep(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("sweep")
    return record_sweep(d, sweep_config(), OFFSETS, duration_s=30.0)


def _offsets(path: Path) -> np.ndarray:
    table = tomllib.loads(path.read_text(encoding="utf-8"))
    return np.asarray(table["receivers"]["offsets_ticks"], dtype=np.float64)


def test_surveyed_from_sim_truth_with_plot(
    sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "offsets.toml"
    png = tmp_path / "residuals.png"
    code = _run(["calibrate", str(sweep), "--out", str(out), "--plot", str(png)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "surveyed" in text
    assert "offsets_ticks = [" in text  # the lines to paste
    assert "receiver 0 = 0" in text
    got = _offsets(out)
    assert np.max(np.abs(got - TRUE_REL)) < 2.0
    assert png.stat().st_size > 10_000
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_self_calibration_and_apply(
    sweep: Path, tmp_path: Path, repo_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg_path = tmp_path / "uwb.toml"
    original = (repo_root / "config" / "default.toml").read_text(encoding="utf-8")
    cfg_path.write_text(original, encoding="utf-8")
    out = tmp_path / "offsets.toml"
    code = _run(
        ["calibrate", str(sweep), "--mode", "self", "--out", str(out), "--apply", str(cfg_path)]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert "self-calibration" in text
    got = _offsets(out)
    assert np.max(np.abs(got - TRUE_REL)) < 3.0
    applied = load_config(cfg_path)
    np.testing.assert_allclose(applied.receivers.offsets_ticks, np.round(got, 2))
    new = cfg_path.read_text(encoding="utf-8").splitlines()
    old = original.splitlines()
    assert sum(a != b for a, b in zip(old, new, strict=True)) == 1


def test_survey_csv(sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a static survey of one emitter is enough for the surveyed path: use the truth of one
    from uwb_companion.io.mcap_source import read_can_frames, read_topic

    first_ns = next(iter(read_can_frames(sweep))).host_time_ns
    rows = ["time_s,x_m,y_m,z_m,emitter_id"]
    for _, m in read_topic(sweep, "/sim/truth"):
        if m["emitter_id"] == 1 and not m["lost"]:
            x, y, z = m["position_body_m"]
            # sim time == host time in this recording; shift so time_s is relative
            rows.append(f"{(m['time_ns'] - first_ns) * 1e-9:.6f},{x},{y},{z},1")
    csv = tmp_path / "survey.csv"
    csv.write_text("\n".join(rows) + "\n", encoding="utf-8")
    out = tmp_path / "o.toml"
    code = _run(["calibrate", str(sweep), "--truth", str(csv), "--emitter", "1", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "survey" in text
    assert np.max(np.abs(_offsets(out) - TRUE_REL)) < 2.5


def test_refuses_a_static_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = record_sweep(
        tmp_path, sweep_config(own_motion="static", neighbours=1), OFFSETS, duration_s=10.0
    )
    out = tmp_path / "o.toml"
    code = _run(["calibrate", str(path), "--mode", "self", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 1
    assert "refused" in err
    assert "condition number" in err
    assert not out.exists()


def test_refuses_an_empty_recording(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = record_sweep(tmp_path, sweep_config(neighbours=0), OFFSETS, duration_s=1.0)
    code = _run(["calibrate", str(path), "--out", str(tmp_path / "o.toml")])
    assert code == 1
    assert "no arrival sets" in capsys.readouterr().err


def test_missing_input_is_an_error(tmp_path: Path) -> None:
    assert _run(["calibrate", str(tmp_path / "nope.mcap"), "--out", str(tmp_path / "o")]) == 1


def test_several_recordings_with_overlapping_clocks(
    sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # the same run twice: host times overlap, so direction windows must stay per recording
    out = tmp_path / "o.toml"
    code = _run(["calibrate", str(sweep), str(sweep), "--mode", "self", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert "read 2 recording(s)" in text
    assert "(input 1)" in text
    assert np.max(np.abs(_offsets(out) - TRUE_REL)) < 3.0


def test_surveyed_refine_positions_and_apply(
    sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg_path = tmp_path / "uwb.toml"
    cfg_path.write_text("# my drone\n[receivers]\ncount = 5  # five\n", encoding="utf-8")
    out = tmp_path / "o.toml"
    code = _run(
        [
            "calibrate",
            str(sweep),
            "--refine-positions",
            "--out",
            str(out),
            "--apply",
            str(cfg_path),
        ]
    )
    text = capsys.readouterr().out
    assert code == 0, text
    assert "refined receiver positions" in text
    applied = load_config(cfg_path)
    assert len(applied.receivers.positions_m) == 5
    assert np.max(np.abs(np.asarray(applied.receivers.offsets_ticks) - TRUE_REL)) < 3.0
    assert cfg_path.read_text(encoding="utf-8").startswith("# my drone\n[receivers]\n")
    assert "count = 5  # five" in cfg_path.read_text(encoding="utf-8")


def test_the_apply_file_is_the_config_when_no_config_is_given(
    sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg_path = tmp_path / "uwb.toml"
    listed = ", ".join(f"{v:.1f}" for v in OFFSETS)
    cfg_path.write_text(f"[receivers]\noffsets_ticks = [{listed}]  # old\n", encoding="utf-8")
    out = tmp_path / "o.toml"
    code = _run(["calibrate", str(sweep), "--out", str(out), "--apply", str(cfg_path)])
    text = capsys.readouterr().out
    assert code == 0, text
    assert f"config {cfg_path}: 5 receivers" in text
    assert "offsets in use -31, 55, 12, -58, 40" in text
    # the offsets in use were right: the residual barely changes
    before_after = next(ln for ln in text.splitlines() if ln.startswith("residual RMS before"))
    before, after = (float(x) for x in before_after.split(":")[1].split("ticks")[0].split("->"))
    assert before < 1.1 * after
    assert "# old" in cfg_path.read_text(encoding="utf-8")
