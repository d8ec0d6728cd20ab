"""The autopilot's inbound MAVLink -> our own state samples (pure; one source for link and replay).

Stage: between the MAVLink codec and the tracker. Used by ``io/mavlink_link.AutopilotLink``
(live: ``now_ns`` is the link's clock at receipt) and by ``uwb_companion.replay`` (``now_ns`` is
the recorded receive time), so a replay stamps and filters exactly as the link did.

- :func:`parse`: bytes -> dialect messages with one list of parser exceptions; on one the
  codec's buffer is reset (the codec object is kept: it holds the signing state).
- :func:`bad_data_kind`: the counter of a ``BAD_DATA`` (bad signature, unsigned rejected, CRC,
  prefix, malformed).
- :class:`AutopilotIdentity`: the target autopilot's (sysid, compid), configured or learned from
  its first HEARTBEAT (not from a GCS's sysid 255); our own sysid follows it.
- :class:`InboundDecoder`: ``feed(msg, now_ns) -> samples`` for messages of the target
  autopilot: ATTITUDE_QUATERNION (normalised), ATTITUDE (only while no quaternion came for
  0.5 s), LOCAL_POSITION_NED, ALTITUDE (amsl, local, relative; NaN when absent), and TIMESYNC
  replies to our requests (``timesync.request`` arms them). Each sample's stamp is its
  ``time_boot_ms`` mapped to host time through the TIMESYNC offset once known, else the
  receive time (also when the mapped time is implausible: more than 20 ms ahead or 0.5 s
  behind, counted). Non-finite values are counted and dropped, never raised.
  With ``landed_state``, also the autopilot's landed state, on every attitude sample
  (``AttitudeSample.landed``): EXTENDED_SYS_STATE's ``landed_state`` (ON_GROUND: landed;
  IN_AIR, TAKEOFF, LANDING: not; UNDEFINED: no information), else its HEARTBEAT (disarmed, or
  ``system_status`` STANDBY: landed; else not), each for ``LANDED_STATE_STALE_NS``; else
  ``None``. What the autopilots send (their sources): ArduCopter's
  ``GCS_MAVLINK_Copter::landed_state()`` is ON_GROUND exactly when ``ap.land_complete``, and its
  ``system_status()`` STANDBY then too (CRITICAL on a failsafe, else ACTIVE); PX4 streams
  EXTENDED_SYS_STATE at 1 Hz by default (``configure_stream_local("EXTENDED_SYS_STATE", 1.0f)``)
  and its HEARTBEAT is STANDBY while disarmed. Off by default: the link must hand the decoder
  HEARTBEAT and EXTENDED_SYS_STATE (and request the latter) before replay may use them, or a
  replay would see a landed state the live daemon did not.

Units: host monotonic ns; metres, m/s, quaternions ``(w, x, y, z)`` body FRD -> local NED.
Counter names are the link's (``rx_*``): the daemon shows them as ``mavlink.rx_*``, replay too.
"""

from __future__ import annotations

import enum
import math
import struct
from collections import Counter
from typing import Final

from uwb_companion.geometry import euler_to_quaternion
from uwb_companion.model import AltitudeSample, AttitudeSample, OwnPositionSample
from uwb_companion.outputs import _dialect as dialect
from uwb_companion.outputs.timesync import TimesyncEstimator

__all__ = [
    "DEFAULT_SYSID_BEFORE_LEARNING",
    "GCS_SYSID",
    "LANDED_STATE_STALE_NS",
    "PARSE_ERRORS",
    "QUATERNION_PREFERRED_NS",
    "STAMP_FUTURE_TOLERANCE_NS",
    "STAMP_MAX_AGE_NS",
    "AutopilotIdentity",
    "Heartbeat",
    "InboundDecoder",
    "Sample",
    "bad_data_kind",
    "parse",
]

Sample = AttitudeSample | OwnPositionSample | AltitudeSample

