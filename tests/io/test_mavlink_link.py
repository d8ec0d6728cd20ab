"""AutopilotLink against a pymavlink-codec peer on loopback.

The peer here is our own dialect's codec over a plain UDP socket (not mavsdk): these tests need
to craft what mavsdk cannot send (signed or corrupted frames, a chosen sysid, silence on
demand). The mavsdk mock autopilot plays the autopilot in test_mavlink_mavsdk.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import hashlib
import math
import os
import socket
import time
from collections.abc import AsyncIterator, Callable, Sequence
from pathlib import Path
from typing import Final, Literal

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.outputs.helpers import make_track
from uwb_companion.config import MavlinkConfig
from uwb_companion.errors import ConfigError
from uwb_companion.io.mavlink_link import AutopilotLink, load_signing_key
from uwb_companion.io.transports import Transport, parse_url
from uwb_companion.model import AltitudeSample, AttitudeSample, OwnPositionSample, Track
from uwb_companion.outputs import dialect


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Events:
    """A LinkEvents that keeps everything."""

    def __init__(self) -> None:
        self.attitude: list[AttitudeSample] = []
        self.position: list[OwnPositionSample] = []
        self.altitude: list[AltitudeSample] = []
        self.raw: list[tuple[str, str]] = []
        self.states: list[bool] = []

    def on_attitude(self, s: AttitudeSample) -> None:
        self.attitude.append(s)

    def on_local_position(self, s: OwnPositionSample) -> None:
        self.position.append(s)

    def on_altitude(self, s: AltitudeSample) -> None:
        self.altitude.append(s)

    def on_raw(
        self, direction: Literal["rx", "tx"], data: bytes, name: str, host_time_ns: int
    ) -> None:
        del data, host_time_ns
        self.raw.append((direction, name))

    def on_link_state(self, alive: bool) -> None:
        self.states.append(alive)


class Tracks:
    def __init__(self, tracks: Sequence[Track] = ()) -> None:
        self.items = list(tracks)

    def tracks(self, now_ns: int) -> Sequence[Track]:
        return [
            dataclasses.replace(t, host_time_ns=now_ns, last_update_ns=now_ns) for t in self.items
        ]


class Peer:
    """A pymavlink-codec autopilot on a UDP socket (sends to the link's udpin port)."""

    def __init__(self, port: int, sysid: int = 7, key: bytes | None = None) -> None:
        self.addr = ("127.0.0.1", port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.codec = dialect.MAVLink(None, sysid, 1)
        self.codec.robust_parsing = True
        self.rx_codec = dialect.MAVLink(None, 0, 0)
        self.rx_codec.robust_parsing = True
        if key is not None:
            for c in (self.codec, self.rx_codec):
                c.signing.secret_key = key
                c.signing.timestamp = int(time.time() * 1e5) - 1_420_070_400 * 100_000
                c.signing.allow_unsigned_callback = lambda _m, _i: False
            self.codec.signing.sign_outgoing = True
        self.received: list[dialect.MAVLink_message] = []
        self.boot_ns = time.monotonic_ns() - 10_000_000_000  # an autopilot up for 10 s

    def send(self, msg: dialect.MAVLink_message) -> None:
        buf = msg.pack(self.codec)
        self.codec.seq = (self.codec.seq + 1) % 256
        self.sock.sendto(buf, self.addr)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.addr)

    def heartbeat(self) -> None:
        self.send(
            dialect.MAVLink_heartbeat_message(
                type=dialect.MAV_TYPE_QUADROTOR,
                autopilot=dialect.MAV_AUTOPILOT_ARDUPILOTMEGA,
                base_mode=0,
                custom_mode=0,
                system_status=dialect.MAV_STATE_STANDBY,
                mavlink_version=3,
            )
        )

    def drain(self, *, reply: bool = True) -> None:
        while True:
            try:
                data = self.sock.recv(65536)
            except BlockingIOError:
                return
            for m in self.rx_codec.parse_buffer(data) or []:
                if reply and m.get_type() == "TIMESYNC" and m.tc1 == 0:
                    now = time.monotonic_ns() - self.boot_ns
                    self.send(dialect.MAVLink_timesync_message(tc1=now, ts1=m.ts1))
                self.received.append(m)

    def of(self, name: str) -> list[dialect.MAVLink_message]:
        return [m for m in self.received if m.get_type() == name]

    def close(self) -> None:
        self.sock.close()


@contextlib.asynccontextmanager
async def running(link: AutopilotLink) -> AsyncIterator[asyncio.Event]:
    stop = asyncio.Event()
    task = asyncio.create_task(link.run(stop))
    async with asyncio.timeout(2):  # the socket is bound before the peer talks
        while link._main.transport is None:  # noqa: ASYNC110 - no event to wait on here
            await asyncio.sleep(0.005)
    try:
        yield stop
    finally:
        stop.set()
        async with asyncio.timeout(5):
            await task


async def pump(peer: Peer, seconds: float, *, heartbeat: bool = True) -> None:
    """Play the autopilot for ``seconds``: only where a test needs a window (nothing may arrive
    in it, or a rate is measured over it). To wait for something, use :func:`pump_until`."""
    end = time.monotonic() + seconds
    next_hb = 0.0
    while time.monotonic() < end:
        if heartbeat and time.monotonic() >= next_hb:
            peer.heartbeat()
            next_hb = time.monotonic() + 0.5
        peer.drain(reply=heartbeat)  # a silent autopilot answers nothing
        await asyncio.sleep(0.01)
    peer.drain(reply=heartbeat)


async def pump_until(
    peer: Peer, done: Callable[[], object], *, heartbeat: bool = True, timeout_s: float = 5.0
) -> None:
    """Play the autopilot (heartbeats at 2 Hz, TIMESYNC answered) until ``done()`` is true;
    ``TimeoutError`` after ``timeout_s`` (a deadline, not a wait: it returns as soon as done)."""
    next_hb = 0.0
    async with asyncio.timeout(timeout_s):
        while True:
            if heartbeat and time.monotonic() >= next_hb:
                peer.heartbeat()
                next_hb = time.monotonic() + 0.5
            peer.drain(reply=heartbeat)
            if done():
                return
            await asyncio.sleep(0.01)


async def until(done: Callable[[], object], *, timeout_s: float = 5.0) -> None:
    """Wait for ``done()`` (checked every 5 ms); ``TimeoutError`` after ``timeout_s``."""
    async with asyncio.timeout(timeout_s):
        while not done():  # noqa: ASYNC110 - the link's counters have no event to wait on
            await asyncio.sleep(0.005)


def is_alive(link: AutopilotLink) -> bool:
    """``link.alive``, read through a call (it changes while we wait)."""
    return link.alive


def link_cfg(port: int, **kw: object) -> MavlinkConfig:
    return dataclasses.replace(MavlinkConfig(url=f"udpin:127.0.0.1:{port}"), **kw)  # type: ignore[arg-type]


async def test_learns_sysid_heartbeat_timesync_and_outputs() -> None:
    port = free_udp_port()
    events = Events()
    link = AutopilotLink(link_cfg(port), Tracks([make_track(3, (2.0, 1.0, 0.0))]), events)
    peer = Peer(port, sysid=7)
    try:
        async with running(link):
            await pump_until(
                peer,
                lambda: (
                    link.target_system == 7
                    and link.alive
                    and link.timesync.synced
                    and {int(c.param1) for c in peer.of("COMMAND_LONG") if c.command == 511}
                    >= {31, 32, 141}
                    and peer.of("OBSTACLE_DISTANCE_3D")
                    and peer.of("UWB_NEIGHBOUR")
                ),
            )
            assert link.target_system == 7
            assert link.alive
            hb = peer.of("HEARTBEAT")
            assert hb, "no heartbeat from the link"
            h = hb[-1]
            assert h.get_srcSystem() == 7
            assert h.get_srcComponent() == 191
            assert h.type == dialect.MAV_TYPE_ONBOARD_CONTROLLER
            assert h.autopilot == dialect.MAV_AUTOPILOT_INVALID
            cmds = [c for c in peer.of("COMMAND_LONG") if c.command == 511]
            assert {int(c.param1) for c in cmds} >= {31, 32, 141}
            assert link.timesync.synced
            od3 = peer.of("OBSTACLE_DISTANCE_3D")
            assert od3
            assert all(m.obstacle_id == 3 and m.frame == 12 for m in od3)
            assert peer.of("UWB_NEIGHBOUR")
            assert all(m.get_srcSystem() == 7 for m in peer.received)
    finally:
        peer.close()
    assert events.states[0] is True
    assert ("tx", "HEARTBEAT") in events.raw
    assert ("rx", "HEARTBEAT") in events.raw


async def test_inputs_delivered_and_stamped() -> None:
    port = free_udp_port()
    events = Events()
    link = AutopilotLink(link_cfg(port), Tracks(), events)
    peer = Peer(port, sysid=1)
    try:
        async with running(link):
            await pump_until(peer, lambda: link.timesync.synced)
            sent_ns = time.monotonic_ns()
            boot_ms = (sent_ns - peer.boot_ns) // 1_000_000
            peer.send(
                dialect.MAVLink_attitude_quaternion_message(
                    time_boot_ms=boot_ms - 200,  # measured 200 ms before it was sent
                    q1=2.0,
                    q2=0.0,
                    q3=0.0,
                    q4=0.0,
                    rollspeed=0.0,
                    pitchspeed=0.0,
                    yawspeed=0.0,
                )
            )
            peer.send(
                dialect.MAVLink_local_position_ned_message(
                    time_boot_ms=boot_ms, x=1.0, y=2.0, z=-3.0, vx=0.1, vy=0.2, vz=0.3
                )
            )
            peer.send(
                dialect.MAVLink_altitude_message(
                    time_usec=boot_ms * 1000,
                    altitude_monotonic=0.0,
                    altitude_amsl=123.5,
                    altitude_local=3.0,
                    altitude_relative=3.0,
                    altitude_terrain=0.0,
                    bottom_clearance=0.0,
                )
            )
            await pump_until(peer, lambda: events.attitude and events.position and events.altitude)
    finally:
        peer.close()
    assert len(events.attitude) == 1
    a = events.attitude[0]
    assert a.q_body_to_ned == (1.0, 0.0, 0.0, 0.0)  # normalised
    # Stamped through TIMESYNC at its measurement time, not at receipt.
    assert abs(a.host_time_ns - (sent_ns - 200_000_000)) < 30_000_000
    assert events.position[0].position_ned_m == (1.0, 2.0, -3.0)
    assert events.altitude[0].altitude_m == 123.5


async def test_link_loss_and_return_noticed_within_2_s() -> None:
    port = free_udp_port()
    events = Events()
    link = AutopilotLink(link_cfg(port), Tracks(), events)
    peer = Peer(port)
    try:
        async with running(link):
            await pump_until(peer, lambda: is_alive(link))
            t0 = time.monotonic()
            while is_alive(link) and time.monotonic() - t0 < 3:
                await pump(peer, 0.05, heartbeat=False)
            lost_after = time.monotonic() - t0
            assert not is_alive(link)
            assert lost_after < 2.0
            t1 = time.monotonic()
            while not is_alive(link) and time.monotonic() - t1 < 3:
                await pump(peer, 0.05)
            assert is_alive(link)
            assert time.monotonic() - t1 < 2.0
            # Outputs keep flowing after the return.
            n = len(peer.of("OBSTACLE_DISTANCE_3D"))
            await pump_until(peer, lambda: len(peer.of("OBSTACLE_DISTANCE_3D")) > n)
    finally:
        peer.close()
    assert events.states == [True, False, True, False]  # the last: run() returned
    assert link.counters()["link_lost"] == 1


async def test_waits_for_sysid_before_sending_on_udpin() -> None:
    port = free_udp_port()
    link = AutopilotLink(link_cfg(port), Tracks(), Events())
    peer = Peer(port)
    try:
        async with running(link):
            peer.send_raw(b"\x00")  # lets udpin know our address, not an autopilot
            await pump(peer, 0.5, heartbeat=False)
            assert peer.received == []
            assert link.target_system is None
    finally:
        peer.close()


async def test_never_learns_sysid_255() -> None:
    port = free_udp_port()
    link = AutopilotLink(link_cfg(port), Tracks(), Events())
    peer = Peer(port, sysid=255)
    try:
        async with running(link):
            # three heartbeats of sysid 255 refused (the link answers nothing meanwhile)
            await pump_until(peer, lambda: link.counters().get("rx_autopilot_sysid_255", 0) >= 3)
            assert link.target_system is None
    finally:
        peer.close()
    assert link.target_system is None


async def test_udpout_announces_with_default_sysid_then_learns() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as srv:
        srv.bind(("127.0.0.1", 0))
        srv.setblocking(False)
        port = srv.getsockname()[1]
        link = AutopilotLink(MavlinkConfig(url=f"udpout:127.0.0.1:{port}"), Tracks(), Events())
        codec = dialect.MAVLink(None, 0, 0)
        ap = dialect.MAVLink(None, 9, 1)
        got: list[dialect.MAVLink_message] = []
        async with running(link), asyncio.timeout(5):
            peer_addr = None
            while link.target_system != 9 or not any(
                m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 9 for m in got
            ):
                with contextlib.suppress(BlockingIOError):
                    data, peer_addr = srv.recvfrom(4096)
                    got += codec.parse_buffer(data) or []
                if peer_addr is not None and not any(m.get_srcSystem() == 9 for m in got):
                    hb = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3)
                    srv.sendto(hb.pack(ap), peer_addr)
                await asyncio.sleep(0.01)
    hbs = [m for m in got if m.get_type() == "HEARTBEAT"]
    assert hbs[0].get_srcSystem() == 1  # DEFAULT_SYSID_BEFORE_LEARNING
    assert hbs[-1].get_srcSystem() == 9
    assert link.target_system == 9


