"""The records that flow through the pipeline.

Stage boundaries (each record is produced by one stage and consumed by the next):

``RawCanFrame`` (io/can_bus, sim) -> board codec + assembler -> ``ArrivalSet``
-> solver input (seconds, NaN = missing) -> ``Solutions`` (solver, arrays over N packets)
-> tracker -> ``Track`` per neighbour -> outputs (MAVLink).

The autopilot link produces ``AttitudeSample``, ``OwnPositionSample`` and ``AltitudeSample`` for
the tracker. Time on the host is an integer of monotonic nanoseconds (``_ns``); UWB time is raw
40-bit ticks (``_ticks``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntFlag
from typing import Final, NewType

import numpy as np
import numpy.typing as npt

__all__ = [
    "MAX_RECEIVERS",
    "AltitudeSample",
    "ArrivalSet",
    "AttitudeSample",
    "BoardInfo",
    "BoardStatus",
    "BoardStatusFlag",
    "EmitterId",
    "Float64Array",
    "NeighbourState",
    "NeighbourStateFlag",
    "NeighbourStates",
    "OwnPositionSample",
    "RangeSource",
    "RawCanFrame",
    "Solutions",
    "Track",
    "concat_solutions",
    "take_rows",
]

Float64Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]

EmitterId = NewType("EmitterId", int)
"""802.15.4 short address of a neighbour; it is also its track id."""

MAX_RECEIVERS = 8
"""Receiver slots in protocol v1."""


@dataclass(frozen=True, slots=True, kw_only=True)
class RawCanFrame:
    """One CAN frame as received, before any decoding.

    ``host_time_ns`` is the host's monotonic clock when the frame was read (not the bus
    adapter's timestamp, which is not on our clock).
    """

    arbitration_id: int
    data: bytes
    host_time_ns: int
    is_fd: bool = False
    is_extended_id: bool = False
    is_error_frame: bool = False
    is_remote_frame: bool = False
    bitrate_switch: bool = False

    def __post_init__(self) -> None:
        if not 0 <= self.arbitration_id < (1 << 29):
            raise ValueError(f"arbitration_id must be in [0, 2^29), got {self.arbitration_id}")
        if len(self.data) > 64:
            raise ValueError(f"data must be at most 64 bytes, got {len(self.data)}")


@dataclass(frozen=True, slots=True, kw_only=True)
class ArrivalSet:
    """The receive timestamps of one UWB packet at our receivers.

    ``ticks[i]`` is receiver i's raw 40-bit RX timestamp (board timebase, offsets not removed),
    valid where bit i of ``rx_mask`` is set and 0 elsewhere. Powers are dBm, ``None`` when the
    encoding does not carry them (classic CAN) and NaN per slot when the board reports
    "unknown" (−128). ``board_seq`` is the ARRIVAL_FD frame counter, ``None`` for classic.
    ``unhealthy_mask`` marks receivers the last BOARD_STATUS reported unhealthy: they stay in
    the record (for the recording) but are left out of solving.
    """

    emitter_id: int
    seq: int
    host_time_ns: int
    rx_mask: int
    ticks: tuple[int, ...]
    rx_power_dbm: tuple[float, ...] | None = None
    fp_power_dbm: tuple[float, ...] | None = None
    board_seq: int | None = None
    unhealthy_mask: int = 0
    payload: bytes | None = None
    """The UWB packet's payload as received (protocol 2's ARRIVAL_PAYLOAD), ``None`` when the
    packet carried none, its payload frames were faulty, or the board speaks protocol 1."""

    def __post_init__(self) -> None:
        if not 0 <= self.emitter_id <= 0xFFFF:
            raise ValueError(f"emitter_id must be a u16, got {self.emitter_id}")
        if not 0 <= self.seq <= 0xFF:
            raise ValueError(f"seq must be a u8, got {self.seq}")
        if not 0 <= self.rx_mask <= 0xFF:
            raise ValueError(f"rx_mask must be a u8, got {self.rx_mask}")
        if len(self.ticks) != MAX_RECEIVERS:
            raise ValueError(f"ticks must have {MAX_RECEIVERS} slots, got {len(self.ticks)}")

    @property
    def usable_mask(self) -> int:
        """Receivers with a timestamp and reported healthy."""
        return self.rx_mask & ~self.unhealthy_mask & 0xFF

    @property
    def receiver_count(self) -> int:
        """Number of usable receivers."""
        return self.usable_mask.bit_count()


class BoardStatusFlag(IntFlag):
    """BOARD_STATUS ``flags`` bits (protocol v1)."""

    CLOCK_LOCKED = 0x01
    RX_OVERFLOW = 0x02
    FIRST_AFTER_BOOT = 0x04
    CALIBRATION_MODE = 0x08


@dataclass(frozen=True, slots=True, kw_only=True)
class BoardStatus:
    """A BOARD_STATUS frame (1 Hz and at every change of flags), received at ``host_time_ns``.

    ``board_time_ticks`` is the board's 40-bit tick counter when the frame was queued;
    ``rx_healthy`` bit i: receiver i present and locked to the shared clock; ``flags`` are
    :class:`BoardStatusFlag` bits; ``temperature_c`` is the board temperature, °C.
    """

    host_time_ns: int
    board_time_ticks: int
    rx_healthy: int
    flags: int
    temperature_c: int

    def __post_init__(self) -> None:
        if not 0 <= self.board_time_ticks < (1 << 40):
            raise ValueError(f"board_time_ticks must be a u40, got {self.board_time_ticks}")
        if not 0 <= self.rx_healthy <= 0xFF:
            raise ValueError(f"rx_healthy must be a u8, got {self.rx_healthy}")
        if not 0 <= self.flags <= 0xFF:
            raise ValueError(f"flags must be a u8, got {self.flags}")
        if not -128 <= self.temperature_c <= 127:
            raise ValueError(f"temperature_c must be an i8, got {self.temperature_c}")

    @property
    def clock_locked(self) -> bool:
        """Bit 0: the receivers are locked to the shared clock."""
        return bool(self.flags & _BOARDSTATUSFLAG_CLOCK_LOCKED)

    @property
    def rx_overflow(self) -> bool:
        """Bit 1: the board dropped receptions since the last status."""
        return bool(self.flags & _BOARDSTATUSFLAG_RX_OVERFLOW)

    @property
    def first_after_boot(self) -> bool:
        """Bit 2: the first status after the board booted."""
        return bool(self.flags & _BOARDSTATUSFLAG_FIRST_AFTER_BOOT)

    @property
    def calibration_mode(self) -> bool:
        """Bit 3: the board is in calibration mode."""
        return bool(self.flags & _BOARDSTATUSFLAG_CALIBRATION_MODE)


@dataclass(frozen=True, slots=True, kw_only=True)
class BoardInfo:
    """A BOARD_INFO frame (at boot, every 10 s, and as the answer to BEACON_CONFIG)."""

    host_time_ns: int
    protocol_version: int
    receiver_count: int
    firmware: tuple[int, int, int]
    own_id: int

    def __post_init__(self) -> None:
        if not 0 <= self.protocol_version <= 0xFF:
            raise ValueError(f"protocol_version must be a u8, got {self.protocol_version}")
        if not 0 <= self.receiver_count <= 0xFF:
            raise ValueError(f"receiver_count must be a u8, got {self.receiver_count}")
        if not all(0 <= v <= 0xFF for v in self.firmware):
            raise ValueError(f"firmware must be 3 u8 (major, minor, patch), got {self.firmware}")
        if not 0 <= self.own_id <= 0xFFFF:
            raise ValueError(f"own_id must be a u16, got {self.own_id}")

    @property
    def firmware_version(self) -> str:
        """``"major.minor.patch"``."""
        return ".".join(str(v) for v in self.firmware)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Solutions:
    """Solver output for N packets (row i answers row i of the input).

    Positions and covariances are in body FRD, metres. ``direction`` is a unit vector, always
    finite where ``ok``. ``range_m`` is clamped to the solver's maximum; trust it only where
    ``range_valid``. ``residual_s`` is the RMS TDoA residual at the solution.
    """

    position_m: Float64Array  # (N, 3)
    covariance_m2: Float64Array  # (N, 3, 3)
    direction: Float64Array  # (N, 3)
    range_m: Float64Array  # (N,)
    range_std_m: Float64Array  # (N,)
    angle_std_rad: Float64Array  # (N,)
    range_valid: BoolArray  # (N,)
    ok: BoolArray  # (N,)
    residual_s: Float64Array  # (N,)
    receivers_used: IntArray  # (N,)
    inverse_range_per_m: Float64Array = dataclasses.field(default_factory=lambda: _no_rows())
    """(N,) the inverse range ρ = 1/r the packet's wavefront curvature says, *not* bounded
    (may be ≤ 0 far away: a plane wave), NaN where the method gives none (not given: NaN)."""
    inverse_range_std_per_m: Float64Array = dataclasses.field(default_factory=lambda: _no_rows())
    """(N,) its std (1/m); NaN where none."""

    def __post_init__(self) -> None:
        n = self.ok.shape[0] if np.ndim(self.ok) == 1 else 0
        for name in ("inverse_range_per_m", "inverse_range_std_per_m"):
            if n and getattr(self, name).shape == (0,):  # not given: NaN rows
                object.__setattr__(self, name, np.full(n, np.nan))

    def __len__(self) -> int:
        return int(self.ok.shape[0])


def _no_rows() -> Float64Array:
    out: Float64Array = np.empty(0)
    return out


def concat_solutions(parts: Sequence[Solutions]) -> Solutions:
    """Stack several ``Solutions`` row-wise (chunks of one batch, or several steps)."""
    if len(parts) == 1:
        return parts[0]
    return Solutions(
        **{
            f.name: np.concatenate([getattr(p, f.name) for p in parts])
            for f in dataclasses.fields(Solutions)
        }
    )


def take_rows(sol: Solutions, start: int, stop: int) -> Solutions:
    """Rows ``start:stop`` of ``sol`` (views)."""
    return Solutions(
        **{f.name: getattr(sol, f.name)[start:stop] for f in dataclasses.fields(Solutions)}
    )


@dataclass(frozen=True, slots=True, kw_only=True)
class AttitudeSample:
    """Our attitude at host time ``host_time_ns``: body FRD -> local NED, ``(w, x, y, z)``.

    ``landed``: the autopilot's landed state when the sample was decoded (EXTENDED_SYS_STATE's
    ``landed_state``, else its HEARTBEAT; ``autopilot_inbound``), ``None`` when unknown. It rides
    on the attitude, the one stream every autopilot sends, so the link, replay and the pipeline
    carry it without a sample type of its own (the tracker and our beacon read it)."""

    host_time_ns: int
    q_body_to_ned: tuple[float, float, float, float]
    landed: bool | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class OwnPositionSample:
    """Our position and velocity in the autopilot's local NED frame (LOCAL_POSITION_NED)."""

    host_time_ns: int
    position_ned_m: tuple[float, float, float]
    velocity_ned_m_s: tuple[float, float, float]


