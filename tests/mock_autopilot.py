"""A mock autopilot on mavsdk (4.x, ``mavsdk.asyncio``) for the link's tests.

mavsdk is a C++ MAVLink stack independent of pymavlink, so it catches our codec mistakes. It
plays an autopilot on loopback (``ComponentType.AUTOPILOT``, sysid 1 by default, component 1):

- HEARTBEAT: mavsdk's own (1 Hz);
- MAV_CMD_SET_MESSAGE_INTERVAL: mavsdk's telemetry server answers it (COMMAND_ACK) and, for
  ATTITUDE, streams through ``publish_attitude``; ATTITUDE_QUATERNION and LOCAL_POSITION_NED
  (which the telemetry server does not publish as such) the mock streams itself through
  mavlink_direct once asked;
- ALTITUDE (once asked): ``altitude_amsl_m`` (100 m: the simulator's default base), local and
  relative from the position's down;
- TIMESYNC: mavsdk does not answer a companion's TIMESYNC requests, so the mock answers them
  through mavlink_direct (tc1 = its boot clock in ns, ts1 echoed), as ArduPilot and PX4 do;
- it receives our messages through mavlink_direct (``load_custom_xml`` with our dialect, so
  UWB_NEIGHBOUR decodes) and keeps them with their receive time (ms on its boot clock) for the
  acceptance model (``tests/ardupilot_proximity.py``).

``pause()``/``resume()`` drop and re-add the connection (link loss and return).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.mavlink_direct import MavlinkDirectAsync, MavlinkMessage
from mavsdk.asyncio.plugins.telemetry_server import (
    AngularVelocityBody,
    EulerAngle,
    TelemetryServerAsync,
)

from uwb_companion.outputs import _dialect as dialect

DIALECT_XML = (
    Path(__file__).resolve().parent.parent / "uwb_companion" / "outputs" / "uwb_companion.xml"
)


@dataclass
class Received:
    """A message the mock received: name, fields, receive time on the mock's boot clock."""

    name: str
    fields: dict[str, Any]
    boot_ms: int
    system_id: int
    component_id: int


