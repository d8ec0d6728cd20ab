"""Hostile or absurd configuration through the CLI: exit 2 with a message, no traceback."""

from __future__ import annotations

from pathlib import Path

import pytest

from uwb_companion.cli import main


def run_check(config: Path | str, capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main(["run", "--config", str(config), "--check"])
    err = capsys.readouterr().err
    assert "Traceback" not in err
    return int(exc.value.code or 0), err


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (b'[can]\nchannel = "\xff\xfe"\n', "not a UTF-8 text file"),
        (b"\x00\x01\x02\x03" * 64, "not valid TOML"),
        (b"[logging]\nfile_max_mb = 1e308\n", "[logging].file_max_mb must be <="),
        (b"[mavlink]\nattitude_rate_hz = 1e-300\n", "[mavlink].attitude_rate_hz must be >= 0.1"),
        (b"[mavlink]\ntimesync_interval_s = 1e-6\n", "timesync_interval_s must be >= 0.1"),
        (b"[receivers]\nradius_m = 1e308\n", "[receivers].radius_m must be <= 10"),
        (b"[receivers]\nradius_m = 1e-300\n", "[receivers].radius_m must be >= 0.01"),
        (
            b"[receivers]\npositions_m = [[0,0,0],[0.1,0,0],[0.2,0,0],[0.3,0,0]]\n",
            "receivers are collinear",
        ),
        (
            b"[receivers]\npositions_m = [[0.1,0,0],[0.1,0,0],[0,0.1,0],[0,0,0.1]]\n",
            "coincident",
        ),
        (b'[mavlink]\nsigning_key_file = "/dev/zero"\n', "larger than 4096 bytes"),
    ],
)
def test_bad_config_exits_2_with_a_message(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: bytes, message: str
) -> None:
    p = tmp_path / "bad.toml"
    p.write_bytes(text)
    code, err = run_check(p, capsys)
    assert code == 2
    assert message in err
    assert str(p) in err


def test_dev_zero_as_the_config_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    code, err = run_check("/dev/zero", capsys)
    assert code == 2
    assert "/dev/zero: larger than 1 MiB" in err
