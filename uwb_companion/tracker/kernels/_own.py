"""Own state at one time: the interpolation of the histories (``history.py``), compiled.

Part of :mod:`uwb_companion.tracker.kernels` (see there for the state layout)."""

from __future__ import annotations

import math

import numpy as np

from uwb_companion._jit import jit
from uwb_companion.model import Float64Array, IntArray
from uwb_companion.tracker.kernels._layout import _MAX_EXTRAPOLATION_NS


@jit(inline=True)
def _bracket(times: IntArray, t: int) -> tuple[int, int, float]:
    """``history._Series.bracket`` (needs a non-empty series)."""
    n = times.shape[0]
    j = int(np.searchsorted(times, t))
    if j == 0:
        return 0, 0, 0.0
    if j >= n:
        return n - 1, n - 1, 0.0
    i = j - 1
    return i, j, (t - times[i]) / (times[j] - times[i])


@jit
def _own_at(pos_t: IntArray, pos_v: Float64Array, use_own: bool, t: int, out: Float64Array) -> None:
    """Our position at ``t`` (``PositionHistory.position``); zeros without samples or with
    ``use_own_motion`` off."""
    if not use_own or pos_t.shape[0] == 0:
        out[0] = out[1] = out[2] = 0.0
        return
    i, j, f = _bracket(pos_t, t)
    if i != j:
        for c in range(3):
            out[c] = pos_v[i, c] + f * (pos_v[j, c] - pos_v[i, c])
        return
    dt_ns = t - pos_t[i]
    if dt_ns > 0:
        dt_s = min(dt_ns, _MAX_EXTRAPOLATION_NS) * 1e-9
        for c in range(3):
            out[c] = pos_v[i, c] + dt_s * pos_v[i, 3 + c]
    else:
        for c in range(3):
            out[c] = pos_v[i, c]


@jit(inline=True)
def _own_velocity_at(
    pos_t: IntArray, pos_v: Float64Array, use_own: bool, t: int, out: Float64Array
) -> bool:
    """Our velocity at ``t`` (LOCAL_POSITION_NED's, interpolated between its samples, the
    last one held for ``_MAX_EXTRAPOLATION_NS``); False (``out`` zeros) without a sample near
    ``t`` or with ``use_own_motion`` off."""
    out[0] = out[1] = out[2] = 0.0
    if not use_own or pos_t.shape[0] == 0:
        return False
    i, j, f = _bracket(pos_t, t)
    if i != j:
        for c in range(3):
            out[c] = pos_v[i, 3 + c] + f * (pos_v[j, 3 + c] - pos_v[i, 3 + c])
        return True
    if abs(t - pos_t[i]) > _MAX_EXTRAPOLATION_NS:
        return False
    for c in range(3):
        out[c] = pos_v[i, 3 + c]
    return True


@jit
def _altitude_at(alt_t: IntArray, alt_v: Float64Array, max_gap_ns: int, t: int) -> float:
    """``AltitudeHistory.altitude`` (NaN for ``None``)."""
    if alt_t.shape[0] == 0:
        return math.nan
    i, j, f = _bracket(alt_t, t)
    if i == j:
        if abs(t - alt_t[i]) > max_gap_ns:
            return math.nan
        return float(alt_v[i])
    a, b = alt_v[i], alt_v[j]
    return float(a + f * (b - a))


@jit
def _matrix_at(att_t: IntArray, att_q: Float64Array, t: int, R: Float64Array) -> None:
    """``AttitudeHistory.matrix``: body FRD -> local NED at ``t`` (slerp, held at the ends)."""
    if att_t.shape[0] == 0:
        for r in range(3):
            for c in range(3):
                R[r, c] = 1.0 if r == c else 0.0
        return
    i, j, f = _bracket(att_t, t)
    w, x, y, z = att_q[i, 0], att_q[i, 1], att_q[i, 2], att_q[i, 3]
    if i != j:
        a0, a1, a2, a3 = w, x, y, z
        b0, b1, b2, b3 = att_q[j, 0], att_q[j, 1], att_q[j, 2], att_q[j, 3]
        na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
        nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3)
        a0, a1, a2, a3 = a0 / na, a1 / na, a2 / na, a3 / na
        b0, b1, b2, b3 = b0 / nb, b1 / nb, b2 / nb, b3 / nb
        dot = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
        if dot < 0.0:
            b0, b1, b2, b3, dot = -b0, -b1, -b2, -b3, -dot
        if dot > 0.9995:
            w, x = a0 + f * (b0 - a0), a1 + f * (b1 - a1)
            y, z = a2 + f * (b2 - a2), a3 + f * (b3 - a3)
            n = math.sqrt(w * w + x * x + y * y + z * z)
            w, x, y, z = w / n, x / n, y / n, z / n
        else:
            theta = math.acos(min(dot, 1.0))
            s = math.sin(theta)
            ka, kb = math.sin((1 - f) * theta) / s, math.sin(f * theta) / s
            w, x = ka * a0 + kb * b0, ka * a1 + kb * b1
            y, z = ka * a2 + kb * b2, ka * a3 + kb * b3
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@jit
def _tangent_basis(ux: float, uy: float, uz: float, out: Float64Array) -> None:
    """``mixture.tangent_basis`` into ``out`` (3, 2)."""
    if abs(ux) < 0.9:
        e1x, e1y, e1z = 0.0, uz, -uy
    else:
        e1x, e1y, e1z = -uz, 0.0, ux
    n = math.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / n, e1y / n, e1z / n
    out[0, 0], out[1, 0], out[2, 0] = e1x, e1y, e1z
    out[0, 1] = uy * e1z - uz * e1y
    out[1, 1] = uz * e1x - ux * e1z
    out[2, 1] = ux * e1y - uy * e1x
