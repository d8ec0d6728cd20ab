"""Time-stamped histories of our own attitude, position and altitude, with interpolation.

Stage: pure helper of the tracker. Samples arrive from the autopilot link (host monotonic ns);
packets are placed in the local frame with our attitude and position *at the packet's time*, so
a yawing or tilting drone does not smear its tracks:

Non-finite or absurd samples (beyond 10 000 km, a zero quaternion) are refused.

- attitude: slerp between the two samples around the time; held at the ends (no extrapolation);
- position: linear between samples; beyond the newest, extrapolated with its velocity for at most
  ``_MAX_EXTRAPOLATION_NS``, then held; before the oldest, held;
- altitude: linear between samples, held at the ends; ``None`` when the nearest sample is older
  than ``max_gap_ns`` from the time asked.

Samples are kept for ``history_ns`` behind the newest one. Out-of-order samples are inserted in
place; non-finite samples are refused (counted by the caller).
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from typing import Final

import numpy as np

from uwb_companion.geometry import quaternion_to_matrix
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    Float64Array,
    IntArray,
    OwnPositionSample,
)

__all__ = ["AltitudeHistory", "AttitudeHistory", "PositionHistory"]

_MAX_EXTRAPOLATION_NS: Final = 250_000_000
_MAX_SAMPLES: Final = 4096
_MAX_POSITION_M: Final = 1e7
"""Positions and altitudes beyond this (10 000 km) are refused as nonsense."""
_MAX_SPEED_M_S: Final = 1e4
_MAX_CACHE: Final = 4096
"""Attitude matrices / positions kept per asked time (cleared by every new sample)."""


_BUFFER_ROWS: Final = 256
"""Rows of a series' first buffer (it moves to one twice its length when full)."""

_SMALL: Final = 4
"""Up to this many times, the vectorised lookups loop over the scalar ones (cheaper)."""


def _slerp(q0: Float64Array, q1: Float64Array, t: float) -> Float64Array:
    """``geometry.quaternion_slerp`` of two unit quaternions, in scalar arithmetic."""
    a0, a1, a2, a3 = (float(v) for v in q0)
    b0, b1, b2, b3 = (float(v) for v in q1)
    na = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
    nb = math.sqrt(b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3)
    a0, a1, a2, a3 = a0 / na, a1 / na, a2 / na, a3 / na
    b0, b1, b2, b3 = b0 / nb, b1 / nb, b2 / nb, b3 / nb
    dot = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3
    if dot < 0.0:
        b0, b1, b2, b3, dot = -b0, -b1, -b2, -b3, -dot
    if dot > 0.9995:
        c = [a0 + t * (b0 - a0), a1 + t * (b1 - a1), a2 + t * (b2 - a2), a3 + t * (b3 - a3)]
        n = math.sqrt(sum(v * v for v in c))
        return np.array([v / n for v in c])
    theta = math.acos(min(dot, 1.0))
    s = math.sin(theta)
    ka, kb = math.sin((1 - t) * theta) / s, math.sin(t * theta) / s
    return np.array([ka * a0 + kb * b0, ka * a1 + kb * b1, ka * a2 + kb * b2, ka * a3 + kb * b3])


