"""AutopilotLink against the mavsdk mock autopilot; outputs judged by the ArduPilot model.

mavsdk plays the autopilot (heartbeat, SET_MESSAGE_INTERVAL acks, attitude, TIMESYNC replies
through mavlink_direct) and decodes our messages with its own stack (libmav), our dialect loaded
with ``load_custom_xml``. Every OBSTACLE_DISTANCE_3D it received is fed, with its receive time,
to the AP_Proximity_MAV model: the test asserts they would be *used*.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import socket
import time
from collections.abc import AsyncIterator, Sequence
from typing import Literal

import pytest

pytest.importorskip("mavsdk")

from tests.ardupilot_proximity import ProximityMav, px4_blocked_bins
from tests.mock_autopilot import MockAutopilot
from tests.outputs.helpers import make_track
from uwb_companion.config import MavlinkConfig
from uwb_companion.io.mavlink_link import AutopilotLink
from uwb_companion.model import AltitudeSample, AttitudeSample, OwnPositionSample, Track

pytestmark = pytest.mark.slow


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Events:
    def __init__(self) -> None:
        self.attitude: list[AttitudeSample] = []
        self.position: list[OwnPositionSample] = []
        self.states: list[bool] = []

    def on_attitude(self, s: AttitudeSample) -> None:
        self.attitude.append(s)

    def on_local_position(self, s: OwnPositionSample) -> None:
        self.position.append(s)

    def on_altitude(self, s: AltitudeSample) -> None:
        del s

    def on_raw(
        self, direction: Literal["rx", "tx"], data: bytes, name: str, host_time_ns: int
    ) -> None:
        del direction, data, name, host_time_ns

    def on_link_state(self, alive: bool) -> None:
        self.states.append(alive)


class Tracks:
    def __init__(self, tracks: Sequence[Track] = ()) -> None:
        self.items = list(tracks)

    def tracks(self, now_ns: int) -> Sequence[Track]:
        return [
            dataclasses.replace(t, host_time_ns=now_ns, last_update_ns=now_ns) for t in self.items
        ]


@contextlib.asynccontextmanager
async def session(
    tracks: Sequence[Track], *, quaternion: bool = True, bins: bool = False
) -> AsyncIterator[tuple[AutopilotLink, MockAutopilot, Events]]:
    port = free_udp_port()
    events = Events()
    cfg = MavlinkConfig(url=f"udpin:127.0.0.1:{port}")
    if bins:
        cfg = dataclasses.replace(
            cfg, obstacle_distance=dataclasses.replace(cfg.obstacle_distance, enabled=True)
        )
    link = AutopilotLink(cfg, Tracks(tracks), events)
    stop = asyncio.Event()
    task = asyncio.create_task(link.run(stop))
    mock = MockAutopilot(link_port=port, quaternion=quaternion)
    try:
        async with mock:
            yield link, mock, events
    finally:
        stop.set()
        async with asyncio.timeout(5):
            await task


async def wait_for(cond: object, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if cond():  # type: ignore[operator]
            return True
        await asyncio.sleep(0.02)
    return bool(cond())  # type: ignore[operator]


async def test_mock_autopilot_accepts_our_outputs() -> None:
    tracks = [
        make_track(11, (3.0, 0.5, -0.2), range_std_m=0.3),
        make_track(12, (-2.0, -2.0, 0.5), range_std_m=0.3),
    ]
    async with session(tracks) as (link, mock, events):
        assert await wait_for(lambda: link.alive and link.timesync.synced, 6.0)
        assert await wait_for(lambda: len(events.attitude) >= 5, 4.0)
        assert await wait_for(lambda: len(events.position) >= 2, 4.0)
        # the outputs accumulate (a condition, not a fixed window)
        assert await wait_for(
            lambda: len(mock.of("OBSTACLE_DISTANCE_3D")) >= 20 and mock.of("UWB_NEIGHBOUR"), 6.0
        )
    assert link.target_system == 1
    hb = [r for r in mock.of("HEARTBEAT") if r.component_id == 191]
    assert hb
    assert hb[-1].fields["type"] == 18
    assert hb[-1].fields["autopilot"] == 8
    assert mock.timesync_replies >= 1
    od3 = mock.of("OBSTACLE_DISTANCE_3D")
    assert len(od3) >= 20
    ap = ProximityMav()
    per_stamp: dict[int, set[int]] = {}
    for r in od3:
        verdict = ap.handle_obstacle_distance_3d(r.fields, now_ms=1000 + r.boot_ms)
        assert verdict == "used", (verdict, r.fields)
        per_stamp.setdefault(int(r.fields["time_boot_ms"]), set()).add(int(r.fields["obstacle_id"]))
    full = [ids for ids in per_stamp.values() if ids == {11, 12}]
    assert len(full) >= len(per_stamp) - 2  # one scan per cycle with both neighbours
    last = od3[-1].boot_ms + 1000
    assert ap.status(last) == "Good"
    assert len(ap.obstacles(last)) == 2
    # time_boot_ms is in the autopilot's clock (TIMESYNC): within 100 ms of its receive time.
    late = od3[-5:]
    assert all(abs(int(r.fields["time_boot_ms"]) - r.boot_ms) < 100 for r in late)
    un = mock.of("UWB_NEIGHBOUR")
    assert un
    assert {int(r.fields["neighbour_id"]) for r in un} == {11, 12}
    assert all(r.fields["dialect_version"] == 1 for r in un)
    # The attitude was stamped through TIMESYNC, not just at receipt.
    assert events.attitude[-1].q_body_to_ned == pytest.approx((1.0, 0.0, 0.0, 0.0))
    assert events.position[-1].position_ned_m == pytest.approx((1.0, 2.0, -3.0))


async def test_keepalive_keeps_ardupilot_healthy_without_neighbours() -> None:
    async with session([]) as (link, mock, _events):
        assert await wait_for(lambda: link.alive, 6.0)
        assert await wait_for(lambda: len(mock.of("OBSTACLE_DISTANCE_3D")) >= 20, 6.0)
    od3 = mock.of("OBSTACLE_DISTANCE_3D")
    assert len(od3) >= 20
    ap = ProximityMav()
    prev = None
    for r in od3:
        now = 1000 + r.boot_ms
        if prev is not None:
            assert ap.status(now - 1) == "Good"  # never "PRX1: No Data" between messages
        assert ap.handle_obstacle_distance_3d(r.fields, now_ms=now) == "zero_vector"
        prev = now
    assert ap.obstacles(prev or 0) == []


async def test_attitude_fallback_when_no_quaternion() -> None:
    async with session([], quaternion=False) as (link, mock, events):
        assert await wait_for(lambda: link.alive, 6.0)
        assert await wait_for(lambda: len(events.attitude) >= 3, 8.0)
    cmds = [r for r in mock.of("COMMAND_LONG") if int(r.fields["command"]) == 511]
    asked = {int(r.fields["param1"]) for r in cmds}
    assert {30, 31} <= asked
    w, _x, _y, z = events.attitude[-1].q_body_to_ned
    assert abs(abs(w) - abs(z)) < 1e-3  # 90 deg yaw from the telemetry server


async def test_obstacle_distance_bins_accepted_by_px4_and_ardupilot() -> None:
    tracks = [make_track(21, (0.0, 4.0, 0.0), range_std_m=0.2)]  # 90 deg right, 4 m
    async with session(tracks, bins=True) as (link, mock, _events):
        assert await wait_for(lambda: link.alive, 6.0)
        assert await wait_for(lambda: len(mock.of("OBSTACLE_DISTANCE")) >= 5, 4.0)
    msgs = mock.of("OBSTACLE_DISTANCE")
    ap = ProximityMav()
    for r in msgs:
        f = r.fields
        assert f["frame"] == 12
        assert len(f["distances"]) == 72
        blocked = px4_blocked_bins(f)
        assert 18 in blocked
        assert all(14 <= b <= 22 for b in blocked)
        assert int(f["distances"][18]) == 360  # cm
        assert int(f["distances"][0]) == int(f["max_distance"]) + 1
        assert ap.handle_obstacle_distance(f, now_ms=1000 + r.boot_ms) > 0
    faces = ap.obstacles(1000 + msgs[-1].boot_ms)
    assert len(faces) == 1
    assert abs(faces[0].distance_m - 3.6) < 1e-6


async def test_link_loss_and_return_with_mavsdk() -> None:
    async with session([make_track(31, (2.0, 0.0, 0.0))]) as (link, mock, events):
        assert await wait_for(lambda: link.alive, 6.0)
        await mock.pause()
        t0 = time.monotonic()
        assert await wait_for(lambda: not link.alive, 3.0)
        assert time.monotonic() - t0 < 2.0
        await mock.resume()
        t1 = time.monotonic()
        assert await wait_for(lambda: link.alive, 3.0)
        assert time.monotonic() - t1 < 2.0
        n = len(mock.of("OBSTACLE_DISTANCE_3D"))
        assert await wait_for(lambda: len(mock.of("OBSTACLE_DISTANCE_3D")) > n + 5, 3.0)
    assert events.states[:3] == [True, False, True]
