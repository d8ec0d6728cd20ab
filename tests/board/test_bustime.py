"""CAN bus time of the protocol's frames, packet bus time and load; ``capacity --can``."""

from __future__ import annotations

import json

import pytest

from uwb_companion.board import bustime
from uwb_companion.cli import main


def test_frame_times_known_values() -> None:
    # classic, 8 bytes: 111 bits + 13 trailing... 34 + 64 stuffed bits, 13 fixed
    assert bustime.can_classic_frame_s(8, worst=False) == pytest.approx(111e-6)
    assert bustime.can_classic_frame_s(8) == pytest.approx(135e-6)  # + 24 stuff bits
    # FD 64 bytes, 1/5 Mbit/s: 30 nominal bits + 542 + 7 fixed stuff bits at 5 Mbit/s
    assert bustime.can_fd_frame_s(64, worst=False) == pytest.approx(30e-6 + 549 / 5e6)
    assert bustime.can_fd_frame_s(64) == pytest.approx(169.6e-6)
    # CRC-17 up to 16 bytes, CRC-21 above
    assert bustime.can_fd_frame_s(20) - bustime.can_fd_frame_s(16) > 32 / 5e6


def test_packet_frames_follow_the_protocol() -> None:
    assert bustime.packet_frames(5, None, fd=True) == [64]
    assert bustime.packet_frames(5, 16, fd=True) == [64, 20]  # 4 + 16 -> DLC 20
    assert bustime.packet_frames(5, None, fd=False) == [8, 8, 8]  # HEAD + 2 DELTAs
    assert bustime.packet_frames(8, 16, fd=False) == [8] * 7  # HEAD + 3 DELTAs + 3 segments
    assert bustime.packet_frames(4, 24, fd=False) == [8] * 6
    with pytest.raises(ValueError, match="receivers"):
        bustime.packet_frames(9, None, fd=True)


def test_bus_load_at_the_paper_rates() -> None:
    # the figures of docs/protocol.md
    assert bustime.bus_load(1338, 5, 16, fd=False) == pytest.approx(1.084, abs=1e-3)
    assert bustime.bus_load(1338, 5, 16, fd=True) == pytest.approx(0.336, abs=1e-3)
    assert bustime.bus_load(5500, 5, None, fd=True) == pytest.approx(0.933, abs=1e-3)
    assert bustime.bus_load(5500, 5, 16, fd=True) > 1.0
    assert bustime.bus_load(1000, 5, 16, fd=False, worst=False) < bustime.bus_load(
        1000, 5, 16, fd=False
    )


def test_capacity_can_option(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["capacity", "--can", "--json"])
    assert exc.value.code == 0
    out = json.loads(capsys.readouterr().out)
    # the ALOHA ceiling of the paper's frame time (1338.7 packets/s) and --can-rate (5500)
    loads = {(c["bus"], c["packets_per_s"] > 2000): c for c in out["can"]}
    assert loads[("classic", False)]["packets_per_s"] == pytest.approx(1338.7, abs=0.1)
    assert loads[("classic", False)]["load_worst"] == pytest.approx(1.084, abs=2e-3)
    assert loads[("fd", True)]["load_worst"] > 1.0
    with pytest.raises(SystemExit) as exc:
        main(["capacity", "--can", "--can-payload", "0", "--receivers", "4"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    assert "CAN bus load, 4 receivers, no payload" in text
    with pytest.raises(SystemExit) as exc:
        main(["capacity", "--can", "--can-payload", "25"])
    assert exc.value.code == 2