def _matrix(q: Float64Array) -> Float64Array:
    """``geometry.quaternion_to_matrix`` of one quaternion, in scalar arithmetic."""
    w, x, y, z = (float(v) for v in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


class _Series:
    """Sorted times with a value per time, trimmed to ``history_ns`` behind the newest.

    The values live in a numpy buffer (rows ``[_lo, _lo + n)``), so ``arrays`` hands out views
    instead of stacking every sample at each call (the tracker asks at every update, and a
    50 Hz attitude sample arrives at about every other one). A row once handed out is never
    written again: a sample appended goes past it, one replaced or inserted out of order
    moves the whole series to a new buffer."""

    __slots__ = ("_arrays", "_dim", "_history_ns", "_lo", "_tbuf", "_times", "_vbuf")

    def __init__(self, history_ns: int, dim: int) -> None:
        self._history_ns = history_ns
        self._dim = dim
        self._times: list[int] = []
        self._lo = 0
        self._tbuf: IntArray = np.zeros(_BUFFER_ROWS, dtype=np.int64)
        self._vbuf: Float64Array = np.zeros((_BUFFER_ROWS, dim))
        self._arrays: tuple[IntArray, Float64Array] | None = None

    def arrays(self) -> tuple[IntArray, Float64Array]:
        """Times (n,) and values (n, d) as arrays (views, cached until the next insert)."""
        if self._arrays is None:
            lo, hi = self._lo, self._lo + len(self._times)
            self._arrays = (self._tbuf[lo:hi], self._vbuf[lo:hi])
        return self._arrays

    def brackets(self, t_ns: IntArray) -> tuple[IntArray, IntArray, Float64Array]:
        """``bracket`` of every time in ``t_ns`` (same rule; needs a non-empty series)."""
        times, _ = self.arrays()
        n = times.shape[0]
        j = np.searchsorted(times, t_ns, side="left")
        lo = j == 0
        hi = j >= n
        i = np.clip(j - 1, 0, n - 1)
        j = np.clip(j, 0, n - 1)
        i = np.where(lo, 0, i)
        i = np.where(hi, n - 1, i)
        j = np.where(lo | hi, i, j)
        t0, t1 = times[i], times[j]
        span = np.where(i == j, 1, t1 - t0)
        f: Float64Array = np.where(i == j, 0.0, (t_ns - t0) / span)
        return i, j, f

    def __len__(self) -> int:
        return len(self._times)

    def _move(self, at: int) -> None:
        """The series into a new buffer, with a free row at index ``at`` (``at`` = n: none
        inside, only room at the end)."""
        n = len(self._times)
        rows = max(2 * (n + 1), _BUFFER_ROWS)
        tb = np.zeros(rows, dtype=np.int64)
        vb = np.zeros((rows, self._dim))
        lo = self._lo
        tb[:at], vb[:at] = self._tbuf[lo : lo + at], self._vbuf[lo : lo + at]
        tb[at + 1 : n + 1] = self._tbuf[lo + at : lo + n]
        vb[at + 1 : n + 1] = self._vbuf[lo + at : lo + n]
        self._tbuf, self._vbuf, self._lo = tb, vb, 0

    def insert(self, t_ns: int, value: Sequence[float] | Float64Array) -> None:
        """Add (or replace, at an equal time) the sample ``value`` (d,) at ``t_ns``."""
        times = self._times
        n = len(times)
        self._arrays = None
        if times and t_ns == times[-1]:
            self._move(n)  # not in place: a view handed out keeps its values
            self._vbuf[n - 1] = value
            return
        if not times or t_ns > times[-1]:
            if self._lo + n == self._tbuf.shape[0]:
                self._move(n)
            row = self._lo + n
            self._tbuf[row] = t_ns
            self._vbuf[row] = value
            times.append(t_ns)
        else:
            i = bisect.bisect_left(times, t_ns)
            if times[i] == t_ns:
                self._move(n)
                self._vbuf[i] = value
                return
            self._move(i)
            self._tbuf[i] = t_ns
            self._vbuf[i] = value
            times.insert(i, t_ns)
        horizon = times[-1] - self._history_ns
        drop = 0
        while drop < len(times) - 2 and times[drop + 1] < horizon:
            drop += 1
        drop = max(drop, len(times) - _MAX_SAMPLES)
        if drop > 0:
            del times[:drop]
            self._lo += drop

    def bracket(self, t_ns: int) -> tuple[int, int, float]:
        """Indices (i, j) around ``t_ns`` and the fraction between them (i == j at the ends)."""
        n = len(self._times)
        j = bisect.bisect_left(self._times, t_ns)
        if j == 0:
            return 0, 0, 0.0
        if j >= n:
            return n - 1, n - 1, 0.0
        i = j - 1
        t0, t1 = self._times[i], self._times[j]
        return i, j, (t_ns - t0) / (t1 - t0)

    def time(self, i: int) -> int:
        return self._times[i]

    def value(self, i: int) -> Float64Array:
        out: Float64Array = self._vbuf[self._lo + i]
        return out


class AttitudeHistory:
    """Body FRD -> local NED attitude over time; identity (level, north-facing) when empty."""

    __slots__ = ("_cache", "_series")

    def __init__(self, history_ns: int) -> None:
        self._series = _Series(history_ns, 4)
        self._cache: dict[int, Float64Array] = {}

    def __len__(self) -> int:
        return len(self._series)

    def arrays(self) -> tuple[IntArray, Float64Array]:
        """Sample times (n,) and unit quaternions (n, 4) (cached until the next sample)."""
        return self._series.arrays()

    def push(self, s: AttitudeSample) -> bool:
        """Add a sample; ``False`` (refused) when it is not a finite, non-zero quaternion."""
        try:  # in scalars: numpy's calls on a 4-vector cost ~1 µs each, at 50 Hz
            w, x, y, z = (float(v) for v in s.q_body_to_ned)
        except (TypeError, ValueError):
            return False
        if not (math.isfinite(w) and math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            return False
        scale = max(abs(w), abs(x), abs(y), abs(z))
        if not scale > 1e-6:
            return False
        w, x, y, z = w / scale, x / scale, y / scale, z / scale
        n = math.sqrt(w * w + x * x + y * y + z * z)
        self._series.insert(s.host_time_ns, (w / n, x / n, y / n, z / n))
        self._cache.clear()
        return True

    def quaternion(self, t_ns: int) -> Float64Array:  # (4,)
        """Attitude at ``t_ns`` (slerp between samples, held at the ends)."""
        if not len(self._series):
            return np.array([1.0, 0.0, 0.0, 0.0])
        i, j, f = self._series.bracket(t_ns)
        if i == j:
            return self._series.value(i)
        return _slerp(self._series.value(i), self._series.value(j), f)

    def matrix(self, t_ns: int) -> Float64Array:  # (3, 3), R @ v_body = v_ned
        """Rotation matrix body FRD -> local NED at ``t_ns``."""
        m = self._cache.get(t_ns)
        if m is None:
            if len(self._cache) >= _MAX_CACHE:
                self._cache.clear()
            m = self._cache[t_ns] = (
                _matrix(self.quaternion(t_ns)) if len(self._series) else np.eye(3)
            )
        return m

    def matrices(self, t_ns: IntArray) -> Float64Array:  # (n,) -> (n, 3, 3)
        """``matrix`` of every time in ``t_ns``, vectorised (the same slerp, row by row)."""
        n = t_ns.shape[0]
        if not len(self._series):
            return np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
        times = t_ns.tolist()
        if n <= _SMALL:
            return np.array([self.matrix(t) for t in times]).reshape(n, 3, 3)
        cache = self._cache
        hits = [cache.get(t) for t in times]
        if all(h is not None for h in hits):
            return np.array(hits)
        out = self._matrices(t_ns)
        if len(cache) + n > _MAX_CACHE:
            cache.clear()
        cache.update(zip(times, out, strict=True))
        return out

    def _matrices(self, t_ns: IntArray) -> Float64Array:
        _, vals = self._series.arrays()
        i, j, f = self._series.brackets(t_ns)
        a, b = vals[i], vals[j]
        a = a / np.linalg.norm(a, axis=1, keepdims=True)
        b = b / np.linalg.norm(b, axis=1, keepdims=True)
        dot = np.einsum("ni,ni->n", a, b)
        b = np.where((dot < 0.0)[:, None], -b, b)
        dot = np.abs(dot)
        lin = a + f[:, None] * (b - a)
        lin /= np.linalg.norm(lin, axis=1, keepdims=True)
        theta = np.arccos(np.minimum(dot, 1.0))
        sn = np.sin(theta)
        near = dot > 0.9995
        sn_safe = np.where(near, 1.0, sn)
        sl = (np.sin((1 - f) * theta) / sn_safe)[:, None] * a + (np.sin(f * theta) / sn_safe)[
            :, None
        ] * b
        q = np.where(near[:, None], lin, sl)
        q = np.where((i == j)[:, None], vals[i], q)
        out: Float64Array = quaternion_to_matrix(q)
        return out


class PositionHistory:
    """Our LOCAL_POSITION_NED over time; ``None`` when empty."""

    __slots__ = ("_cache", "_series")

    def __init__(self, history_ns: int) -> None:
        self._series = _Series(history_ns, 6)
        self._cache: dict[int, Float64Array] = {}

    def __len__(self) -> int:
        return len(self._series)

    def arrays(self) -> tuple[IntArray, Float64Array]:
        """Sample times (n,) and position, velocity (n, 6) (cached until the next sample)."""
        return self._series.arrays()

    def push(self, s: OwnPositionSample) -> bool:
        """Add a sample (position and velocity); ``False`` when the position is not finite.

        A non-finite velocity is taken as zero (only extrapolation uses it).
        """
        v = [float(a) for a in (*s.position_ned_m, *s.velocity_ned_m_s)]
        if len(v) != 6 or not all(math.isfinite(a) for a in v[:3]):
            return False
        if max(abs(v[0]), abs(v[1]), abs(v[2])) > _MAX_POSITION_M:
            return False
        for i in range(3, 6):
            if not (math.isfinite(v[i]) and abs(v[i]) < _MAX_SPEED_M_S):
                v[i] = 0.0
        self._series.insert(s.host_time_ns, v)
        self._cache.clear()
        return True

    def position(self, t_ns: int) -> Float64Array | None:  # (3,)
        """Our position at ``t_ns`` in local NED, metres."""
        if not len(self._series):
            return None
        i, j, f = self._series.bracket(t_ns)
        a = self._series.value(i)
        if i != j:
            b = self._series.value(j)
            out: Float64Array = a[:3] + f * (b[:3] - a[:3])
            return out
        dt_ns = t_ns - self._series.time(i)
        if dt_ns > 0:
            dt_s = min(dt_ns, _MAX_EXTRAPOLATION_NS) * 1e-9
            ext: Float64Array = a[:3] + dt_s * a[3:]
            return ext
        held: Float64Array = a[:3].copy()
        return held

    def positions(self, t_ns: IntArray) -> Float64Array | None:  # (n,) -> (n, 3)
        """``position`` of every time in ``t_ns`` (same rules), vectorised."""
        if not len(self._series):
            return None
        asked = t_ns.tolist()
        if len(asked) <= _SMALL:
            return np.array([self.position(t) for t in asked]).reshape(-1, 3)
        cache = self._cache
        hits = [cache.get(t) for t in asked]
        if all(h is not None for h in hits):
            return np.array(hits)
        out = self._positions(t_ns)
        if len(cache) + len(asked) > _MAX_CACHE:
            cache.clear()
        cache.update(zip(asked, out, strict=True))
        return out

    def _positions(self, t_ns: IntArray) -> Float64Array:
        times, vals = self._series.arrays()
        i, j, f = self._series.brackets(t_ns)
        a, b = vals[i], vals[j]
        inner = a[:, :3] + f[:, None] * (b[:, :3] - a[:, :3])
        dt_ns = t_ns - times[i]
        dt_s = np.minimum(dt_ns, _MAX_EXTRAPOLATION_NS) * 1e-9
        ext = a[:, :3] + dt_s[:, None] * a[:, 3:]
        out: Float64Array = np.where(
            (i != j)[:, None], inner, np.where((dt_ns > 0)[:, None], ext, a[:, :3])
        )
        return out


class AltitudeHistory:
    """Our altitude (positive up) over time."""

    __slots__ = ("_max_gap_ns", "_series")

    def __init__(self, history_ns: int, max_gap_ns: int) -> None:
        self._series = _Series(history_ns, 1)
        self._max_gap_ns = max_gap_ns

    def __len__(self) -> int:
        return len(self._series)

    def arrays(self) -> tuple[IntArray, Float64Array]:
        """Sample times (n,) and altitudes (n,) (cached until the next sample)."""
        times, values = self._series.arrays()
        return times, np.ascontiguousarray(values[:, 0])

    def push(self, s: AltitudeSample) -> bool:
        """Add a sample; ``False`` when it is not finite."""
        if not math.isfinite(s.altitude_m) or abs(s.altitude_m) > _MAX_POSITION_M:
            return False
        self._series.insert(s.host_time_ns, (s.altitude_m,))
        return True

    def altitude(self, t_ns: int) -> float | None:
        """Our altitude at ``t_ns``, or ``None`` without a sample within ``max_gap_ns``."""
        if not len(self._series):
            return None
        i, j, f = self._series.bracket(t_ns)
        if i == j:
            if abs(t_ns - self._series.time(i)) > self._max_gap_ns:
                return None
            return float(self._series.value(i)[0])
        a = float(self._series.value(i)[0])
        b = float(self._series.value(j)[0])
        return a + f * (b - a)