def write_key(tmp_path: Path, key: bytes, *, hex_form: bool) -> Path:
    p = tmp_path / "signing.key"
    p.write_bytes(key.hex().encode() + b"\n" if hex_form else key)
    return p


def test_signing_key_file_forms(tmp_path: Path) -> None:
    key = os.urandom(32)
    assert load_signing_key(write_key(tmp_path, key, hex_form=True)) == key
    assert load_signing_key(write_key(tmp_path, key, hex_form=False)) == key
    bad = tmp_path / "bad.key"
    bad.write_bytes(b"short")
    with pytest.raises(ConfigError, match="32-byte"):
        load_signing_key(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load_signing_key(tmp_path / "missing.key")


async def test_signing_signs_and_rejects_unsigned(tmp_path: Path) -> None:
    key = os.urandom(32)
    port = free_udp_port()
    cfg = link_cfg(port, signing_key_file=str(write_key(tmp_path, key, hex_form=True)))
    events = Events()
    link = AutopilotLink(cfg, Tracks([make_track(1, (2.0, 0.0, 0.0))]), events)
    signed_peer = Peer(port, sysid=4, key=key)
    unsigned = dialect.MAVLink(None, 4, 1)
    try:
        async with running(link):
            await pump_until(signed_peer, lambda: link.target_system == 4 and signed_peer.received)
            # Unsigned HEARTBEAT is allowed; unsigned attitude is not.
            q = dialect.MAVLink_attitude_quaternion_message(1, 1.0, 0.0, 0.0, 0.0, 0, 0, 0)
            signed_peer.send_raw(q.pack(unsigned))
            wrong = dialect.MAVLink(None, 4, 1)
            wrong.signing.secret_key = os.urandom(32)
            wrong.signing.sign_outgoing = True
            wrong.signing.timestamp = signed_peer.codec.signing.timestamp
            signed_peer.send_raw(q.pack(wrong))
            await pump_until(
                signed_peer,
                lambda: (
                    link.counters().get("rx_rejected_unsigned", 0) >= 1
                    and link.counters().get("rx_bad_signature", 0) >= 1
                ),
            )
    finally:
        signed_peer.close()
    assert signed_peer.received
    assert all(m._signed for m in signed_peer.received)  # verified with the key
    c = link.counters()
    assert c["rx_rejected_unsigned"] >= 1
    assert c["rx_bad_signature"] >= 1
    assert c["rx_good_signatures"] > 0
    assert events.attitude == []


async def test_malformed_bytes_counted_never_raised() -> None:
    port = free_udp_port()
    link = AutopilotLink(link_cfg(port), Tracks(), Events())
    peer = Peer(port)
    try:
        async with running(link):
            await pump_until(peer, lambda: is_alive(link))
            good = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3).pack(peer.codec)
            corrupt = bytearray(good)
            corrupt[-1] ^= 0xFF
            peer.send_raw(bytes(corrupt))
            peer.send_raw(b"\x55" * 40)
            peer.send_raw(os.urandom(300))
            await pump_until(
                peer,
                lambda: (
                    link.counters().get("rx_bad_crc", 0) >= 1
                    and link.counters().get("rx_bad_prefix", 0) >= 1
                ),
            )
            assert link.alive
    finally:
        peer.close()
    c = link.counters()
    assert c.get("rx_bad_crc", 0) >= 1
    assert c.get("rx_bad_prefix", 0) >= 1


