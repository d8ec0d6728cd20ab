"""What a replay read, computed and wrote: :class:`ReplaySummary` (its text and JSON forms) and
the fault-counter rule shared with ``inspect``."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from uwb_companion.replay.truth import TruthError

__all__ = ["ReplaySummary", "is_fault_counter"]

_FAULT_WORDS = (
    "drop",
    "fail",
    "error",
    "bad",
    "timeout",
    "invalid",
    "unlock",
    "lost",
    "mismatch",
    "gap",
    "duplicate",
    "overflow",
    "reboot",
    "unhealthy",
    "without",
    "wrong",
    "empty",
    "incomplete",
    "out_of_order",
    "gated",
    "unknown",
    "implausible",
    "reject",
    "stale",
    "expired",
    "unconfigured",
    "disk_full",
)


def is_fault_counter(name: str) -> bool:
    """Whether a counter name denotes a fault (drops, errors, timeouts, ...)."""
    last = name.rsplit(".", 1)[-1].lower()
    return any(w in last for w in _FAULT_WORDS)


@dataclass(slots=True, kw_only=True)
class ReplaySummary:
    """What a replay read, computed and wrote."""

    inputs: list[str]
    config_source: str
    solver: str
    truncated_inputs: list[str] = field(default_factory=list)
    bad_chunks: int = 0
    file_faults: dict[str, int] = field(default_factory=dict)
    """the inputs' own damage and undecodable content (``McapFile.faults``), summed"""
    frames: int = 0
    steps: int = 0
    arrival_sets: int = 0
    solved: int = 0
    solved_ok: int = 0
    tracks_updated: int = 0
    board_events: int = 0
    mavlink_rx: int = 0
    mavlink_tx: int = 0
    truth_messages: int = 0
    wall_s: float = 0.0
    counters: dict[str, int] = field(default_factory=dict)
    truth: TruthError | None = None
    out: str | None = None
    out_messages: int = 0

    @property
    def faults(self) -> dict[str, int]:
        """Nonzero fault counters of the inputs (``file.*``), the pipeline, assembler, tracker
        and MAVLink decoding."""
        out = {k: v for k, v in sorted(self.counters.items()) if v and is_fault_counter(k)}
        out.update(sorted(self.file_faults.items()))
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-compatible form (``--json``)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "truth"}
        d["faults"] = self.faults
        d["truth"] = None
        if self.truth is not None:
            d["truth"] = {
                k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in dataclasses.asdict(self.truth).items()
            }
        return d

    def text(self) -> str:
        """The human summary."""
        rate_f = self.frames / self.wall_s if self.wall_s > 0 else float("inf")
        rate_p = self.arrival_sets / self.wall_s if self.wall_s > 0 else float("inf")
        lines = [
            f"replayed {', '.join(self.inputs)}"
            + (
                f" (truncated: {', '.join(self.truncated_inputs)})" if self.truncated_inputs else ""
            ),
            f"  config: {self.config_source}; solver: {self.solver}",
            f"  CAN frames {self.frames}, steps {self.steps}, board events {self.board_events}, "
            f"MAVLink rx {self.mavlink_rx}, outputs regenerated {self.mavlink_tx}",
            f"  packets (arrival sets) {self.arrival_sets}, solved {self.solved} "
            f"(ok {self.solved_ok}), track updates {self.tracks_updated}",
            f"  speed: {rate_p:,.0f} packets/s, {rate_f:,.0f} frames/s ({self.wall_s:.2f} s)",
        ]
        if self.bad_chunks:
            lines.append(f"  damaged chunks skipped: {self.bad_chunks}")
        faults = self.faults
        if faults:
            lines.append("  faults: " + ", ".join(f"{k} {v}" for k, v in faults.items()))
        else:
            lines.append("  faults: none")
        t = self.truth
        if t is not None:
            lines.append(
                f"  vs /sim/truth: {t.matched} of {t.solutions} solutions matched; direction error "
                f"RMS {t.direction_rms_deg:.2f} deg (median {t.direction_median_deg:.2f}, "
                f"p95 {t.direction_p95_deg:.2f})"
            )
            if t.range_valid:
                lines.append(
                    f"  range error (range-valid rows, {t.range_valid}): RMS {t.range_rms_m:.2f} m,"
                    f" median |error| {t.range_median_abs_m:.2f} m"
                )
            else:
                lines.append("  range error: no solution had an observable range")
        if self.out is not None:
            lines.append(f"  wrote {self.out} ({self.out_messages} messages)")
        return "\n".join(lines)
