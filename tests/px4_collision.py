"""A model of PX4's collision prevention as it takes our OBSTACLE_DISTANCE (and other sensors).

Written from PX4-Autopilot's ``src/lib/collision_prevention/CollisionPrevention.cpp`` (main,
read in 2026 with the search tool; see docs/mavlink.md). The MAVLink receiver stamps an
OBSTACLE_DISTANCE on receipt (``time_usec`` is not used) and takes ``increment_f`` when it is
positive, else ``increment``. Then, at each position-control step:

- ``_updateObstacleMap``: a DISTANCE_SENSOR (not up or down facing, fresher than 0.5 s) or an
  OBSTACLE_DISTANCE (fresher than 0.5 s, increment > 0) updates the fused 72 × 5° body-frame
  map, whose ``min_distance`` is the **smallest** of every sensor's and ``max_distance`` the
  largest; each bin is written only when ``_enterData`` allows it (below);
  ``_addObstacleSensorData`` maps bin ``i`` to message index
  ``ceil(wrap_360(i·5 - angle_offset) / increment)`` (BODY_FRD; LOCAL_NED and GLOBAL are
  rotated by the vehicle's yaw) and skips 65535 ("unknown");
- ``_enterData(bin, sensor_range, reading)``: a reading **in range** (below its sensor's max) is
  taken when the bin holds an out-of-range value, or an in-range value of a sensor whose max
  range is *not shorter* than this one's; a reading **out of range** is taken when the bin is
  out of range and this sensor's range is not shorter, or when the bin's value came from a
  sensor of the same max range. So **the shorter-range sensor's in-range reading owns its
  bin**, however far, and a longer-range sensor cannot write there, however close its
  obstacle; with equal max ranges the last writer wins;
- ``_updateObstacleData``: a bin not written for 0.5 s (``RANGE_STREAM_TIMEOUT_US``) becomes
  65535; with no bin < 65535 in a map fresher than 0.5 s there is "No obstacle data, not
  moving" (and Loiter after 5 s, ``TIMEOUT_HOLD_US``);
- ``_getVelocityCompensationAcceleration``: only bins with
  ``min_distance < bin_distance < 65535`` (the fused map's min) are braked for; a bin
  exactly at the minimum is **skipped**; the braking distance is the bin's distance minus
  ``max(min_distance, CP_DIST)``, minus ``CP_DELAY`` and (for an in-range bin) the data's age
  times the speed towards it; the speed allowed towards it is
  ``math::trajectory::computeMaxSpeedFromDistance(MPC_JERK_MAX, MPC_ACC_HOR, d, 0)``.

Times are µs on the autopilot's clock, distances in the map are cm (uint16), as in PX4. The
vehicle is level and yaw-aligned with north unless ``vehicle_yaw_rad`` says otherwise.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

BIN_SIZE_DEG: Final = 5
BIN_COUNT: Final = 72
UINT16_MAX: Final = 65535
RANGE_STREAM_TIMEOUT_US: Final = 500_000
TIMEOUT_HOLD_US: Final = 5_000_000
MAV_FRAME_GLOBAL: Final = 0
MAV_FRAME_LOCAL_NED: Final = 1
MAV_FRAME_BODY_FRD: Final = 12


def _f32(x: float) -> float:
    return float(np.float32(x))


def compute_max_speed_from_distance(
    jerk: float, accel: float, braking_distance: float, final_speed: float
) -> float:
    """``math::trajectory::computeMaxSpeedFromDistance`` (constant-jerk braking)."""
    b = 4.0 * accel * accel / jerk
    c = -2.0 * accel * braking_distance - final_speed * final_speed
    return 0.5 * (-b + math.sqrt(b * b - 4.0 * c))


@dataclass(frozen=True, slots=True, kw_only=True)
class Px4Params:
    """The parameters involved (PX4 defaults, except ``CP_DIST`` which is off by default)."""

    cp_dist_m: float = 1.5
    cp_delay_s: float = 0.4
    mpc_jerk_max: float = 8.0
    mpc_acc_hor: float = 3.0
    mpc_vel_p_acc: float = 1.8


@dataclass
class CollisionPrevention:
    """PX4's fused obstacle map and the braking it derives (see the module docstring)."""

    params: Px4Params = field(default_factory=Px4Params)
    vehicle_yaw_rad: float = 0.0
    distances_cm: list[int] = field(default_factory=lambda: [UINT16_MAX] * BIN_COUNT)
    data_timestamps_us: list[int] = field(default_factory=lambda: [0] * BIN_COUNT)
    data_maxranges_cm: list[int] = field(default_factory=lambda: [0] * BIN_COUNT)
    map_timestamp_us: int = 0
    map_min_distance_cm: int = UINT16_MAX
    map_max_distance_cm: int = 0
    rejected: int = 0
    """bins a sensor offered that ``_enterData`` refused"""

    # -- inputs -----------------------------------------------------------------------------

    def _enter_data(self, i: int, sensor_range_m: float, reading_m: float) -> bool:
        """``CollisionPrevention::_enterData``."""
        sensor_range_cm = int(100.0 * _f32(sensor_range_m) + 0.5)
        d, maxr = self.distances_cm[i], self.data_maxranges_cm[i]
        if reading_m < sensor_range_m:
            ok = (d < maxr and sensor_range_cm <= maxr) or d >= maxr
        else:
            ok = (d >= maxr and sensor_range_cm >= maxr) or (d < maxr and sensor_range_cm == maxr)
        if not ok:
            self.rejected += 1
        return ok

    def handle_obstacle_distance(self, msg: Mapping[str, Any], now_us: int) -> int:
        """One OBSTACLE_DISTANCE received at ``now_us``; returns the bins written (or -1)."""
        increment = _f32(msg.get("increment_f", 0.0))
        if increment <= 0.0:
            increment = float(int(msg.get("increment", 0)))
        frame = int(msg.get("frame", 0))
        if increment <= 0.0:
            return -1
        if frame not in (MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_NED, MAV_FRAME_GLOBAL):
            return -1  # "Obstacle message received in unsupported frame"
        min_cm, max_cm = int(msg["min_distance"]), int(msg["max_distance"])
        self.map_timestamp_us = max(self.map_timestamp_us, now_us)
        self.map_max_distance_cm = max(self.map_max_distance_cm, max_cm)
        self.map_min_distance_cm = min(self.map_min_distance_cm, min_cm)
        offset = _f32(msg.get("angle_offset", 0.0))
        factor = np.float32(1.0) / np.float32(increment)
        yaw_deg = math.degrees(self.vehicle_yaw_rad) if frame != MAV_FRAME_BODY_FRD else 0.0
        written = 0
        for i in range(BIN_COUNT):
            angle = np.float32((yaw_deg + i * BIN_SIZE_DEG - offset) % 360.0)
            idx = math.ceil(float(angle * factor))
            if idx >= len(msg["distances"]):
                continue  # past the array (PX4 would read beyond it)
            d = int(msg["distances"][idx])
            if d == UINT16_MAX:
                continue
            if self._enter_data(i, max_cm * 0.01, d * 0.01):
                self.distances_cm[i] = d
                self.data_timestamps_us[i] = self.map_timestamp_us
                self.data_maxranges_cm[i] = max_cm
                written += 1
        return written

    def handle_distance_sensor(
        self,
        *,
        current_m: float,
        min_m: float,
        max_m: float,
        yaw_deg: float,
        h_fov_rad: float,
        now_us: int,
    ) -> int:
        """One DISTANCE_SENSOR (e.g. a forward lidar) at ``now_us``; returns the bins written."""
        self.map_timestamp_us = max(self.map_timestamp_us, now_us)
        self.map_max_distance_cm = max(self.map_max_distance_cm, int(max_m * 100.0))
        self.map_min_distance_cm = min(self.map_min_distance_cm, int(min_m * 100.0))
        reading = min(current_m, max_m)
        if reading <= min_m:
            return 0  # "discard values below min range"
        half_deg = math.degrees(h_fov_rad / 2.0)
        lower = math.floor((yaw_deg % 360.0 - half_deg) / BIN_SIZE_DEG)
        upper = math.floor((yaw_deg % 360.0 + half_deg) / BIN_SIZE_DEG)
        lower += 1 if lower < 0 else 0
        upper += 1 if upper < 0 else 0
        range_cm = int(100.0 * max_m + 0.5)
        written = 0
        for b in range(lower, upper + 1):
            i = b % BIN_COUNT
            if self._enter_data(i, max_m, reading):
                self.distances_cm[i] = int(100.0 * reading + 0.5)
                self.data_timestamps_us[i] = self.map_timestamp_us
                self.data_maxranges_cm[i] = range_cm
                written += 1
        return written

    # -- what it does with them -------------------------------------------------------------

    def update_obstacle_data(self, now_us: int) -> bool:
        """``_updateObstacleData``: stale bins -> 65535; True when obstacle data is present."""
        present = False
        for i in range(BIN_COUNT):
            if now_us - self.data_timestamps_us[i] > RANGE_STREAM_TIMEOUT_US:
                self.distances_cm[i] = UINT16_MAX
            if (
                self.distances_cm[i] < UINT16_MAX
                and now_us - self.map_timestamp_us < RANGE_STREAM_TIMEOUT_US
            ):
                present = True
        return present

    def braking_bins(self, now_us: int) -> list[int]:
        """The bins ``_getVelocityCompensationAcceleration`` considers at all."""
        self.update_obstacle_data(now_us)
        return [
            i for i, d in enumerate(self.distances_cm) if self.map_min_distance_cm < d < UINT16_MAX
        ]

    def max_speed_towards(self, bin_index: int, now_us: int, speed_m_s: float) -> float:
        """The speed allowed towards bin ``bin_index`` flying at ``speed_m_s`` towards it.

        ``inf`` when the bin is not braked for (no data, or skipped as at the minimum).
        """
        if bin_index not in self.braking_bins(now_us):
            return math.inf
        p = self.params
        d = self.distances_cm[bin_index] * 0.01
        keep = max(self.map_min_distance_cm / 100.0, p.cp_dist_m)
        delay = speed_m_s * p.cp_delay_s
        if d < self.data_maxranges_cm[bin_index] * 0.01:
            delay += speed_m_s * (now_us - self.data_timestamps_us[bin_index]) * 1e-6
        stop = max(0.0, d - keep - delay)
        return compute_max_speed_from_distance(p.mpc_jerk_max, p.mpc_acc_hor, stop, 0.0)
