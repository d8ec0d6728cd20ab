"""The generated dialect: committed module == regenerated one; our message and its id."""

from __future__ import annotations

import importlib.metadata
import re
import tomllib
from pathlib import Path

import pytest

from uwb_companion.outputs import DIALECT_VERSION, dialect
from uwb_companion.outputs.regenerate import DIALECT_PY, DIALECT_XML, generate

# Ranges allocated in mavlink/mavlink's all.xml, and the window it keeps for the next ones.
ALLOCATED = [
    (0, 9999),
    (10001, 10999),
    (11000, 11999),
    (42000, 42999),
    (50000, 50099),
    (52000, 52099),
    (52100, 59999),
    (60000, 60099),
]


PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def test_committed_module_matches_regeneration(tmp_path: Path) -> None:
    # mavgen's output differs between pymavlink releases: the module is checked against the
    # release it records (the test extra installs it), never against whatever is installed
    installed = importlib.metadata.version("pymavlink")
    if installed != dialect.PYMAVLINK_VERSION:
        pytest.skip(
            f"outputs/_dialect.py was generated with pymavlink {dialect.PYMAVLINK_VERSION}, "
            f"{installed} is installed: pip install 'pymavlink=={dialect.PYMAVLINK_VERSION}' to "
            "check it for drift (or regenerate: python -m uwb_companion.outputs.regenerate)"
        )
    out = tmp_path / "dialect.py"
    text = generate(out)
    committed = DIALECT_PY.read_text(encoding="utf-8")
    assert text == committed, "run: python -m uwb_companion.outputs.regenerate"


def test_the_test_extra_pins_the_pymavlink_that_generated_the_module() -> None:
    extras = tomllib.loads(PYPROJECT.read_text(encoding="utf-8"))["project"][
        "optional-dependencies"
    ]
    pins = [r for r in extras["test"] if re.match(r"pymavlink\s*==", r)]
    assert pins == [f"pymavlink=={dialect.PYMAVLINK_VERSION}"], (
        "pyproject.toml's test extra must pin the pymavlink recorded in outputs/_dialect.py"
    )


def test_module_reads_no_environment() -> None:
    assert "os.environ" not in DIALECT_PY.read_text(encoding="utf-8")


def test_uwb_neighbour_id_outside_allocated_ranges() -> None:
    mid = dialect.MAVLINK_MSG_ID_UWB_NEIGHBOUR
    assert all(not lo <= mid <= hi for lo, hi in ALLOCATED)
    assert mid < (1 << 24)


def test_dialect_version_matches_xml() -> None:
    xml = DIALECT_XML.read_text(encoding="utf-8")
    m = re.search(r'<entry value="(\d+)" name="UWB_COMPANION_DIALECT_VERSION_CURRENT"', xml)
    assert m is not None
    assert int(m.group(1)) == DIALECT_VERSION


def test_ardupilot_and_mavlink2_messages_present() -> None:
    assert dialect.MAVLINK_MSG_ID_OBSTACLE_DISTANCE_3D == 11037
    assert dialect.MAVLINK_MSG_ID_OBSTACLE_DISTANCE == 330
    assert dialect.MAVLINK_MSG_ID_SENSOR_OFFSETS == 150  # ardupilotmega.xml


def test_uwb_neighbour_round_trip() -> None:
    tx = dialect.MAVLink(None, 3, 191)
    rx = dialect.MAVLink(None, 0, 0)
    msg = dialect.MAVLink_uwb_neighbour_message(
        time_usec=123456789,
        neighbour_id=0xBEEF,
        x=1.5,
        y=-2.0,
        z=0.25,
        covariance=[0.1, 0.01, 0.0, 0.2, 0.0, 0.3],
        azimuth=-0.9,
        elevation=-0.1,
        range=2.5,
        range_std=0.4,
        angle_std=0.02,
        flags=3,
        receivers_used=5,
        packets_fused=77,
        age_ms=12,
        dialect_version=DIALECT_VERSION,
    )
    out = rx.parse_buffer(msg.pack(tx))
    assert out is not None
    assert len(out) == 1
    got = out[0]
    assert got.get_type() == "UWB_NEIGHBOUR"
    assert got.get_srcSystem() == 3
    assert got.get_srcComponent() == 191
    assert got.neighbour_id == 0xBEEF
    assert got.packets_fused == 77
    assert abs(got.covariance[3] - 0.2) < 1e-6
