"""Calibration inputs: arrival sets -> arrays, and the survey (CSV or simulator truth).

Stage: pure (text and records in, arrays out; the command reads the files).

Survey CSV (``--truth FILE.csv``): one header line, then one row per surveyed instant::

    time_s,x_m,y_m,z_m[,emitter_id]

- ``x_m, y_m, z_m``: the emitter's position relative to our drone in **body FRD** (x forward,
  y right, z down, origin at the centre of the receiver array), metres.
- Time base: ``time_s`` is seconds since the first ``/uwb/can`` frame of the first recording
  given (the recording's own clock, host monotonic); or name the column ``host_time_ns`` to
  give absolute host monotonic nanoseconds (the recordings' log times, ``export``'s
  ``log_time_ns``).
  ``time``/``x``/``y``/``z`` are accepted as short names for the first four columns.
- Each packet takes the position linearly interpolated at its host time; a packet before the
  first or after the last row, or inside a gap between rows longer than ``max_gap_s``, is not
  used. A survey with a single row (per emitter) is a static survey: it holds at all times.
- ``emitter_id`` (optional): the row is the position of that emitter; without it, the rows
  apply to every emitter, so the recording must hold one emitter only (or pick one).

Lines starting with ``#`` and blank lines are ignored.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from uwb_companion.errors import UwbCompanionError
from uwb_companion.model import ArrivalSet
from uwb_companion.timebase import wrap_diff_ticks_array

__all__ = [
    "ArrivalArrays",
    "Survey",
    "SurveyError",
    "arrival_arrays",
    "match_sim_truth",
    "parse_survey_csv",
    "survey_positions",
]

Float64Array = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

_ALIASES: Final = {"time": "time_s", "x": "x_m", "y": "y_m", "z": "z_m", "emitter": "emitter_id"}


class SurveyError(UwbCompanionError):
    """The survey file is malformed or does not cover the recording."""


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class ArrivalArrays:
    """N arrival sets as arrays (row i is set i)."""

    ticks: Float64Array  # (N, s) relative to each row's first usable receiver, NaN = unusable
    emitter_ids: IntArray  # (N,)
    seqs: IntArray  # (N,)
    host_time_ns: IntArray  # (N,)

    def __len__(self) -> int:
        return int(self.ticks.shape[0])


def arrival_arrays(sets: Sequence[ArrivalSet], receivers: int) -> ArrivalArrays:
    """Raw ticks of ``sets`` for ``receivers`` slots, relative to each row's first usable
    receiver (offsets not removed; exact integer differences modulo 2^40). Unhealthy or
    missing receptions are NaN."""
    if not sets:
        return ArrivalArrays(
            ticks=np.empty((0, receivers)),
            emitter_ids=np.empty(0, dtype=np.int64),
            seqs=np.empty(0, dtype=np.int64),
            host_time_ns=np.empty(0, dtype=np.int64),
        )
    n = len(sets)
    raw = np.array([a.ticks[:receivers] for a in sets], dtype=np.int64).reshape(n, receivers)
    usable = np.array([a.usable_mask for a in sets], dtype=np.int64)
    ok = ((usable[:, None] >> np.arange(receivers, dtype=np.int64)[None, :]) & 1).astype(bool)
    ref = raw[np.arange(n), np.argmax(ok, axis=1)]
    # integer differences modulo 2^40 first (exact), then float
    ticks: Float64Array = np.where(
        ok, wrap_diff_ticks_array(raw, ref[:, None]).astype(np.float64), np.nan
    )
    return ArrivalArrays(
        ticks=ticks,
        emitter_ids=np.array([a.emitter_id for a in sets], dtype=np.int64),
        seqs=np.array([a.seq for a in sets], dtype=np.int64),
        host_time_ns=np.array([a.host_time_ns for a in sets], dtype=np.int64),
    )


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Survey:
    """A parsed survey CSV. ``absolute``: times are host ns (else seconds from the start)."""

    times: Float64Array  # (M,) seconds from the start, or host ns when absolute
    positions_m: Float64Array  # (M, 3) body FRD
    emitter_ids: IntArray | None  # (M,) or None (rows apply to every emitter)
    absolute: bool
    source: str


def parse_survey_csv(text: str, source: str = "<survey>") -> Survey:
    """Parse the survey CSV described in the module docstring; errors name line and value."""
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise SurveyError(f"{source}: empty survey (expected a header time_s,x_m,y_m,z_m)")
    reader = csv.reader(io.StringIO("\n".join(lines)))
    header = [_ALIASES.get(h.strip().lower(), h.strip().lower()) for h in next(reader)]
    absolute = "host_time_ns" in header
    tcol = "host_time_ns" if absolute else "time_s"
    need = [tcol, "x_m", "y_m", "z_m"]
    missing = [c for c in need if c not in header]
    if missing:
        raise SurveyError(
            f"{source}: header {','.join(header)!r} lacks {', '.join(missing)}; expected "
            "time_s,x_m,y_m,z_m[,emitter_id] (or host_time_ns instead of time_s)"
        )
    unknown = [c for c in header if c not in (*need, "emitter_id")]
    if unknown:
        raise SurveyError(f"{source}: unknown column(s) {', '.join(unknown)}")
    idx = {c: header.index(c) for c in header}
    has_id = "emitter_id" in idx
    times: list[float] = []
    pos: list[tuple[float, float, float]] = []
    ids: list[int] = []
    for lineno, row in enumerate(reader, start=2):
        if len(row) != len(header):
            raise SurveyError(
                f"{source}: data line {lineno}: {len(row)} fields, expected {len(header)}"
            )
        try:
            t = float(row[idx[tcol]])
            p = (float(row[idx["x_m"]]), float(row[idx["y_m"]]), float(row[idx["z_m"]]))
            if has_id:
                ids.append(int(row[idx["emitter_id"]]))
        except ValueError as exc:
            raise SurveyError(f"{source}: data line {lineno}: {exc}") from exc
        if not (math.isfinite(t) and all(math.isfinite(v) for v in p)):
            raise SurveyError(f"{source}: data line {lineno}: values must be finite, got {row}")
        times.append(t)
        pos.append(p)
    if not times:
        raise SurveyError(f"{source}: no data rows after the header")
    return Survey(
        times=np.asarray(times, dtype=np.float64),
        positions_m=np.asarray(pos, dtype=np.float64).reshape(-1, 3),
        emitter_ids=np.asarray(ids, dtype=np.int64) if has_id else None,
        absolute=absolute,
        source=source,
    )


def _interpolate(
    t_rows: Float64Array, p_rows: Float64Array, t: Float64Array, max_gap: float
) -> Float64Array:
    out: Float64Array = np.full((t.shape[0], 3), np.nan)
    order = np.argsort(t_rows, kind="stable")
    tr, pr = t_rows[order], p_rows[order]
    if tr.shape[0] == 1:
        out[:] = pr[0]
        return out
    k = np.searchsorted(tr, t, side="right")
    inside = (k > 0) & (k < tr.shape[0]) | (t == tr[-1])
    k = np.clip(k, 1, tr.shape[0] - 1)
    t0, t1 = tr[k - 1], tr[k]
    gap_ok = (t1 - t0) <= max_gap
    frac = np.where(t1 > t0, (t - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)
    p = pr[k - 1] + frac[:, None] * (pr[k] - pr[k - 1])
    ok = inside & gap_ok
    out[ok] = p[ok]
    return out


def survey_positions(
    survey: Survey,
    emitter_ids: IntArray,
    host_time_ns: IntArray,
    *,
    start_ns: int,
    max_gap_s: float = 0.5,
) -> Float64Array:
    """The surveyed body-FRD position of each packet, (N, 3); NaN where the survey is silent.

    ``start_ns``: host time of the first ``/uwb/can`` frame (the origin of ``time_s``).
    """
    if survey.absolute:
        t = host_time_ns.astype(np.float64)
        rows_t = survey.times
        gap = max_gap_s * 1e9
    else:
        t = (host_time_ns - start_ns).astype(np.float64) * 1e-9
        rows_t = survey.times
        gap = max_gap_s
    out: Float64Array = np.full((t.shape[0], 3), np.nan)
    if survey.emitter_ids is None:
        heard = sorted({int(e) for e in emitter_ids})
        if len(heard) > 1:
            raise SurveyError(
                f"{survey.source}: the survey has no emitter_id column but the recording holds "
                f"{len(heard)} emitters ({', '.join(map(str, heard))}); add an emitter_id "
                "column or choose one with --emitter"
            )
        return _interpolate(rows_t, survey.positions_m, t, gap)
    for e in np.unique(survey.emitter_ids):
        rows = survey.emitter_ids == e
        pk = emitter_ids == e
        if np.any(pk):
            out[pk] = _interpolate(rows_t[rows], survey.positions_m[rows], t[pk], gap)
    return out


def match_sim_truth(
    truth: Sequence[Mapping[str, Any]],
    arrivals: ArrivalArrays,
    *,
    tolerance_s: float = 0.05,
) -> Float64Array:
    """Body-FRD truth of each arrival set from ``/sim/truth`` messages, (N, 3), NaN = none.

    A truth message is matched on ``(emitter_id, seq)`` and time. The truth's ``time_ns`` may
    be on another clock (the simulator's) than the sets' host time: the constant offset
    between them is found as the most common difference over the ``(emitter_id, seq)``
    candidates, then each set takes the candidate within ``tolerance_s`` of it.
    """
    n = len(arrivals)
    out: Float64Array = np.full((n, 3), np.nan)
    index: dict[tuple[int, int], list[tuple[int, Float64Array]]] = {}
    for m in truth:
        if m.get("lost") or m.get("collided"):
            continue
        try:
            key = (int(m["emitter_id"]), int(m["seq"]))
            t_ns = int(m["time_ns"])
            p = np.asarray(m["position_body_m"], dtype=np.float64).reshape(3)
        except (KeyError, TypeError, ValueError):
            continue
        index.setdefault(key, []).append((t_ns, p))
    if not index or n == 0:
        return out
    diffs: list[int] = []
    step = max(1, n // 2000)
    for i in range(0, n, step):
        for t_ns, _ in index.get((int(arrivals.emitter_ids[i]), int(arrivals.seqs[i])), []):
            diffs.append(int(arrivals.host_time_ns[i]) - t_ns)
    if not diffs:
        return out
    bins = np.round(np.asarray(diffs, dtype=np.float64) / (tolerance_s * 1e9))
    vals, counts = np.unique(bins, return_counts=True)
    mode = vals[np.argmax(counts)]
    near = np.asarray(diffs, dtype=np.float64)[np.abs(bins - mode) <= 1]
    offset_ns = float(np.median(near))
    tol_ns = tolerance_s * 1e9
    for i in range(n):
        best: Float64Array | None = None
        best_err = tol_ns
        for t_ns, p in index.get((int(arrivals.emitter_ids[i]), int(arrivals.seqs[i])), []):
            err = abs(int(arrivals.host_time_ns[i]) - t_ns - offset_ns)
            if err <= best_err:
                best, best_err = p, err
        if best is not None:
            out[i] = best
    return out
