"""Receiver layouts, frames and rotations.

Stage: pure helpers shared by the solver, the tracker, the outputs and the simulator.

Frames:
- body FRD: x forward, y right, z down, origin at the centre of the receiver sphere (our drone).
- local NED: x north, y east, z down; gravity-aligned.
  ``q_body_to_ned`` rotates body vectors into it.

Quaternions are ``(w, x, y, z)``, Hamilton convention, as in MAVLink ATTITUDE_QUATERNION
(which gives the rotation from body FRD to local NED).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Final, Literal

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:
    from uwb_companion.config import ReceiversConfig

__all__ = [
    "THOMSON_COUNTS",
    "Float64Array",
    "azimuth_elevation_rad",
    "euler_to_quaternion",
    "layout_m",
    "offsets_from_config",
    "quaternion_multiply",
    "quaternion_slerp",
    "quaternion_to_matrix",
    "receivers_from_config",
    "thomson_layout_m",
]

Float64Array = npt.NDArray[np.float64]

THOMSON_COUNTS: Final = (4, 5, 6, 8)
"""Receiver counts with a Thomson-problem layout (the paper's Figure 2, plus 8)."""

# Square antiprism polar angle minimising the Coulomb energy of 8 points (E = 19.675288),
# found numerically (scipy bounded minimisation over the antiprism family).
_THOMSON8_POLAR_RAD: Final = 0.9758833768061763


def thomson_layout_m(count: int, radius_m: float) -> Float64Array:  # shape (count, 3)
    """Receivers on a sphere of ``radius_m`` as the Thomson-problem solution for ``count``.

    - 4: regular tetrahedron (one receiver straight up, -z in FRD).
    - 5: triangular bipyramid (two poles on z, three on the equator, one forward).
    - 6: octahedron (±x, ±y, ±z).
    - 8: square antiprism.

    Parameters
    ----------
    count : int
        One of 4, 5, 6, 8.
    radius_m : float
        Sphere radius (half the paper's wingspan S), metres, > 0.

    Returns
    -------
    ndarray, shape (count, 3)
        Positions in body FRD, metres.
    """
    if count not in THOMSON_COUNTS:
        raise ValueError(f"receiver count must be one of {THOMSON_COUNTS}, got {count}")
    if not radius_m > 0:
        raise ValueError(f"radius_m must be > 0, got {radius_m}")
    if count == 4:
        s = 1.0 / math.sqrt(3.0)
        pts = [[s, s, -s], [s, -s, s], [-s, s, s], [-s, -s, -s]]
    elif count == 5:
        pts = [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]] + [
            [math.cos(a), math.sin(a), 0.0] for a in (0.0, 2 * math.pi / 3, 4 * math.pi / 3)
        ]
    elif count == 6:
        pts = [[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]]
    else:
        t = _THOMSON8_POLAR_RAD
        pts = []
        for k in range(4):
            a = k * math.pi / 2
            pts.append([math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), -math.cos(t)])
            b = a + math.pi / 4
            pts.append([math.sin(t) * math.cos(b), math.sin(t) * math.sin(b), math.cos(t)])
    out: Float64Array = np.asarray(pts, dtype=np.float64)
    out /= np.linalg.norm(out, axis=1, keepdims=True)
    out *= radius_m
    return out


def layout_m(
    kind: Literal["thomson"], count: int, radius_m: float
) -> Float64Array:  # shape (count, 3)
    """Dispatch on a layout name (only ``"thomson"`` today)."""
    if kind != "thomson":
        raise ValueError(f"unknown layout {kind!r}, expected 'thomson'")
    return thomson_layout_m(count, radius_m)


def receivers_from_config(cfg: ReceiversConfig) -> Float64Array:  # shape (s, 3)
    """Receiver positions in body FRD, metres, from ``[receivers]``.

    Explicit ``positions_m`` win; otherwise the ``layout`` with ``count`` receivers on a sphere
    of ``radius_m``. Row order is the receiver slot order of the board protocol.
    """
    if cfg.positions_m:
        pos: Float64Array = np.array(cfg.positions_m, dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(pos)):
            raise ValueError(f"receivers positions_m must be finite, got {cfg.positions_m!r}")
        return pos
    return layout_m(cfg.layout, cfg.count, cfg.radius_m)


def offsets_from_config(cfg: ReceiversConfig) -> Float64Array:  # shape (s,)
    """Per-receiver delay offsets, ticks (reported = true + offset); zeros when not configured."""
    n = len(cfg.positions_m) if cfg.positions_m else cfg.count
    if not cfg.offsets_ticks:
        zeros: Float64Array = np.zeros(n, dtype=np.float64)
        return zeros
    off: Float64Array = np.array(cfg.offsets_ticks, dtype=np.float64)
    if off.shape != (n,) or not np.all(np.isfinite(off)):
        raise ValueError(
            f"receivers offsets_ticks must be {n} finite values, got {cfg.offsets_ticks!r}"
        )
    return off


def quaternion_to_matrix(q: Float64Array) -> Float64Array:  # (..., 4) -> (..., 3, 3)
    """Rotation matrix of unit quaternion(s) ``(w, x, y, z)``; ``R @ v_body = v_ned``."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    r: Float64Array = np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )
    return r


def euler_to_quaternion(roll_rad: float, pitch_rad: float, yaw_rad: float) -> Float64Array:
    """Aerospace ZYX Euler angles (as in MAVLink ATTITUDE) to ``(w, x, y, z)``."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    q: Float64Array = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    return q


def quaternion_multiply(a: Float64Array, b: Float64Array) -> Float64Array:
    """Hamilton product ``a ⊗ b`` of ``(w, x, y, z)`` quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    q: Float64Array = np.array(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ]
    )
    return q


def quaternion_slerp(q0: Float64Array, q1: Float64Array, t: float) -> Float64Array:
    """Spherical interpolation from ``q0`` (t = 0) to ``q1`` (t = 1), shortest path."""
    a = np.asarray(q0, dtype=np.float64) / np.linalg.norm(q0)
    b = np.asarray(q1, dtype=np.float64) / np.linalg.norm(q1)
    dot = float(np.dot(a, b))
    if dot < 0.0:
        b, dot = -b, -dot
    if dot > 0.9995:
        out: Float64Array = a + t * (b - a)
        return out / np.linalg.norm(out)
    theta = math.acos(min(dot, 1.0))
    s = math.sin(theta)
    res: Float64Array = (math.sin((1 - t) * theta) / s) * a + (math.sin(t * theta) / s) * b
    return res


def azimuth_elevation_rad(v_frd: Float64Array) -> tuple[Float64Array, Float64Array]:
    """Azimuth (from forward, positive to the right) and elevation (positive up) of FRD vectors.

    ``v_frd`` has shape (..., 3). Elevation is ``atan2(-z, hypot(x, y))`` since z points down.
    """
    v = np.asarray(v_frd, dtype=np.float64)
    az: Float64Array = np.arctan2(v[..., 1], v[..., 0])
    el: Float64Array = np.arctan2(-v[..., 2], np.hypot(v[..., 0], v[..., 1]))
    return az, el