DEFAULT_SYSID_BEFORE_LEARNING: Final = 1
"""Our sysid before the vehicle's is known (the ArduPilot/PX4 default)."""
GCS_SYSID: Final = 255
"""A ground station's sysid: never learned as the autopilot's."""
QUATERNION_PREFERRED_NS: Final = 500_000_000
"""ATTITUDE is ignored this soon after an ATTITUDE_QUATERNION."""
STAMP_MAX_AGE_NS: Final = 500_000_000
"""A mapped stamp older than this (vs the receive time) is implausible."""
STAMP_FUTURE_TOLERANCE_NS: Final = 20_000_000
"""A mapped stamp this far ahead of the receive time is implausible (the offset's error from
asymmetric delays may put it slightly ahead: that is clamped, not counted)."""

PARSE_ERRORS: Final = (
    dialect.MAVError,
    struct.error,
    ValueError,
    IndexError,
    TypeError,
    OverflowError,
)
"""What pymavlink's ``parse_buffer`` raises with ``robust_parsing`` (it returns BAD_DATA for
most faults; these are the remainder)."""

_NORM_MIN: Final = 1e-6
LANDED_STATE_STALE_NS: Final = 3_000_000_000
"""A landed state (EXTENDED_SYS_STATE, HEARTBEAT) older than this is no longer used."""


def parse(codec: dialect.MAVLink, data: bytes) -> list[dialect.MAVLink_message] | None:
    """``codec.parse_buffer(data)``; ``None`` after a parser exception, the codec's buffer then
    reset so the next packet starts clean (count it as ``rx_parser_errors``)."""
    try:
        msgs: list[dialect.MAVLink_message] = codec.parse_buffer(data) or []
    except PARSE_ERRORS:
        codec.buf = bytearray()
        codec.buf_index = 0
        codec.expected_length = dialect.HEADER_LEN_V1 + 2
        return None
    return msgs


def bad_data_kind(msg: dialect.MAVLink_bad_data) -> str:
    """The counter of a ``BAD_DATA``: ``rx_bad_signature`` (signed, failed),
    ``rx_rejected_unsigned`` (signing required), ``rx_bad_crc``, ``rx_bad_prefix``,
    ``rx_malformed``."""
    reason = str(msg.reason)
    if "signature" in reason:
        data = bytes(msg.data)
        signed = len(data) > 2 and data[0] == 0xFD and bool(data[2] & 0x01)
        return "rx_bad_signature" if signed else "rx_rejected_unsigned"
    if "CRC" in reason:
        return "rx_bad_crc"
    if "prefix" in reason:
        return "rx_bad_prefix"
    return "rx_malformed"


class Heartbeat(enum.Enum):
    """What an autopilot's HEARTBEAT did to :class:`AutopilotIdentity`."""

    GCS = "gcs"  # from sysid 255: ignored
    LEARNED = "learned"  # the target's component (and sysid, unless configured) learned now
    SEEN = "seen"  # nothing new


class AutopilotIdentity:
    """The target autopilot's (sysid, compid). ``system_id`` 0: learned from the first
    autopilot HEARTBEAT; else that sysid's first HEARTBEAT gives the component."""

    __slots__ = ("_component", "_system")

    def __init__(self, system_id: int = 0) -> None:
        self._system: int | None = system_id or None
        self._component: int | None = None

    @property
    def system(self) -> int | None:
        """The vehicle's sysid (configured or learned), ``None`` before it is known."""
        return self._system

    @property
    def component(self) -> int | None:
        """The autopilot's component id, once its HEARTBEAT was seen."""
        return self._component

    @property
    def our_system_id(self) -> int:
        """The sysid we send with: the vehicle's once its autopilot is known, else the
        configured one, else ``DEFAULT_SYSID_BEFORE_LEARNING``."""
        return self._system or DEFAULT_SYSID_BEFORE_LEARNING

    def heartbeat(self, src_sys: int, src_comp: int) -> Heartbeat:
        """A HEARTBEAT that proves an autopilot (the caller checks: not MAV_AUTOPILOT_INVALID,
        validly signed when signing is on)."""
        if src_sys == GCS_SYSID:
            return Heartbeat.GCS
        if self._system is None:
            self._system = src_sys
        if src_sys == self._system and self._component is None:
            self._component = src_comp
            return Heartbeat.LEARNED
        return Heartbeat.SEEN

    def is_target(self, src_sys: int, src_comp: int) -> bool:
        """Whether a message comes from the target autopilot."""
        return src_sys == self._system and src_comp == self._component


