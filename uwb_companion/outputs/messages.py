"""Message builders: ``Track`` -> MAVLink messages of the generated dialect (pure).

Inputs are tracks in body FRD (metres) and times already in the autopilot's clock
(``time_boot_ms``/``time_usec``, the caller converts with TIMESYNC). Outputs are message objects
of :mod:`uwb_companion.outputs._dialect`, ready for ``msg.pack(mav)``.

What the autopilots do with them (read from their sources; see docs/mavlink.md):

- OBSTACLE_DISTANCE_3D (ArduPilot AP_Proximity_MAV, PRX1_TYPE=2): only MAV_FRAME_BODY_FRD is
  used; x, y, z and min/max in metres (float); a vector whose length is outside
  [min_distance, max_distance] or zero is dropped; messages sharing one time_boot_ms form one
  scan. The message has no uncertainty field, so we send the neighbour's direction at the
  conservative distance ``r - k·σ_r`` clipped to ``min_distance``.
- OBSTACLE_DISTANCE (PX4 collision prevention, also ArduPilot): 72 bins of 5°, distances and
  min/max in **centimetres** (uint16); bin ``j`` is centred on ``j·5°`` clockwise from the nose
  (angle_offset 0); ``max_distance + 1`` means "nothing in this bin" (PX4: out of range = free;
  ArduPilot: above max = face cleared); 65535 means "unknown" and is never sent.

Invariants: every distance sent lies in [min, max]; no NaN reaches the wire (a track with a
non-finite position is skipped).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Final

import numpy as np

from uwb_companion.config import ObstacleDistance3dConfig, ObstacleDistanceConfig
from uwb_companion.model import Track
from uwb_companion.outputs import _dialect as dialect

__all__ = [
    "DIALECT_VERSION",
    "FLAG_AUTOPILOT_TIME",
    "FLAG_COASTING",
    "FLAG_RANGE_VALID",
    "FLAG_TRACKED",
    "OBSTACLE_BINS",
    "OBSTACLE_BIN_DEG",
    "conservative_distance_m",
    "obstacle_distance",
    "obstacle_distance_3d",
    "obstacle_distance_3d_keepalive",
    "obstacle_distance_bins_cm",
    "threat_order",
    "track_is_finite",
    "uwb_neighbour",
]

DIALECT_VERSION: Final = int(dialect.UWB_COMPANION_DIALECT_VERSION_CURRENT)
"""Version of our dialect (``UWB_COMPANION_DIALECT_VERSION`` in uwb_companion.xml)."""

OBSTACLE_BINS: Final = 72
OBSTACLE_BIN_DEG: Final = 5.0

FLAG_RANGE_VALID: Final = int(dialect.UWB_NEIGHBOUR_FLAGS_RANGE_VALID)
FLAG_TRACKED: Final = int(dialect.UWB_NEIGHBOUR_FLAGS_TRACKED)
FLAG_COASTING: Final = int(dialect.UWB_NEIGHBOUR_FLAGS_COASTING)
FLAG_AUTOPILOT_TIME: Final = int(dialect.UWB_NEIGHBOUR_FLAGS_AUTOPILOT_TIME)

_U16_UNKNOWN: Final = 65535
# Float32 on the wire: keep a margin so the vector's length, recomputed in float32 by the
# autopilot, still lies inside [min, max].
_REL_MARGIN: Final = 1e-5


def _xyz(track: Track) -> tuple[float, float, float]:
    x, y, z = track.position_body_m.tolist()
    return (float(x), float(y), float(z))


def track_is_finite(track: Track) -> bool:
    """True when the position and range can be sent (no NaN or inf)."""
    x, y, z = _xyz(track)
    return (
        math.isfinite(x) and math.isfinite(y) and math.isfinite(z) and math.isfinite(track.range_m)
    )


def conservative_distance_m(track: Track, k_sigma: float, min_distance_m: float) -> float:
    """``r - k·σ_r`` clipped below at ``min_distance_m``; unknown range -> ``min_distance_m``.

    A range the tracker does not call observable (``range_valid`` false) is unknown, whatever
    its value and std say: the message carries no uncertainty, so the only safe distance is
    the minimum (the neighbour may be right here).
    """
    if not track.range_valid:
        return min_distance_m
    r = track.range_m
    s = track.range_std_m if math.isfinite(track.range_std_m) else math.inf
    d = r - k_sigma * s
    if not math.isfinite(d):
        return min_distance_m
    return max(min_distance_m, d)


def threat_order(tracks: Iterable[Track], k_sigma: float) -> list[Track]:
    """Tracks, most threatening first: smallest conservative distance, then lowest id.

    Tracks carry no relative velocity (the tracker's state stays internal), so threat is the
    conservative distance ``r - k·σ_r``: the neighbour that may be closest goes first.
    """

    def key(t: Track) -> tuple[float, int]:
        d = t.range_m - k_sigma * (t.range_std_m if math.isfinite(t.range_std_m) else math.inf)
        return (d if math.isfinite(d) else -math.inf, t.emitter_id)

    return sorted(tracks, key=key)


def _clip_in_range(d: float, lo: float, hi: float) -> float:
    return min(max(d, lo * (1.0 + _REL_MARGIN) + 1e-6), hi * (1.0 - _REL_MARGIN))


def obstacle_distance_3d(
    track: Track, *, time_boot_ms: int, cfg: ObstacleDistance3dConfig
) -> dialect.MAVLink_obstacle_distance_3d_message | None:
    """OBSTACLE_DISTANCE_3D for one neighbour, or ``None`` when it is beyond ``max_distance``.

    The vector points at the neighbour (body FRD) with length ``max(r - k·σ_r, min)``;
    ``obstacle_id`` is the neighbour id. ``None`` also for a non-finite track.
    """
    x, y, z = _xyz(track)
    n = math.sqrt(x * x + y * y + z * z)
    if not (math.isfinite(n) and math.isfinite(track.range_m)):
        return None
    d = conservative_distance_m(track, cfg.k_sigma, cfg.min_distance_m)
    if d > cfg.max_distance_m:
        return None
    d = _clip_in_range(d, cfg.min_distance_m, cfg.max_distance_m)
    if n > 0.0:
        scale = d / n
        ux, uy, uz = x * scale, y * scale, z * scale
    else:  # no direction: straight ahead, as Track.direction_body does
        ux, uy, uz = d, 0.0, 0.0
    return dialect.MAVLink_obstacle_distance_3d_message(
        time_boot_ms=int(time_boot_ms) & 0xFFFFFFFF,
        sensor_type=dialect.MAV_DISTANCE_SENSOR_UNKNOWN,
        frame=dialect.MAV_FRAME_BODY_FRD,
        obstacle_id=int(track.emitter_id) & 0xFFFF,
        x=ux,
        y=uy,
        z=uz,
        min_distance=float(cfg.min_distance_m),
        max_distance=float(cfg.max_distance_m),
    )


def obstacle_distance_3d_keepalive(
    *, time_boot_ms: int, cfg: ObstacleDistance3dConfig
) -> dialect.MAVLink_obstacle_distance_3d_message:
    """The keepalive sent in a cycle without any neighbour in range.

    A zero vector in MAV_FRAME_BODY_FRD with a new time_boot_ms. AP_Proximity_MAV refreshes its
    ``_last_update_ms`` before any validity check (so "PRX1: No Data" never appears), resets
    the boundary because the time_boot_ms is new (stale neighbours disappear), then drops the
    zero vector (``obstacle.is_zero()``): nothing false enters the boundary. obstacle_id 65535.
    """
    return dialect.MAVLink_obstacle_distance_3d_message(
        time_boot_ms=int(time_boot_ms) & 0xFFFFFFFF,
        sensor_type=dialect.MAV_DISTANCE_SENSOR_UNKNOWN,
        frame=dialect.MAV_FRAME_BODY_FRD,
        obstacle_id=_U16_UNKNOWN,
        x=0.0,
        y=0.0,
        z=0.0,
        min_distance=float(cfg.min_distance_m),
        max_distance=float(cfg.max_distance_m),
    )


def _cm(x_m: float) -> int:
    return round(x_m * 100.0)


def obstacle_distance_bins_cm(tracks: Iterable[Track], cfg: ObstacleDistanceConfig) -> list[int]:
    """The 72 distances (cm) of OBSTACLE_DISTANCE from the tracks.

    Bin ``j`` is centred on azimuth ``j·5°`` (body FRD, clockwise from the nose). A neighbour at
    azimuth ``a`` and horizontal distance ``ρ`` covers every bin whose 5° span meets
    ``a ± asin(min(1, R/ρ))`` with ``R = safety_radius + k·σ_lat`` and ``σ_lat = r·σ_angle``
    (all bins when ``R >= ρ``); each covered bin holds the smallest conservative distance
    ``max(r - k·σ_r, min)`` (cm). Neighbours more than ``max_elevation_deg`` above or below the
    body XY plane, or beyond ``max_distance``, are left out. Empty bins hold ``max + 1``.
    """
    min_cm = _cm(cfg.min_distance_m)
    max_cm = _cm(cfg.max_distance_m)
    empty = max_cm + 1
    bins = np.full(OBSTACLE_BINS, empty, dtype=np.int64)
    centres_deg = np.arange(OBSTACLE_BINS, dtype=np.float64) * OBSTACLE_BIN_DEG
    for t in tracks:
        if not track_is_finite(t):
            continue
        x, y, z = _xyz(t)
        rho = math.hypot(x, y)
        elevation_deg = math.degrees(math.atan2(-z, rho))
        if abs(elevation_deg) > cfg.max_elevation_deg:
            continue
        d_m = conservative_distance_m(t, cfg.k_sigma, cfg.min_distance_m)
        if d_m > cfg.max_distance_m:
            continue
        d_cm = min(max(_cm(d_m), min_cm), max_cm)
        angle_std = t.angle_std_rad if math.isfinite(t.angle_std_rad) else math.pi
        extent_m = cfg.safety_radius_m + cfg.k_sigma * max(t.range_m, 0.0) * angle_std
        if rho <= 1e-9 or extent_m >= rho:
            bins = np.minimum(bins, d_cm)
            continue
        half_deg = math.degrees(math.asin(extent_m / rho))
        az_deg = math.degrees(math.atan2(y, x)) % 360.0
        sep = np.abs((centres_deg - az_deg + 180.0) % 360.0 - 180.0)
        covered = sep <= half_deg + OBSTACLE_BIN_DEG / 2.0
        bins = np.where(covered, np.minimum(bins, d_cm), bins)
    return [int(v) for v in bins]


def obstacle_distance(
    tracks: Sequence[Track], *, time_usec: int, cfg: ObstacleDistanceConfig
) -> dialect.MAVLink_obstacle_distance_message:
    """OBSTACLE_DISTANCE (72 × 5°, MAV_FRAME_BODY_FRD, cm) from the tracks."""
    return dialect.MAVLink_obstacle_distance_message(
        time_usec=int(time_usec) & 0xFFFFFFFFFFFFFFFF,
        sensor_type=dialect.MAV_DISTANCE_SENSOR_UNKNOWN,
        distances=obstacle_distance_bins_cm(tracks, cfg),
        increment=int(OBSTACLE_BIN_DEG),
        min_distance=_cm(cfg.min_distance_m),
        max_distance=_cm(cfg.max_distance_m),
        increment_f=float(OBSTACLE_BIN_DEG),
        angle_offset=0.0,
        frame=dialect.MAV_FRAME_BODY_FRD,
    )


def _f32(x: float) -> float:
    return float(x) if math.isfinite(x) else math.nan


def uwb_neighbour(
    track: Track, *, time_usec: int, now_ns: int, autopilot_time: bool
) -> dialect.MAVLink_uwb_neighbour_message:
    """UWB_NEIGHBOUR: the full estimate (body FRD) with the covariance's upper triangle."""
    x, y, z = _xyz(track)
    c = track.covariance_body_m2.tolist()
    cov = [c[0][0], c[0][1], c[0][2], c[1][1], c[1][2], c[2][2]]
    flags = FLAG_TRACKED
    if track.range_valid:
        flags |= FLAG_RANGE_VALID
    if track.coasting:
        flags |= FLAG_COASTING
    if autopilot_time:
        flags |= FLAG_AUTOPILOT_TIME
    age_ms = min(max((now_ns - track.last_update_ns) // 1_000_000, 0), 0xFFFF)
    return dialect.MAVLink_uwb_neighbour_message(
        time_usec=int(time_usec) & 0xFFFFFFFFFFFFFFFF,
        neighbour_id=int(track.emitter_id) & 0xFFFF,
        x=_f32(x),
        y=_f32(y),
        z=_f32(z),
        covariance=[_f32(v) for v in cov],
        azimuth=_f32(math.atan2(y, x)),
        elevation=_f32(math.atan2(-z, math.hypot(x, y))),
        range=_f32(track.range_m),
        range_std=_f32(track.range_std_m),
        angle_std=_f32(track.angle_std_rad),
        flags=flags,
        receivers_used=min(max(int(track.receivers_used), 0), 0xFF),
        packets_fused=min(max(int(track.packets_fused), 0), 0xFFFFFFFF),
        age_ms=int(age_ms),
        dialect_version=DIALECT_VERSION,
    )
