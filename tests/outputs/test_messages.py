"""Message builders, checked against the ArduPilot and PX4 acceptance models."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from tests.ardupilot_proximity import ProximityMav, px4_blocked_bins, px4_obstacle_map
from tests.outputs.helpers import make_track
from uwb_companion.config import ObstacleDistance3dConfig, ObstacleDistanceConfig
from uwb_companion.outputs import dialect
from uwb_companion.outputs import messages as m

CFG3 = ObstacleDistance3dConfig()
CFG2 = ObstacleDistanceConfig(enabled=True)


def fields(msg: dialect.MAVLink_message) -> dict[str, Any]:
    """Decode through the wire, as an autopilot would see it."""
    mav = dialect.MAVLink(None, 1, 191)
    out = dialect.MAVLink(None, 0, 0).parse_buffer(msg.pack(mav))
    assert out is not None
    assert len(out) == 1
    d: dict[str, Any] = out[0].to_dict()
    return d


def test_conservative_distance() -> None:
    t = make_track(1, (4.0, 0.0, 0.0), range_std_m=0.5)
    assert m.conservative_distance_m(t, 2.0, 0.2) == 3.0
    t = make_track(1, (1.0, 0.0, 0.0), range_std_m=2.0)
    assert m.conservative_distance_m(t, 2.0, 0.2) == 0.2
    t = make_track(1, (1.0, 0.0, 0.0), range_std_m=math.inf)
    assert m.conservative_distance_m(t, 2.0, 0.2) == 0.2
    # a range the tracker does not call observable is unknown, however small its std claims
    t = make_track(1, (30.0, 0.0, 0.0), range_std_m=1.0, range_valid=False)
    assert m.conservative_distance_m(t, 2.0, 0.2) == 0.2


def test_obstacle_distance_3d_fields_and_acceptance() -> None:
    t = make_track(42, (3.0, 4.0, -1.0), range_std_m=0.25)
    msg = m.obstacle_distance_3d(t, time_boot_ms=1000, cfg=CFG3)
    assert msg is not None
    f = fields(msg)
    assert f["frame"] == dialect.MAV_FRAME_BODY_FRD
    assert f["obstacle_id"] == 42
    r = math.sqrt(26.0)
    length = math.sqrt(float(f["x"]) ** 2 + float(f["y"]) ** 2 + float(f["z"]) ** 2)
    assert abs(length - (r - 0.5)) < 1e-4
    assert float(f["z"]) < 0  # above us: negative z in FRD
    ap = ProximityMav()
    assert ap.handle_obstacle_distance_3d(f, now_ms=10_000) == "used"
    assert ap.status(10_100) == "Good"
    assert ap.status(10_600) == "NoData"


def test_far_neighbour_not_sent() -> None:
    t = make_track(1, (80.0, 0.0, 0.0))
    assert m.obstacle_distance_3d(t, time_boot_ms=1, cfg=CFG3) is None


def test_keepalive_keeps_proximity_healthy_and_clears_the_boundary() -> None:
    ap = ProximityMav()
    t = make_track(1, (2.0, 0.0, 0.0))
    msg = m.obstacle_distance_3d(t, time_boot_ms=100, cfg=CFG3)
    assert msg is not None
    assert ap.handle_obstacle_distance_3d(fields(msg), now_ms=1000) == "used"
    assert len(ap.obstacles(1000)) == 1
    for i in range(1, 30):
        keep = m.obstacle_distance_3d_keepalive(time_boot_ms=100 + 50 * i, cfg=CFG3)
        assert ap.handle_obstacle_distance_3d(fields(keep), now_ms=1000 + 50 * i) == "zero_vector"
        assert ap.status(1000 + 50 * i + 1) == "Good"
    assert ap.obstacles(2500) == []


@given(
    x=st.floats(-60, 60),
    y=st.floats(-60, 60),
    z=st.floats(-60, 60),
    std=st.floats(0.0, 20.0),
)
def test_any_track_is_used_or_not_sent(x: float, y: float, z: float, std: float) -> None:
    if math.sqrt(x * x + y * y + z * z) < 1e-3:
        return
    t = make_track(7, (x, y, z), range_std_m=std)
    msg = m.obstacle_distance_3d(t, time_boot_ms=5, cfg=CFG3)
    d = m.conservative_distance_m(t, CFG3.k_sigma, CFG3.min_distance_m)
    if d > CFG3.max_distance_m:
        assert msg is None
        return
    assert msg is not None
    ap = ProximityMav()
    assert ap.handle_obstacle_distance_3d(fields(msg), now_ms=100) == "used"


def test_non_finite_track_is_skipped() -> None:
    t = make_track(1, (math.nan, 0.0, 0.0))
    assert m.obstacle_distance_3d(t, time_boot_ms=1, cfg=CFG3) is None
    assert m.obstacle_distance_bins_cm([t], CFG2) == [5001] * 72


def test_bins_units_and_extent() -> None:
    # 10 m ahead, 0.5 m safety radius + 2 * 10 m * 0.02 rad = 0.9 m -> +-5.2 deg: the bins
    # spanning [-7.5, 7.5] deg (71, 0, 1) are met, bin 2 (7.5 to 12.5 deg) is not.
    t = make_track(1, (10.0, 0.0, 0.0), range_std_m=0.5, angle_std_rad=0.02)
    bins = m.obstacle_distance_bins_cm([t], CFG2)
    assert len(bins) == 72
    assert bins[0] == 900  # (10 - 2 * 0.5) m in cm
    assert bins[1] == 900
    assert bins[71] == 900
    assert bins[2] == 5001
    assert bins[70] == 5001
    assert bins[36] == 5001
    wide = make_track(1, (10.0, 0.0, 0.0), range_std_m=0.5, angle_std_rad=0.1)  # +-14.5 deg
    bins_wide = m.obstacle_distance_bins_cm([wide], CFG2)
    assert [i for i, b in enumerate(bins_wide) if b == 900] == [0, 1, 2, 3, 69, 70, 71]
    # 90 deg to the right -> bin 18.
    t2 = make_track(2, (0.0, 3.0, 0.0), range_std_m=0.1)
    bins = m.obstacle_distance_bins_cm([t, t2], CFG2)
    assert bins[18] == 280


def test_close_neighbour_fills_every_bin() -> None:
    t = make_track(1, (0.3, 0.0, 0.0), range_std_m=0.1)
    assert m.obstacle_distance_bins_cm([t], CFG2) == [20] * 72


def test_high_neighbour_left_out_of_the_2d_map() -> None:
    t = make_track(1, (1.0, 0.0, -5.0))
    assert m.obstacle_distance_bins_cm([t], CFG2) == [5001] * 72


def test_obstacle_distance_accepted_by_px4_and_ardupilot() -> None:
    t = make_track(1, (0.0, -4.0, 0.0), range_std_m=0.2)  # to the left: 270 deg
    msg = m.obstacle_distance([t], time_usec=1, cfg=CFG2)
    f = fields(msg)
    assert f["frame"] == dialect.MAV_FRAME_BODY_FRD
    assert f["increment"] == 5
    assert abs(float(f["increment_f"]) - 5.0) < 1e-6
    assert f["min_distance"] == 20
    assert f["max_distance"] == 5000
    blocked = px4_blocked_bins(f)
    assert 54 in blocked
    assert all(50 <= b <= 58 for b in blocked)
    pmap = px4_obstacle_map(f)
    assert pmap is not None
    assert pmap[54] == 360
    ap = ProximityMav()
    assert ap.handle_obstacle_distance(f, now_ms=100) == len(blocked)
    faces = ap.obstacles(100)
    assert len(faces) == 1
    assert abs(faces[0].distance_m - 3.6) < 1e-6
    assert ap.status(200) == "Good"


def test_uwb_neighbour_fields() -> None:
    t = make_track(
        9, (1.0, 1.0, 0.0), coasting=True, host_time_ns=5_000_000_000, last_update_ns=4_000_000_000
    )
    msg = m.uwb_neighbour(t, time_usec=7, now_ns=5_000_000_000, autopilot_time=True)
    f = fields(msg)
    assert f["neighbour_id"] == 9
    assert f["age_ms"] == 1000
    flags = int(f["flags"])
    assert flags & m.FLAG_COASTING
    assert flags & m.FLAG_TRACKED
    assert flags & m.FLAG_AUTOPILOT_TIME
    assert flags & m.FLAG_RANGE_VALID
    azimuth = f["azimuth"]
    assert isinstance(azimuth, float)
    assert abs(azimuth - math.pi / 4) < 1e-6
    cov = np.asarray(f["covariance"])
    assert cov.shape == (6,)


def test_threat_order_nearest_first() -> None:
    a = make_track(1, (10.0, 0.0, 0.0), range_std_m=0.1)
    b = make_track(2, (5.0, 0.0, 0.0), range_std_m=0.1)
    c = make_track(3, (8.0, 0.0, 0.0), range_std_m=3.0)  # may be at 2 m
    assert [t.emitter_id for t in m.threat_order([a, b, c], 2.0)] == [3, 2, 1]
