"""Solutions against ``/sim/truth``: direction and range errors (pure).

Inputs: solution rows (a :class:`SolutionLog` filled step by step, or ``/uwb/solutions``
messages) and ``/sim/truth`` messages. A solution matches the truth of the same emitter and seq
nearest in time, within 2 s. Output: :class:`TruthError` (degrees, metres).
"""

from __future__ import annotations

import bisect
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np

__all__ = ["SolutionLog", "TruthError", "truth_errors"]

_TRUTH_MATCH_NS: Final = 2_000_000_000


@dataclass(frozen=True, slots=True, kw_only=True)
class TruthError:
    """Solutions against simulator truth (matched by emitter, seq and nearest time)."""

    solutions: int
    matched: int
    direction_rms_deg: float
    direction_median_deg: float
    direction_p95_deg: float
    range_valid: int
    range_rms_m: float
    range_median_abs_m: float


@dataclass(slots=True)
class SolutionLog:
    """The columns of solutions needed for truth errors, appended per step (compact)."""

    emitter_id: list[Any] = field(default_factory=list)
    seq: list[Any] = field(default_factory=list)
    host_time_ns: list[Any] = field(default_factory=list)
    ok: list[Any] = field(default_factory=list)
    direction: list[Any] = field(default_factory=list)
    range_m: list[Any] = field(default_factory=list)
    range_valid: list[Any] = field(default_factory=list)

    def add(self, sets: Sequence[Any], sol: Any) -> None:
        """Rows of one step (``sets[i]`` answered by row i of ``sol``)."""
        n = min(len(sets), len(sol))
        self.emitter_id.append(np.array([s.emitter_id for s in sets[:n]], dtype=np.int64))
        self.seq.append(np.array([s.seq for s in sets[:n]], dtype=np.int64))
        self.host_time_ns.append(np.array([s.host_time_ns for s in sets[:n]], dtype=np.int64))
        self.ok.append(np.asarray(sol.ok[:n], dtype=bool))
        self.direction.append(np.asarray(sol.direction[:n], dtype=np.float64))
        self.range_m.append(np.asarray(sol.range_m[:n], dtype=np.float64))
        self.range_valid.append(np.asarray(sol.range_valid[:n], dtype=bool))

    def add_rows(self, rows: Sequence[dict[str, Any]]) -> None:
        """Rows as ``/uwb/solutions`` messages."""
        nan3 = [float("nan")] * 3
        self.emitter_id.append(np.array([r["emitter_id"] for r in rows], dtype=np.int64))
        self.seq.append(np.array([r["seq"] for r in rows], dtype=np.int64))
        self.host_time_ns.append(np.array([r["host_time_ns"] for r in rows], dtype=np.int64))
        self.ok.append(np.array([bool(r["ok"]) for r in rows], dtype=bool))
        self.direction.append(
            np.array(
                [[np.nan if v is None else v for v in (r["direction"] or nan3)] for r in rows],
                dtype=np.float64,
            ).reshape(-1, 3)
        )
        self.range_m.append(
            np.array([np.nan if r["range_m"] is None else r["range_m"] for r in rows])
        )
        self.range_valid.append(np.array([bool(r["range_valid"]) for r in rows], dtype=bool))

    def columns(self) -> dict[str, Any]:
        """Concatenated columns."""
        if not self.ok:
            return {
                "emitter_id": np.zeros(0, np.int64),
                "seq": np.zeros(0, np.int64),
                "host_time_ns": np.zeros(0, np.int64),
                "ok": np.zeros(0, bool),
                "direction": np.zeros((0, 3)),
                "range_m": np.zeros(0),
                "range_valid": np.zeros(0, bool),
            }
        return {
            k: np.concatenate(getattr(self, k))
            for k in (
                "emitter_id",
                "seq",
                "host_time_ns",
                "ok",
                "direction",
                "range_m",
                "range_valid",
            )
        }


def truth_errors(
    solutions: SolutionLog | Sequence[dict[str, Any]], truths: Sequence[dict[str, Any]]
) -> TruthError | None:
    """Direction error (ok rows) and range error (range-valid rows) of solutions vs truth.

    ``solutions``: a ``SolutionLog`` or ``/uwb/solutions`` messages; ``truths``: ``/sim/truth``
    messages. A solution matches the truth of the same emitter and seq nearest in time (within
    2 s). ``None`` when there is no truth.
    """
    if not truths:
        return None
    if not isinstance(solutions, SolutionLog):
        log = SolutionLog()
        if solutions:
            log.add_rows(solutions)
        solutions = log
    cols = solutions.columns()
    index: dict[tuple[int, int], tuple[list[int], list[Any]]] = defaultdict(lambda: ([], []))
    for t in sorted(truths, key=lambda d: int(d.get("time_ns", 0))):
        times, items = index[(int(t["emitter_id"]), int(t["seq"]) & 0xFF)]
        times.append(int(t.get("time_ns", 0)))
        items.append(t["position_body_m"])
    ok_idx = np.flatnonzero(cols["ok"])
    rows: list[int] = []  # matched solution rows, and their truth positions
    truth_pos: list[Any] = []
    em, sq, ht = cols["emitter_id"], cols["seq"], cols["host_time_ns"]
    for i in ok_idx.tolist():
        entry = index.get((int(em[i]), int(sq[i])))
        if entry is None:
            continue
        times, items = entry
        t_ns = int(ht[i])
        k = bisect.bisect_left(times, t_ns)
        cands = [j for j in (k - 1, k) if 0 <= j < len(times)]
        best = min(cands, key=lambda j: abs(times[j] - t_ns))
        if abs(times[best] - t_ns) > _TRUTH_MATCH_NS:
            continue
        rows.append(i)
        truth_pos.append(items[best])
    # the errors of every matched row at once
    idx = np.asarray(rows, dtype=np.int64)
    truth = np.asarray(truth_pos, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(cols["direction"], dtype=np.float64).reshape(-1, 3)[idx]
    r_true = np.linalg.norm(truth, axis=1)
    dn = np.linalg.norm(d, axis=1)
    use = (r_true > 0) & np.isfinite(dn) & (dn != 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        c = np.einsum("ij,ij->i", d, truth) / (dn * r_true)
    a = np.degrees(np.arccos(np.clip(c[use], -1.0, 1.0)))
    rv = np.asarray(cols["range_valid"], dtype=bool)[idx] & use
    rm = np.asarray(cols["range_m"], dtype=np.float64)[idx]
    rv &= np.isfinite(rm)
    r = rm[rv] - r_true[rv]
    nan = float("nan")
    return TruthError(
        solutions=len(ok_idx),
        matched=int(a.size),
        direction_rms_deg=float(np.sqrt(np.mean(a**2))) if a.size else nan,
        direction_median_deg=float(np.median(a)) if a.size else nan,
        direction_p95_deg=float(np.percentile(a, 95)) if a.size else nan,
        range_valid=int(r.size),
        range_rms_m=float(np.sqrt(np.mean(r**2))) if r.size else nan,
        range_median_abs_m=float(np.median(np.abs(r))) if r.size else nan,
    )