@settings(max_examples=100)
@given(st.lists(st.binary(min_size=0, max_size=300), max_size=8))
def test_any_bytes_never_raise(chunks: list[bytes]) -> None:
    link = AutopilotLink(MavlinkConfig(url="udpin:127.0.0.1:0"), Tracks(), Events())
    for c in chunks:
        link._on_data(link._main, c)
        link._on_data(link._main, b"\xfd" + c)


def test_bad_url_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="url"):
        AutopilotLink(MavlinkConfig(url="udp:nowhere"), Tracks(), Events())
    with pytest.raises(ConfigError, match="allow_unsigned"):
        AutopilotLink(
            MavlinkConfig(url="udpin:127.0.0.1:0", allow_unsigned=("NOPE",)), Tracks(), Events()
        )


async def test_statustext_rate_limited_per_kind() -> None:
    port = free_udp_port()
    link = AutopilotLink(link_cfg(port), Tracks(), Events())
    peer = Peer(port)
    try:
        link.report_fault("board_lost", "UWB: board lost (queued before the link is up)")
        async with running(link):
            await pump_until(peer, lambda: peer.of("STATUSTEXT"))
            for _ in range(5):
                link.report_fault("board_lost", "UWB: board lost")
            link.report_fault("clock_unlocked", "UWB: clock unlocked")
            await pump_until(peer, lambda: len(peer.of("STATUSTEXT")) >= 2)
    finally:
        peer.close()
    texts = [m.text for m in peer.of("STATUSTEXT")]
    assert texts == ["UWB: board lost (queued before the link is up)", "UWB: clock unlocked"]
    assert all(m.severity == dialect.MAV_SEVERITY_WARNING for m in peer.of("STATUSTEXT"))
    assert link.counters()["statustext_suppressed"] == 5