@dataclass(frozen=True, slots=True, kw_only=True)
class AltitudeSample:
    """Our altitude (ALTITUDE.altitude_amsl or altitude_local), metres, positive up.

    ``amsl_m``, ``local_m`` and ``relative_m`` are ALTITUDE's three references where the link
    has them (NaN otherwise): the pipeline picks ``[beacon].altitude_reference`` among them, for
    the tracker and for our own payload alike, so both sides of an altitude difference use the
    swarm's common reference.
    """

    host_time_ns: int
    altitude_m: float
    amsl_m: float = math.nan
    local_m: float = math.nan
    relative_m: float = math.nan

    def reference_m(self, reference: str) -> float:
        """The altitude in ``reference`` ("amsl", "local", "relative"); ``altitude_m`` when the
        link did not report that one (a sample built before the references existed)."""
        v = {"amsl": self.amsl_m, "local": self.local_m, "relative": self.relative_m}.get(
            reference, math.nan
        )
        if math.isnan(v) and all(
            math.isnan(a) for a in (self.amsl_m, self.local_m, self.relative_m)
        ):
            return self.altitude_m
        return v


class NeighbourStateFlag(IntFlag):
    """``flags`` of the neighbour-state payload, format 1 (protocol 2)."""

    ALTITUDE_VALID = 0x01
    VELOCITY_VALID = 0x02
    HEADING_VALID = 0x04
    LANDED = 0x08


