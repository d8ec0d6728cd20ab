"""A model of how ArduPilot's AP_Proximity_MAV (PRX1_TYPE=2) accepts our messages.

Written from ArduPilot's ``libraries/AP_Proximity/AP_Proximity_MAV.cpp`` and
``AP_Proximity_Boundary_3D`` (master, read in 2026; see docs/mavlink.md). Only the parts that
decide whether a message is *used*:

- ``update()``: status ``NoData`` when no message refreshed ``_last_update_ms`` for 500 ms, else
  ``Good`` (NoData blocks arming with a proximity pre-arm check, "PRX1: No Data");
- OBSTACLE_DISTANCE_3D: ``_last_update_ms`` is refreshed first, for every message; then the
  frame must be MAV_FRAME_BODY_FRD (else ignored); a time_boot_ms different from the previous
  message's, or more than 50 ms since the previous message, resets the boundary (a new scan);
  min/max are taken from the message (metres); the vector (x, y, -z) must be non-zero with
  length in [min, max]; it lands in one of 8 sectors (45°, centred on 0°, 45°, ...) × 5 layers
  (pitch limited to [-75°, 74.9°], 30° each), which keeps only the closest;
- OBSTACLE_DISTANCE: increment from ``increment_f`` or ``increment`` (else ignored); min/max
  in cm; ``_last_update_ms`` refreshed; bins of 0, 65535, < min or > max are skipped; the
  closest valid bin per 45° sector is kept, a sector without one is cleared;
- faces not refreshed for 1 s expire (the face timeout noted in shared/notes/findings.md; the
  AP_Proximity_Boundary_3D version read for this model has none, and a new scan resets the
  boundary anyway, so with our 20 Hz scans it never decides anything).

The model takes the message fields (a mapping) and the receive time in ms. ``obstacle_id`` is
not read by ArduPilot, and neither is ``sensor_type``.

Also ``px4_obstacle_map``: PX4 CollisionPrevention's use of OBSTACLE_DISTANCE (body FRD or local
NED frame; 65535 = unknown; a reading at or beyond max_distance = free).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal

MAV_FRAME_BODY_FRD: Final = 12
MAV_FRAME_GLOBAL: Final = 0
MAV_FRAME_LOCAL_NED: Final = 1
PROXIMITY_MAV_TIMEOUT_MS: Final = 500
PROXIMITY_3D_MSG_TIMEOUT_MS: Final = 50
FACE_TIMEOUT_MS: Final = 1000
NUM_SECTORS: Final = 8
NUM_LAYERS: Final = 5
SECTOR_WIDTH_DEG: Final = 45.0
PITCH_WIDTH_DEG: Final = 30.0  # 150 deg of pitch (-75..75) over 5 layers
UINT16_MAX: Final = 65535

Verdict = Literal["used", "wrong_frame", "out_of_range", "zero_vector", "farther_in_face"]


def _f32(x: float) -> float:
    """Round through float32, as the autopilot holds the fields."""
    import struct

    return float(struct.unpack("<f", struct.pack("<f", float(x)))[0])


@dataclass
class Face:
    """One boundary face (layer, sector): the closest obstacle and when it was set."""

    distance_m: float
    yaw_deg: float
    pitch_deg: float
    set_ms: int


@dataclass
class ProximityMav:
    """State of one AP_Proximity_MAV backend plus its 3-D boundary."""

    last_update_ms: int = 0
    last_3d_msg_time_boot_ms: int | None = None
    distance_min_m: float = 0.0
    distance_max_m: float = 0.0
    faces: dict[tuple[int, int], Face] = field(default_factory=dict)
    verdicts: dict[str, int] = field(default_factory=dict)
    scans: int = 0

    # -- status ---------------------------------------------------------------------------

    def status(self, now_ms: int) -> Literal["Good", "NoData"]:
        """``update()``: NoData when nothing arrived for 500 ms (or ever)."""
        if self.last_update_ms == 0 or now_ms - self.last_update_ms > PROXIMITY_MAV_TIMEOUT_MS:
            return "NoData"
        return "Good"

    def obstacles(self, now_ms: int) -> list[Face]:
        """The faces still valid at ``now_ms`` (1 s face timeout)."""
        return [f for f in self.faces.values() if now_ms - f.set_ms <= FACE_TIMEOUT_MS]

    # -- geometry -------------------------------------------------------------------------

    @staticmethod
    def face_of(pitch_deg: float, yaw_deg: float) -> tuple[int, int]:
        """``boundary.get_face(pitch, yaw)``: pitch within [-75, 74.9], 30° layers, 45° sectors."""
        sector = int(((yaw_deg + SECTOR_WIDTH_DEG / 2) % 360.0) // SECTOR_WIDTH_DEG)
        layer = int((min(max(pitch_deg, -75.0), 74.9) + 75.0) // PITCH_WIDTH_DEG)
        return (min(max(layer, 0), NUM_LAYERS - 1), sector % NUM_SECTORS)

    def _count(self, verdict: str) -> None:
        self.verdicts[verdict] = self.verdicts.get(verdict, 0) + 1

    # -- OBSTACLE_DISTANCE_3D -------------------------------------------------------------

    def handle_obstacle_distance_3d(self, msg: Mapping[str, Any], now_ms: int) -> Verdict:
        """One OBSTACLE_DISTANCE_3D received at ``now_ms``; returns what happened to it."""
        previous_sys_time = self.last_update_ms
        self.last_update_ms = now_ms
        time_diff = now_ms - previous_sys_time
        previous_stamp = self.last_3d_msg_time_boot_ms
        self.last_3d_msg_time_boot_ms = int(msg["time_boot_ms"])
        if int(msg["frame"]) != MAV_FRAME_BODY_FRD:
            self._count("wrong_frame")
            return "wrong_frame"
        if (
            previous_stamp != self.last_3d_msg_time_boot_ms
            or time_diff > PROXIMITY_3D_MSG_TIMEOUT_MS
        ):
            self.faces.clear()
            self.scans += 1
        self.distance_min_m = _f32(msg["min_distance"])
        self.distance_max_m = _f32(msg["max_distance"])
        x, y, z = _f32(msg["x"]), _f32(msg["y"]), -_f32(msg["z"])
        length = _f32(math.sqrt(x * x + y * y + z * z))
        if length == 0.0:
            self._count("zero_vector")
            return "zero_vector"
        if length < self.distance_min_m or length > self.distance_max_m:
            self._count("out_of_range")
            return "out_of_range"
        yaw = math.degrees(math.atan2(y, x)) % 360.0
        pitch = math.degrees(math.pi / 2 - math.atan2(math.hypot(x, y), z))
        pitch = (pitch + 180.0) % 360.0 - 180.0
        face = self.face_of(pitch, yaw)
        existing = self.faces.get(face)
        if existing is not None and existing.distance_m < length:
            self._count("farther_in_face")
            return "farther_in_face"
        self.faces[face] = Face(distance_m=length, yaw_deg=yaw, pitch_deg=pitch, set_ms=now_ms)
        self._count("used")
        return "used"

    # -- OBSTACLE_DISTANCE ----------------------------------------------------------------

    def handle_obstacle_distance(self, msg: Mapping[str, Any], now_ms: int) -> int:
        """One OBSTACLE_DISTANCE; returns the number of bins used (0 if ignored)."""
        increment = float(msg.get("increment_f", 0.0)) or float(msg.get("increment", 0))
        if increment == 0.0:
            self._count("bad_increment")
            return 0
        total = min(int(360.0 / abs(increment) + 0.5), 72)
        min_cm, max_cm = int(msg["min_distance"]), int(msg["max_distance"])
        self.distance_min_m = min_cm * 0.01
        self.distance_max_m = max_cm * 0.01
        self.last_update_ms = now_ms
        offset = float(msg.get("angle_offset", 0.0))
        closest: dict[int, float] = {}
        used = 0
        for j in range(total):
            d = int(msg["distances"][j])
            if d in (0, UINT16_MAX) or d < min_cm or d > max_cm:
                continue
            angle = (j * increment + offset) % 360.0
            _, sector = self.face_of(0.0, angle)
            closest[sector] = min(closest.get(sector, math.inf), d * 0.01)
            used += 1
        for sector in range(NUM_SECTORS):
            key = (2, sector)
            if sector in closest:
                self.faces[key] = Face(
                    distance_m=closest[sector],
                    yaw_deg=sector * SECTOR_WIDTH_DEG,
                    pitch_deg=0.0,
                    set_ms=now_ms,
                )
            else:
                self.faces.pop(key, None)
        self._count("used" if used else "no_valid_bin")
        return used


def px4_obstacle_map(msg: Mapping[str, Any]) -> list[int] | None:
    """PX4's 72-bin body-frame map from one OBSTACLE_DISTANCE (cm; 65535 = no data).

    ``None`` when PX4 would reject it (frame not BODY_FRD/LOCAL_NED/GLOBAL, increment 0). A bin
    whose value is at or beyond ``max_distance`` is "free" (PX4: out of range).
    """
    frame = int(msg.get("frame", 0))
    increment = float(msg.get("increment_f", 0.0)) or float(msg.get("increment", 0))
    if increment <= 0.0 or frame not in (MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_NED, MAV_FRAME_GLOBAL):
        return None
    out = [UINT16_MAX] * 72
    offset = float(msg.get("angle_offset", 0.0))
    for i in range(72):
        idx = math.ceil(((i * 5.0 - offset) % 360.0) / increment) % 72
        d = int(msg["distances"][idx])
        if d != UINT16_MAX:
            out[i] = d
    return out


def px4_blocked_bins(msg: Mapping[str, Any]) -> list[int]:
    """The bins PX4 treats as holding an obstacle (reading below max_distance)."""
    m = px4_obstacle_map(msg)
    if m is None:
        return []
    max_cm = int(msg["max_distance"])
    return [i for i, d in enumerate(m) if d < max_cm]