async def test_uwb_neighbour_on_its_own_route() -> None:
    port = free_udp_port()
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as router:
        router.bind(("127.0.0.1", 0))
        router.setblocking(False)
        rport = router.getsockname()[1]
        cfg = link_cfg(
            port,
            uwb_neighbour=dataclasses.replace(
                MavlinkConfig().uwb_neighbour, url=f"udpout:127.0.0.1:{rport}"
            ),
        )
        link = AutopilotLink(cfg, Tracks([make_track(5, (2.0, 0.0, 0.0))]), Events())
        peer = Peer(port, sysid=3)
        codec = dialect.MAVLink(None, 0, 0)
        got: list[dialect.MAVLink_message] = []
        try:
            async with running(link), asyncio.timeout(5):
                # until the neighbour message came on its route and the scans on the main one
                while not (
                    any(m.get_type() == "UWB_NEIGHBOUR" for m in got)
                    and peer.of("OBSTACLE_DISTANCE_3D")
                ):
                    await pump(peer, 0.05)
                    with contextlib.suppress(BlockingIOError):
                        while True:
                            got += codec.parse_buffer(router.recv(4096)) or []
        finally:
            peer.close()
    names = {m.get_type() for m in got}
    assert "UWB_NEIGHBOUR" in names
    assert "OBSTACLE_DISTANCE_3D" not in names
    assert not peer.of("UWB_NEIGHBOUR")  # not on the autopilot link
    assert peer.of("OBSTACLE_DISTANCE_3D")
    assert all(m.get_srcSystem() == 3 for m in got if m.get_type() == "UWB_NEIGHBOUR")


