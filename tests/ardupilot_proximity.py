"""A model of how ArduPilot's proximity library takes our messages (AP_Proximity_MAV, PRX1_TYPE=2).

Written from ArduPilot master (read in 2026 with the search tool; see docs/mavlink.md), the parts
that decide what avoidance and the pre-arm check see:

- ``AP_Proximity_MAV::handle_obstacle_distance_3d_msg`` (``libraries/AP_Proximity/
  AP_Proximity_MAV.cpp``): ``_last_update_ms`` is refreshed first, for every message; a frame
  other than MAV_FRAME_BODY_FRD is then ignored; a ``time_boot_ms`` different from the previous
  message's, or more than 50 ms (``PROXIMITY_TIMESTAMP_MSG_TIMEOUT_MS``) since the previous
  message, **commits** ``temp_boundary`` to the boundary and clears it
  (``AP_Proximity_Temp_Boundary::update_3D_boundary``): a scan lands when the next one starts,
  one cycle late; faces the new scan does not mention are *not* cleared. ``min_distance`` and
  ``max_distance`` are taken from the message (metres); a zero vector or one whose length is
  outside ``[min, max]`` is dropped; then ``ignore_reading`` (``AP_Proximity_Backend.cpp``):
  ``PRX1_MAX`` and ``PRX1_MIN`` when non-zero, and ``PRX_IGN_GND``
  (``AP_Proximity::check_obstacle_near_ground``: armed, a healthy downward rangefinder, an
  obstacle at most 0.5 m above us and lower than ``altitude - PRX_ALT_MIN`` below us is
  ignored); the vector goes into one of 8 sectors × 5 layers (``get_face``), the temp boundary
  keeping the closest per face;
- ``AP_Proximity_MAV::handle_obstacle_distance_msg``: increment from ``increment_f`` or
  ``increment``; ``_last_update_ms`` is the receive time (our ``time_usec`` is boot time, which
  ``AP_RTC::convert_usec_to_system_boot_usec`` does not convert); then ``boundary.reset()``:
  **every face of every layer, whichever PRX instance set it**, is invalidated (the boundary
  is the frontend's, shared by all instances); bins of 0, 65535, below min or above max, or
  ignored, are skipped; the closest bin of each run of consecutive bins in one 45° sector sets
  that middle-layer face (sector 0 spans bins 68-71 and 0-4: the later run wins);
- ``AP_Proximity_Boundary_3D`` (``AP_Proximity_Boundary_3D.cpp``): ``set_face_attributes``
  ignores an update from another instance whose face holds a shorter filtered distance set
  within 1 s; it stores the raw distance and low-passes it (``set_filtered_distance``: a
  first-order filter at ``PRX_FILT`` Hz, default 0.25, reset to the sample when the face was
  last set 1 s or more ago, ``PROXIMITY_FILT_RESET_TIME``); ``check_face_timeout``, run from
  ``AP_Proximity::update`` at most every 750 ms (``PROXIMITY_BOUNDARY_3D_TIMEOUT_MS``),
  invalidates faces not set for more than 1 s (``PROXIMITY_FACE_RESET_MS``): a neighbour that
  left lingers 1 to 1.75 s;
- avoidance reads the **filtered** distances (``get_horizontal_object_angle_and_distance``,
  the boundary points of ``update_boundary``); the pre-arm check reads the **raw** closest
  distance of the middle layer and above (``get_closest_object``): ``AP_Arming_Copter::
  proximity_checks`` fails at ``distance <= 0.6`` m ("Proximity N deg, D m (want > 0.6m)")
  when proximity avoidance is enabled; ``AP_Proximity::prearm_healthy`` fails with "PRX1: No
  Data" while ``update()`` reports NoData (nothing refreshed ``_last_update_ms`` for 500 ms,
  ``PROXIMITY_MAV_TIMEOUT_MS``).

``obstacle_id`` and ``sensor_type`` are not read by ArduPilot. The model is driven by the
messages in time order (receive time in ms on the autopilot's clock); ``AP_Proximity::update``
is taken to run continuously (the 750 ms timeout checks happen exactly on their cadence).
Several backends may share one :class:`Boundary3D` (``ProximityMav(boundary=b, instance=1)``).

Floating point: ArduPilot holds the fields and computes lengths in float32; so does the model.
PX4's collision prevention is in ``tests/px4_collision.py``; ``px4_obstacle_map`` and
``px4_blocked_bins`` are kept here for the tests that import them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final, Literal

import numpy as np

MAV_FRAME_BODY_FRD: Final = 12
MAV_FRAME_GLOBAL: Final = 0
MAV_FRAME_LOCAL_NED: Final = 1
PROXIMITY_MAV_TIMEOUT_MS: Final = 500
PROXIMITY_TIMESTAMP_MSG_TIMEOUT_MS: Final = 50
PROXIMITY_3D_MSG_TIMEOUT_MS: Final = PROXIMITY_TIMESTAMP_MSG_TIMEOUT_MS
PROXIMITY_FACE_RESET_MS: Final = 1000
FACE_TIMEOUT_MS: Final = PROXIMITY_FACE_RESET_MS
PROXIMITY_BOUNDARY_3D_TIMEOUT_MS: Final = 750
PROXIMITY_FILT_RESET_TIME_MS: Final = 1000
PRX_FILT_DEFAULT_HZ: Final = 0.25
PREARM_TOLERANCE_M: Final = 0.6
NUM_SECTORS: Final = 8
NUM_LAYERS: Final = 5
MIDDLE_LAYER: Final = 2
SECTOR_WIDTH_DEG: Final = 45.0
PITCH_WIDTH_DEG: Final = 30.0  # 150 deg of pitch (-75..75) over 5 layers
UINT16_MAX: Final = 65535
_FLT_EPSILON: Final = 1.1920929e-07

Verdict = Literal[
    "used", "wrong_frame", "out_of_range", "zero_vector", "farther_in_face", "ignored"
]
FaceKey = tuple[int, int]  # (layer, sector)


def _f32(x: float) -> float:
    """Round through float32, as the autopilot holds the fields."""
    return float(np.float32(x))


@dataclass(frozen=True, slots=True, kw_only=True)
class ProximityParams:
    """The parameters that matter here (``PRX_*`` and ``PRX1_*``; ArduPilot's defaults)."""

    filt_hz: float = PRX_FILT_DEFAULT_HZ
    """``PRX_FILT``: cutoff of each face's low-pass filter; 0 = no filter."""
    min_m: float = 0.0
    """``PRX1_MIN``: readings closer are ignored; 0 = not applied."""
    max_m: float = 0.0
    """``PRX1_MAX``: readings farther are ignored; 0 = not applied."""
    ign_gnd: bool = False
    """``PRX_IGN_GND`` (Copter): ignore obstacles near the ground (armed, with a rangefinder)."""
    alt_min_m: float = 1.0
    """``PRX_ALT_MIN`` (``_alt_min_m``): the ground margin of ``PRX_IGN_GND``."""


class LowPass:
    """``LowPassFilterFloat`` (``DigitalLPF::apply``): first order; cutoff or dt <= 0: passes."""

    __slots__ = ("initialised", "output")

    def __init__(self) -> None:
        self.output = 0.0
        self.initialised = False

    def apply(self, sample: float, cutoff_hz: float, dt_s: float) -> float:
        if cutoff_hz <= 0.0 or dt_s <= 0.0:
            self.output = sample
            self.initialised = True
            return self.output
        rc = 1.0 / (2.0 * math.pi * cutoff_hz)
        alpha = min(max(dt_s / (dt_s + rc), 0.0), 1.0)
        self.output = _f32(self.output + (sample - self.output) * alpha)
        if not self.initialised:
            self.initialised = True
            self.output = sample
        return self.output

    def reset(self, value: float) -> None:
        self.output = value
        self.initialised = True


@dataclass
class Face:
    """One valid boundary face (layer, sector) as avoidance and the pre-arm check see it."""

    distance_m: float
    """raw distance (the pre-arm check reads this)"""
    yaw_deg: float
    pitch_deg: float
    set_ms: int
    filtered_m: float = math.nan
    """low-passed by PRX_FILT (avoidance reads this)"""
    instance: int = 0
    layer: int = 0
    sector: int = 0


class _FaceState:
    __slots__ = ("distance", "filt", "instance", "last_update_ms", "pitch", "valid", "yaw")

    def __init__(self) -> None:
        self.valid = False
        self.distance = 0.0
        self.yaw = 0.0
        self.pitch = 0.0
        self.instance = 0
        self.last_update_ms = 0
        self.filt = LowPass()


@dataclass
class Boundary3D:
    """``AP_Proximity_Boundary_3D``: the frontend's boundary, shared by every PRX instance."""

    filt_hz: float = PRX_FILT_DEFAULT_HZ
    last_check_ms: int = 0
    """``_last_check_face_timeout_ms``: the phase of the 750 ms timeout checks."""
    _faces: dict[FaceKey, _FaceState] = field(default_factory=dict)

    def _state(self, key: FaceKey) -> _FaceState:
        st = self._faces.get(key)
        if st is None:
            st = self._faces[key] = _FaceState()
        return st

    def advance(self, now_ms: int) -> None:
        """Run the ``check_face_timeout`` calls due up to ``now_ms`` (every 750 ms)."""
        while now_ms - self.last_check_ms >= PROXIMITY_BOUNDARY_3D_TIMEOUT_MS:
            if not any(st.valid for st in self._faces.values()):
                n = (now_ms - self.last_check_ms) // PROXIMITY_BOUNDARY_3D_TIMEOUT_MS
                self.last_check_ms += n * PROXIMITY_BOUNDARY_3D_TIMEOUT_MS
                return
            t = self.last_check_ms + PROXIMITY_BOUNDARY_3D_TIMEOUT_MS
            self.last_check_ms = t
            for st in self._faces.values():
                if st.valid and t - st.last_update_ms > PROXIMITY_FACE_RESET_MS:
                    st.valid = False

    def set_face_attributes(
        self, key: FaceKey, pitch: float, yaw: float, distance: float, instance: int, now_ms: int
    ) -> bool:
        """Store one face's distance (False when another instance's shorter one holds it)."""
        st = self._state(key)
        if (
            instance != st.instance
            and st.valid
            and st.filt.output < distance
            and now_ms - st.last_update_ms < PROXIMITY_FACE_RESET_MS
        ):
            return False
        st.yaw, st.pitch, st.distance = yaw, pitch, distance
        st.valid = True
        st.instance = instance
        dt_ms = now_ms - st.last_update_ms
        if dt_ms < PROXIMITY_FILT_RESET_TIME_MS:
            st.filt.apply(distance, self.filt_hz, dt_ms * 0.001)
        else:
            st.filt.reset(distance)
        st.last_update_ms = now_ms
        return True

    def reset(self) -> None:
        """``reset()``: every face of every layer invalid (whichever instance set it)."""
        for st in self._faces.values():
            st.valid = False

    def faces(self, now_ms: int) -> list[Face]:
        """The valid faces at ``now_ms`` (after the timeout checks due by then)."""
        self.advance(now_ms)
        return [
            Face(
                distance_m=st.distance,
                yaw_deg=st.yaw,
                pitch_deg=st.pitch,
                set_ms=st.last_update_ms,
                filtered_m=st.filt.output,
                instance=st.instance,
                layer=key[0],
                sector=key[1],
            )
            for key, st in sorted(self._faces.items())
            if st.valid
        ]

    def closest_object(self, now_ms: int) -> Face | None:
        """``get_closest_object`` (pre-arm): raw distance, middle layer and above."""
        faces = [f for f in self.faces(now_ms) if f.layer >= MIDDLE_LAYER]
        return min(faces, key=lambda f: f.distance_m) if faces else None


@dataclass
class ProximityMav:
    """One AP_Proximity_MAV backend (PRX``instance+1``) writing into a :class:`Boundary3D`."""

    params: ProximityParams = field(default_factory=ProximityParams)
    boundary: Boundary3D | None = None
    instance: int = 0
    armed: bool = False
    rangefinder_alt_m: float | None = None
    """a healthy downward rangefinder's altitude (for ``PRX_IGN_GND``), or None"""
    body_to_ned: tuple[tuple[float, float, float], ...] = (
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
    )
    last_update_ms: int = 0
    last_3d_msg_time_boot_ms: int = 0
    distance_min_m: float = 0.0
    distance_max_m: float = 0.0
    verdicts: dict[str, int] = field(default_factory=dict)
    scans: int = 0
    """scans committed (a new time_boot_ms, or 50 ms without a message)"""
    _temp: dict[FaceKey, tuple[float, float, float]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.boundary is None:
            self.boundary = Boundary3D(filt_hz=self.params.filt_hz)

    @property
    def _b(self) -> Boundary3D:
        assert self.boundary is not None
        return self.boundary

    # -- status ---------------------------------------------------------------------------

    def status(self, now_ms: int) -> Literal["Good", "NoData"]:
        """``update()``: NoData when nothing arrived for 500 ms (or ever)."""
        if self.last_update_ms == 0 or now_ms - self.last_update_ms > PROXIMITY_MAV_TIMEOUT_MS:
            return "NoData"
        return "Good"

    def obstacles(self, now_ms: int) -> list[Face]:
        """The boundary's valid faces at ``now_ms`` (what the last committed scans left)."""
        return self._b.faces(now_ms)

    def avoidance_distances(self, now_ms: int) -> dict[FaceKey, float]:
        """The filtered distance of each valid face: what simple avoidance acts on."""
        return {(f.layer, f.sector): f.filtered_m for f in self._b.faces(now_ms)}

    def prearm_failure(self, now_ms: int, *, avoidance_enabled: bool = True) -> str | None:
        """The pre-arm failure message, or None when this sensor lets the copter arm."""
        if self.status(now_ms) == "NoData":
            return f"PRX{self.instance + 1}: No Data"
        closest = self._b.closest_object(now_ms) if avoidance_enabled else None
        if closest is not None and closest.distance_m <= PREARM_TOLERANCE_M:
            return (
                f"Proximity {int(closest.yaw_deg)} deg, {closest.distance_m:4.2f}m "
                f"(want > {PREARM_TOLERANCE_M:0.1f}m)"
            )
        return None

    # -- geometry -------------------------------------------------------------------------

    @staticmethod
    def face_of(pitch_deg: float, yaw_deg: float) -> FaceKey:
        """``boundary.get_face(pitch, yaw)``: pitch within [-75, 74.9], 30° layers, 45° sectors."""
        sector = int(((yaw_deg + SECTOR_WIDTH_DEG / 2) % 360.0) // SECTOR_WIDTH_DEG)
        layer = int((min(max(pitch_deg, -75.0), 74.9) + 75.0) // PITCH_WIDTH_DEG)
        return (min(max(layer, 0), NUM_LAYERS - 1), sector % NUM_SECTORS)

    @staticmethod
    def vector_length_f32(msg: Mapping[str, Any]) -> float:
        """``Vector3f(x, y, z).length()`` of an OBSTACLE_DISTANCE_3D, in float32."""
        v = np.array([msg["x"], msg["y"], msg["z"]], dtype=np.float32)
        return float(np.sqrt(np.sum(v * v, dtype=np.float32), dtype=np.float32))

    def _count(self, verdict: str) -> None:
        self.verdicts[verdict] = self.verdicts.get(verdict, 0) + 1

    def ignore_reading(self, pitch_deg: float, yaw_deg: float, distance_m: float) -> bool:
        """``AP_Proximity_Backend::ignore_reading`` (no ignore areas for MAVLink readings)."""
        p = self.params
        if p.max_m != 0.0 and distance_m > p.max_m:
            return True
        if p.min_m != 0.0 and distance_m < p.min_m:
            return True
        return self._near_ground(pitch_deg, yaw_deg, distance_m)

    def _near_ground(self, pitch_deg: float, yaw_deg: float, distance_m: float) -> bool:
        """``AP_Proximity::check_obstacle_near_ground``."""
        p = self.params
        if not p.ign_gnd or not self.armed or self.rangefinder_alt_m is None:
            return False
        if not -90.0 <= pitch_deg <= 90.0:
            return False
        yaw = math.radians((yaw_deg + 180.0) % 360.0 - 180.0)
        pitch = math.radians(-pitch_deg)  # offset_bearing(yaw, -pitch, d): z down
        obj = (
            math.cos(pitch) * math.cos(yaw) * distance_m,
            math.cos(pitch) * math.sin(yaw) * distance_m,
            math.sin(pitch) * distance_m,
        )
        z_ned = sum(self.body_to_ned[2][i] * obj[i] for i in range(3))
        return z_ned > -0.5 and (self.rangefinder_alt_m - p.alt_min_m) < z_ned

    # -- OBSTACLE_DISTANCE_3D -------------------------------------------------------------

    def _commit(self, now_ms: int) -> None:
        for key, (d, yaw, pitch) in self._temp.items():
            self._b.set_face_attributes(key, pitch, yaw, d, self.instance, now_ms)
        self._temp.clear()
        self.scans += 1

    def handle_obstacle_distance_3d(self, msg: Mapping[str, Any], now_ms: int) -> Verdict:
        """One OBSTACLE_DISTANCE_3D received at ``now_ms``; returns what happened to it.

        "used": it is the closest of its face (or ties with it) in the scan being assembled;
        it reaches the boundary when the next scan starts.
        """
        self._b.advance(now_ms)
        previous_sys_time = self.last_update_ms
        self.last_update_ms = now_ms
        time_diff = now_ms - previous_sys_time
        previous_stamp = self.last_3d_msg_time_boot_ms
        self.last_3d_msg_time_boot_ms = int(msg["time_boot_ms"]) & 0xFFFFFFFF
        if int(msg["frame"]) != MAV_FRAME_BODY_FRD:
            self._count("wrong_frame")
            return "wrong_frame"
        if (
            previous_stamp != self.last_3d_msg_time_boot_ms
            or time_diff > PROXIMITY_TIMESTAMP_MSG_TIMEOUT_MS
        ):
            self._commit(now_ms)
        self.distance_min_m = _f32(msg["min_distance"])
        self.distance_max_m = _f32(msg["max_distance"])
        length = self.vector_length_f32(msg)
        if abs(length) < _FLT_EPSILON:
            self._count("zero_vector")
            return "zero_vector"
        if length < self.distance_min_m or length > self.distance_max_m:
            self._count("out_of_range")
            return "out_of_range"
        x, y, z = _f32(msg["x"]), _f32(msg["y"]), -_f32(msg["z"])  # FRU
        yaw = math.degrees(math.atan2(y, x)) % 360.0
        pitch = math.degrees(math.pi / 2 - math.atan2(math.hypot(x, y), z))
        pitch = (pitch + 180.0) % 360.0 - 180.0
        if self.ignore_reading(pitch, yaw, length):
            self._count("ignored")
            return "ignored"
        key = self.face_of(pitch, yaw)
        existing = self._temp.get(key)
        if existing is not None and existing[0] < length:
            self._count("farther_in_face")
            return "farther_in_face"
        if existing is None or length < existing[0]:  # add_distance keeps the first of a tie
            self._temp[key] = (length, yaw, pitch)
        # "used" for a tie too: the face holds this distance (another direction in the face)
        self._count("used")
        return "used"

    # -- OBSTACLE_DISTANCE ----------------------------------------------------------------

    def handle_obstacle_distance(self, msg: Mapping[str, Any], now_ms: int) -> int:
        """One OBSTACLE_DISTANCE; returns the number of bins used (0 if ignored).

        It resets the whole boundary first: with OBSTACLE_DISTANCE_3D on the same autopilot,
        every 3-D face (and every other instance's) disappears until the next commit.
        """
        self._b.advance(now_ms)
        increment = _f32(msg.get("increment_f", 0.0))
        if abs(increment) < _FLT_EPSILON:
            increment = float(int(msg.get("increment", 0)))
        if increment == 0.0:
            self._count("bad_increment")
            return 0
        total = min(int(360.0 / abs(increment) + 0.5), 72)
        min_cm, max_cm = int(msg["min_distance"]), int(msg["max_distance"])
        self.distance_min_m = min_cm * 0.01
        self.distance_max_m = max_cm * 0.01
        self.last_update_ms = now_ms
        offset = float(msg.get("angle_offset", 0.0)) % 360.0
        self._b.reset()
        used = 0
        run_key: FaceKey | None = None
        run_best: tuple[float, float] | None = None  # (distance, yaw)

        def store() -> None:
            if run_key is not None and run_best is not None:
                self._b.set_face_attributes(
                    run_key, 0.0, run_best[1], run_best[0], self.instance, now_ms
                )

        for j in range(total):
            d = int(msg["distances"][j])
            d_m = d * 0.01
            angle = (j * increment + offset) % 360.0
            if d in (0, UINT16_MAX) or d < min_cm or d > max_cm:
                continue
            if self.ignore_reading(0.0, angle, d_m):
                continue
            key = self.face_of(0.0, angle)
            if key != run_key:
                store()
                run_key, run_best = key, None
            if run_best is None or d_m < run_best[0]:
                run_best = (d_m, angle)
            used += 1
        store()
        self._count("used" if used else "no_valid_bin")
        return used


def px4_obstacle_map(msg: Mapping[str, Any]) -> list[int] | None:
    """PX4's 72-bin body-frame map from one OBSTACLE_DISTANCE alone (cm; 65535 = no data).

    ``None`` when PX4 would reject it (frame not BODY_FRD/LOCAL_NED/GLOBAL, increment 0). See
    ``tests/px4_collision.py`` for the full model (merge with other sensors, timeouts, braking).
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
