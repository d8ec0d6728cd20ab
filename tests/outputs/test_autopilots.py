"""What ArduPilot (current master) and PX4 do with our obstacle messages, through their models."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from hypothesis import given
from hypothesis import strategies as st

from tests.ardupilot_proximity import Boundary3D, ProximityMav, ProximityParams
from tests.outputs.helpers import make_track
from tests.px4_collision import UINT16_MAX, CollisionPrevention
from uwb_companion.config import MavlinkConfig, ObstacleDistance3dConfig, ObstacleDistanceConfig
from uwb_companion.model import Track
from uwb_companion.outputs import OutputKind, OutputScheduler, dialect
from uwb_companion.outputs import messages as m

MS = 1_000_000
CFG3 = ObstacleDistance3dConfig()
CFG2 = ObstacleDistanceConfig(enabled=True)


def wire(msg: dialect.MAVLink_message) -> dict[str, Any]:
    mav = dialect.MAVLink(None, 1, 191)
    out = dialect.MAVLink(None, 0, 0).parse_buffer(msg.pack(mav))
    assert out is not None
    d: dict[str, Any] = out[0].to_dict()
    return d


def fly_3d(ap: ProximityMav, tracks_at: Any, t0_ms: int, t1_ms: int) -> None:
    """Our scheduler at its default 20 Hz feeding ArduPilot from t0 to t1 (ms)."""
    sched = OutputScheduler(MavlinkConfig(), start_ns=t0_ms * MS)
    for t_ms in range(t0_ms, t1_ms + 1):
        t = t_ms * MS
        tracks = [dataclasses.replace(x, host_time_ns=t, last_update_ns=t) for x in tracks_at(t_ms)]
        for item in sched.poll(t, tracks, time_boot_ms=t_ms, time_usec=0, autopilot_time=True):
            if item.kind is OutputKind.OBSTACLE_DISTANCE_3D:
                ap.handle_obstacle_distance_3d(wire(item.message), now_ms=t_ms)


# -- ArduPilot -------------------------------------------------------------------------------


def test_a_swarm_on_the_ground_with_unknown_ranges_can_arm() -> None:
    # The case: neighbours at 4.3, 5.4 and 7.7 m whose range the tracker does not call
    # observable. The old outputs sent them at min_distance (0.2 m): "PreArm: Proximity".
    far = [
        make_track(2, (4.3, 0.0, 0.0), range_std_m=3.0, range_valid=False, range_lower_m=2.1),
        make_track(3, (0.0, 5.4, 0.0), range_std_m=3.0, range_valid=False, range_lower_m=2.6),
        make_track(4, (-7.7, 0.0, 0.0), range_std_m=4.0, range_valid=False, range_lower_m=3.5),
    ]
    ap = ProximityMav()
    fly_3d(ap, lambda _t: far, 1000, 3000)
    assert ap.status(3000) == "Good"
    assert ap.prearm_failure(3000) is None
    assert sorted(round(f.distance_m, 2) for f in ap.obstacles(3000)) == [2.1, 2.6, 3.5]
    # a neighbour that may really be within 0.6 m still blocks arming
    near = make_track(1, (0.0, -0.75, 0.0), range_std_m=0.3, range_lower_m=0.4)
    ap = ProximityMav()
    fly_3d(ap, lambda _t: [*far, near], 1000, 3000)
    failure = ap.prearm_failure(3000)
    assert failure is not None
    assert failure.startswith("Proximity 270 deg, 0.40m")
    assert ProximityMav().prearm_failure(3000) == "PRX1: No Data"


def approach(ap: ProximityMav, speed_m_s: float, start_m: float, t_end_ms: int) -> float:
    """A neighbour straight ahead closing at ``speed_m_s``, sent at its true distance."""

    def at(t_ms: int) -> list[Track]:
        d = start_m - speed_m_s * (t_ms - 1000) * 1e-3
        return [make_track(7, (d, 0.0, 0.0), range_lower_m=d)]

    fly_3d(ap, at, 1000, t_end_ms)
    return start_m - speed_m_s * (t_end_ms - 1000) * 1e-3


def test_prx_filt_makes_a_closing_neighbour_look_metres_farther() -> None:
    slow = ProximityMav()  # PRX_FILT 0.25 Hz (the default)
    truth = approach(slow, 2.0, 10.0, 4000)
    seen_slow = slow.avoidance_distances(4000)[(2, 0)]
    off = ProximityMav(params=ProximityParams(filt_hz=0.0))
    approach(off, 2.0, 10.0, 4000)
    seen_off = off.avoidance_distances(4000)[(2, 0)]
    # a first-order lag of 1/(2*pi*0.25 Hz) = 0.64 s at 2 m/s: about 1.3 m farther
    assert seen_slow - truth > 1.1
    # without the filter only the scan landing one cycle (50 ms) late remains: 0.1 m
    assert 0.0 <= seen_off - truth <= 0.11
    # the pre-arm check reads the raw distance, not the filtered one
    assert slow.obstacles(4000)[0].distance_m == seen_off


def test_obstacle_distance_resets_every_instance_of_the_shared_boundary() -> None:
    boundary = Boundary3D()
    ours = ProximityMav(boundary=boundary, instance=0)
    # PRX2 (a lidar, say) holds a face behind us
    boundary.set_face_attributes((2, 4), 0.0, 180.0, 6.0, 1, 1000)
    assert [(f.layer, f.sector, f.instance) for f in ours.obstacles(1000)] == [(2, 4, 1)]
    t = make_track(1, (3.0, 0.0, 0.0), range_lower_m=2.5)
    used = ours.handle_obstacle_distance(
        wire(m.obstacle_distance([t], time_usec=0, cfg=CFG2)), 1010
    )
    assert used > 0
    assert [(f.layer, f.sector) for f in ours.obstacles(1010)] == [(2, 0)]  # the lidar's is gone


def test_a_shorter_distance_of_another_instance_holds_its_face() -> None:
    boundary = Boundary3D()
    ours = ProximityMav(boundary=boundary, instance=0)
    boundary.set_face_attributes((2, 0), 0.0, 0.0, 1.5, 1, 1000)  # PRX2 sees 1.5 m ahead
    fly_3d(ours, lambda _t: [make_track(1, (5.0, 0.0, 0.0), range_lower_m=4.0)], 1000, 1400)
    (face,) = ours.obstacles(1400)
    assert (face.instance, face.distance_m) == (1, 1.5)


def test_prx1_min_above_our_floor_drops_neighbours_that_may_touch_us() -> None:
    touching = make_track(1, (0.5, 0.0, 0.0), range_lower_m=0.0)  # sent at 0.21 m
    msg = m.obstacle_distance_3d(touching, time_boot_ms=5, cfg=CFG3)
    assert msg is not None
    assert ProximityMav().handle_obstacle_distance_3d(wire(msg), 100) == "used"
    strict = ProximityMav(params=ProximityParams(min_m=0.3))
    assert strict.handle_obstacle_distance_3d(wire(msg), 100) == "ignored"
    far = make_track(2, (30.0, 0.0, 0.0), range_lower_m=25.0)
    msg = m.obstacle_distance_3d(far, time_boot_ms=5, cfg=CFG3)
    assert msg is not None
    assert ProximityMav(params=ProximityParams(max_m=20.0)).handle_obstacle_distance_3d(
        wire(msg), 100
    ) == ("ignored")


def test_prx_ign_gnd_drops_neighbours_at_our_height_below_one_metre() -> None:
    level = make_track(1, (3.0, 0.0, 0.0), range_lower_m=2.5)
    msg = m.obstacle_distance_3d(level, time_boot_ms=5, cfg=CFG3)
    assert msg is not None
    params = ProximityParams(ign_gnd=True)
    taking_off = ProximityMav(params=params, armed=True, rangefinder_alt_m=0.5)
    assert taking_off.handle_obstacle_distance_3d(wire(msg), 100) == "ignored"
    flying = ProximityMav(params=params, armed=True, rangefinder_alt_m=5.0)
    assert flying.handle_obstacle_distance_3d(wire(msg), 100) == "used"
    # sent at 4.8 m: 4.4 m below us, 5 m up: within PRX_ALT_MIN (1 m) of the ground
    below = make_track(2, (2.0, 0.0, 4.5), range_lower_m=4.8)
    msg = m.obstacle_distance_3d(below, time_boot_ms=6, cfg=CFG3)
    assert msg is not None
    assert flying.handle_obstacle_distance_3d(wire(msg), 200) == "ignored"
    disarmed = ProximityMav(params=params, armed=False, rangefinder_alt_m=0.5)
    assert disarmed.handle_obstacle_distance_3d(wire(msg), 100) == "used"


# -- PX4 -------------------------------------------------------------------------------------


@given(
    tracks=st.lists(
        st.tuples(
            st.floats(-30, 30),
            st.floats(-30, 30),
            st.floats(-5, 5),
            st.one_of(st.just(0.0), st.floats(0.0, 60.0)),
            st.floats(0.0, 0.3),
        ),
        max_size=12,
    ),
    min_m=st.sampled_from([0.0, 0.1, 0.2, 0.35, 0.6]),
)
def test_px4_brakes_for_every_bin_we_fill(
    tracks: list[tuple[float, float, float, float, float]], min_m: float
) -> None:
    cfg = dataclasses.replace(CFG2, min_distance_m=min_m)
    ts = [
        make_track(i, (x, y, z), range_lower_m=lo, angle_std_rad=a)
        for i, (x, y, z, lo, a) in enumerate(tracks)
        if x * x + y * y + z * z > 1e-4
    ]
    f = wire(m.obstacle_distance(ts, time_usec=0, cfg=cfg))
    px4 = CollisionPrevention()
    assert px4.handle_obstacle_distance(f, now_us=1_000_000) == 72
    filled = [i for i, d in enumerate(f["distances"]) if d <= int(f["max_distance"])]
    braked = px4.braking_bins(1_000_000)
    assert set(filled) <= set(braked)  # none skipped as "at min_distance"
    assert px4.update_obstacle_data(1_000_000)  # never "No obstacle data"


def test_px4_skips_a_bin_at_exactly_min_distance() -> None:
    # What the old outputs sent for every neighbour of unknown range.
    f = wire(m.obstacle_distance([], time_usec=0, cfg=CFG2))
    f["distances"] = list(f["distances"])
    f["distances"][0] = int(f["min_distance"])
    f["distances"][1] = int(f["min_distance"]) + 1
    px4 = CollisionPrevention()
    px4.handle_obstacle_distance(f, now_us=1_000_000)
    braked = px4.braking_bins(1_000_000)
    assert 0 not in braked
    assert 1 in braked
    assert math.isinf(px4.max_speed_towards(0, 1_000_000, 2.0))
    assert px4.max_speed_towards(1, 1_000_000, 2.0) == 0.0  # inside CP_DIST: stop


def test_px4_a_shorter_range_lidar_hides_a_neighbour_in_its_bin() -> None:
    neighbour = make_track(1, (3.0, 0.0, 0.0), range_lower_m=3.0, angle_std_rad=0.0)
    ours = wire(m.obstacle_distance([neighbour], time_usec=0, cfg=CFG2))  # max 50 m
    px4 = CollisionPrevention()
    t = 1_000_000
    for _ in range(5):  # PX4 takes its distance sensors first, then OBSTACLE_DISTANCE
        px4.handle_distance_sensor(
            current_m=10.0, min_m=0.1, max_m=12.0, yaw_deg=0.0, h_fov_rad=0.05, now_us=t
        )
        px4.handle_obstacle_distance(ours, now_us=t)
        t += 100_000
    assert px4.distances_cm[0] == 1000  # the wall at 10 m, not our neighbour at 3 m
    assert px4.distances_cm[1] == 300  # beside the lidar's bin the neighbour is seen
    # with our max_distance below the lidar's, our in-range bins win instead
    short = dataclasses.replace(CFG2, max_distance_m=10.0)
    ours = wire(m.obstacle_distance([neighbour], time_usec=0, cfg=short))
    px4 = CollisionPrevention()
    for _ in range(5):
        px4.handle_distance_sensor(
            current_m=10.0, min_m=0.1, max_m=12.0, yaw_deg=0.0, h_fov_rad=0.05, now_us=t
        )
        px4.handle_obstacle_distance(ours, now_us=t)
        t += 100_000
    assert px4.distances_cm[0] == 300


def test_px4_forgets_bins_after_half_a_second() -> None:
    t = make_track(1, (3.0, 0.0, 0.0), range_lower_m=2.0)
    px4 = CollisionPrevention()
    px4.handle_obstacle_distance(wire(m.obstacle_distance([t], time_usec=0, cfg=CFG2)), 1_000_000)
    assert px4.update_obstacle_data(1_400_000)
    assert not px4.update_obstacle_data(1_600_000)
    assert px4.distances_cm == [UINT16_MAX] * 72


def test_ardupilot_keeps_the_last_run_of_bins_in_sector_0() -> None:
    # Sector 0 spans bins 68-71 and 0-4; handle_obstacle_distance_msg stores a face at each
    # change of face among the valid bins, so the 68-71 run overwrites the 0-4 one when a
    # valid bin of another sector lies between them.
    near = make_track(1, (2.0, 0.2, 0.0), range_lower_m=2.0, angle_std_rad=0.0)  # ~6 deg
    far = make_track(2, (6.0, -1.0, 0.0), range_lower_m=6.0, angle_std_rad=0.0)  # ~351 deg
    side = make_track(3, (0.0, 4.0, 0.0), range_lower_m=4.0, angle_std_rad=0.0)  # 90 deg
    narrow = dataclasses.replace(CFG2, safety_radius_m=0.0)  # one bin each
    for tracks, expected in (([near, far], 2.0), ([near, far, side], 6.0)):
        ap = ProximityMav()
        ap.handle_obstacle_distance(wire(m.obstacle_distance(tracks, time_usec=0, cfg=narrow)), 100)
        (face,) = [f for f in ap.obstacles(100) if f.sector == 0]
        assert face.distance_m == expected