# The bits as plain ints for the properties above and below: ``int & IntFlag`` goes through
# Flag.__rand__ and builds an enum member (~1.5 us; the tracker asks these per packet).
_BOARDSTATUSFLAG_CLOCK_LOCKED: Final = int(BoardStatusFlag.CLOCK_LOCKED)
_BOARDSTATUSFLAG_RX_OVERFLOW: Final = int(BoardStatusFlag.RX_OVERFLOW)
_BOARDSTATUSFLAG_FIRST_AFTER_BOOT: Final = int(BoardStatusFlag.FIRST_AFTER_BOOT)
_BOARDSTATUSFLAG_CALIBRATION_MODE: Final = int(BoardStatusFlag.CALIBRATION_MODE)
_NEIGHBOURSTATEFLAG_ALTITUDE_VALID: Final = int(NeighbourStateFlag.ALTITUDE_VALID)
_NEIGHBOURSTATEFLAG_VELOCITY_VALID: Final = int(NeighbourStateFlag.VELOCITY_VALID)
_NEIGHBOURSTATEFLAG_HEADING_VALID: Final = int(NeighbourStateFlag.HEADING_VALID)
_NEIGHBOURSTATEFLAG_LANDED: Final = int(NeighbourStateFlag.LANDED)


@dataclass(frozen=True, slots=True, kw_only=True)
class NeighbourState:
    """A drone's own state as its autopilot knows it: payload format 1 (16 bytes on the wire).

    What we put in our BEACON_PAYLOAD and read from a neighbour's ARRIVAL_PAYLOAD. Units are SI
    here (the wire has mm, cm/s, centidegrees; ``board.payload`` converts). ``altitude_m`` is
    positive up in the swarm's common reference; ``velocity_ned_m_s`` in the emitter's local NED;
    ``heading_rad`` clockwise from north in [0, 2π); ``age_ms`` the state's age when handed to
    the board (65535 = older). A field is meaningful only where its ``flags`` bit is set.
    """

    flags: int
    altitude_m: float
    velocity_ned_m_s: tuple[float, float, float]
    heading_rad: float
    age_ms: int

    def __post_init__(self) -> None:
        if not 0 <= self.flags <= 0xFF:
            raise ValueError(f"flags must be a u8, got {self.flags}")
        if not 0 <= self.age_ms <= 0xFFFF:
            raise ValueError(f"age_ms must be a u16, got {self.age_ms}")

    @property
    def altitude_valid(self) -> bool:
        """Bit 0: ``altitude_m`` holds a fresh altitude."""
        return bool(self.flags & _NEIGHBOURSTATEFLAG_ALTITUDE_VALID)

    @property
    def velocity_valid(self) -> bool:
        """Bit 1: ``velocity_ned_m_s`` holds a fresh velocity."""
        return bool(self.flags & _NEIGHBOURSTATEFLAG_VELOCITY_VALID)

    @property
    def heading_valid(self) -> bool:
        """Bit 2: ``heading_rad`` holds a fresh heading."""
        return bool(self.flags & _NEIGHBOURSTATEFLAG_HEADING_VALID)

    @property
    def landed(self) -> bool:
        """Bit 3: the emitter reports it is on the ground."""
        return bool(self.flags & _NEIGHBOURSTATEFLAG_LANDED)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class NeighbourStates:
    """The neighbour states of n packets as columns (``board.payload.decode_neighbour_states``):
    row i is packet i's :class:`NeighbourState` where ``present[i]``, else it carried none (or
    one that did not decode); the other columns hold 0 there. Same units as ``NeighbourState``.
    """

    present: BoolArray  # (n,)
    flags: IntArray  # (n,) u8
    altitude_m: Float64Array  # (n,)
    velocity_ned_m_s: Float64Array  # (n, 3)
    heading_rad: Float64Array  # (n,)
    age_ms: IntArray  # (n,) u16

    def __post_init__(self) -> None:
        n = self.present.shape[0]
        for name in ("flags", "altitude_m", "heading_rad", "age_ms"):
            if getattr(self, name).shape != (n,):
                raise ValueError(f"{name} must have shape ({n},), got {getattr(self, name).shape}")
        if self.velocity_ned_m_s.shape != (n, 3):
            raise ValueError(
                f"velocity_ned_m_s must have shape ({n}, 3), got {self.velocity_ned_m_s.shape}"
            )

    def __len__(self) -> int:
        return int(self.present.shape[0])

    @staticmethod
    def empty(n: int) -> NeighbourStates:
        """``n`` packets without a state: every column zero, to be filled in place."""
        return NeighbourStates(
            present=np.zeros(n, dtype=np.bool_), flags=np.zeros(n, dtype=np.int64),
            altitude_m=np.zeros(n), velocity_ned_m_s=np.zeros((n, 3)), heading_rad=np.zeros(n),
            age_ms=np.zeros(n, dtype=np.int64),
        )  # fmt: skip

    @staticmethod
    def from_rows(states: Sequence[NeighbourState | None]) -> NeighbourStates:
        """The columns of ``states`` (``None``: a packet without one)."""
        out = NeighbourStates.empty(len(states))
        for i, st in enumerate(states):
            if st is None:
                continue
            out.present[i] = True
            out.flags[i] = st.flags
            out.altitude_m[i] = st.altitude_m
            out.velocity_ned_m_s[i] = st.velocity_ned_m_s
            out.heading_rad[i] = st.heading_rad
            out.age_ms[i] = st.age_ms
        return out

    def row(self, i: int) -> NeighbourState | None:
        """Packet ``i``'s state, ``None`` where it carried none."""
        if not self.present[i]:
            return None
        vn, ve, vd = self.velocity_ned_m_s[i].tolist()
        return NeighbourState(
            flags=int(self.flags[i]),
            altitude_m=float(self.altitude_m[i]),
            velocity_ned_m_s=(vn, ve, vd),
            heading_rad=float(self.heading_rad[i]),
            age_ms=int(self.age_ms[i]),
        )


