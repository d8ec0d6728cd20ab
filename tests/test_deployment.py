"""The shipped systemd units: hardened (systemd-analyze security), timers that agree with the
config, ordering with the CAN bring-up and mavlink-router."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from uwb_companion.config import load_config

REPO = Path(__file__).resolve().parent.parent
UNIT = REPO / "config" / "uwb-companion.service"
CAN_UNIT = REPO / "config" / "systemd" / "uwb-can@.service"


def _settings(path: Path) -> dict[str, list[str]]:
    """``Key=value`` lines of a unit file (comments skipped), every value of a repeated key."""
    out: dict[str, list[str]] = {}
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        out.setdefault(key, []).append(value)
    return out


def _exposure(path: Path, tmp_path: Path, name: str) -> float:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip("systemd-analyze is not installed here (the score is checked where it is)")
    unit = tmp_path / name
    unit.write_text(path.read_text())
    r = subprocess.run(
        [analyze, "security", "--offline=yes", "--no-pager", str(unit)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d+)", r.stdout + r.stderr)
    if m is None:
        pytest.skip(f"systemd-analyze security --offline is not supported here: {r.stderr[:200]}")
    return float(m.group(1))


def test_the_service_scores_ok_in_systemd_analyze_security(tmp_path: Path) -> None:
    # 9.2 ("UNSAFE") before hardening; the target is <= 4.0 ("OK")
    assert _exposure(UNIT, tmp_path, "uwb-companion.service") <= 4.0


def test_the_can_bring_up_unit_is_hardened_too(tmp_path: Path) -> None:
    # it needs CAP_NET_ADMIN and runs as root: more exposed than the daemon, still "OK"
    assert _exposure(CAN_UNIT, tmp_path, "uwb-can@can0.service") <= 5.0


def test_the_service_keeps_what_the_daemon_needs() -> None:
    s = _settings(UNIT)
    assert s["Type"] == ["notify"]
    # numba's JIT maps W->X pages: MemoryDenyWriteExecute would stop the daemon at its first
    # kernel call
    assert "MemoryDenyWriteExecute" not in s
    assert "PrivateDevices" not in s  # would hide the serial ports
    families = s["RestrictAddressFamilies"][0].split()
    assert {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN", "AF_NETLINK"} <= set(families)
    assert s["ProtectSystem"] == ["strict"]
    assert s["StateDirectory"] == ["uwb-companion"]
    assert s["CacheDirectory"] == ["uwb-companion"]
    assert s["Environment"] == ["NUMBA_CACHE_DIR=/var/cache/uwb-companion"]
    assert any(d.startswith("char-ttyAMA") for d in s["DeviceAllow"])
    assert any(d.startswith("char-ttyTHS") for d in s["DeviceAllow"])
    assert s["SupplementaryGroups"] == ["dialout"]


def test_the_service_is_ordered_after_the_can_bring_up_and_mavlink_router() -> None:
    s = _settings(UNIT)
    after = " ".join(s["After"]).split()
    wants = " ".join(s["Wants"]).split()
    assert "mavlink-router.service" in after
    assert "mavlink-router.service" in wants  # weak: harmless where it is not installed
    assert "uwb-can@can0.service" in after
    # ordering only: a Wants= would hold an slcan-only system 90 s for a can0 that never comes
    assert "uwb-can@can0.service" not in wants
    assert "Requires" not in s  # nothing stops the daemon from starting and saying why


def test_the_default_grace_fits_the_units_stop_timeout() -> None:
    # the daemon extends the stop timeout to grace + 5 s (EXTEND_TIMEOUT_USEC); the default
    # grace fits the unit's own TimeoutStopSec even without that
    s = _settings(UNIT)
    stop_s = float(s["TimeoutStopSec"][0])
    cfg = load_config(REPO / "config" / "default.toml")
    assert cfg.daemon.shutdown_grace_s + 1.0 <= stop_s
    watchdog_s = float(s["WatchdogSec"][0])
    assert watchdog_s >= 2.0  # pings every half of it


def test_the_can_unit_brings_the_interface_up_in_fd_mode() -> None:
    s = _settings(CAN_UNIT)
    assert s["Type"] == ["oneshot"]
    assert s["BindsTo"] == ["sys-subsystem-net-devices-%i.device"]
    start = " ".join(s["ExecStart"])
    assert "fd on" in start
    assert "dbitrate ${CAN_DBITRATE}" in start
    assert "Environment" in s
    assert "CAN_BITRATE=1000000" in s["Environment"][0]
    assert "CAN_DBITRATE=5000000" in s["Environment"][0]
