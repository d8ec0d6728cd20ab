"""A small simulated autopilot on UDP loopback, for the demo (tests use mavsdk instead).

Shell (asyncio). It plays the ArduPilot side of the link with our generated dialect as a pure
codec:

- HEARTBEAT at 1 Hz (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_ARDUPILOTMEGA, sysid 1, compid 1):
  armed and ACTIVE, or with ``landed`` disarmed and STANDBY plus EXTENDED_SYS_STATE ON_GROUND
  (as ArduCopter on the ground);
- ATTITUDE_QUATERNION, LOCAL_POSITION_NED and ALTITUDE (AMSL = ``altitude_base_m`` − down)
  from the simulated own drone, at the rates asked
  with MAV_CMD_SET_MESSAGE_INTERVAL (nothing streams until asked, as on a real autopilot with
  SRx rates at 0), answered with COMMAND_ACK;
- TIMESYNC replies (tc1 = our boot time in ns);
- it checks what it receives as ArduPilot's AP_Proximity_MAV would (BODY_FRD frame, distance
  within [min, max]), counting accepted and rejected OBSTACLE_DISTANCE_3D.

It listens (``udpin``) on 127.0.0.1 and answers the last peer that wrote to it, so the daemon
connects with ``udpout:127.0.0.1:PORT``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

from uwb_companion.model import AttitudeSample, OwnPositionSample
from uwb_companion.outputs import dialect

__all__ = ["SimAutopilot"]

_logger = logging.getLogger(__name__)

_MSG_ATTITUDE_QUATERNION = 31
_MSG_LOCAL_POSITION_NED = 32
_MSG_ATTITUDE = 30
_MSG_ALTITUDE = 141


class _Protocol(asyncio.DatagramProtocol):
    def __init__(self, owner: SimAutopilot) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self._owner._on_datagram(data, addr)  # noqa: SLF001 - the protocol is the owner's part


class SimAutopilot:
    """A mock autopilot on UDP loopback, driven by the simulator's own-drone truth.

    Parameters
    ----------
    attitude : callable
        ``attitude(host_time_ns) -> AttitudeSample`` of the simulated own drone.
    position : callable
        ``position(host_time_ns) -> OwnPositionSample``.
    host : str
        Address to listen on (loopback).
    port : int
        0 picks a free port; read it back from ``port`` after ``start``.
    """

    def __init__(
        self,
        attitude: Callable[[int], AttitudeSample],
        position: Callable[[int], OwnPositionSample],
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        system_id: int = 1,
        altitude_base_m: float = 100.0,
        landed: bool = False,
    ) -> None:
        self._attitude = attitude
        self._position = position
        self._altitude_base_m = altitude_base_m
        self._landed = landed
        self._host = host
        self._port = port
        self._mav = dialect.MAVLink(None, srcSystem=system_id, srcComponent=1)
        self._mav.robust_parsing = True
        self._transport: asyncio.DatagramTransport | None = None
        self._peer: tuple[str, int] | None = None
        self._boot_ns = time.monotonic_ns()
        # As ArduPilot with its SRx rates: position streams by default, attitude when asked.
        self._intervals_us: dict[int, int] = {_MSG_LOCAL_POSITION_NED: 100_000}
        self.counts: Counter[str] = Counter()
        self.last_obstacles: dict[int, Any] = {}

    @property
    def port(self) -> int:
        """The UDP port listened on."""
        return self._port

    async def start(self) -> None:
        """Bind the UDP socket."""
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _Protocol(self), local_addr=(self._host, self._port)
        )
        self._transport = transport
        self._port = int(transport.get_extra_info("sockname")[1])

    def close(self) -> None:
        """Close the socket."""
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    def _boot_ms(self, now_ns: int) -> int:
        return (now_ns - self._boot_ns) // 1_000_000

    def _send(self, msg: Any) -> None:
        if self._transport is None or self._peer is None:
            return
        self._transport.sendto(msg.pack(self._mav), self._peer)
        self.counts[f"tx.{msg.get_type()}"] += 1

    def _on_datagram(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self._peer = (str(addr[0]), int(addr[1]))
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - a mock must survive anything the peer sends
            self.counts["rx.malformed"] += 1
            return
        for msg in msgs:
            self._on_message(msg)

    def _on_message(self, msg: Any) -> None:
        name = msg.get_type()
        self.counts[f"rx.{name}"] += 1
        if name == "COMMAND_LONG" and int(msg.command) == 511:  # MAV_CMD_SET_MESSAGE_INTERVAL
            self._intervals_us[int(msg.param1)] = int(msg.param2)
            self._send(self._mav.command_ack_encode(511, 0))
        elif name == "TIMESYNC" and int(msg.tc1) == 0:
            now_ns = time.monotonic_ns()
            self._send(self._mav.timesync_encode(now_ns - self._boot_ns, int(msg.ts1)))
        elif name == "OBSTACLE_DISTANCE_3D":
            in_range = msg.min_distance <= _norm(msg.x, msg.y, msg.z) <= msg.max_distance
            if int(msg.frame) == 12 and in_range:  # MAV_FRAME_BODY_FRD
                self.counts["proximity.accepted"] += 1
                self.last_obstacles[int(msg.obstacle_id)] = msg
            else:
                self.counts["proximity.rejected"] += 1

    async def run(self, stop: asyncio.Event) -> None:
        """Stream until ``stop`` is set."""
        if self._transport is None:
            await self.start()
        next_hb = next_att = next_pos = next_alt = 0
        # as ArduCopter: on the ground disarmed and STANDBY (land_complete), EXTENDED_SYS_STATE
        # ON_GROUND; in flight armed and ACTIVE
        base_mode = 0x01 if self._landed else 0x81
        status = 3 if self._landed else 4  # MAV_STATE_STANDBY, MAV_STATE_ACTIVE
        landed_state = 1  # MAV_LANDED_STATE_ON_GROUND (sent only with ``landed``)
        try:
            while not stop.is_set():
                now_ns = time.monotonic_ns()
                if now_ns >= next_hb:
                    next_hb = now_ns + 1_000_000_000
                    self._send(self._mav.heartbeat_encode(2, 3, base_mode, 0, status))
                    if self._landed:
                        self._send(self._mav.extended_sys_state_encode(0, landed_state))
                att_us = self._intervals_us.get(_MSG_ATTITUDE_QUATERNION, 0)
                if att_us > 0 and now_ns >= next_att:
                    next_att = now_ns + att_us * 1000
                    q = self._attitude(now_ns).q_body_to_ned
                    self._send(
                        self._mav.attitude_quaternion_encode(
                            self._boot_ms(now_ns), q[0], q[1], q[2], q[3], 0.0, 0.0, 0.0
                        )
                    )
                pos_us = self._intervals_us.get(_MSG_LOCAL_POSITION_NED, 0)
                if pos_us > 0 and now_ns >= next_pos:
                    next_pos = now_ns + pos_us * 1000
                    p = self._position(now_ns)
                    self._send(
                        self._mav.local_position_ned_encode(
                            self._boot_ms(now_ns), *p.position_ned_m, *p.velocity_ned_m_s
                        )
                    )
                alt_us = self._intervals_us.get(_MSG_ALTITUDE, 0)
                if alt_us > 0 and now_ns >= next_alt:
                    next_alt = now_ns + alt_us * 1000
                    z = self._position(now_ns).position_ned_m[2]
                    amsl = self._altitude_base_m - z
                    self._send(
                        self._mav.altitude_encode(
                            (now_ns - self._boot_ns) // 1000, amsl, amsl, -z, -z, float("nan"), -1.0
                        )
                    )
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(0.005):
                        await stop.wait()
        finally:
            self.close()


def _norm(x: float, y: float, z: float) -> float:
    return float((x * x + y * y + z * z) ** 0.5)