async def test_tcp_link_reconnects_after_the_server_goes_away() -> None:
    accepted: list[asyncio.StreamWriter] = []

    async def on_client(_r: asyncio.StreamReader, w: asyncio.StreamWriter) -> None:
        accepted.append(w)

    server = await asyncio.start_server(on_client, "127.0.0.1", 0)
    port = server.sockets[0].getsockname()[1]
    cfg = dataclasses.replace(MavlinkConfig(url=f"tcp:127.0.0.1:{port}"), reconnect_backoff_s=0.05)
    link = AutopilotLink(cfg, Tracks(), Events())
    stop = asyncio.Event()
    task = asyncio.create_task(link.run(stop))
    try:
        async with asyncio.timeout(3):
            while not accepted:  # noqa: ASYNC110 - polling the test server's list
                await asyncio.sleep(0.01)
        accepted[0].close()  # the autopilot side drops the connection
        async with asyncio.timeout(3):
            while len(accepted) < 2:  # noqa: ASYNC110
                await asyncio.sleep(0.01)
        assert link.counters()["main.losses"] >= 1
    finally:
        stop.set()
        async with asyncio.timeout(5):
            await task
        for w in accepted:
            w.close()
        server.close()
        await server.wait_closed()
    assert link.counters()["main.opens"] >= 2


async def test_open_failures_are_retried_with_backoff() -> None:
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nobody listens there
    cfg = dataclasses.replace(
        MavlinkConfig(url=f"tcp:127.0.0.1:{port}"),
        reconnect_backoff_s=0.02,
        reconnect_backoff_max_s=0.1,
    )
    link = AutopilotLink(cfg, Tracks(), Events())
    stop = asyncio.Event()
    start = time.monotonic()
    task = asyncio.create_task(link.run(stop))
    try:
        await until(lambda: link.counters().get("main.open_failures", 0) >= 5)
        elapsed_s = time.monotonic() - start
    finally:
        stop.set()
        async with asyncio.timeout(3):
            await task  # returns only because stop was set
    # 5 failures wait 20 + 40 + 80 + 100 ms in between (doubling, capped): not a hot loop
    assert elapsed_s >= 0.9 * 0.24


async def test_udpin_keeps_answering_the_autopilot_when_a_gcs_talks() -> None:
    port = free_udp_port()
    link = AutopilotLink(link_cfg(port), Tracks([make_track(2, (3.0, 0.0, 0.0))]), Events())
    peer = Peer(port, sysid=5)
    gcs = Peer(port, sysid=255)
    try:
        async with running(link):
            await pump_until(peer, lambda: peer.of("OBSTACLE_DISTANCE_3D"))
            n_gcs = len(gcs.received)
            for _ in range(20):
                gcs.send(dialect.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3))  # a GCS
                await pump(peer, 0.03)
            gcs.drain()
            assert len(gcs.received) == n_gcs == 0
            assert peer.of("OBSTACLE_DISTANCE_3D")
    finally:
        peer.close()
        gcs.close()


async def test_serial_link_on_a_pty() -> None:
    import tty

    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)
    cfg = MavlinkConfig(url=f"{os.ttyname(slave)}:921600")
    link = AutopilotLink(cfg, Tracks([make_track(8, (2.0, 0.0, 0.0))]), Events())
    ap = dialect.MAVLink(None, 2, 1)
    rx = dialect.MAVLink(None, 0, 0)
    got: list[dialect.MAVLink_message] = []
    try:
        async with running(link), asyncio.timeout(5):
            next_hb = 0.0
            while link.target_system != 2 or not {"HEARTBEAT", "OBSTACLE_DISTANCE_3D"} <= {
                m.get_type() for m in got
            }:
                if time.monotonic() >= next_hb:
                    os.write(master, dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3).pack(ap))
                    next_hb = time.monotonic() + 0.3
                with contextlib.suppress(BlockingIOError):
                    got += rx.parse_buffer(os.read(master, 4096)) or []
                await asyncio.sleep(0.01)
    finally:
        os.close(master)
        os.close(slave)
    assert link.target_system == 2
    names = {m.get_type() for m in got}
    assert {"HEARTBEAT", "OBSTACLE_DISTANCE_3D"} <= names


async def test_timesync_request_flood_is_rate_limited() -> None:
    port = free_udp_port()
    link = AutopilotLink(link_cfg(port), Tracks(), Events())
    peer = Peer(port)
    try:
        async with running(link):
            await pump_until(peer, lambda: link.timesync.synced)
            before = len([m for m in peer.of("TIMESYNC") if m.tc1 != 0 and m.ts1 == 42])
            for _ in range(200):
                peer.send(dialect.MAVLink_timesync_message(tc1=0, ts1=42))
            await pump_until(
                peer,
                lambda: (
                    link.counters().get("timesync_replies_suppressed", 0) >= 190
                    and any(m.tc1 != 0 and m.ts1 == 42 for m in peer.of("TIMESYNC"))
                ),
            )
    finally:
        peer.close()
    replies = [m for m in peer.of("TIMESYNC") if m.tc1 != 0 and m.ts1 == 42]
    assert before == 0
    assert 1 <= len(replies) <= 5
    assert link.counters()["timesync_replies_suppressed"] >= 190


