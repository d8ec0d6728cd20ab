"""TOML configuration -> frozen dataclasses, validated.

Stage: shell helper (the only module that reads files for configuration; no environment reads).

Every section is a frozen dataclass whose defaults are the documented defaults of
``config/default.toml`` (a test keeps the two equal). The loader is generic: it walks the
dataclass fields, so adding a field with a default and a ``_f(..., ge=...)`` bound is all a new
key needs. Errors are ``ConfigError`` naming the file, the key, the value and the expectation;
unknown keys are errors, since a typo must not be silently ignored.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final, Literal, get_args, get_origin

from uwb_companion.errors import ConfigError
from uwb_companion.solver import FlightMethod

__all__ = [
    "BoardConfig",
    "CanConfig",
    "Config",
    "DaemonConfig",
    "LoggingConfig",
    "MavlinkConfig",
    "ObstacleDistance3dConfig",
    "ObstacleDistanceConfig",
    "ReceiversConfig",
    "RecordingConfig",
    "SimConfig",
    "SolverConfig",
    "StatustextConfig",
    "TrackerConfig",
    "UwbNeighbourConfig",
    "config_to_dict",
    "load_config",
    "notify_socket_path",
    "parse_config",
    "watchdog_usec",
]


def _f(
    default: Any,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    lt: float | None = None,
) -> Any:
    """A field with a default and numeric bounds the loader checks."""
    meta = {k: v for k, v in (("ge", ge), ("gt", gt), ("le", le), ("lt", lt)) if v is not None}
    return field(default=default, metadata=meta)


@dataclass(frozen=True, slots=True, kw_only=True)
class CanConfig:
    """``[can]``: the bus to the UWB hub board, built explicitly (never ~/.canrc or env)."""

    interface: Literal["socketcan", "virtual", "slcan"] = "socketcan"
    channel: str = "can0"
    fd: bool = True
    bitrate: int = _f(1_000_000, gt=0)
    data_bitrate: int = _f(5_000_000, gt=0)
    base_id: int = _f(0x300, ge=0, le=0x7FF - 0x21)
    rx_queue_frames: int = _f(8192, ge=16)
    reopen_backoff_s: float = _f(0.25, ge=0.01, le=60)
    reopen_backoff_max_s: float = _f(5.0, ge=0.01, le=600)
    slcan_baudrate: int = _f(3_000_000, gt=0)
    slcan_sleep_after_open_s: float = _f(0.0, ge=0, le=10)


@dataclass(frozen=True, slots=True, kw_only=True)
class BoardConfig:
    """``[board]``: protocol behaviour and the BEACON_CONFIG sent at start."""

    send_beacon_config: bool = False
    beacon_interval_ms: int = _f(100, ge=0, le=0xFFFF)
    own_id: int = _f(0, ge=0, le=0xFFFF)
    tx_power: int = _f(0, ge=0, le=33)
    head_timeout_ms: float = _f(100.0, ge=1, le=60_000)
    protocol_versions: tuple[int, ...] = (1, 2)
    """BOARD_INFO protocol versions accepted: 1 (timestamps only), 2 (1 + payloads)."""
    payload_wait_ms: float = _f(2.0, gt=0, le=100)
    lost_after_s: float = _f(3.0, ge=0.1, le=3600)

    def __post_init__(self) -> None:
        if not self.protocol_versions or not set(self.protocol_versions) <= {1, 2}:
            raise ValueError(
                "protocol_versions must list versions this uwb-companion speaks (1, 2), got "
                f"{list(self.protocol_versions)}"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class ReceiversConfig:
    """``[receivers]``: where our receivers sit (body FRD) and their delays."""

    layout: Literal["thomson"] = "thomson"
    count: int = _f(5, ge=4, le=8)
    radius_m: float = _f(0.25, ge=0.01, le=10)  # a drone's array: centimetres to metres
    positions_m: tuple[tuple[float, float, float], ...] = ()
    offsets_ticks: tuple[float, ...] = ()
    sigma_ticks: float = _f(10.0, ge=0.01, le=10_000)
    allow_coplanar: bool = False

    def __post_init__(self) -> None:
        n = len(self.positions_m) if self.positions_m else self.count
        if self.positions_m and not 4 <= n <= 8:
            raise ValueError(f"positions_m must list 4 to 8 receivers, got {n}")
        if self.positions_m and self.count != n:
            # positions_m places the receivers: their number is the count
            object.__setattr__(self, "count", n)
        if not self.positions_m and self.count not in (4, 5, 6, 8):
            raise ValueError(f"a thomson layout has 4, 5, 6 or 8 receivers, got count {n}")
        if self.offsets_ticks and len(self.offsets_ticks) != n:
            raise ValueError(
                f"offsets_ticks must have {n} entries (one per receiver), "
                f"got {len(self.offsets_ticks)}: {list(self.offsets_ticks)}"
            )
        if self.positions_m:
            _check_layout(self.positions_m, allow_coplanar=self.allow_coplanar)


_LAYOUT_MIN_SPACING_M = 0.01
_LAYOUT_MIN_EXTENT_RATIO = 0.05


def _check_layout(
    positions_m: tuple[tuple[float, float, float], ...], *, allow_coplanar: bool = False
) -> None:
    """Receivers that can give a direction: no two within 1 cm, and a layout spread in all
    three axes. TDoA resolves the direction from the baselines between receivers: collinear
    receivers leave a cone, coplanar ones a mirror ambiguity (above/below their plane). The
    check is the conditioning of the layout: the RMS extent along its thinnest principal axis
    must be at least 5 % of that along its widest. A flat array (receivers on a drone's arms)
    is accepted with ``allow_coplanar``: every direction then has a mirror image through the
    array's plane, and which of the two a packet gives is not known (docs/solver.md)."""
    import numpy as np

    pos = np.array(positions_m, dtype=np.float64)
    if not np.isfinite(pos).all():
        raise ValueError(f"positions_m must be finite, got {[list(p) for p in positions_m]}")
    gaps = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=2)
    gaps[np.diag_indices(len(pos))] = np.inf
    i, j = np.unravel_index(int(np.argmin(gaps)), gaps.shape)
    if gaps[i, j] < _LAYOUT_MIN_SPACING_M:
        raise ValueError(
            f"positions_m: receivers {i} and {j} are {gaps[i, j]:.4f} m apart (coincident); "
            f"expected at least {_LAYOUT_MIN_SPACING_M} m between any two"
        )
    extent = np.linalg.svd(pos - pos.mean(axis=0), compute_uv=False) / np.sqrt(len(pos))
    ratio = float(extent[-1] / extent[0])
    if ratio < _LAYOUT_MIN_EXTENT_RATIO:
        shape = "collinear" if extent[1] / extent[0] < _LAYOUT_MIN_EXTENT_RATIO else "coplanar"
        if shape == "coplanar" and allow_coplanar:
            return
        raise ValueError(
            f"positions_m: the receivers are {shape} (RMS extent {extent[0]:.3f}, "
            f"{extent[1]:.3f}, {extent[2]:.4f} m along the layout's principal axes; thinnest/"
            f"widest = {ratio:.3f}, expected >= {_LAYOUT_MIN_EXTENT_RATIO}): TDoA cannot "
            "resolve a direction from them; place at least one receiver off their "
            + (
                "line"
                if shape == "collinear"
                else "plane (or set allow_coplanar = true and accept that a neighbour's "
                "elevation sign is ambiguous: above and below the plane look the same)"
            )
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class SolverConfig:
    """``[solver]``: :func:`uwb_companion.solver.solve` options (see docs/solver.md)."""

    method: FlightMethod = "default"  # uwb_companion.solver.METHODS (its flight methods)
    max_range_m: float = _f(50.0, gt=0, le=10_000)
    max_batch: int = _f(512, ge=1)
    range_valid_max_rel_std: float = _f(0.3, gt=0, le=1)
    reject_outliers: bool = True


@dataclass(frozen=True, slots=True, kw_only=True)
class TrackerConfig:
    """``[tracker]``: per-neighbour fusion."""

    enabled: bool = True
    gate_probability: float = _f(0.999, gt=0, lt=1)
    coast_after_s: float = _f(0.5, gt=0)
    timeout_s: float = _f(3.0, gt=0)
    accel_noise_m_s2: float = _f(0.3, gt=0)
    initial_speed_std_m_s: float = _f(0.5, gt=0)
    range_prior_min_m: float = _f(0.5, gt=0)
    range_prior_max_m: float = _f(50.0, gt=0)
    range_components: int = _f(8, ge=1, le=32)
    direction_noise: Literal["isotropic", "full"] = "isotropic"
    angle_noise_floor_rad: float = _f(0.002, ge=0)
    range_valid_fraction: float = _f(0.25, gt=0, le=1)
    reinit_after_gated: int = _f(5, ge=1)
    history_s: float = _f(2.0, gt=0)
    use_own_motion: bool = True
    use_altitude: bool = False
    altitude_std_m: float = _f(0.3, gt=0)
    altitude_noise_m: float = _f(0.1, gt=0)
    altitude_correlation_s: float = _f(10.0, gt=0)
    neighbour_altitude_m: dict[str, float] = field(default_factory=dict)
    distance_probability: float = _f(0.99, gt=0.5, lt=1)
    use_curvature: bool = True
    use_payloads: bool = True
    payload_max_age_ms: int = _f(500, ge=0, le=65535)
    payload_altitude_std_m: float = _f(0.5, gt=0)
    payload_altitude_noise_m: float = _f(0.1, gt=0)
    payload_velocity_noise_m_s: float = _f(0.15, gt=0)
    payload_heading_misalignment_deg: float = _f(5.0, ge=0, le=90)
    own_position_jump_m: float = _f(1.0, gt=0)
    range_rate_std_m_s: float = _f(1.0, gt=0)
    landed_range_rate_std_m_s: float = _f(0.1, gt=0)

    def __post_init__(self) -> None:
        if self.landed_range_rate_std_m_s > self.range_rate_std_m_s:
            raise ValueError(
                f"landed_range_rate_std_m_s ({self.landed_range_rate_std_m_s}) must be <= "
                f"range_rate_std_m_s ({self.range_rate_std_m_s}): on the ground the range "
                "changes no faster than in flight"
            )
        if self.range_prior_max_m <= self.range_prior_min_m:
            raise ValueError(
                f"range_prior_max_m ({self.range_prior_max_m}) must be > range_prior_min_m "
                f"({self.range_prior_min_m})"
            )
        if self.timeout_s < self.coast_after_s:
            raise ValueError(
                f"timeout_s ({self.timeout_s}) must be >= coast_after_s ({self.coast_after_s})"
            )
        for key, alt in self.neighbour_altitude_m.items():
            if not key.isdigit() or not 0 <= int(key) <= 0xFFFF:
                raise ValueError(
                    f"neighbour_altitude_m keys must be emitter ids 0-65535 written as strings "
                    f'(e.g. "12" = 3.0), got {key!r}'
                )
            if not math.isfinite(alt):
                raise ValueError(f"neighbour_altitude_m[{key!r}] must be finite, got {alt}")


def _check_obstacle_range(min_distance_m: float, max_distance_m: float) -> None:
    # A bound below the minimum is sent as min + 1 cm (outputs.messages.MIN_DISTANCE_MARGIN_M).
    if min_distance_m + 0.01 >= max_distance_m:
        raise ValueError(
            f"max_distance_m ({max_distance_m}) must exceed min_distance_m ({min_distance_m}) "
            "by more than 0.01 (a distance below the minimum is sent as min + 1 cm)"
        )


@dataclass(frozen=True, slots=True, kw_only=True)
class ObstacleDistance3dConfig:
    """``[mavlink.obstacle_distance_3d]``: ArduPilot proximity (PRX1_TYPE=2)."""

    enabled: bool = True
    rate_hz: float = _f(20.0, ge=0.1, le=200)
    min_distance_m: float = _f(0.2, ge=0)
    max_distance_m: float = _f(50.0, gt=0)

    def __post_init__(self) -> None:
        _check_obstacle_range(self.min_distance_m, self.max_distance_m)


@dataclass(frozen=True, slots=True, kw_only=True)
class ObstacleDistanceConfig:
    """``[mavlink.obstacle_distance]``: 72 × 5° bins (PX4 collision prevention, ArduPilot)."""

    enabled: bool = False
    rate_hz: float = _f(10.0, ge=0.1, le=200)
    safety_radius_m: float = _f(0.5, ge=0)
    angle_k_sigma: float = _f(2.58, ge=0)
    min_distance_m: float = _f(0.2, ge=0)
    max_distance_m: float = _f(50.0, gt=0, le=655.0)
    max_elevation_deg: float = _f(60.0, ge=0, le=90)

    def __post_init__(self) -> None:
        _check_obstacle_range(self.min_distance_m, self.max_distance_m)


@dataclass(frozen=True, slots=True, kw_only=True)
class UwbNeighbourConfig:
    """``[mavlink.uwb_neighbour]``: our dialect's full estimate, for logs and ground tools.

    ``url``: an extra link for it (e.g. mavlink-router's UDP port); empty = the main link.
    """

    enabled: bool = True
    rate_hz: float = _f(10.0, ge=0.1, le=200)
    url: str = ""


@dataclass(frozen=True, slots=True, kw_only=True)
class StatustextConfig:
    """``[mavlink.statustext]``: important faults to the autopilot, rate-limited."""

    enabled: bool = True
    min_interval_s: float = _f(5.0, ge=0, le=3600)


@dataclass(frozen=True, slots=True, kw_only=True)
class MavlinkConfig:
    """``[mavlink]``: the autopilot link."""

    url: str = "/dev/ttyAMA0:921600"
    system_id: int = _f(0, ge=0, le=254)
    component_id: int = _f(191, ge=1, le=254)
    signing_key_file: str = ""
    allow_unsigned: tuple[str, ...] = ("HEARTBEAT", "RADIO_STATUS")
    signing_streams_max: int = _f(64, ge=1, le=65_536)
    allow_obstacle_distance_with_ardupilot: bool = False
    link_budget_bytes_s: float = _f(46_080.0, ge=10, le=1e7)
    heartbeat_timeout_s: float = _f(1.5, ge=0.1, le=60)
    attitude_rate_hz: float = _f(50.0, ge=0.1, le=200)
    position_rate_hz: float = _f(10.0, ge=0, le=100)
    reconnect_backoff_s: float = _f(1.0, ge=0.01, le=60)
    reconnect_backoff_max_s: float = _f(10.0, ge=0.01, le=600)
    max_age_s: float = _f(0.5, ge=0.01, le=60)
    timesync_interval_s: float = _f(1.0, ge=0.1, le=3600)
    obstacle_distance_3d: ObstacleDistance3dConfig = field(default_factory=ObstacleDistance3dConfig)
    obstacle_distance: ObstacleDistanceConfig = field(default_factory=ObstacleDistanceConfig)
    uwb_neighbour: UwbNeighbourConfig = field(default_factory=UwbNeighbourConfig)
    statustext: StatustextConfig = field(default_factory=StatustextConfig)

    def __post_init__(self) -> None:
        if 0 < self.position_rate_hz < 0.1:
            raise ValueError(
                f"position_rate_hz must be 0 (do not ask) or >= 0.1, got {self.position_rate_hz}"
            )
        if self.reconnect_backoff_max_s < self.reconnect_backoff_s:
            raise ValueError(
                f"reconnect_backoff_max_s ({self.reconnect_backoff_max_s}) must be >= "
                f"reconnect_backoff_s ({self.reconnect_backoff_s})"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class RecordingConfig:
    """``[recording]``: MCAP of every stage."""

    enabled: bool = True
    dir: str = "logs"
    max_file_mb: float = _f(256.0, ge=0.01, le=1e6)
    max_file_s: float = _f(900.0, ge=0.1, le=7 * 86_400)
    keep_gb: float = _f(4.0, ge=0.001, le=1e6)
    chunk_kib: int = _f(64, ge=4, le=256)
    flush_interval_s: float = _f(0.5, ge=0.01, le=1.0)
    queue_messages: int = _f(200_000, ge=100)
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    fsync: bool = True


@dataclass(frozen=True, slots=True, kw_only=True)
class LoggingConfig:
    """``[logging]``: stderr always (journald); ``file`` adds a rotating log file."""

    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    file: str = ""
    file_max_mb: float = _f(10.0, ge=0.01, le=1e5)
    file_backups: int = _f(3, ge=0, le=1000)


@dataclass(frozen=True, slots=True, kw_only=True)
class SimConfig:
    """``[sim]``: the board/swarm simulator (``simulate`` and ``demo``)."""

    seed: int = _f(1, ge=0)
    neighbours: int = _f(5, ge=0, le=1000)
    motion: Literal["static", "hover", "circle", "random-walk", "approach", "mixed"] = "mixed"
    rate_hz: float = _f(10.0, gt=0)
    distance_min_m: float = _f(1.0, gt=0)
    distance_max_m: float = _f(10.0, gt=0)
    noise: Literal["none", "uniform", "gaussian", "dw1000-measured"] = "dw1000-measured"
    noise_ticks: float = _f(5.0, ge=0)
    nlos_fraction: float = _f(0.0, ge=0, le=1)
    packet_loss: float = _f(0.0, ge=0, le=1)
    miss_probability: float = _f(0.0, ge=0, le=1)
    collisions: bool = False
    own_motion: Literal["static", "hover", "yaw-sweep", "circle"] = "hover"
    fd: bool = True
    elevation_max_deg: float = _f(45.0, ge=0, le=90)
    hover_radius_m: float = _f(0.05, ge=0)
    circle_radius_m: float = _f(2.0, ge=0)
    circle_period_s: float = _f(20.0, gt=0)
    walk_speed_m_s: float = _f(0.5, ge=0)
    approach_speed_m_s: float = _f(2.0, gt=0)
    """``approach``: the speed at which a neighbour flies straight at our start position"""
    approach_start_s: float = _f(2.0, ge=0)
    """``approach``: when it sets off (static before)"""
    approach_stop_m: float = _f(1.0, gt=0)
    """``approach``: where it stops, from our start position"""
    rate_jitter: float = _f(0.1, ge=0, lt=1)
    rate_spread: float = _f(0.0, ge=0, lt=1)
    first_emitter_id: int = _f(1, ge=0, le=0xFFFF)
    frame_time_us: float = _f(137.4, gt=0)
    offsets_ticks: tuple[float, ...] = ()
    offset_spread_ticks: float = _f(0.0, ge=0)
    orientation_bias_ticks: float = _f(0.0, ge=0)
    own_hover_radius_m: float = _f(0.05, ge=0)
    own_circle_radius_m: float = _f(3.0, ge=0)
    own_circle_period_s: float = _f(30.0, gt=0)
    yaw_sweep_period_s: float = _f(20.0, gt=0)
    yaw_sweep_pitch_deg: float = _f(10.0, ge=0, le=45)
    clock_start_ticks: int = _f(-1, ge=-1, le=(1 << 40) - 1)
    temperature_c: int = _f(35, ge=-128, le=127)
    protocol: int = _f(2, ge=1, le=2)
    altitude_base_m: float = _f(100.0, ge=-1000, le=10000)
    payload_altitude_offset_std_m: float = _f(0.5, ge=0, le=100)
    payload_altitude_drift_std_m_s: float = _f(0.005, ge=0, le=10)
    payload_velocity_noise_m_s: float = _f(0.1, ge=0, le=100)
    payload_heading_misalignment_deg: float = _f(3.0, ge=0, le=180)
    payload_stale_fraction: float = _f(0.05, ge=0, le=1)
    payload_missing_fraction: float = _f(0.05, ge=0, le=1)
    payload_absent_neighbours: int = _f(1, ge=0, le=1000)
    landed: bool = False

    def __post_init__(self) -> None:
        if self.landed and (self.motion != "static" or self.own_motion != "static"):
            raise ValueError(
                f'landed = true needs motion = "static" and own_motion = "static" (a swarm on '
                f"the ground), got motion {self.motion!r}, own_motion {self.own_motion!r}"
            )
        if self.distance_min_m > self.distance_max_m:
            raise ValueError(
                f"distance_min_m ({self.distance_min_m}) must be <= distance_max_m "
                f"({self.distance_max_m})"
            )
        if self.neighbours and self.first_emitter_id + self.neighbours - 1 > 0xFFFF:
            raise ValueError(
                f"first_emitter_id {self.first_emitter_id} + {self.neighbours} neighbours "
                "exceeds the u16 address space"
            )


@dataclass(frozen=True, slots=True, kw_only=True)
class BeaconConfig:
    """``[beacon]``: our own state in every beacon (BEACON_PAYLOAD, protocol 2)."""

    enabled: bool = True
    altitude_reference: Literal["amsl", "local", "relative"] = "amsl"
    interval_ms: int = _f(100, ge=10, le=900)
    stale_after_s: float = _f(0.5, gt=0, le=5)


@dataclass(frozen=True, slots=True, kw_only=True)
class DaemonConfig:
    """``[daemon]``: lifecycle."""

    # the stop timeout follows: on stop the daemon asks systemd for grace + 5 s
    # (EXTEND_TIMEOUT_USEC), whatever the unit's TimeoutStopSec
    shutdown_grace_s: float = _f(4.0, ge=0.1, le=30)
    # /diagnostics and STATUS=; the watchdog has its own timer (half of $WATCHDOG_USEC)
    stats_interval_s: float = _f(1.0, ge=0.05, le=60)
    watchdog: bool = True


@dataclass(frozen=True, slots=True, kw_only=True)
class Config:
    """The whole configuration. ``source`` names the file it came from, for messages."""

    can: CanConfig = field(default_factory=CanConfig)
    board: BoardConfig = field(default_factory=BoardConfig)
    receivers: ReceiversConfig = field(default_factory=ReceiversConfig)
    solver: SolverConfig = field(default_factory=SolverConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    mavlink: MavlinkConfig = field(default_factory=MavlinkConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    logging: LoggingConfig = field(default_factory=LoggingConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    beacon: BeaconConfig = field(default_factory=BeaconConfig)
    daemon: DaemonConfig = field(default_factory=DaemonConfig)
    source: str = field(default="<defaults>", metadata={"internal": True})


# ---------------------------------------------------------------------------------------------


def _describe(tp: Any) -> str:
    origin = get_origin(tp)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    if origin is tuple:
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"an array of {_describe(args[0])}"
        return f"an array of {len(args)} values"
    if dataclasses.is_dataclass(tp):
        return "a table"
    if origin is dict:
        return f"a table of {_describe(get_args(tp)[1])}"
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}.get(
        tp, str(tp)
    )


def _convert(value: Any, tp: Any, where: str, source: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and convert it (lists -> tuples)."""
    origin = get_origin(tp)

    def bad() -> ConfigError:
        return ConfigError(f"{source}: {where} must be {_describe(tp)}, got {value!r}")

    if origin is Literal:
        if value not in get_args(tp):
            raise bad()
        return value
    if origin in (typing.Union, types.UnionType):
        for arm in get_args(tp):
            if arm is type(None) and value is None:
                return None
        for arm in get_args(tp):
            if arm is type(None):
                continue
            try:
                return _convert(value, arm, where, source)
            except ConfigError:
                continue
        raise bad()
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise bad()
        args = get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(v, args[0], f"{where}[{i}]", source) for i, v in enumerate(value))
        if len(value) != len(args):
            raise bad()
        return tuple(
            _convert(v, a, f"{where}[{i}]", source)
            for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise bad()
        return _build(tp, value, where, source)  # type: ignore[arg-type]
    if origin is dict:
        if not isinstance(value, dict):
            raise bad()
        key_tp, value_tp = get_args(tp)
        if key_tp is not str:
            raise bad()
        return {str(k): _convert(v, value_tp, f"{where}.{k}", source) for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise bad()
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad()
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise bad()
        if not math.isfinite(value):
            raise ConfigError(f"{source}: {where} must be a finite number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise bad()
        return value
    raise bad()


def _within(bound: str, value: float, limit: float) -> bool:
    if bound == "ge":
        return value >= limit
    if bound == "gt":
        return value > limit
    if bound == "le":
        return value <= limit
    return value < limit


_REMOVED_KEYS: Final[Mapping[str, str]] = types.MappingProxyType(
    {
        "mavlink.obstacle_distance_3d.k_sigma": (
            "was removed: the distance sent is now the track's lower confidence bound of its "
            "range at [tracker].distance_probability (docs/mavlink.md); delete the key"
        ),
        "mavlink.obstacle_distance.k_sigma": (
            "was removed: the bin distance is now the track's lower confidence bound of its "
            "range at [tracker].distance_probability; the angular widening it also set is "
            "[mavlink.obstacle_distance].angle_k_sigma (docs/mavlink.md)"
        ),
    }
)
"""Keys of older versions: a config that still has one gets this message, not "unknown"."""


_FLOAT_MAX = 1e9
_FLOAT_MIN_POSITIVE = 1e-9


def _check_magnitude(value: float, bounds: Any, where: str, source: str, given: Any) -> None:
    """Every number key without bounds of its own: within +-1e9, and a key that must be
    > 0 at least 1e-9 (beyond these no setting means anything, and periods or sizes derived
    from it overflow)."""
    if "le" not in bounds and "lt" not in bounds and abs(value) > _FLOAT_MAX:
        raise ConfigError(
            f"{source}: {where} must be within +-{_FLOAT_MAX:g}, got {given!r} "
            "(no sensible setting is this large)"
        )
    if bounds.get("gt") == 0 and "ge" not in bounds and value < _FLOAT_MIN_POSITIVE:
        raise ConfigError(
            f"{source}: {where} must be >= {_FLOAT_MIN_POSITIVE:g}, got {given!r} "
            "(a positive value this small means nothing and overflows what derives from it)"
        )


def _build(cls: type[Any], table: dict[str, Any], prefix: str, source: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    for key in table:
        removed = _REMOVED_KEYS.get(f"{prefix}.{key}" if prefix else key)
        if removed is not None and key not in fields:
            raise ConfigError(f"{source}: [{prefix}].{key} {removed}")
        if key not in fields:
            known = ", ".join(sorted(fields))
            what = f"key [{prefix}].{key}" if prefix else f"table [{key}]"
            raise ConfigError(f"{source}: unknown {what}; expected one of: {known}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in table:
            continue
        where = f"[{prefix}].{name}" if prefix else f"[{name}]"
        tp = hints[name]
        if dataclasses.is_dataclass(tp) and isinstance(table[name], dict):
            kwargs[name] = _build(tp, table[name], f"{prefix}.{name}" if prefix else name, source)  # type: ignore[arg-type]
            continue
        value = _convert(table[name], tp, where, source)
        for bound, word in (("ge", ">="), ("gt", ">"), ("le", "<="), ("lt", "<")):
            b = f.metadata.get(bound)
            if b is not None and not _within(bound, value, b):
                raise ConfigError(f"{source}: {where} must be {word} {b}, got {table[name]!r}")
        if tp is float:
            _check_magnitude(value, f.metadata, where, source, table[name])
        kwargs[name] = value
    try:
        return cls(**kwargs)
    except ValueError as exc:
        raise ConfigError(f"{source}: [{prefix}]: {exc}") from exc


_RENAMED_KEYS: dict[tuple[str, str], tuple[str, Any]] = {
    # [board].expected_protocol_version = N (before protocol 2) means "accept N only"
    ("board", "expected_protocol_version"): ("protocol_versions", lambda v: [v]),
}
"""Keys of earlier versions (configs, and the configs recordings carry) -> today's key."""


def _migrate(table: dict[str, Any]) -> dict[str, Any]:
    """``table`` with the renamed keys of earlier versions under today's names."""
    out = dict(table)
    for (section, old), (new, convert) in _RENAMED_KEYS.items():
        sec = out.get(section)
        if isinstance(sec, dict) and old in sec:
            sec = dict(sec)
            value = sec.pop(old)
            sec.setdefault(new, convert(value))
            out[section] = sec
    return out


def removed_keys_in(table: dict[str, Any], prefix: str = "") -> list[str]:
    """The dotted names of the keys of ``table`` that an earlier version had (``_REMOVED_KEYS``)."""
    out: list[str] = []
    for key, value in table.items():
        name = f"{prefix}.{key}" if prefix else key
        if name in _REMOVED_KEYS:
            out.append(name)
        elif isinstance(value, dict):
            out.extend(removed_keys_in(value, name))
    return out


def _without(table: dict[str, Any], names: Sequence[str], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in table.items():
        name = f"{prefix}.{key}" if prefix else key
        if name in names:
            continue
        out[key] = _without(value, names, name) if isinstance(value, dict) else value
    return out


def parse_config(
    table: dict[str, Any], source: str = "<memory>", *, recorded: bool = False
) -> Config:
    """Build a :class:`Config` from a parsed TOML table; missing keys take their defaults.

    ``recorded``: the config a recording carries, written by an earlier version: keys that
    version had and this one removed are dropped (``removed_keys_in`` names them) instead of
    being an error, so old recordings replay. A user's own config still gets the message.
    """
    if recorded:
        table = _without(table, removed_keys_in(table))
    cfg: Config = _build(Config, _migrate(table), "", source)
    return dataclasses.replace(cfg, source=source)


_CONFIG_MAX_BYTES = 1 << 20


def load_config(path: str | Path | None) -> Config:
    """Read ``path`` (TOML); ``None`` gives the embedded defaults."""
    if path is None:
        return Config()
    p = Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(_CONFIG_MAX_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read the config file: {exc.strerror}") from exc
    if len(raw) > _CONFIG_MAX_BYTES:
        raise ConfigError(
            f"{p}: larger than {_CONFIG_MAX_BYTES // (1 << 20)} MiB; expected a TOML config file"
        )
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{p}: not a UTF-8 text file (byte 0x{raw[exc.start]:02x} at offset {exc.start}); "
            "expected a TOML config file"
        ) from exc
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from exc
    return parse_config(table, str(p))


def config_to_dict(cfg: Any) -> dict[str, Any]:
    """The config as plain TOML/JSON-compatible data (tuples -> lists), for the recording."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        if f.metadata.get("internal"):
            continue
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = config_to_dict(v)
        elif isinstance(v, tuple):
            out[f.name] = [list(x) if isinstance(x, tuple) else x for x in v]
        elif isinstance(v, dict):
            out[f.name] = dict(v)
        else:
            out[f.name] = v
    return out


def notify_socket_path() -> str:
    """systemd's ``$NOTIFY_SOCKET`` ("" when not run by systemd with Type=notify).

    The one environment read of the package: it lives here, beside the other inputs.
    """
    import os

    return os.environ.get("NOTIFY_SOCKET", "")


def watchdog_usec() -> int:
    """systemd's ``$WATCHDOG_USEC`` (the unit's ``WatchdogSec=`` in µs) for this process; 0 when
    there is no watchdog, or when ``$WATCHDOG_PID`` names another process (sd_watchdog_enabled).
    """
    import os

    pid = os.environ.get("WATCHDOG_PID", "")
    if pid and pid != str(os.getpid()):
        return 0
    try:
        usec = int(os.environ.get("WATCHDOG_USEC", "0"))
    except ValueError:
        return 0
    return max(usec, 0)