class RangeSource(IntFlag):
    """What made a track's range known (``Track.range_sources``); 0 = only the prior."""

    SOLVER = 0x01
    """valid single-packet ranges (near field)"""
    CURVATURE = 0x02
    """the wavefront's curvature accumulated over packets (a lower bound far away)"""
    PARALLAX = 0x04
    """our own motion across the line of sight"""
    ALTITUDE = 0x08
    """the altitude difference (a neighbour's payload or the static table)"""
    VELOCITY = 0x10
    """the neighbour's reported velocity with the bearing rate"""


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Track:
    """The fused estimate of one neighbour at ``host_time_ns``.

    The tracker keeps its state in local NED; ``position_body_m`` and ``covariance_body_m2`` are
    rotated back to body FRD with our attitude at ``host_time_ns``. ``range_valid`` says the
    fused range is observable (its std well below the range).
    """

    emitter_id: int
    host_time_ns: int
    position_body_m: Float64Array  # (3,) FRD
    covariance_body_m2: Float64Array  # (3, 3) FRD
    position_ned_m: Float64Array  # (3,) relative position, local NED
    covariance_ned_m2: Float64Array  # (3, 3)
    range_m: float
    range_std_m: float
    angle_std_rad: float
    range_valid: bool
    coasting: bool
    packets_fused: int
    receivers_used: int
    last_update_ns: int
    range_lower_m: float = 0.0
    """One-sided lower confidence bound of the range at ``[tracker].distance_probability``
    (0.99): the distance the obstacle outputs send. From the tracker, never below
    ``[tracker].range_prior_min_m`` (0.5 m) while only the packets' curvature bounds it (the
    prior's support), and tightening as packets show no curvature (docs/tracker.md,
    "Conservative distance"); 0 in a Track built without it."""
    range_sources: int = 0
    """:class:`RangeSource` bits: what the range (and its bound) rests on."""

    @property
    def direction_body(self) -> Float64Array:
        """Unit vector towards the neighbour in body FRD."""
        n = float(np.linalg.norm(self.position_body_m))
        out: Float64Array = self.position_body_m / n if n > 0 else np.array([1.0, 0.0, 0.0])
        return out