async def test_port_in_use_is_retried_until_free() -> None:
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", 0))
    port = blocker.getsockname()[1]
    cfg = dataclasses.replace(link_cfg(port), reconnect_backoff_s=0.05, reconnect_backoff_max_s=0.1)
    link = AutopilotLink(cfg, Tracks(), Events())
    stop = asyncio.Event()
    task = asyncio.create_task(link.run(stop))
    try:
        await until(lambda: link.counters().get("main.open_failures", 0) >= 2)
        assert link.counters().get("main.opens", 0) == 0
        blocker.close()
        async with asyncio.timeout(2):
            while link._main.transport is None:  # noqa: ASYNC110 - polling the link's state
                await asyncio.sleep(0.01)
    finally:
        blocker.close()
        stop.set()
        async with asyncio.timeout(5):
            await task
    assert link.counters()["main.opens"] == 1


@given(st.text(max_size=40))
def test_parse_url_raises_only_config_error(url: str) -> None:
    from uwb_companion.io.transports import parse_url

    with contextlib.suppress(ConfigError):
        parse_url(url)


async def test_idle_link_does_not_spin() -> None:
    calls = 0
    reached = asyncio.Event()

    def clock() -> int:
        nonlocal calls
        calls += 1
        if calls == 30:
            reached.set()
        return time.monotonic_ns()

    link = AutopilotLink(MavlinkConfig(url="udpin:127.0.0.1:0"), Tracks(), Events(), clock=clock)
    stop = asyncio.Event()
    start = time.monotonic()
    task = asyncio.create_task(link.run(stop))
    try:
        async with asyncio.timeout(5):
            await reached.wait()
        elapsed_s = time.monotonic() - start
    finally:
        stop.set()
        async with asyncio.timeout(5):
            await task
    # about 20 wake-ups a second (the output cadence), two reads each: 30 reads take ~0.75 s;
    # at most 150 reads a second allowed (a spinning loop makes them in microseconds)
    assert elapsed_s >= 30 / 150


async def test_a_blocked_event_loop_is_not_a_link_loss() -> None:
    port = free_udp_port()
    events = Events()
    link = AutopilotLink(link_cfg(port), Tracks(), events)
    peer = Peer(port)
    try:
        async with running(link):
            await pump_until(peer, lambda: is_alive(link))
            # The autopilot keeps talking while something blocks our loop for 2 s.
            loop = asyncio.get_running_loop()
            sender = loop.run_in_executor(None, _heartbeats_for, peer, 2.2)
            time.sleep(2.0)  # noqa: ASYNC251 - the point: a blocked event loop
            await sender
            await pump_until(peer, lambda: link.counters().get("loop_stalls", 0) >= 1)
            assert is_alive(link)
    finally:
        peer.close()
    assert events.states == [True, False]  # up, then down only when run() returned
    assert link.counters()["loop_stalls"] >= 1


def _heartbeats_for(peer: Peer, seconds: float) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        peer.heartbeat()
        time.sleep(0.2)


def test_non_finite_inputs_are_counted_not_delivered() -> None:
    events = Events()
    link = AutopilotLink(MavlinkConfig(url="udpin:127.0.0.1:0"), Tracks(), events)
    ap = dialect.MAVLink(None, 1, 1)
    nan = float("nan")

    def feed(msg: dialect.MAVLink_message) -> None:
        buf = msg.pack(ap)
        ap.seq = (ap.seq + 1) % 256
        link._on_data(link._main, buf)

    feed(dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3))
    assert link.target_system == 1
    feed(dialect.MAVLink_attitude_quaternion_message(5, nan, 0.0, 0.0, 0.0, 0, 0, 0))
    feed(dialect.MAVLink_attitude_quaternion_message(5, 0.0, 0.0, 0.0, 0.0, 0, 0, 0))
    feed(dialect.MAVLink_attitude_message(5, float("inf"), 0.0, 0.0, 0, 0, 0))
    feed(dialect.MAVLink_local_position_ned_message(5, nan, 0.0, 0.0, 0.0, 0.0, 0.0))
    feed(dialect.MAVLink_altitude_message(5000, 0.0, nan, nan, nan, 0.0, 0.0))
    assert events.attitude == []
    assert events.position == []
    assert events.altitude == []
    assert link.counters()["rx_invalid_values"] == 5
    # ALTITUDE with only the relative reference is a sample: the pipeline picks
    # [beacon].altitude_reference from its three (altitude_m stays AMSL, else local).
    feed(dialect.MAVLink_altitude_message(5000, 0.0, nan, nan, 7.5, 0.0, 0.0))
    [alt] = events.altitude
    assert (alt.relative_m, alt.reference_m("relative")) == (7.5, 7.5)
    assert all(math.isnan(v) for v in (alt.altitude_m, alt.amsl_m, alt.local_m))
    assert math.isnan(alt.reference_m("amsl"))
    assert link.counters()["rx_invalid_values"] == 5
    # A foreign system's attitude is not ours.
    other = dialect.MAVLink(None, 9, 1)
    link._on_data(
        link._main,
        dialect.MAVLink_attitude_quaternion_message(5, 1.0, 0.0, 0.0, 0.0, 0, 0, 0).pack(other),
    )
    assert events.attitude == []
    assert link.counters()["rx_foreign"] >= 1


