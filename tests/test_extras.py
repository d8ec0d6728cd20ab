"""The ``[analysis]`` extra (matplotlib, tqdm): the commands that need it say so before any
work when it is absent; the core (the daemon) imports none of it."""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import pytest

from uwb_companion.commands import calibrate, campaign
from uwb_companion.extras import MissingExtraError, require_analysis


def _hide(monkeypatch: pytest.MonkeyPatch, *modules: str) -> None:
    for m in modules:
        monkeypatch.setitem(sys.modules, m, None)  # import m -> ImportError, find_spec -> None


def _args(module: object, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)  # type: ignore[attr-defined]
    return parser.parse_args(argv)


def test_require_analysis_names_the_extra(monkeypatch: pytest.MonkeyPatch) -> None:
    require_analysis("anything")  # installed here (the test extra pulls it)
    _hide(monkeypatch, "tqdm")
    with pytest.raises(MissingExtraError, match=r"needs tqdm, from the \[analysis\] extra"):
        require_analysis("campaign")


def test_campaign_without_matplotlib_stops_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _hide(monkeypatch, "matplotlib", "matplotlib.pyplot")
    out = tmp_path / "out"
    args = _args(campaign, ["--scale", "smoke", "--out", str(out), "--no-progress"])
    with pytest.raises(MissingExtraError, match=r"pip install 'uwb-companion\[analysis\]'"):
        campaign.run(args)
    assert not out.exists()  # nothing ran


def test_campaign_progress_needs_tqdm_but_no_progress_does_not(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    _hide(monkeypatch, "tqdm")
    with pytest.raises(MissingExtraError, match="tqdm"):
        campaign.run(_args(campaign, ["--scale", "smoke", "--out", "/nonexistent/x"]))
    bar = campaign._progress_bar(disabled=True)  # --no-progress: no tqdm import at all
    bar.extend(10.0)
    bar.advance(5.0)
    bar.close()


def test_calibrate_plot_without_matplotlib_stops_before_any_work(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _hide(monkeypatch, "matplotlib", "matplotlib.pyplot")
    png = str(tmp_path / "r.png")
    args = _args(calibrate, [str(tmp_path / "absent.mcap"), "--out", "o.toml", "--plot", png])
    # the extra is checked first: the missing recording is not even looked at
    with pytest.raises(MissingExtraError, match="calibrate --plot needs matplotlib"):
        calibrate.run(args)


def test_the_daemon_imports_no_analysis_module() -> None:
    code = (
        "import sys; import uwb_companion.cli, uwb_companion.daemon, uwb_companion.commands.run;"
        "bad = [m for m in ('matplotlib', 'tqdm', 'PIL') if m in sys.modules]; print(bad)"
    )
    r = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert r.stdout.strip() == "[]"
