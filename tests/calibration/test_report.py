"""The report, the --out fragment, and the --apply config editor."""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from tests.calibration import synth
from uwb_companion.calibration import calibrate_surveyed
from uwb_companion.calibration.report import (
    GAUGE_NOTE,
    apply_to_config_text,
    format_report,
    offsets_toml,
    receivers_lines,
)
from uwb_companion.config import parse_config
from uwb_companion.errors import ConfigError

OFF = np.array([0.0, 12.345, -40.5, 7.0, 59.99])


def _result() -> object:
    rng = np.random.default_rng(1)
    pos = synth.random_positions(rng, 300, 1.0, 5.0)
    arr = synth.arrivals(pos, OFF, rng)
    return calibrate_surveyed(arr, synth.RECEIVERS_M, pos)


def test_report_and_fragment() -> None:
    r = _result()
    text = format_report(r, positions=False)  # type: ignore[arg-type]
    assert "receiver 0 = 0" in text
    assert "condition number" in text
    assert receivers_lines(r)[0] in text  # type: ignore[arg-type]
    frag = offsets_toml(r, positions=False, inputs=["a.mcap"])  # type: ignore[arg-type]
    assert GAUGE_NOTE in frag
    table = tomllib.loads(frag)
    assert list(table) == ["receivers"]
    cfg = parse_config(table, "offsets.toml")  # a valid config fragment
    assert len(cfg.receivers.offsets_ticks) == 5
    assert cfg.receivers.offsets_ticks[0] == 0.0


def test_apply_to_the_default_config_keeps_every_other_line(repo_root: Path) -> None:
    text = (repo_root / "config" / "default.toml").read_text(encoding="utf-8")
    out = apply_to_config_text(text, OFF)
    old_lines, new_lines = text.splitlines(), out.splitlines()
    assert len(old_lines) == len(new_lines)
    changed = [(a, b) for a, b in zip(old_lines, new_lines, strict=True) if a != b]
    assert len(changed) == 1
    old, new = changed[0]
    assert old.startswith("offsets_ticks = []")
    assert new.startswith("offsets_ticks = [0.00, 12.35, -40.50, 7.00, 59.99]")
    assert old[old.index("#") :] == new[new.index("#") :]  # the comment is kept
    cfg = parse_config(tomllib.loads(out))
    assert cfg.receivers.offsets_ticks == (0.0, 12.35, -40.5, 7.0, 59.99)


def test_apply_replaces_a_multi_line_array_and_positions() -> None:
    text = (
        "# mine\n[can]\nchannel = 'can1'  # [receivers] in a comment\n\n"
        "[receivers]\ncount = 5\noffsets_ticks = [\n  1.0,  # first\n  2.0, 3.0, 4.0, 5.0,\n]\n"
        "sigma_ticks = 9.0\n\n[solver]\nmax_range_m = 30.0\n"
    )
    pos = synth.RECEIVERS_M * 1.01
    out = apply_to_config_text(text, OFF, positions_m=pos)
    t = tomllib.loads(out)
    assert t["receivers"]["offsets_ticks"] == [0.0, 12.35, -40.5, 7.0, 59.99]
    np.testing.assert_allclose(t["receivers"]["positions_m"], pos, atol=1e-4)
    assert t["receivers"]["sigma_ticks"] == 9.0
    assert t["solver"]["max_range_m"] == 30.0
    assert "# mine" in out
    assert "# [receivers] in a comment" in out


def test_apply_inserts_a_missing_key_or_table() -> None:
    out = apply_to_config_text("[receivers]\n# comment\ncount = 5\n", OFF)
    assert tomllib.loads(out)["receivers"]["count"] == 5
    assert len(tomllib.loads(out)["receivers"]["offsets_ticks"]) == 5
    out2 = apply_to_config_text("[can]\nfd = false\n", OFF)
    t2 = tomllib.loads(out2)
    assert t2["can"]["fd"] is False
    assert len(t2["receivers"]["offsets_ticks"]) == 5
    assert out2.startswith("[can]\nfd = false\n")


def test_apply_refuses_invalid_toml() -> None:
    with pytest.raises(ConfigError, match="not valid TOML"):
        apply_to_config_text("[receivers\n", OFF, source="x.toml")