async def test_tcpin_link_serves_a_client_autopilot() -> None:
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    link = AutopilotLink(
        MavlinkConfig(url=f"tcpin:127.0.0.1:{port}"),
        Tracks([make_track(4, (2.0, 0.0, 0.0))]),
        Events(),
    )
    ap = dialect.MAVLink(None, 6, 1)
    rx = dialect.MAVLink(None, 0, 0)
    got: list[dialect.MAVLink_message] = []
    async with running(link):
        reader, writer = await asyncio.open_connection("127.0.0.1", port)
        try:
            async with asyncio.timeout(5):
                while link.target_system != 6 or not {"HEARTBEAT", "OBSTACLE_DISTANCE_3D"} <= {
                    m.get_type() for m in got
                }:
                    writer.write(dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3).pack(ap))
                    await writer.drain()
                    with contextlib.suppress(TimeoutError):
                        async with asyncio.timeout(0.2):
                            got += rx.parse_buffer(await reader.read(4096)) or []
        finally:
            writer.close()
            await writer.wait_closed()
    assert link.target_system == 6
    assert {"HEARTBEAT", "OBSTACLE_DISTANCE_3D"} <= {m.get_type() for m in got}


async def test_data_aligned_outputs_leave_at_once_and_keep_the_rate() -> None:
    """send_due_outputs (called by the daemon after each step) sends a due scan at once; the
    timer waits ``output_grace_s`` more (capped at half the shortest period), and the rate
    stays the configured 20 Hz."""
    port = free_udp_port()
    link = AutopilotLink(
        link_cfg(port), Tracks([make_track(3, (2.0, 1.0, 0.0))]), Events(), output_grace_s=0.4
    )
    assert not link.send_due_outputs(time.monotonic_ns())  # not running: nothing sent
    peer = Peer(port, sysid=7)
    try:
        async with running(link):
            await pump_until(peer, lambda: link.target_system == 7 and is_alive(link))
            peer.received.clear()
            sent = 0
            calls = 0
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                calls += 1
                sent += link.send_due_outputs(time.monotonic_ns())
                peer.drain()
                await asyncio.sleep(0.005)
            await pump(peer, 0.05)
            scans = {m.time_boot_ms for m in peer.of("OBSTACLE_DISTANCE_3D")}
    finally:
        peer.close()
    # OBSTACLE_DISTANCE_3D at 20 Hz, UWB_NEIGHBOUR at 10 Hz: 30 due cycles, never one per call;
    # the timer sends a cycle the calls missed 25 ms late (grace capped at half a period)
    assert 16 <= len(scans) <= 22, (len(scans), sent, calls)
    assert 12 <= sent <= 33
    assert calls > 3 * sent
    assert link.counters()["outputs_data_aligned"] == sent


def test_output_grace_is_capped_at_half_the_fastest_period() -> None:
    cfg = link_cfg(free_udp_port())
    fast = dataclasses.replace(
        cfg, obstacle_distance_3d=dataclasses.replace(cfg.obstacle_distance_3d, rate_hz=100.0)
    )
    link = AutopilotLink(fast, Tracks(), Events(), output_grace_s=0.01)
    assert link._output_grace_ns == 5_000_000  # 100 Hz: half of 10 ms
    slow = AutopilotLink(cfg, Tracks(), Events(), output_grace_s=0.01)
    assert slow._output_grace_ns == 10_000_000  # 20 Hz: the 10 ms asked


class _Capture(Transport):
    """A connected transport that keeps what is written (the link's wire, in order)."""

    def __init__(self) -> None:
        super().__init__(parse_url("udpout:127.0.0.1:9"), lambda _b: None)
        self.sent: list[bytes] = []

    @property
    def connected(self) -> bool:
        return True

    def _write(self, data: bytes) -> bool:
        self.sent.append(bytes(data))
        return True

    def _close(self) -> None:
        pass


def _golden_tracks(now_ns: int) -> list[Track]:
    """40 neighbours: near and far (beyond max_distance), NaN, stale, coasting, unobservable."""
    out = []
    for i in range(40):
        a = 0.37 * i
        r = 1.0 + 1.6 * i  # up to 63 m: beyond max_distance_m (50 m)
        t = make_track(
            i + 1,
            (r * math.cos(a), r * math.sin(a), -0.3 + 0.05 * i),
            host_time_ns=now_ns,
            range_std_m=0.1 + 0.02 * i,
            angle_std_rad=0.01 + 0.003 * i,
            range_valid=i % 7 != 3,
            coasting=i % 5 == 4,
            last_update_ns=now_ns - (10_000_000 * (i % 9)) - (3_000_000_000 if i == 11 else 0),
            range_lower_m=None if i % 4 else 0.5 * r,
        )
        if i == 17:
            t = dataclasses.replace(t, position_body_m=np.array([math.nan, 0.0, 0.0]))
        out.append(t)
    return out


