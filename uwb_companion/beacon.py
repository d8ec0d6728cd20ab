"""Our own state for our beacons: autopilot samples -> ``NeighbourState`` (protocol 2).

Stage: pure core (no clock, no I/O: time comes in as ``now_ns``, host monotonic). The daemon
feeds it the samples the autopilot link decodes and asks it, at ``[beacon].interval_ms``, for
the state to hand the board as BEACON_PAYLOAD (payload format 1, ``board.payload``); the board
puts it in every beacon it emits, so each neighbour's tracker gets our altitude and velocity.

Inputs
    - ``push_attitude``: ATTITUDE_QUATERNION (or ATTITUDE) -> our heading (yaw, clockwise from
      north, in our local NED), and the autopilot's landed state it carries
      (``AttitudeSample.landed``) -> the LANDED bit;
    - ``push_position``: LOCAL_POSITION_NED -> our velocity (local NED);
    - ``push_altitude``: ALTITUDE -> our altitude in ``[beacon].altitude_reference`` (the swarm's
      common reference: barometric AMSL by default; every drone must use the same one).
Output
    ``state(now_ns)``: a field's valid flag is set only when its newest sample is at most
    ``stale_after_s`` old (and finite); ``age_ms`` is the age at ``now_ns`` of the oldest field
    marked valid (0 when none is: nothing in the payload is then usable, its age says nothing).
    LANDED is set only while the newest attitude sample is that fresh and says landed (unknown
    is not landed: a neighbour slows its curvature filter for us only on a positive report).
Invariants: never raises on a sample (non-finite values are counted and ignored); the payload
says what it does not know rather than sending an old value as new.
"""

from __future__ import annotations

import math
from typing import Final

from uwb_companion.config import BeaconConfig
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    NeighbourState,
    NeighbourStateFlag,
    OwnPositionSample,
)

__all__ = ["OwnStateBeacon", "yaw_from_quaternion_rad"]

_AGE_MAX_MS: Final = 0xFFFF


def yaw_from_quaternion_rad(q_body_to_ned: tuple[float, float, float, float]) -> float:
    """Heading of the body x axis, clockwise from north, in [0, 2π) (ZYX yaw)."""
    w, x, y, z = q_body_to_ned
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)) % (2.0 * math.pi)
    return 0.0 if yaw >= 2.0 * math.pi else yaw  # a tiny negative angle rounds up to 2π


class OwnStateBeacon:
    """Builds our payload from the autopilot's streams; see the module docstring."""

    def __init__(self, cfg: BeaconConfig) -> None:
        self._cfg = cfg
        self._stale_ns = int(cfg.stale_after_s * 1e9)
        self._interval_ns = int(cfg.interval_ms * 1_000_000)
        self._heading: tuple[int, float] | None = None
        self._landed = False
        self._velocity: tuple[int, tuple[float, float, float]] | None = None
        self._altitude: tuple[int, float] | None = None
        self._next_due_ns: int | None = None
        self._counts = dict.fromkeys(
            ("sent", "bad_samples", "altitude_stale", "velocity_stale", "heading_stale"), 0
        )

    def push_attitude(self, s: AttitudeSample) -> None:
        """Our attitude -> heading."""
        q = s.q_body_to_ned
        if not all(math.isfinite(v) for v in q) or sum(v * v for v in q) < 1e-12:
            self._counts["bad_samples"] += 1
            return
        if self._heading is None or s.host_time_ns >= self._heading[0]:
            self._heading = (s.host_time_ns, yaw_from_quaternion_rad(q))
            self._landed = s.landed is True

    def push_position(self, s: OwnPositionSample) -> None:
        """Our LOCAL_POSITION_NED -> velocity."""
        v = s.velocity_ned_m_s
        if not all(math.isfinite(c) for c in v):
            self._counts["bad_samples"] += 1
            return
        if self._velocity is None or s.host_time_ns >= self._velocity[0]:
            self._velocity = (s.host_time_ns, (float(v[0]), float(v[1]), float(v[2])))

    def push_altitude(self, s: AltitudeSample) -> None:
        """Our ALTITUDE -> altitude in the configured reference."""
        alt = s.reference_m(self._cfg.altitude_reference)
        if not math.isfinite(alt):
            self._counts["bad_samples"] += 1
            return
        if self._altitude is None or s.host_time_ns >= self._altitude[0]:
            self._altitude = (s.host_time_ns, float(alt))

    def due(self, now_ns: int) -> bool:
        """True when a BEACON_PAYLOAD should go out now (every ``interval_ms``)."""
        return self._next_due_ns is None or now_ns >= self._next_due_ns

    def take(self, now_ns: int) -> NeighbourState:
        """The state to send now; the next one is due ``interval_ms`` later."""
        self._next_due_ns = now_ns + self._interval_ns
        self._counts["sent"] += 1
        st = self.state(now_ns)
        for name, bit in (
            ("altitude_stale", NeighbourStateFlag.ALTITUDE_VALID),
            ("velocity_stale", NeighbourStateFlag.VELOCITY_VALID),
            ("heading_stale", NeighbourStateFlag.HEADING_VALID),
        ):
            if not st.flags & bit:
                self._counts[name] += 1
        return st

    def state(self, now_ns: int) -> NeighbourState:
        """Our state at ``now_ns`` (pure: does not advance the schedule)."""
        flags = 0
        oldest: list[int] = []

        def fresh(t_ns: int) -> bool:
            return -self._stale_ns <= now_ns - t_ns <= self._stale_ns

        alt = 0.0
        if self._altitude is not None and fresh(self._altitude[0]):
            flags |= NeighbourStateFlag.ALTITUDE_VALID
            alt = self._altitude[1]
            oldest.append(self._altitude[0])
        vel = (0.0, 0.0, 0.0)
        if self._velocity is not None and fresh(self._velocity[0]):
            flags |= NeighbourStateFlag.VELOCITY_VALID
            vel = self._velocity[1]
            oldest.append(self._velocity[0])
        heading = 0.0
        if self._heading is not None and fresh(self._heading[0]):
            flags |= NeighbourStateFlag.HEADING_VALID
            heading = self._heading[1]
            oldest.append(self._heading[0])
            if self._landed:
                flags |= NeighbourStateFlag.LANDED
        age_ms = (now_ns - min(oldest)) // 1_000_000 if oldest else 0
        return NeighbourState(
            flags=int(flags),
            altitude_m=alt,
            velocity_ned_m_s=vel,
            heading_rad=heading,
            age_ms=min(max(int(age_ms), 0), _AGE_MAX_MS),
        )

    def counters(self) -> dict[str, int]:
        """sent, bad_samples, and how many sent states had each field stale or missing."""
        return dict(self._counts)
