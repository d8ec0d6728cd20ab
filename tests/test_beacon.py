"""Our own state out (protocol 2): the payload the daemon hands the board."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from uwb_companion.beacon import OwnStateBeacon, yaw_from_quaternion_rad
from uwb_companion.board.payload import decode_neighbour_state, encode_neighbour_state
from uwb_companion.config import BeaconConfig
from uwb_companion.geometry import euler_to_quaternion
from uwb_companion.model import AltitudeSample, AttitudeSample, OwnPositionSample

S = 1_000_000_000


def _q(yaw_rad: float) -> tuple[float, float, float, float]:
    q = euler_to_quaternion(0.05, -0.1, yaw_rad)
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _fed(cfg: BeaconConfig | None = None) -> OwnStateBeacon:
    b = OwnStateBeacon(cfg or BeaconConfig())
    b.push_attitude(AttitudeSample(host_time_ns=10 * S, q_body_to_ned=_q(math.radians(30))))
    b.push_position(
        OwnPositionSample(
            host_time_ns=10 * S + 50_000_000,
            position_ned_m=(1.0, 2.0, -10.0),
            velocity_ned_m_s=(1.5, -0.5, 0.2),
        )
    )
    b.push_altitude(
        AltitudeSample(
            host_time_ns=10 * S + 20_000_000,
            altitude_m=123.0,
            amsl_m=123.0,
            local_m=10.0,
            relative_m=9.5,
        )
    )
    return b


def test_fresh_sources_are_valid_and_age_is_that_of_the_oldest() -> None:
    st_ = _fed().state(10 * S + 100_000_000)
    assert st_.altitude_valid
    assert st_.velocity_valid
    assert st_.heading_valid
    assert not st_.landed
    assert st_.altitude_m == 123.0
    assert st_.velocity_ned_m_s == (1.5, -0.5, 0.2)
    assert st_.heading_rad == pytest.approx(math.radians(30), abs=1e-9)
    assert st_.age_ms == 100  # the attitude, 100 ms old


def test_a_stale_source_has_its_flag_cleared_and_no_longer_sets_the_age() -> None:
    b = _fed(BeaconConfig(stale_after_s=0.5))
    b.push_attitude(AttitudeSample(host_time_ns=10 * S + 500_000_000, q_body_to_ned=_q(0.0)))
    st_ = b.state(10 * S + 560_000_000)  # altitude 540 ms, velocity 510 ms, attitude 60 ms old
    assert not st_.altitude_valid
    assert not st_.velocity_valid
    assert st_.heading_valid
    assert st_.age_ms == 60


def test_landed_follows_the_autopilot_and_goes_stale_with_the_attitude() -> None:
    """LANDED only on a positive, fresh report (unknown is not landed); it travels on the wire."""
    b = _fed(BeaconConfig(stale_after_s=0.5))
    t = 10 * S + 100_000_000
    b.push_attitude(AttitudeSample(host_time_ns=t, q_body_to_ned=_q(0.0), landed=True))
    st_ = b.state(t + 100_000_000)
    assert st_.landed
    assert decode_neighbour_state(encode_neighbour_state(st_)).landed
    assert not b.state(t + 600_000_000).landed  # the attitude stale: not landed either
    for landed in (False, None):
        b.push_attitude(AttitudeSample(host_time_ns=t + S, q_body_to_ned=_q(0.0), landed=landed))
        assert not b.state(t + S).landed
    # an older sample does not overwrite the newest state
    b.push_attitude(AttitudeSample(host_time_ns=t, q_body_to_ned=_q(0.0), landed=True))
    assert not b.state(t + S).landed


def test_nothing_known_says_so() -> None:
    st_ = OwnStateBeacon(BeaconConfig()).state(5 * S)
    assert st_.flags == 0
    assert st_.age_ms == 0


@pytest.mark.parametrize(("ref", "alt"), [("amsl", 123.0), ("local", 10.0), ("relative", 9.5)])
def test_altitude_in_the_configured_reference(ref: str, alt: float) -> None:
    st_ = _fed(BeaconConfig(altitude_reference=ref)).state(10 * S + 30_000_000)  # type: ignore[arg-type]
    assert st_.altitude_m == alt


def test_a_reference_the_autopilot_does_not_report_is_not_valid() -> None:
    b = OwnStateBeacon(BeaconConfig(altitude_reference="relative"))
    b.push_altitude(AltitudeSample(host_time_ns=S, altitude_m=50.0, amsl_m=50.0))
    assert not b.state(S).altitude_valid
    assert b.counters()["bad_samples"] == 1


def test_non_finite_samples_are_counted_and_ignored() -> None:
    b = _fed()
    b.push_position(
        OwnPositionSample(
            host_time_ns=11 * S, position_ned_m=(0, 0, 0), velocity_ned_m_s=(math.nan, 0, 0)
        )
    )
    b.push_attitude(AttitudeSample(host_time_ns=11 * S, q_body_to_ned=(0.0, 0.0, 0.0, 0.0)))
    assert b.counters()["bad_samples"] == 2
    assert b.state(10 * S + 100_000_000).velocity_ned_m_s == (1.5, -0.5, 0.2)


def test_schedule_and_counters() -> None:
    b = _fed(BeaconConfig(interval_ms=100))
    assert b.due(10 * S)
    b.take(10 * S)
    assert not b.due(10 * S + 99_000_000)
    assert b.due(10 * S + 100_000_000)
    b.take(20 * S)  # everything stale by then
    c = b.counters()
    assert c["sent"] == 2
    assert c["altitude_stale"] == 1
    assert c["velocity_stale"] == 1
    assert c["heading_stale"] == 1


def test_the_state_fits_payload_format_1() -> None:
    st_ = _fed().state(10 * S + 100_000_000)
    data = encode_neighbour_state(st_)
    assert len(data) == 16
    back = decode_neighbour_state(data)
    assert back.flags == st_.flags
    assert back.altitude_m == pytest.approx(st_.altitude_m, abs=1e-3)
    assert back.heading_rad == pytest.approx(st_.heading_rad, abs=2e-4)
    assert back.age_ms == st_.age_ms


@given(st.floats(-math.pi, math.pi), st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))
def test_yaw_is_the_heading_whatever_the_tilt(yaw: float, roll: float, pitch: float) -> None:
    q = euler_to_quaternion(roll, pitch, yaw)
    got = yaw_from_quaternion_rad((float(q[0]), float(q[1]), float(q[2]), float(q[3])))
    assert 0.0 <= got < 2 * math.pi
    d = (got - yaw + math.pi) % (2 * math.pi) - math.pi
    assert abs(d) < 1e-9
