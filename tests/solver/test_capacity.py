"""The capacity calculator: the paper's Table 1 exactly, DW1000 frame times, the CLI."""

from __future__ import annotations

import json

import pytest

from uwb_companion.cli import main
from uwb_companion.solver import capacity as cap

# The paper's Table 1 (UAV controlled at 10 Hz): method, anchors, ALOHA, Max
TABLE1 = [
    ("SDS-TWR", 4, 8, 45),
    ("SS-TWR with initial packet broadcasted", 4, 26, 145),
    ("SS-TWR with initial packet broadcasted and with altimeter", 3, 33, 181),
    ("TDoA", 5, 133, 727),
    ("ToA", 4, 133, 727),
]


def test_table1_reproduced_exactly() -> None:
    rows = cap.table1()
    assert [(r.method, r.anchors, r.aloha, r.max) for r in rows] == TABLE1
    # the paper's frame rates: 7278 frames/s, 1338 with non-slotted ALOHA (§2.1)
    assert int(1 / cap.PAPER_FRAME_S) == 7278
    assert int(cap.ALOHA_EFFICIENCY / cap.PAPER_FRAME_S) == 1338


def test_swarm_size_scales_with_control_frequency() -> None:
    assert cap.swarm_size(cap.PAPER_FRAME_S, 1, 20.0, aloha=False) == 363
    assert cap.swarm_size(1e-3, 1, 10.0, aloha=False) == 100  # exact quotient kept
    with pytest.raises(ValueError, match="transmissions"):
        cap.swarm_size(1e-3, 0, 10.0, aloha=False)
    with pytest.raises(ValueError, match="control_frequency_hz"):
        cap.swarm_size(1e-3, 1, 0.0, aloha=False)


def test_frame_time_formula() -> None:
    # hand computation: (64 + 8) * 1017.63 + 21 * 1025.64 + (288 + 48) * 128.21 ns
    t = cap.frame_time_s(payload_bytes=36, prf_mhz=64, preamble_length=64, data_rate_kbps=6800)
    assert t == pytest.approx((72 * 1017.63 + 21 * 1025.64 + 336 * 128.21) * 1e-9, rel=1e-12)
    # the paper's 137.4 us lies between 35 and 36 bytes at preamble 64 (notes/findings.md)
    t35 = cap.frame_time_s(payload_bytes=35, prf_mhz=64, preamble_length=64)
    assert t35 < cap.PAPER_FRAME_S < t
    # a second Reed-Solomon block past 330 bits
    t41 = cap.frame_time_s(payload_bytes=41, preamble_length=64)
    t42 = cap.frame_time_s(payload_bytes=42, preamble_length=64)
    assert t42 - t41 == pytest.approx((8 + 48) * 128.21e-9, rel=1e-9)
    # 110 kb/s: long SFD, slow PHR and data
    slow = cap.frame_time_s(payload_bytes=20, prf_mhz=16, preamble_length=1024, data_rate_kbps=110)
    expect = (1088 * 993.59 + 21 * 8205.13 + (160 + 48) * 8205.13) * 1e-9
    assert slow == pytest.approx(expect, rel=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"payload_bytes": 0}, "payload_bytes"),
        ({"payload_bytes": 20, "prf_mhz": 32}, "prf_mhz"),
        ({"payload_bytes": 20, "preamble_length": 100}, "preamble_length"),
        ({"payload_bytes": 20, "data_rate_kbps": 1000}, "data_rate_kbps"),
    ],
)
def test_frame_time_rejects_bad_settings(kwargs: dict[str, int], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        cap.frame_time_s(**kwargs)


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    code = exc.value.code
    return int(code) if isinstance(code, int) else 1, capsys.readouterr().out


def test_cli_json_is_table1(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = _run(["capacity", "--json"], capsys)
    assert code == 0
    doc = json.loads(out)
    assert doc["frame_s"] == pytest.approx(137.4e-6)
    assert [set(r) for r in doc["rows"]] == [
        {"method", "anchors", "transmissions", "aloha", "max"}
    ] * 5
    assert [(r["method"], r["anchors"], r["aloha"], r["max"]) for r in doc["rows"]] == TABLE1
    assert [r["transmissions"] for r in doc["rows"]] == [16, 5, 4, 1, 1]


def test_cli_dw1000_options(capsys: pytest.CaptureFixture[str]) -> None:
    argv = [
        "capacity",
        "--json",
        "--payload",
        "36",
        "--preamble",
        "64",
        "--control-frequency",
        "20",
    ]
    code, out = _run(argv, capsys)
    assert code == 0
    doc = json.loads(out)
    frame = cap.frame_time_s(payload_bytes=36, preamble_length=64)
    assert doc["frame_s"] == pytest.approx(frame)
    assert doc["rows"][3]["max"] == int(1 / frame / 20)


def test_cli_table_and_errors(capsys: pytest.CaptureFixture[str]) -> None:
    code, out = _run(["capacity"], capsys)
    assert code == 0
    assert "137.40 us" in out
    assert "SDS-TWR" in out
    assert "727" in out
    code, out = _run(["capacity", "--payload", "5000"], capsys)
    assert code == 2
    assert "payload_bytes" in out
    with pytest.raises(SystemExit):
        main(["capacity", "--prf", "32"])
    assert "invalid choice" in capsys.readouterr().err