def _golden_wire(tmp_path: Path, *, signed: bool) -> tuple[str, dict[str, int]]:
    """Everything the link writes over 2 s of ticks with a PX4 autopilot talking to it."""
    clock = [10_000_000_000]

    class Source:
        def tracks(self, now_ns: int) -> Sequence[Track]:
            return _golden_tracks(now_ns)

    kw: dict[str, object] = {}
    key = bytes(range(32))
    if signed:
        kw["signing_key_file"] = str(write_key(tmp_path, key, hex_form=True))
        kw["allow_unsigned"] = ("HEARTBEAT", "TIMESYNC", "ATTITUDE_QUATERNION")
    cfg = dataclasses.replace(
        MavlinkConfig(url="udpout:127.0.0.1:9", system_id=1, link_budget_bytes_s=20_000.0),
        obstacle_distance=dataclasses.replace(MavlinkConfig().obstacle_distance, enabled=True),
        **kw,  # type: ignore[arg-type]
    )
    link = AutopilotLink(cfg, Source(), Events(), clock=lambda: clock[0])
    cap = _Capture()
    link._main.transport = cap
    link._main.codec.signing.timestamp = 123_456_789  # set from the wall clock otherwise
    ap = dialect.MAVLink(None, 1, 1)
    if signed:  # the autopilot signs with the same key (its stream is 0.5 s behind ours)
        ap.signing.secret_key = key
        ap.signing.sign_outgoing = True
        ap.signing.timestamp = 123_406_789

    def from_autopilot(msg: dialect.MAVLink_message) -> None:
        buf = msg.pack(ap)
        ap.seq = (ap.seq + 1) % 256
        link._on_data(link._main, buf)

    for k in range(200):  # 10 ms ticks
        now = clock[0]
        if k % 100 == 0:
            from_autopilot(
                dialect.MAVLink_heartbeat_message(
                    type=dialect.MAV_TYPE_QUADROTOR,
                    autopilot=dialect.MAV_AUTOPILOT_PX4,
                    base_mode=0,
                    custom_mode=0,
                    system_status=dialect.MAV_STATE_ACTIVE,
                    mavlink_version=3,
                )
            )
        if k % 2 == 0:
            from_autopilot(
                dialect.MAVLink_attitude_quaternion_message(
                    k * 10, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [0.0] * 4
                )
            )
        if k % 50 == 7:
            from_autopilot(dialect.MAVLink_timesync_message(tc1=0, ts1=now // 1000 + 5))
        link._tick(now)
        clock[0] += 10_000_000
    return hashlib.sha256(b"".join(cap.sent)).hexdigest(), link.counters()


# From fe13dc7 (the generated encoder, before the ninth session's frame packer and scheduler
# cuts): any change to a field, the order, a sequence number or a signature of what the link
# writes changes the first; any change to a counter or to their order (/diagnostics keeps it),
# the second (the repr of the counters' items).
GOLDEN_WIRE_SHA256: Final = {
    False: (
        "8801c4cd335a74279280f705735a13e1d9a6442f30c903c0e592f9808fad792c",
        "e5fe08359550a65b7c72e1b38136c5525436466551b0a38d981e17e839576070",
    ),
    True: (
        "9bc280674d607d291a168988e4e3d59b73f4e9a3f477b7d001c6de2af61eec59",
        "aa6f728d87e7c6a9040f68a6c33372cee8c5aed046a321ba7e051dc24171790c",
    ),
}


@pytest.mark.parametrize("signed", [False, True])
def test_wire_bytes_are_those_of_the_old_encoder(tmp_path: Path, signed: bool) -> None:
    digest, counters = _golden_wire(tmp_path, signed=signed)
    counted = hashlib.sha256(repr(list(counters.items())).encode()).hexdigest()
    assert counters["tx_messages"] > 500
    assert counters["dropped_budget_obstacle_distance_3d"] > 0  # the budget path runs too
    assert counters["dropped_invalid"] > 0
    assert counters["dropped_stale"] > 0
    assert counters["dropped_out_of_range"] > 0
    assert (digest, counted) == GOLDEN_WIRE_SHA256[signed]


async def test_what_a_transport_discards_as_the_link_stops_is_in_the_links_counters(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The link closes a route's transport before it takes the transport's counters in: bytes
    a serial port throws away at that last close (``tx_discarded_bytes``) are reported, not
    counted on a transport nobody reads any more."""
    from uwb_companion.io.transports import make_transport as real

    def factory(*args: object, **kwargs: object) -> Transport:
        t = real(*args, **kwargs)  # type: ignore[arg-type]
        close = t.close

        def close_discarding() -> None:  # as a serial port with bytes still queued
            t.counters["tx_discarded_bytes"] = t.counters.get("tx_discarded_bytes", 0) + 123
            close()

        t.close = close_discarding  # type: ignore[method-assign]
        return t

    monkeypatch.setattr("uwb_companion.io.mavlink_link.make_transport", factory)
    link = AutopilotLink(link_cfg(free_udp_port()), Tracks(), Events())
    async with running(link):
        await asyncio.sleep(0.05)
    assert link.counters()["main.tx_discarded_bytes"] == 123