_AIRBORNE_STATES: Final = frozenset(
    (
        dialect.MAV_LANDED_STATE_IN_AIR,
        dialect.MAV_LANDED_STATE_TAKEOFF,
        dialect.MAV_LANDED_STATE_LANDING,
    )
)


class InboundDecoder:
    """The target autopilot's messages -> stamped samples (see the module docstring).

    ``feed`` takes messages already known to come from the target autopilot (the link checks
    identity, signing and the pinned address; replay checks identity). TIMESYNC requests of the
    autopilot (``tc1 == 0``) are left to the caller (the link answers them); its replies to
    ours go to ``timesync``.
    """

    __slots__ = (
        "_counts",
        "_heartbeat_landed",
        "_landed_state",
        "_last_quaternion_ns",
        "_sys_state_landed",
        "timesync",
    )

    def __init__(
        self, timesync: TimesyncEstimator | None = None, *, landed_state: bool = False
    ) -> None:
        self.timesync = timesync if timesync is not None else TimesyncEstimator()
        self._last_quaternion_ns: int | None = None
        self._counts: Counter[str] = Counter()
        self._landed_state = landed_state
        self._sys_state_landed: tuple[int, bool] | None = None
        self._heartbeat_landed: tuple[int, bool] | None = None

    def counters(self) -> dict[str, int]:
        """``rx_attitude_samples``, ``rx_position_samples``, ``rx_altitude_samples``,
        ``rx_invalid_values``, ``rx_stamp_implausible``, ``rx_timesync_ignored``,
        ``rx_landed_states`` (HEARTBEATs and EXTENDED_SYS_STATEs read for the landed state)
        (nonzero)."""
        return dict(self._counts)

    def feed(self, msg: dialect.MAVLink_message, now_ns: int) -> list[Sample]:
        """The samples in one message of the target autopilot received at ``now_ns``."""
        name = msg.get_type()
        if name == "ATTITUDE_QUATERNION":
            return self._attitude_quaternion(msg, now_ns)
        if name == "ATTITUDE":
            return self._attitude(msg, now_ns)
        if name == "LOCAL_POSITION_NED":
            return self._local_position(msg, now_ns)
        if name == "ALTITUDE":
            return self._altitude(msg, now_ns)
        if name == "TIMESYNC":
            tc1, ts1 = int(msg.tc1), int(msg.ts1)
            if tc1 != 0 and not self.timesync.on_reply(tc1, ts1, now_ns):
                self._counts["rx_timesync_ignored"] += 1
        elif self._landed_state and name == "EXTENDED_SYS_STATE":
            state = int(msg.landed_state)
            if state == dialect.MAV_LANDED_STATE_ON_GROUND:
                self._sys_state_landed = (now_ns, True)
            elif state in _AIRBORNE_STATES:
                self._sys_state_landed = (now_ns, False)
            self._counts["rx_landed_states"] += 1
        elif (
            self._landed_state
            and name == "HEARTBEAT"
            and msg.autopilot != dialect.MAV_AUTOPILOT_INVALID
        ):
            armed = bool(int(msg.base_mode) & dialect.MAV_MODE_FLAG_SAFETY_ARMED)
            standby = int(msg.system_status) == dialect.MAV_STATE_STANDBY
            self._heartbeat_landed = (now_ns, not armed or standby)
            self._counts["rx_landed_states"] += 1
        return []

    def landed(self, now_ns: int) -> bool | None:
        """The autopilot's landed state at ``now_ns`` (module docstring), ``None``: unknown."""
        for st in (self._sys_state_landed, self._heartbeat_landed):
            if st is not None and 0 <= now_ns - st[0] <= LANDED_STATE_STALE_NS:
                return st[1]
        return None

    def host_stamp(self, time_boot_ms: int, now_ns: int) -> int:
        """An autopilot ``time_boot_ms`` -> host ns (the receive time until TIMESYNC knows the
        offset, or when the mapped time is implausible)."""
        ap_ns = int(time_boot_ms) * 1_000_000
        ts = self.timesync
        host = ts.to_host_ns(ap_ns) if ts.synced else None
        ts.on_stamp(ap_ns, now_ns)
        if host is None:
            return now_ns
        if host > now_ns:
            if host - now_ns > STAMP_FUTURE_TOLERANCE_NS:
                self._counts["rx_stamp_implausible"] += 1
            return now_ns
        if now_ns - host > STAMP_MAX_AGE_NS:
            self._counts["rx_stamp_implausible"] += 1
            return now_ns
        return host

    def _invalid(self) -> list[Sample]:
        self._counts["rx_invalid_values"] += 1
        return []

    def _attitude_quaternion(self, msg: dialect.MAVLink_message, now: int) -> list[Sample]:
        q = (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4))
        n = math.sqrt(sum(v * v for v in q))
        if not math.isfinite(n) or n < _NORM_MIN:
            return self._invalid()
        self._last_quaternion_ns = now
        self._counts["rx_attitude_samples"] += 1
        qn = (q[0] / n, q[1] / n, q[2] / n, q[3] / n)
        return [
            AttitudeSample(
                host_time_ns=self.host_stamp(msg.time_boot_ms, now),
                q_body_to_ned=qn,
                landed=self.landed(now),
            )
        ]

    def _attitude(self, msg: dialect.MAVLink_message, now: int) -> list[Sample]:
        last_q = self._last_quaternion_ns
        if last_q is not None and now - last_q < QUATERNION_PREFERRED_NS:
            return []
        angles = (float(msg.roll), float(msg.pitch), float(msg.yaw))
        if not all(math.isfinite(a) for a in angles):
            return self._invalid()
        q = euler_to_quaternion(*angles)
        self._counts["rx_attitude_samples"] += 1
        return [
            AttitudeSample(
                host_time_ns=self.host_stamp(msg.time_boot_ms, now),
                q_body_to_ned=(float(q[0]), float(q[1]), float(q[2]), float(q[3])),
                landed=self.landed(now),
            )
        ]

    def _local_position(self, msg: dialect.MAVLink_message, now: int) -> list[Sample]:
        v = [float(x) for x in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)]
        if not all(math.isfinite(x) for x in v):
            return self._invalid()
        self._counts["rx_position_samples"] += 1
        return [
            OwnPositionSample(
                host_time_ns=self.host_stamp(msg.time_boot_ms, now),
                position_ned_m=(v[0], v[1], v[2]),
                velocity_ned_m_s=(v[3], v[4], v[5]),
            )
        ]

    def _altitude(self, msg: dialect.MAVLink_message, now: int) -> list[Sample]:
        amsl = float(msg.altitude_amsl)
        local = float(msg.altitude_local)
        relative = float(msg.altitude_relative)
        refs = [a if math.isfinite(a) else math.nan for a in (amsl, local, relative)]
        if all(math.isnan(a) for a in refs):
            return self._invalid()
        # altitude_m: AMSL, else local (NaN when only the relative one is known: the pipeline
        # reads [beacon].altitude_reference from the three)
        alt = refs[0] if not math.isnan(refs[0]) else refs[1]
        stamp = now
        if msg.time_usec:
            stamp = self.host_stamp(int(msg.time_usec) // 1000, now)
        self._counts["rx_altitude_samples"] += 1
        return [
            AltitudeSample(
                host_time_ns=stamp,
                altitude_m=alt,
                amsl_m=refs[0],
                local_m=refs[1],
                relative_m=refs[2],
            )
        ]