@dataclass
class MockAutopilot:
    """The mock autopilot; ``await start()``, then ``await stop()`` (or ``async with``)."""

    link_port: int
    system_id: int = 1
    quaternion: bool = True
    attitude_q: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    received: list[Received] = field(default_factory=list)
    _mavsdk: Any = None
    _conn: Any = None
    _direct: Any = None
    _telemetry: Any = None
    _tasks: list[asyncio.Task[None]] = field(default_factory=list)
    _boot_ns: int = field(default_factory=time.monotonic_ns)
    _aq_interval_s: float | None = None
    _att_interval_s: float | None = None
    _pos_interval_s: float | None = None
    _alt_interval_s: float | None = None
    altitude_amsl_m: float = 100.0
    """ALTITUDE.altitude_amsl (the simulator's ``[sim].altitude_base_m`` with our drone at its
    start); altitude_local/relative follow the position's down."""
    position_ned_m: tuple[float, float, float] = (1.0, 2.0, -3.0)
    timesync_replies: int = 0

    def boot_ms(self) -> int:
        """The mock's time since boot, ms."""
        return (time.monotonic_ns() - self._boot_ns) // 1_000_000

    async def __aenter__(self) -> MockAutopilot:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    async def start(self) -> None:
        """Create the mavsdk instance and connect to our link (``udpin`` on ``link_port``)."""
        cfg = Configuration.create_with_component_type(ComponentType.AUTOPILOT)
        cfg.system_id = self.system_id
        self._mavsdk = Mavsdk(cfg)
        await self.resume()
        server = await self._mavsdk.server_component()
        self._telemetry = TelemetryServerAsync(server)
        self._tasks.append(asyncio.create_task(self._attach()))
        self._tasks.append(asyncio.create_task(self._stream()))

    async def pause(self) -> None:
        """Drop the connection: the link sees nothing from us."""
        if self._conn is not None:
            await self._mavsdk.remove_connection(self._conn)
            self._conn = None

    async def resume(self) -> None:
        """(Re)connect to the link."""
        if self._conn is None:
            self._conn = await self._mavsdk.add_any_connection(
                f"udpout://127.0.0.1:{self.link_port}"
            )

    async def stop(self) -> None:
        """Cancel the tasks and destroy the mavsdk instance."""
        for t in self._tasks:
            t.cancel()
        for t in self._tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks.clear()
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    # -- the companion, through mavlink_direct ----------------------------------------------

    async def _attach(self) -> None:
        while True:
            systems = await self._mavsdk.get_systems()
            if systems:
                break
            await asyncio.sleep(0.05)
        self._direct = MavlinkDirectAsync(systems[0])
        await self._direct.load_custom_xml(DIALECT_XML.read_text(encoding="utf-8"))
        async for msg in self._direct.subscribe_message(""):
            fields = json.loads(msg.fields_json)
            rec = Received(
                name=msg.message_name,
                fields=fields,
                boot_ms=self.boot_ms(),
                system_id=msg.system_id,
                component_id=msg.component_id,
            )
            self.received.append(rec)
            await self._handle(rec)

    async def _handle(self, rec: Received) -> None:
        if rec.name == "TIMESYNC" and int(rec.fields["tc1"]) == 0:
            now_ns = time.monotonic_ns() - self._boot_ns
            await self.send("TIMESYNC", tc1=now_ns, ts1=int(rec.fields["ts1"]))
            self.timesync_replies += 1
        elif rec.name == "COMMAND_LONG" and int(rec.fields["command"]) == 511:
            msg_id = int(rec.fields["param1"])
            interval_s = float(rec.fields["param2"]) * 1e-6
            if msg_id == dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION and self.quaternion:
                self._aq_interval_s = interval_s
            if msg_id == dialect.MAVLINK_MSG_ID_ATTITUDE:
                self._att_interval_s = interval_s
            if msg_id == dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
                self._pos_interval_s = interval_s
            if msg_id == dialect.MAVLINK_MSG_ID_ALTITUDE:
                self._alt_interval_s = interval_s

    async def send(self, name: str, **fields: Any) -> None:
        """Send one message to the companion through mavlink_direct (fields validated)."""
        if self._direct is None:
            return
        cls = dialect.mavlink_map[getattr(dialect, f"MAVLINK_MSG_ID_{name}")]
        unknown = set(fields) - set(cls.fieldnames)
        if unknown:  # mavsdk only warns and sends zeros: refuse here
            raise ValueError(f"{name}: unknown fields {sorted(unknown)}")
        message = MavlinkMessage(name, self.system_id, 1, 0, 0, json.dumps(fields))
        await self._direct.send_message(message)

    async def _stream(self) -> None:
        next_aq = next_att = next_pos = next_alt = time.monotonic()
        while True:
            await asyncio.sleep(0.005)
            now = time.monotonic()
            if self._aq_interval_s is not None and now >= next_aq:
                next_aq = now + self._aq_interval_s
                w, x, y, z = self.attitude_q
                await self.send(
                    "ATTITUDE_QUATERNION",
                    time_boot_ms=self.boot_ms(),
                    q1=w,
                    q2=x,
                    q3=y,
                    q4=z,
                    rollspeed=0.0,
                    pitchspeed=0.0,
                    yawspeed=0.0,
                )
            if self._pos_interval_s is not None and now >= next_pos:
                next_pos = now + self._pos_interval_s
                x, y, z = self.position_ned_m
                await self.send(
                    "LOCAL_POSITION_NED",
                    time_boot_ms=self.boot_ms(),
                    x=x,
                    y=y,
                    z=z,
                    vx=0.0,
                    vy=0.0,
                    vz=0.0,
                )
            if self._alt_interval_s is not None and now >= next_alt:
                next_alt = now + self._alt_interval_s
                down = self.position_ned_m[2]
                await self.send(
                    "ALTITUDE",
                    time_usec=self.boot_ms() * 1000,
                    altitude_monotonic=self.altitude_amsl_m,
                    altitude_amsl=self.altitude_amsl_m,
                    altitude_local=-down,
                    altitude_relative=-down,
                    altitude_terrain=0.0,
                    bottom_clearance=0.0,
                )
            if self._att_interval_s is not None and now >= next_att:
                next_att = now + self._att_interval_s
                await self._telemetry.publish_attitude(
                    EulerAngle(0.0, 0.0, 90.0, self.boot_ms() * 1000), AngularVelocityBody(0, 0, 0)
                )

    # -- queries ----------------------------------------------------------------------------

    def of(self, name: str) -> list[Received]:
        """The received messages named ``name``, in order."""
        return [r for r in self.received if r.name == name]
