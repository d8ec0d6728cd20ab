"""Message builders, checked against the ArduPilot and PX4 acceptance models."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.ardupilot_proximity import ProximityMav, px4_blocked_bins, px4_obstacle_map
from tests.outputs.helpers import make_track
from uwb_companion.config import ObstacleDistance3dConfig, ObstacleDistanceConfig, parse_config
from uwb_companion.errors import ConfigError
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


def test_distance_sent_is_the_lower_bound() -> None:
    t = make_track(1, (4.0, 0.0, 0.0), range_lower_m=3.0)
    assert m.distance_sent_m(t, 0.2) == 3.0
    # below the minimum: min + 1 cm, never the minimum itself
    for lower in (0.0, 0.1, 0.2, -1.0, math.nan, math.inf):
        t = make_track(1, (1.0, 0.0, 0.0), range_lower_m=lower)
        assert m.distance_sent_m(t, 0.2) == pytest.approx(0.21)
    # between min and min + 1 cm: raised to min + 1 cm as well
    t = make_track(1, (1.0, 0.0, 0.0), range_lower_m=0.205)
    assert m.distance_sent_m(t, 0.2) == pytest.approx(0.21)


def test_unobservable_far_track_is_sent_at_its_bound_not_at_min_distance() -> None:
    # The old code sent every range_valid=False track at min_distance (0.2 m): an obstacle
    # touching the vehicle. The bound says the neighbour is at least 5.5 m away.
    t = make_track(3, (6.0, 6.0, 0.0), range_std_m=4.0, range_valid=False, range_lower_m=5.5)
    msg = m.obstacle_distance_3d(t, time_boot_ms=10, cfg=CFG3)
    assert msg is not None
    f = fields(msg)
    length = math.sqrt(float(f["x"]) ** 2 + float(f["y"]) ** 2 + float(f["z"]) ** 2)
    assert length == pytest.approx(5.5, abs=1e-5)
    assert math.degrees(math.atan2(float(f["y"]), float(f["x"]))) == pytest.approx(45.0)
    bins = m.obstacle_distance_bins_cm([t], CFG2)
    assert bins[9] == 550  # 45 deg
    assert min(bins) == 550
    # UWB_NEIGHBOUR still says the range itself is not observable
    un = fields(m.uwb_neighbour(t, time_usec=1, now_ns=0, autopilot_time=True))
    assert not int(un["flags"]) & m.FLAG_RANGE_VALID


def test_bound_beyond_max_distance_is_not_sent() -> None:
    t = make_track(1, (70.0, 0.0, 0.0), range_lower_m=50.5, range_valid=False)
    assert m.obstacle_distance_3d(t, time_boot_ms=1, cfg=CFG3) is None
    assert m.obstacle_distance_bins_cm([t], CFG2) == [5001] * 72
    # a far estimate whose bound is within range is sent at the bound
    t = make_track(1, (70.0, 0.0, 0.0), range_lower_m=20.0, range_valid=False)
    assert m.obstacle_distance_3d(t, time_boot_ms=1, cfg=CFG3) is not None


@given(
    lower=st.one_of(st.floats(-1.0, 60.0), st.just(0.0), st.sampled_from([0.2, 0.205, 0.21])),
    min_m=st.sampled_from([0.0, 0.05, 0.2, 0.3, 0.6, 1.234]),
    x=st.floats(-50, 50),
    y=st.floats(-50, 50),
    z=st.floats(-20, 20),
)
def test_never_exactly_the_minimum(
    lower: float, min_m: float, x: float, y: float, z: float
) -> None:
    if math.sqrt(x * x + y * y + z * z) < 1e-3:
        return
    cfg3 = ObstacleDistance3dConfig(min_distance_m=min_m)
    cfg2 = ObstacleDistanceConfig(enabled=True, min_distance_m=min_m, max_elevation_deg=90.0)
    t = make_track(5, (x, y, z), range_lower_m=lower)
    msg = m.obstacle_distance_3d(t, time_boot_ms=1, cfg=cfg3)
    if msg is None:
        assert lower > cfg3.max_distance_m
    else:
        f = fields(msg)
        length = ProximityMav.vector_length_f32(f)
        assert length > float(np.float32(f["min_distance"]))
        assert length <= float(np.float32(f["max_distance"]))
        assert length >= min(max(lower, 0.0), cfg3.max_distance_m * (1 - 1e-5)) - 1e-4
    bins = fields(m.obstacle_distance([t], time_usec=1, cfg=cfg2))
    min_cm = int(bins["min_distance"])
    assert all(min_cm < d <= int(bins["max_distance"]) + 1 for d in bins["distances"])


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


def test_keepalive_keeps_proximity_healthy_and_commits_the_last_scan() -> None:
    ap = ProximityMav()
    t = make_track(1, (2.0, 0.0, 0.0))
    msg = m.obstacle_distance_3d(t, time_boot_ms=100, cfg=CFG3)
    assert msg is not None
    assert ap.handle_obstacle_distance_3d(fields(msg), now_ms=1000) == "used"
    assert ap.obstacles(1000) == []  # the scan lands when the next one starts
    gone = []
    for i in range(1, 50):
        keep = m.obstacle_distance_3d_keepalive(time_boot_ms=100 + 50 * i, cfg=CFG3)
        assert ap.handle_obstacle_distance_3d(fields(keep), now_ms=1000 + 50 * i) == "zero_vector"
        assert ap.status(1000 + 50 * i + 1) == "Good"
        gone.append(not ap.obstacles(1000 + 50 * i))
    # committed by the first keepalive (1050 ms), then it lingers until a 750 ms timeout check
    # finds it older than 1 s: the check at 2250 ms
    first_gone = 1000 + 50 * (gone.index(True) + 1)
    assert first_gone == 2250
    assert all(gone[gone.index(True) :])


@given(
    x=st.floats(-60, 60),
    y=st.floats(-60, 60),
    z=st.floats(-60, 60),
    lower=st.floats(-1.0, 80.0),
)
def test_any_track_is_used_or_not_sent(x: float, y: float, z: float, lower: float) -> None:
    if math.sqrt(x * x + y * y + z * z) < 1e-3:
        return
    t = make_track(7, (x, y, z), range_lower_m=lower)
    msg = m.obstacle_distance_3d(t, time_boot_ms=5, cfg=CFG3)
    if m.distance_sent_m(t, CFG3.min_distance_m) > CFG3.max_distance_m:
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
    # 10 m ahead, sent at 9 m: a 0.5 m body at 9 m spans asin(0.5/9) = 3.2 deg, widened by
    # 2.58 * 0.02 rad = 3.0 deg -> +-6.1 deg: the bins spanning [-7.5, 7.5] deg (71, 0, 1) are
    # met, bin 2 (7.5 to 12.5 deg) is not.
    t = make_track(1, (10.0, 0.0, 0.0), range_lower_m=9.0, angle_std_rad=0.02)
    bins = m.obstacle_distance_bins_cm([t], CFG2)
    assert len(bins) == 72
    assert bins[0] == 900
    assert bins[1] == 900
    assert bins[71] == 900
    assert bins[2] == 5001
    assert bins[70] == 5001
    assert bins[36] == 5001
    wide = make_track(1, (10.0, 0.0, 0.0), range_lower_m=9.0, angle_std_rad=0.1)  # +-18 deg
    bins_wide = m.obstacle_distance_bins_cm([wide], CFG2)
    assert [i for i, b in enumerate(bins_wide) if b == 900] == [0, 1, 2, 3, 4, 68, 69, 70, 71]
    # 90 deg to the right -> bin 18.
    t2 = make_track(2, (0.0, 3.0, 0.0), range_lower_m=2.8)
    bins = m.obstacle_distance_bins_cm([t, t2], CFG2)
    assert bins[18] == 280
    # the span follows the distance sent, not the estimate: the same direction with a low
    # bound covers more bins (a body at 2 m spans 14.5 deg, +3.0: bins 0, +-1, +-2, +-3)
    near = make_track(3, (10.0, 0.0, 0.0), range_lower_m=2.0, angle_std_rad=0.02)
    assert sum(b == 200 for b in m.obstacle_distance_bins_cm([near], CFG2)) == 7
    # distances are rounded down to the centimetre
    t3 = make_track(4, (0.0, -5.0, 0.0), range_lower_m=4.567)
    assert m.obstacle_distance_bins_cm([t3], CFG2)[54] == 456


def test_close_neighbour_fills_every_bin() -> None:
    t = make_track(1, (0.3, 0.0, 0.0), range_lower_m=0.1)
    assert m.obstacle_distance_bins_cm([t], CFG2) == [21] * 72  # min + 1 cm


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


def test_threat_order_by_the_bound() -> None:
    a = make_track(1, (10.0, 0.0, 0.0), range_lower_m=9.8)
    b = make_track(2, (5.0, 0.0, 0.0), range_lower_m=4.8)
    c = make_track(3, (8.0, 0.0, 0.0), range_lower_m=2.0)  # may be at 2 m
    d = make_track(4, (30.0, 0.0, 0.0), range_lower_m=math.nan)  # nothing bounds it
    assert [t.emitter_id for t in m.threat_order([a, b, c, d])] == [4, 3, 2, 1]


@pytest.mark.parametrize(
    ("section", "hint"),
    [("obstacle_distance_3d", "lower confidence bound"), ("obstacle_distance", "angle_k_sigma")],
)
def test_an_old_config_with_k_sigma_gets_a_clear_message(section: str, hint: str) -> None:
    with pytest.raises(ConfigError, match=rf"\[mavlink\.{section}\]\.k_sigma was removed.*{hint}"):
        parse_config({"mavlink": {section: {"k_sigma": 2.0}}}, "old.toml")


def test_builder_fields_land_in_their_named_fields() -> None:
    # the builders return positional Fields (the constructor's order): each value by name
    t = make_track(0x1234, (3.0, 4.0, -1.0), range_lower_m=2.0, coasting=True)
    od3 = m.obstacle_distance_3d_fields(t, time_boot_ms=77, cfg=CFG3)
    assert od3 is not None
    f = dict(zip(dialect.MAVLink_obstacle_distance_3d_message.fieldnames, od3, strict=True))
    assert (f["time_boot_ms"], f["obstacle_id"]) == (77, 0x1234)
    assert f["frame"] == dialect.MAV_FRAME_BODY_FRD
    assert f["sensor_type"] == dialect.MAV_DISTANCE_SENSOR_UNKNOWN
    assert (f["min_distance"], f["max_distance"]) == (CFG3.min_distance_m, CFG3.max_distance_m)
    assert math.hypot(f["x"], f["y"], f["z"]) == pytest.approx(2.0)
    assert (f["x"] > 0, f["y"] > 0, f["z"] < 0) == (True, True, True)
    keep = m.obstacle_distance_3d_keepalive_fields(time_boot_ms=78, cfg=CFG3)
    f = dict(zip(dialect.MAVLink_obstacle_distance_3d_message.fieldnames, keep, strict=True))
    assert (f["time_boot_ms"], f["obstacle_id"], f["x"], f["y"], f["z"]) == (78, 65535, 0, 0, 0)
    od = m.obstacle_distance_fields([t], time_usec=99, cfg=CFG2)
    f = dict(zip(dialect.MAVLink_obstacle_distance_message.fieldnames, od, strict=True))
    assert f["time_usec"] == 99
    assert f["distances"] == m.obstacle_distance_bins_cm([t], CFG2)
    assert (f["increment"], f["increment_f"], f["angle_offset"]) == (5, 5.0, 0.0)
    assert (f["min_distance"], f["max_distance"]) == (20, 5000)
    assert f["frame"] == dialect.MAV_FRAME_BODY_FRD
    un = m.uwb_neighbour_fields(t, time_usec=5, now_ns=3_000_000, autopilot_time=True)
    f = dict(zip(dialect.MAVLink_uwb_neighbour_message.fieldnames, un, strict=True))
    assert (f["time_usec"], f["neighbour_id"], f["age_ms"]) == (5, 0x1234, 3)
    assert (f["x"], f["y"], f["z"]) == (3.0, 4.0, -1.0)
    c = t.covariance_body_m2
    assert f["covariance"] == [c[0, 0], c[0, 1], c[0, 2], c[1, 1], c[1, 2], c[2, 2]]
    assert f["azimuth"] == pytest.approx(math.atan2(4.0, 3.0))
    assert f["elevation"] == pytest.approx(math.atan2(1.0, 5.0))
    assert (f["range"], f["range_std"], f["angle_std"]) == (
        t.range_m,
        t.range_std_m,
        t.angle_std_rad,
    )
    assert f["flags"] == m.FLAG_TRACKED | m.FLAG_RANGE_VALID | m.FLAG_COASTING | (
        m.FLAG_AUTOPILOT_TIME
    )
    assert (f["receivers_used"], f["packets_fused"]) == (5, 10)
    assert f["dialect_version"] == m.DIALECT_VERSION
