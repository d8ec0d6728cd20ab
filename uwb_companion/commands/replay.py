"""``uwb-companion replay IN.mcap [...] [--out OUT.mcap] [--solver ...] [--config FILE]``.

Feeds a recording's ``/uwb/can`` through the same ``Pipeline`` as the daemon (decode -> assemble
-> solve -> track), synchronously and as fast as possible, and writes every derived channel to
OUT. Works on ``.part`` and truncated files (every complete chunk is used).

Exactness: frames are grouped into steps by the ``publish_time`` the recorder stored (the
``now_ns`` of the live step), so the assembler sees the same batches and timeouts as live, and
``/uwb/solutions`` comes out byte-identical with the same config (the golden test). Attitude,
position and altitude recorded on ``/mavlink/rx`` are decoded and pushed to the tracker in file
order, i.e. interleaved with the steps as the daemon saw them, and stamped exactly as the link
stamped them (``MavlinkSampleDecoder``: HEARTBEAT target, TIMESYNC from the recorded requests
and replies), so ``/uwb/tracks`` reproduces too.

The config is, in order: ``--config FILE``, the config recorded in the input's metadata, the
defaults. The summary gives packets, solves, fault counters and, when ``/sim/truth`` is present,
the direction and range errors against it.
"""

from __future__ import annotations

import argparse
import bisect
import contextlib
import dataclasses
import json
import logging
import math
import sys
import time
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uwb_companion import __version__
from uwb_companion.config import (
    Config,
    config_to_dict,
    load_config,
    parse_config,
    removed_keys_in,
)
from uwb_companion.errors import ConfigError, DecodeError, SourceError
from uwb_companion.geometry import euler_to_quaternion
from uwb_companion.io import mcap_source
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile, read_metadata
from uwb_companion.io.recorder import RecordingFile, open_recording
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    OwnPositionSample,
    RawCanFrame,
)
from uwb_companion.pipeline import Pipeline, take_rows

__all__ = [
    "MavlinkSampleDecoder",
    "OutputsReplay",
    "ReplaySummary",
    "SolutionLog",
    "TruthError",
    "add_arguments",
    "is_fault_counter",
    "replay",
    "run",
    "truth_errors",
]

_logger = logging.getLogger(__name__)

