"""Hostile input on the autopilot link (issue 14): spoofed peers, forged signatures, floods.

Real sockets on 127.0.0.1 where the address matters (peer pinning); the link's receive path fed
directly where only the bytes matter (signature checks, floods), so the tests stay fast.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from pathlib import Path

import pytest

from tests.io.test_mavlink_link import (
    Events,
    Peer,
    Tracks,
    free_udp_port,
    link_cfg,
    pump,
    running,
    write_key,
)
from tests.outputs.helpers import make_track
from uwb_companion.config import MavlinkConfig
from uwb_companion.errors import ConfigError
from uwb_companion.io.mavlink_link import AutopilotLink, SigningCodec, load_signing_key
from uwb_companion.outputs import dialect

_EPOCH_10US = 1_420_070_400 * 100_000


def signing_now() -> int:
    """The MAVLink signing timestamp of now (10 µs units since 2015)."""
    return time.time_ns() // 10_000 - _EPOCH_10US


def signed_codec(sysid: int, key: bytes, *, timestamp: int, comp: int = 1) -> dialect.MAVLink:
    c = dialect.MAVLink(None, sysid, comp)
    c.signing.secret_key = key
    c.signing.sign_outgoing = True
    c.signing.timestamp = timestamp
    return c


def pack(codec: dialect.MAVLink, msg: dialect.MAVLink_message) -> bytes:
    buf = bytes(msg.pack(codec))
    codec.seq = (codec.seq + 1) % 256
    return buf


def heartbeat(autopilot: int = dialect.MAV_AUTOPILOT_ARDUPILOTMEGA) -> dialect.MAVLink_message:
    return dialect.MAVLink_heartbeat_message(
        type=dialect.MAV_TYPE_QUADROTOR,
        autopilot=autopilot,
        base_mode=0,
        custom_mode=0,
        system_status=dialect.MAV_STATE_STANDBY,
        mavlink_version=3,
    )


def quaternion(t_ms: int = 5) -> dialect.MAVLink_message:
    return dialect.MAVLink_attitude_quaternion_message(t_ms, 1.0, 0.0, 0.0, 0.0, 0, 0, 0)


# ----------------------------------------------------------------------------- peer pinning


async def test_spoofed_heartbeat_from_another_port_takes_no_output() -> None:
    port = free_udp_port()
    link = AutopilotLink(link_cfg(port), Tracks([make_track(3, (2.0, 1.0, 0.0))]), Events())
    real = Peer(port, sysid=1)
    spoofer = Peer(port, sysid=1)  # the same sysid/compid, another source port
    try:
        async with running(link):
            await pump(real, 0.6)
            assert link.peer_address == real.sock.getsockname()
            before = len(real.of("OBSTACLE_DISTANCE_3D"))
            for _ in range(30):
                spoofer.heartbeat()
                await pump(real, 0.03)
            spoofer.drain(reply=False)
            during = len(real.of("OBSTACLE_DISTANCE_3D")) - before
            assert link.peer_address == real.sock.getsockname()
    finally:
        real.close()
        spoofer.close()
    assert spoofer.received == []
    assert during >= 10  # 20 Hz for ~1 s: the real autopilot keeps its outputs
    c = link.counters()
    assert c["rx_other_address"] >= 30
    assert c.get("peer_moved", 0) == 0
    texts = [m.text for m in real.of("STATUSTEXT")]
    assert texts == ["UWB: autopilot ids from another address, ignored"]  # once per interval


async def test_pin_moves_only_after_the_pinned_peer_is_silent() -> None:
    port = free_udp_port()
    cfg = link_cfg(port, heartbeat_timeout_s=0.4)
    link = AutopilotLink(cfg, Tracks([make_track(3, (2.0, 1.0, 0.0))]), Events())
    first = Peer(port, sysid=1)
    second = Peer(port, sysid=1)  # the autopilot after a reboot, from a new port
    try:
        async with running(link):
            await pump(first, 0.4)
            second.heartbeat()  # while the first one talks: ignored
            await pump(first, 0.1)
            assert link.peer_address == first.sock.getsockname()
            await pump(first, 0.6, heartbeat=False)  # the first one falls silent
            await pump(second, 0.6)
            assert link.peer_address == second.sock.getsockname()
    finally:
        first.close()
        second.close()
    assert second.of("OBSTACLE_DISTANCE_3D")
    assert link.counters()["peer_moved"] == 1


async def test_nothing_is_sent_on_udpin_before_the_autopilot_proves_itself() -> None:
    port = free_udp_port()
    link = AutopilotLink(
        link_cfg(port, system_id=1), Tracks([make_track(3, (2.0, 0, 0))]), Events()
    )
    stranger = Peer(port, sysid=1)
    try:
        async with running(link):
            # Not a HEARTBEAT: a TIMESYNC request with the autopilot's ids proves nothing.
            stranger.send(dialect.MAVLink_timesync_message(tc1=0, ts1=123))
            await pump(stranger, 0.5, heartbeat=False)
    finally:
        stranger.close()
    assert stranger.received == []
    assert link.peer_address is None


async def test_with_signing_a_bad_or_missing_signature_never_pins(tmp_path: Path) -> None:
    key = os.urandom(32)
    port = free_udp_port()
    cfg = link_cfg(port, signing_key_file=str(write_key(tmp_path, key, hex_form=False)))
    link = AutopilotLink(cfg, Tracks([make_track(3, (2.0, 1.0, 0.0))]), Events())
    real = Peer(port, sysid=4, key=key)
    forger = Peer(port, sysid=4)
    wrong = signed_codec(4, os.urandom(32), timestamp=signing_now() + 10**9)
    try:
        async with running(link):
            # The forger talks first: neither its wrong-key nor its unsigned HEARTBEAT pins.
            forger.send_raw(pack(wrong, heartbeat()))
            forger.heartbeat()
            await pump(forger, 0.2, heartbeat=False)
            assert link.target_system is None
            await pump(real, 0.6)
            assert link.peer_address == real.sock.getsockname()
            await pump(real, 1.8, heartbeat=False)  # real goes silent past the timeout
            for _ in range(5):
                forger.send_raw(pack(wrong, heartbeat()))
                forger.heartbeat()
                await pump(forger, 0.05, heartbeat=False)
            assert link.peer_address == real.sock.getsockname()
    finally:
        real.close()
        forger.close()
    assert forger.received == []
    c = link.counters()
    assert c["rx_bad_signature"] >= 6
    assert c["rx_unsigned_autopilot_heartbeat"] >= 6
    assert c.get("peer_moved", 0) == 0


# ----------------------------------------------------------------------------- signing


def signed_link(tmp_path: Path, key: bytes, **kw: object) -> tuple[AutopilotLink, Events]:
    cfg = dataclasses.replace(
        MavlinkConfig(url="udpin:127.0.0.1:0"),
        signing_key_file=str(write_key(tmp_path, key, hex_form=True)),
        **kw,  # type: ignore[arg-type]
    )
    events = Events()
    return AutopilotLink(cfg, Tracks(), events), events


def test_a_wrong_key_packet_with_a_high_timestamp_does_not_blind_the_link(tmp_path: Path) -> None:
    key = os.urandom(32)
    link, events = signed_link(tmp_path, key)
    t0 = signing_now()
    ap = signed_codec(1, key, timestamp=t0)
    link._on_data(link._main, pack(ap, heartbeat()))
    assert link.target_system == 1
    forged = signed_codec(1, os.urandom(32), timestamp=t0 + 100_000_000)  # +1000 s
    forged.signing.link_id = ap.signing.link_id
    link._on_data(link._main, pack(forged, quaternion()))
    for _ in range(50):
        link._on_data(link._main, pack(ap, quaternion()))
    assert len(events.attitude) == 50  # every genuine sample after the forged one
    c = link.counters()
    assert c["rx_bad_signature"] == 1
    assert c["signing.bad_signature"] == 1
    assert c["signing.old_timestamp"] == 0


def test_a_bad_signature_is_rejected_even_for_allowed_unsigned_ids(tmp_path: Path) -> None:
    key = os.urandom(32)
    link, _ = signed_link(tmp_path, key)
    forged = signed_codec(1, os.urandom(32), timestamp=signing_now())
    link._on_data(link._main, pack(forged, heartbeat()))
    assert link.target_system is None  # not learned from a forged HEARTBEAT
    c = link.counters()
    assert c["rx_bad_signature"] == 1
    assert c["rx_unsigned_accepted"] == 0


def test_replayed_signed_packet_is_rejected_and_does_not_poison(tmp_path: Path) -> None:
    key = os.urandom(32)
    link, events = signed_link(tmp_path, key)
    ap = signed_codec(1, key, timestamp=signing_now())
    link._on_data(link._main, pack(ap, heartbeat()))
    q = pack(ap, quaternion())
    link._on_data(link._main, q)
    link._on_data(link._main, q)  # the same bytes again: a replay
    link._on_data(link._main, pack(ap, quaternion()))
    assert len(events.attitude) == 2
    assert link.counters()["signing.old_timestamp"] == 1


def test_signing_stream_table_is_bounded(tmp_path: Path) -> None:
    key = os.urandom(32)
    link, _ = signed_link(tmp_path, key, signing_streams_max=8)
    t = signing_now()
    for sysid in range(1, 60):
        link._on_data(link._main, pack(signed_codec(sysid, key, timestamp=t), heartbeat()))
    c = link.counters()
    assert c["signing.streams"] == 8
    assert c["signing.streams_evicted"] == 51


def test_forged_flood_logs_a_bounded_number_of_lines(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    key = os.urandom(32)
    link, events = signed_link(tmp_path, key)
    ap = signed_codec(1, key, timestamp=signing_now())
    link._on_data(link._main, pack(ap, heartbeat()))
    caplog.clear()
    n = 3000
    with caplog.at_level(logging.DEBUG):
        for i in range(n):
            forged = signed_codec(1 + i % 250, os.urandom(32), timestamp=signing_now() + i)
            forged.signing.link_id = i % 256
            link._on_data(link._main, pack(forged, quaternion()))
            link._on_data(link._main, pack(ap, quaternion()))
    loud = [r for r in caplog.records if r.levelno >= logging.INFO]
    assert len(loud) <= 2, [r.getMessage() for r in loud]
    c = link.counters()
    assert c["rx_bad_signature"] == n
    assert c["signing.streams"] == 1  # forged packets never enter the table
    assert len(events.attitude) == n


def test_streams_max_must_be_positive() -> None:
    with pytest.raises(ValueError, match="streams_max"):
        SigningCodec(None, 1, 1, streams_max=0)


def test_key_file_that_never_ends_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="larger than"):
        load_signing_key("/dev/zero")


# ----------------------------------------------------------------------------- ArduPilot


def od_cfg(port: int, **kw: object) -> MavlinkConfig:
    base = link_cfg(port, **kw)
    return dataclasses.replace(
        base, obstacle_distance=dataclasses.replace(base.obstacle_distance, enabled=True)
    )


@pytest.mark.parametrize(
    ("autopilot", "allow", "expect_od"),
    [
        (dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, False, False),
        (dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, True, True),
        (dialect.MAV_AUTOPILOT_PX4, False, True),
    ],
)
async def test_obstacle_distance_refused_toward_ardupilot_with_the_3d_scan(
    autopilot: int, allow: bool, expect_od: bool, caplog: pytest.LogCaptureFixture
) -> None:
    port = free_udp_port()
    cfg = od_cfg(port, allow_obstacle_distance_with_ardupilot=allow)
    link = AutopilotLink(cfg, Tracks([make_track(3, (2.0, 1.0, 0.0))]), Events())
    peer = Peer(port, sysid=1)
    try:
        async with running(link):
            end = time.monotonic() + 0.8
            while time.monotonic() < end:
                peer.send(heartbeat(autopilot))
                await pump(peer, 0.1, heartbeat=False)
    finally:
        peer.close()
    assert link.autopilot_type == autopilot
    assert peer.of("OBSTACLE_DISTANCE_3D")
    assert bool(peer.of("OBSTACLE_DISTANCE")) is expect_od
    texts = [m.text for m in peer.of("STATUSTEXT")]
    refused = link.counters().get("obstacle_distance_refused", 0)
    if expect_od:
        assert refused == 0
        assert texts == []
    else:
        assert refused >= 3
        assert texts == ["UWB: OBSTACLE_DISTANCE off (ArduPilot, 3D scan on)"]
        errors = [r for r in caplog.records if r.levelno == logging.ERROR]
        assert len(errors) == 1
        assert "allow_obstacle_distance_with_ardupilot" in errors[0].getMessage()