SCENE_INTERVAL_NS = 100_000_000  # /viz/scene at 10 Hz of recording time
DIAG_INTERVAL_NS = 1_000_000_000  # /diagnostics at 1 Hz of recording time
REPLAY_WINDOW_SETS = 2048  # arrival sets solved together (rows are batch-independent)
_QUATERNION_PREFERRED_NS = 500_000_000  # ATTITUDE is ignored this soon after a quaternion
_TRUTH_MATCH_NS = 2_000_000_000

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


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``replay``."""
    parser.add_argument(
        "inputs",
        nargs="+",
        type=Path,
        metavar="IN.mcap",
        help="recording(s) to replay, in order (.part and truncated files are accepted)",
    )
    parser.add_argument(
        "--out", type=Path, default=None, help="write every derived channel to this MCAP file"
    )
    parser.add_argument(
        "--solver",
        choices=["default", "nelder-mead"],
        default=None,
        help="solver method (default: the config's [solver].method)",
    )
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="config file (default: the config recorded in the input, else the defaults)",
    )
    parser.add_argument(
        "--json", action="store_true", help="print the summary as JSON instead of text"
    )
    parser.add_argument(
        "--no-mavlink-outputs",
        action="store_true",
        help="do not regenerate the track outputs on OUT's /mavlink/tx",
    )


# --------------------------------------------------------------------------------------------
# MAVLink samples for the tracker


class MavlinkSampleDecoder:
    """Recorded ``/mavlink/rx`` packets -> attitude, position and altitude samples, exactly as
    ``io/mavlink_link.AutopilotLink`` made them live.

    The same rules, in the same order: the autopilot is learned from its HEARTBEAT (not a GCS
    id, not ``MAV_AUTOPILOT_INVALID``) and only its messages are used; TIMESYNC replies feed a
    ``TimesyncEstimator``; each sample's stamp is its ``time_boot_ms`` mapped to host time once
    the offset is known (else the receive time, also when implausible); ATTITUDE is used only
    while no ATTITUDE_QUATERNION came for 0.5 s. The recorded receive time of each packet is the
    link's ``now``, so the stamps, and with them the tracks, reproduce.
    """

    def __init__(self, own_system_id: int = 0, own_component_id: int = 191) -> None:
        # The link's own thresholds, so they are kept in one place (the link).
        from uwb_companion.io.mavlink_link import (
            _GCS_SYSID,
            _QUATERNION_PREFERRED_NS,
            _STAMP_FUTURE_TOLERANCE_NS,
            _STAMP_MAX_AGE_NS,
        )
        from uwb_companion.outputs import dialect
        from uwb_companion.outputs.timesync import TimesyncEstimator

        self._dialect = dialect
        self._codec = dialect.MAVLink(None, 0, 0)
        self._codec.robust_parsing = True
        self._timesync = TimesyncEstimator()
        self._tx_codec = dialect.MAVLink(None, 0, 0)
        self._tx_codec.robust_parsing = True
        self._quaternion_preferred_ns: int = _QUATERNION_PREFERRED_NS
        self._stamp_max_age_ns: int = _STAMP_MAX_AGE_NS
        self._stamp_future_ns: int = _STAMP_FUTURE_TOLERANCE_NS
        self._gcs_sysid: int = _GCS_SYSID
        self._own_system_id = own_system_id
        self._own_component_id = own_component_id
        self._target_system: int | None = own_system_id or None  # as the link: preset by config
        self._target_component: int | None = None
        self._last_q_ns: int | None = None
        self.counts: Counter[str] = Counter()

    @property
    def target(self) -> tuple[int, int] | None:
        """The autopilot's (system id, component id), once its HEARTBEAT was seen."""
        if self._target_system is None or self._target_component is None:
            return None
        return self._target_system, self._target_component

    def decode(
        self, data: bytes, t_ns: int
    ) -> list[AttitudeSample | OwnPositionSample | AltitudeSample]:
        """The samples in one recorded packet (usually zero or one)."""
        d = self._dialect
        try:
            msgs = self._codec.parse_buffer(data) or []
        except (d.MAVError, ValueError, IndexError, TypeError, OverflowError) as exc:
            self.counts["mavlink_parse_errors"] += 1
            _logger.debug("replay: MAVLink parse error: %r", exc)
            self._codec = d.MAVLink(None, 0, 0)
            self._codec.robust_parsing = True
            return []
        out: list[AttitudeSample | OwnPositionSample | AltitudeSample] = []
        for msg in msgs:
            s = self._sample(msg, t_ns)
            if s is not None:
                out.append(s)
        return out

    def on_sent(self, data: bytes) -> None:
        """A recorded ``/mavlink/tx`` packet: our TIMESYNC requests arm the estimator."""
        d = self._dialect
        try:
            msgs = self._tx_codec.parse_buffer(data) or []
        except (d.MAVError, ValueError, IndexError, TypeError, OverflowError):
            self._tx_codec = d.MAVLink(None, 0, 0)
            self._tx_codec.robust_parsing = True
            return
        for msg in msgs:
            if isinstance(msg, d.MAVLink_timesync_message) and int(msg.tc1) == 0:
                self._timesync.request(int(msg.ts1))

    def _stamp(self, time_boot_ms: int, now: int) -> int:
        ap_ns = int(time_boot_ms) * 1_000_000
        ts = self._timesync
        host = ts.to_host_ns(ap_ns) if ts.synced else None
        ts.on_stamp(ap_ns, now)
        if host is None:
            return now
        if host > now:
            if host - now > self._stamp_future_ns:
                self.counts["mavlink_stamp_implausible"] += 1
            return now
        if now - host > self._stamp_max_age_ns:
            self.counts["mavlink_stamp_implausible"] += 1
            return now
        return host

    def _sample(
        self, msg: Any, now: int
    ) -> AttitudeSample | OwnPositionSample | AltitudeSample | None:
        d = self._dialect
        if isinstance(msg, d.MAVLink_bad_data):
            self.counts["mavlink_bad_data"] += 1
            return None
        if isinstance(msg, d.MAVLink_unknown):
            return None
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        # Our own packets echoed back (the link's codec takes the vehicle's sysid once learned).
        own_sys = self._target_system or self._own_system_id
        if src_sys == own_sys and src_comp == self._own_component_id:
            return None
        if (
            isinstance(msg, d.MAVLink_heartbeat_message)
            and msg.autopilot != d.MAV_AUTOPILOT_INVALID
            and src_sys != self._gcs_sysid
        ):
            if self._target_system is None:
                self._target_system = src_sys
            if src_sys == self._target_system and self._target_component is None:
                self._target_component = src_comp
        if src_sys != self._target_system or src_comp != self._target_component:
            return None
        name = msg.get_type()
        if name == "ATTITUDE_QUATERNION":
            q = (float(msg.q1), float(msg.q2), float(msg.q3), float(msg.q4))
            n = math.sqrt(sum(v * v for v in q))
            if not math.isfinite(n) or n < 1e-6:
                self.counts["mavlink_invalid_values"] += 1
                return None
            self._last_q_ns = now
            self.counts["attitude_samples"] += 1
            return AttitudeSample(
                host_time_ns=self._stamp(msg.time_boot_ms, now),
                q_body_to_ned=(q[0] / n, q[1] / n, q[2] / n, q[3] / n),
            )
        if name == "ATTITUDE":
            if (
                self._last_q_ns is not None
                and now - self._last_q_ns < self._quaternion_preferred_ns
            ):
                return None
            angles = (float(msg.roll), float(msg.pitch), float(msg.yaw))
            if not all(math.isfinite(a) for a in angles):
                self.counts["mavlink_invalid_values"] += 1
                return None
            qa = euler_to_quaternion(*angles)
            self.counts["attitude_samples"] += 1
            return AttitudeSample(
                host_time_ns=self._stamp(msg.time_boot_ms, now),
                q_body_to_ned=(float(qa[0]), float(qa[1]), float(qa[2]), float(qa[3])),
            )
        if name == "LOCAL_POSITION_NED":
            v = [float(x) for x in (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)]
            if not all(math.isfinite(x) for x in v):
                self.counts["mavlink_invalid_values"] += 1
                return None
            self.counts["position_samples"] += 1
            return OwnPositionSample(
                host_time_ns=self._stamp(msg.time_boot_ms, now),
                position_ned_m=(v[0], v[1], v[2]),
                velocity_ned_m_s=(v[3], v[4], v[5]),
            )
        if name == "ALTITUDE":
            alt = float(msg.altitude_amsl)
            if not math.isfinite(alt):
                alt = float(msg.altitude_local)
            if not math.isfinite(alt):
                self.counts["mavlink_invalid_values"] += 1
                return None
            stamp = now
            if msg.time_usec:
                stamp = self._stamp(int(msg.time_usec) // 1000, now)
            self.counts["altitude_samples"] += 1
            return AltitudeSample(host_time_ns=stamp, altitude_m=alt)
        if name == "TIMESYNC":
            tc1, ts1 = int(msg.tc1), int(msg.ts1)
            if tc1 != 0 and not self._timesync.on_reply(tc1, ts1, now):
                self.counts["mavlink_timesync_ignored"] += 1
        return None


class OutputsReplay:
    """What the autopilot link would have sent: the pure ``OutputScheduler`` driven at the
    recording's time, its messages packed with the dialect codec (``/mavlink/tx`` of OUT).

    Only the track outputs (OBSTACLE_DISTANCE_3D, OBSTACLE_DISTANCE, UWB_NEIGHBOUR) are
    regenerated, stamped with host time (no TIMESYNC), from the system id in the config (else
    the autopilot's seen on ``/mavlink/rx``, else 1); HEARTBEAT, commands and STATUSTEXT are not.
    """

    def __init__(self, cfg: Config) -> None:
        from uwb_companion.outputs import dialect
        from uwb_companion.outputs.scheduler import OutputScheduler

        self._dialect = dialect
        self._cfg = cfg.mavlink
        self._scheduler: OutputScheduler | None = None
        self._make = OutputScheduler
        self._codec: Any = None
        self.messages = 0

    def poll(self, pipe: Pipeline, now_ns: int, sysid: int | None) -> list[tuple[str, bytes]]:
        """``(name, packet)`` of the outputs due at ``now_ns``."""
        if self._scheduler is None:
            self._scheduler = self._make(self._cfg, start_ns=now_ns)
            sid = self._cfg.system_id or sysid or 1
            self._codec = self._dialect.MAVLink(None, sid, self._cfg.component_id)
        if self._scheduler.next_due_ns() > now_ns:
            return []
        planned = self._scheduler.poll(
            now_ns,
            pipe.tracks(now_ns),
            time_boot_ms=now_ns // 1_000_000,
            time_usec=now_ns // 1_000,
            autopilot_time=False,
        )
        out = []
        for item in planned:
            buf = bytes(item.message.pack(self._codec))
            self._codec.seq = (self._codec.seq + 1) % 256
            out.append((item.message.get_type(), buf))
        self.messages += len(out)
        return out

    def counters(self) -> dict[str, int]:
        """The scheduler's counters."""
        return {} if self._scheduler is None else dict(self._scheduler.counters())


# --------------------------------------------------------------------------------------------
# Errors against /sim/truth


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


# --------------------------------------------------------------------------------------------
# The replay


@dataclass(slots=True, kw_only=True)
class ReplaySummary:
    """What a replay read, computed and wrote."""

    inputs: list[str]
    config_source: str
    solver: str
    truncated_inputs: list[str] = field(default_factory=list)
    bad_chunks: int = 0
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
        """Nonzero fault counters of the pipeline, assembler, tracker and MAVLink decoding."""
        return {k: v for k, v in sorted(self.counters.items()) if v and is_fault_counter(k)}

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


def _recorded_config(path: Path) -> Config | None:
    try:
        md = read_metadata(path)
    except SourceError:
        return None
    text = md.get("run", {}).get("config")
    if not text:
        return None
    try:
        table = json.loads(text)
    except ValueError as exc:
        raise ConfigError(f"{path}: the recorded config is not valid JSON: {exc}") from exc
    dropped = removed_keys_in(table)
    if dropped:
        _logger.info(
            "%s: the recorded config has keys this version removed, ignored: %s",
            path,
            ", ".join(dropped),
        )
    try:
        return parse_config(table, f"{path} (recorded config)", recorded=True)
    except ConfigError as exc:
        raise ConfigError(
            f"{exc} (the recording was made by uwb-companion "
            f"{md.get('run', {}).get('software_version', '?')}; pass --config FILE to replay "
            "with a config this version accepts)"
        ) from exc


def resolve_config(inputs: Sequence[Path], config: Path | None) -> Config:
    """``--config``, else the first input's recorded config, else the defaults."""
    if config is not None:
        return load_config(config)
    for p in inputs:
        cfg = _recorded_config(p)
        if cfg is not None:
            return cfg
    _logger.warning("no config recorded in %s: replaying with the defaults", inputs[0])
    return Config()


def replay(
    inputs: Sequence[Path],
    cfg: Config,
    *,
    out: Path | None = None,
    solver: str | None = None,
    mavlink_outputs: bool = True,
) -> ReplaySummary:
    """Replay ``inputs`` through a fresh ``Pipeline(cfg)``; optionally write OUT.

    With ``mavlink_outputs``, OUT's ``/mavlink/tx`` holds the track outputs the link would have
    sent (see ``OutputsReplay``)."""
    method = solver or cfg.solver.method
    Pipeline.warm_up()  # compile or load the kernels before the clock starts
    mcap_source.warm_up()
    pipe = Pipeline(cfg, solver_method=method)
    summary = ReplaySummary(
        inputs=[str(p) for p in inputs], config_source=cfg.source, solver=method
    )
    mav = MavlinkSampleDecoder(cfg.mavlink.system_id, cfg.mavlink.component_id)
    outputs = OutputsReplay(cfg) if mavlink_outputs else None
    writer: RecordingFile | None = None
    if out is not None:
        md = {}
        with_md = read_metadata(inputs[0]) if inputs else {}
        md.update(with_md.get("run", {}))
        md.update(
            {
                "replay_of": ",".join(p.name for p in inputs),
                "replay_solver": method,
                "replay_software_version": __version__,
                "config": json.dumps(config_to_dict(cfg), sort_keys=True),
                "config_source": cfg.source,
            }
        )
        out.parent.mkdir(parents=True, exist_ok=True)
        writer = open_recording(out, md, cfg.recording)
    receivers_m = pipe.receivers_m
    solutions_seen = SolutionLog()
    truths: list[dict[str, Any]] = []
    pending: list[RawCanFrame] = []
    pending_now: int | None = None
    next_scene: int | None = None
    next_diag: int | None = None
    last_now = 0

    # A window of assembled steps (and the autopilot samples between them, in order) whose
    # arrival sets are solved together as one large batch before the steps are finished: the
    # solver's rows do not depend on the batch, so this is exact, and much faster than
    # solving each recorded step's few packets on their own.
    window: list[tuple[Any, ...]] = []
    window_sets = 0

    def run_step() -> None:
        nonlocal pending, pending_now, window_sets
        if pending_now is None:
            return
        now = pending_now
        frames, pending, pending_now = pending, [], None
        sets, board = pipe.assemble(frames, now)
        window.append(("step", frames, now, sets, board))
        window_sets += len(sets)
        if window_sets >= REPLAY_WINDOW_SETS:
            flush_window()

    def flush_window() -> None:
        nonlocal window, window_sets
        items, window, window_sets = window, [], 0
        all_sets = [st for it in items if it[0] == "step" for st in it[3]]
        sol_all = pipe.solve(all_sets) if all_sets else None
        k = 0
        for it in items:
            if it[0] == "step":
                _, frames, now, sets, board = it
                sol = None
                if sets and sol_all is not None:
                    sol = take_rows(sol_all, k, k + len(sets))
                    k += len(sets)
                finish_step(frames, now, sets, board, sol)
            else:
                for smp in it[1]:
                    if isinstance(smp, AttitudeSample):
                        pipe.push_attitude(smp)
                    elif isinstance(smp, OwnPositionSample):
                        pipe.push_position(smp)
                    else:
                        pipe.push_altitude(smp)

    def finish_step(frames: list[RawCanFrame], now: int, sets: Any, board: Any, sol: Any) -> None:
        nonlocal next_scene, next_diag, last_now
        res = pipe.finish(frames, sets, board, sol)
        last_now = now
        summary.steps += 1
        summary.frames += len(frames)
        summary.arrival_sets += len(res.arrival_sets)
        summary.board_events += len(res.board_events)
        summary.tracks_updated += len(res.tracks)
        if res.solutions is not None:
            summary.solved += len(res.solved_sets)
            summary.solved_ok += int(np.count_nonzero(res.solutions.ok))
            solutions_seen.add(res.solved_sets, res.solutions)
        if writer is not None:
            writer.write_step(res, now)
        # The queries of the tracker (outputs, scene) run with or without OUT: the tracker drops
        # timed-out tracks when asked, so the same queries keep the same tracks.
        if outputs is not None:
            target = mav.target
            for name, buf in outputs.poll(pipe, now, target[0] if target else None):
                if writer is not None:
                    writer.write_mavlink("tx", buf, name, now)
        if next_scene is None or now >= next_scene:
            tracks_now = pipe.tracks(now)
            if writer is not None:
                writer.write_scene(tracks_now, receivers_m, now)
            next_scene = now + SCENE_INTERVAL_NS
        if writer is not None and (next_diag is None or now >= next_diag):
            if next_diag is not None:
                writer.write_diagnostics(_counters(pipe, mav), now, {"replay": 1})
            next_diag = now + DIAG_INTERVAL_NS

    t0 = time.perf_counter()
    try:
        for path in inputs:
            mf = McapFile(path)
            topics = [
                sc.TOPIC_CAN, sc.TOPIC_MAVLINK_RX, sc.TOPIC_MAVLINK_TX, sc.TOPIC_TRUTH,
                sc.TOPIC_STEPS,
            ]  # fmt: skip
            for m in mf.messages(topics):
                topic = m.topic
                if topic == sc.TOPIC_MAVLINK_TX:
                    # Not copied (OUT's /mavlink/tx is regenerated); our TIMESYNC requests
                    # are needed to stamp the autopilot's samples as the link did.
                    with contextlib.suppress(DecodeError):
                        name, data = sc.decode_mavlink(m.data)
                        if name == "TIMESYNC":  # the other ~all are outputs: not parsed
                            mav.on_sent(data)
                    continue
                if topic == sc.TOPIC_CAN:
                    try:
                        frame = sc.decode_can(m.data, m.log_time_ns)
                    except DecodeError as exc:
                        _logger.debug("replay: %s", exc)
                        continue
                    if pending_now is not None and m.publish_time_ns != pending_now:
                        run_step()
                    pending.append(frame)
                    pending_now = m.publish_time_ns
                elif topic == sc.TOPIC_STEPS:
                    # a live step that read no frame but released sets (a set that waited for
                    # its payload, protocol 2): run it, empty, at its time
                    run_step()
                    pending_now = m.publish_time_ns
                    run_step()
                elif topic == sc.TOPIC_MAVLINK_RX:
                    run_step()
                    try:
                        name, data = sc.decode_mavlink(m.data)
                    except DecodeError:
                        continue
                    summary.mavlink_rx += 1
                    # decoded now (the stamping follows the recorded TIMESYNC in file order),
                    # pushed to the tracker in order with the steps of the window
                    window.append(("rx", list(mav.decode(data, m.log_time_ns))))
                    if writer is not None:
                        writer.write_mavlink("rx", data, name, m.log_time_ns)
                else:
                    try:
                        truth = m.decode()
                    except DecodeError:
                        continue
                    summary.truth_messages += 1
                    truths.append(truth)
                    if writer is not None:  # the recorded JSON, copied as it is
                        writer.add(sc.TOPIC_TRUTH, m.log_time_ns, m.data, m.log_time_ns)
            run_step()
            flush_window()
            if mf.truncated:
                summary.truncated_inputs.append(str(path))
            summary.bad_chunks += mf.bad_chunks
        summary.wall_s = time.perf_counter() - t0
        summary.counters = _counters(pipe, mav)
        if outputs is not None:
            summary.counters.update({f"outputs.{k}": v for k, v in outputs.counters().items()})
            summary.mavlink_tx = outputs.messages
        if writer is not None:
            writer.write_diagnostics(summary.counters, last_now, {"replay": 1})
            writer.finish(fsync=False)
            summary.out = str(out)
            summary.out_messages = writer.messages
            writer = None
    finally:
        if writer is not None:
            writer.stream.close()
    summary.truth = truth_errors(solutions_seen, truths)
    return summary


def _counters(pipe: Pipeline, mav: MavlinkSampleDecoder) -> dict[str, int]:
    c = dict(pipe.counters())
    c.update({f"replay.{k}": v for k, v in mav.counts.items()})
    return c


def run(args: argparse.Namespace) -> int:
    """Entry point of ``uwb-companion replay``."""
    inputs: list[Path] = list(args.inputs)
    for p in inputs:
        if not p.is_file():
            print(f"uwb-companion replay: {p}: no such file", file=sys.stderr)
            return 1
    cfg = resolve_config(inputs, args.config)
    try:
        summary = replay(
            inputs,
            cfg,
            out=args.out,
            solver=args.solver,
            mavlink_outputs=not args.no_mavlink_outputs,
        )
    except SourceError as exc:
        print(f"uwb-companion replay: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary.to_dict(), indent=2, sort_keys=True))
    else:
        print(summary.text())
    return 0
