"""The replay: a recording's ``/uwb/can`` through a fresh ``Pipeline``, synchronously.

Exactness: frames are grouped into steps by the ``publish_time`` the recorder stored (the
``now_ns`` of the live step), so the assembler sees the same batches and timeouts as live, and
``/uwb/solutions`` comes out byte-identical with the same config (the golden tests). A
``/uwb/steps`` record is a live step that read no frame but released sets (a set that waited
for its payload): it runs as an empty step at its time. Attitude, position and altitude
recorded on ``/mavlink/rx`` are decoded as the link decoded them (:class:`RecordedAutopilot`)
and pushed to the tracker in file order, i.e. interleaved with the steps as the daemon saw
them, so ``/uwb/tracks`` reproduces too.

Speed: assembled steps, and the autopilot samples between them, gather in a window of typed
items (:class:`AssembledStep`, :class:`AutopilotSamples`) whose arrival sets are solved as one
batch (``WINDOW_SETS``) before the steps are finished in order: solver rows do not depend on
the batch, so this is exact, and much faster than solving each step's few packets alone.

Recording time drives the derived channels: ``/viz/scene`` every ``SCENE_INTERVAL_NS`` (the
daemon's cadence), ``/diagnostics`` every ``DIAG_INTERVAL_NS``.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from uwb_companion import __version__
from uwb_companion.autopilot_inbound import Sample
from uwb_companion.config import Config, config_to_dict, load_config, parse_config, removed_keys_in
from uwb_companion.errors import ConfigError, DecodeError, SourceError
from uwb_companion.io import mcap_source
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile, RecordedMessage, read_metadata
from uwb_companion.io.recorder import RecordingFile, open_recording
from uwb_companion.model import (
    ArrivalSet,
    AttitudeSample,
    OwnPositionSample,
    RawCanFrame,
    Solutions,
)
from uwb_companion.pipeline import BoardReport, Pipeline, take_rows
from uwb_companion.replay.autopilot import RecordedAutopilot
from uwb_companion.replay.outputs import OutputsReplay
from uwb_companion.replay.summary import ReplaySummary
from uwb_companion.replay.truth import SolutionLog, truth_errors

__all__ = [
    "DIAG_INTERVAL_NS",
    "SCENE_INTERVAL_NS",
    "WINDOW_SETS",
    "AssembledStep",
    "AutopilotSamples",
    "Replayer",
    "replay",
    "resolve_config",
]

_logger = logging.getLogger(__name__)

SCENE_INTERVAL_NS: Final = 100_000_000
"""``/viz/scene`` at 10 Hz of recording time: the daemon's cadence, and replay's."""
DIAG_INTERVAL_NS: Final = 1_000_000_000
"""``/diagnostics`` of a replay's OUT at 1 Hz of recording time."""
WINDOW_SETS: Final = 2048
"""Arrival sets solved together (rows are batch-independent)."""

_TOPICS: Final = (
    sc.TOPIC_CAN,
    sc.TOPIC_MAVLINK_RX,
    sc.TOPIC_MAVLINK_TX,
    sc.TOPIC_TRUTH,
    sc.TOPIC_STEPS,
)


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class AssembledStep:
    """A recorded step, assembled, waiting for its rows of the window's batch solve."""

    frames: list[RawCanFrame]
    now_ns: int
    sets: list[ArrivalSet]
    board: list[BoardReport]


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class AutopilotSamples:
    """Samples decoded from one ``/mavlink/rx`` packet, pushed to the tracker in order."""

    samples: list[Sample]


WindowItem = AssembledStep | AutopilotSamples


class Replayer:
    """Recordings -> ``Pipeline`` -> (optionally) OUT, and a :class:`ReplaySummary`.

    ``read(path)`` each input in order, then ``finish()``. ``writer``: OUT, opened by the
    caller (``replay`` opens it with the input's metadata); ``finish`` closes it.
    With ``mavlink_outputs`` the track outputs the link would have sent go to OUT's
    ``/mavlink/tx`` (:class:`OutputsReplay`). ``window_sets``: the sets solved as one batch
    (any size gives the same bytes; the default is the fast one).
    """

    def __init__(
        self,
        cfg: Config,
        *,
        solver: str | None = None,
        writer: RecordingFile | None = None,
        mavlink_outputs: bool = True,
        window_sets: int = WINDOW_SETS,
    ) -> None:
        if window_sets < 1:
            raise ValueError(f"window_sets must be >= 1, got {window_sets}")
        self._window_max = window_sets
        method = solver or cfg.solver.method
        self._pipe = Pipeline(cfg, solver_method=method)
        self._writer = writer
        m = cfg.mavlink
        self._autopilot = RecordedAutopilot(
            m.system_id, m.component_id, signed=bool(m.signing_key_file)
        )
        self._outputs = OutputsReplay(cfg) if mavlink_outputs else None
        self.summary = ReplaySummary(inputs=[], config_source=cfg.source, solver=method)
        self._solutions = SolutionLog()
        self._truths: list[dict[str, object]] = []
        self._pending: list[RawCanFrame] = []
        self._pending_now: int | None = None
        self._window: list[WindowItem] = []
        self._window_sets = 0
        self._next_scene: int | None = None
        self._next_diag: int | None = None
        self._last_now = 0
        self._wall_s = 0.0

    @property
    def pipeline(self) -> Pipeline:
        """The pipeline being fed (its counters and tracks)."""
        return self._pipe

    # ------------------------------------------------------------------ reading

    def read(self, path: Path) -> None:
        """Replay one recording (``.part`` and truncated files: every complete chunk)."""
        t0 = time.perf_counter()
        self.summary.inputs.append(str(path))
        mf = McapFile(path)
        writer = self._writer
        for m in mf.messages(list(_TOPICS)):
            topic = m.topic
            if topic == sc.TOPIC_CAN:  # the bulk: inline
                try:
                    frame = sc.decode_can(m.data, m.log_time_ns)
                except DecodeError as exc:
                    _logger.debug("replay: %s", exc)
                    continue
                if self._pending_now is not None and m.publish_time_ns != self._pending_now:
                    self._end_step()
                self._pending.append(frame)
                self._pending_now = m.publish_time_ns
            elif topic == sc.TOPIC_STEPS:
                self._empty_step(m.publish_time_ns)
            elif topic == sc.TOPIC_MAVLINK_RX:
                self._received(m)
            elif topic == sc.TOPIC_MAVLINK_TX:
                self._sent(m)
            else:
                self._truth(m, writer)
        self._end_step()
        self._flush_window()
        if mf.truncated:
            self.summary.truncated_inputs.append(str(path))
        self.summary.bad_chunks += mf.bad_chunks
        for k, v in mf.faults().items():
            self.summary.file_faults[k] = self.summary.file_faults.get(k, 0) + v
        self._wall_s += time.perf_counter() - t0

    def finish(self) -> ReplaySummary:
        """Counters, the truth errors, OUT's last diagnostics; closes OUT."""
        s = self.summary
        s.wall_s = self._wall_s
        s.counters = self.counters()
        if self._outputs is not None:
            s.counters.update({f"outputs.{k}": v for k, v in self._outputs.counters().items()})
            s.mavlink_tx = self._outputs.messages
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.write_diagnostics(s.counters, self._last_now, {"replay": 1})
            writer.finish(fsync=False)
            s.out_messages = writer.messages
        s.truth = truth_errors(self._solutions, self._truths)
        return s

    def abort(self) -> None:
        """Close OUT without finishing it (after an error)."""
        writer, self._writer = self._writer, None
        if writer is not None:
            writer.stream.close()

    def counters(self) -> dict[str, int]:
        """The pipeline's counters and the autopilot decoding's (``mavlink.rx_*``, the names
        the daemon gives the link's)."""
        c = dict(self._pipe.counters())
        c.update({f"mavlink.{k}": v for k, v in self._autopilot.counters().items()})
        return c

    def _empty_step(self, now_ns: int) -> None:
        # a live step that read no frame but released sets (a set that waited for its
        # payload, protocol 2): run it, empty, at its time
        self._end_step()
        self._pending_now = now_ns
        self._end_step()

    def _received(self, m: RecordedMessage) -> None:
        self._end_step()
        try:
            name, data = sc.decode_mavlink(m.data)
        except DecodeError:
            return
        self.summary.mavlink_rx += 1
        # decoded now (the stamping follows the recorded TIMESYNC in file order), pushed to
        # the tracker in order with the steps of the window
        samples = self._autopilot.received(name, data, m.log_time_ns)
        self._window.append(AutopilotSamples(samples=samples))
        if self._writer is not None:
            self._writer.write_mavlink("rx", data, name, m.log_time_ns)

    def _sent(self, m: RecordedMessage) -> None:
        # Not copied (OUT's /mavlink/tx is regenerated); our TIMESYNC requests are needed to
        # stamp the autopilot's samples as the link did.
        with contextlib.suppress(DecodeError):
            name, data = sc.decode_mavlink(m.data)
            if name == "TIMESYNC":  # the other ~all are outputs: not parsed
                self._autopilot.sent(data)

    def _truth(self, m: RecordedMessage, writer: RecordingFile | None) -> None:
        try:
            truth = m.decode()
        except DecodeError:
            return
        self.summary.truth_messages += 1
        self._truths.append(truth)
        if writer is not None:  # the recorded JSON, copied as it is
            writer.add(sc.TOPIC_TRUTH, m.log_time_ns, m.data, m.log_time_ns)

    # ------------------------------------------------------------------ the window

    def _end_step(self) -> None:
        """The frames gathered for one recorded step -> an assembled window item."""
        now = self._pending_now
        if now is None:
            return
        frames, self._pending, self._pending_now = self._pending, [], None
        sets, board = self._pipe.assemble(frames, now)
        self._window.append(AssembledStep(frames=frames, now_ns=now, sets=sets, board=board))
        self._window_sets += len(sets)
        if self._window_sets >= self._window_max:
            self._flush_window()

    def _flush_window(self) -> None:
        """Solve the window's sets as one batch; finish its steps and push its samples in
        order."""
        items, self._window, self._window_sets = self._window, [], 0
        all_sets = [s for it in items if isinstance(it, AssembledStep) for s in it.sets]
        sol_all = self._pipe.solve(all_sets) if all_sets else None
        pipe = self._pipe
        k = 0
        for it in items:
            if isinstance(it, AssembledStep):
                sol = None
                if it.sets and sol_all is not None:
                    sol = take_rows(sol_all, k, k + len(it.sets))
                    k += len(it.sets)
                self._finish_step(it, sol)
                continue
            for smp in it.samples:
                if isinstance(smp, AttitudeSample):
                    pipe.push_attitude(smp)
                elif isinstance(smp, OwnPositionSample):
                    pipe.push_position(smp)
                else:
                    pipe.push_altitude(smp)

    def _finish_step(self, step: AssembledStep, sol: Solutions | None) -> None:
        pipe, writer, s = self._pipe, self._writer, self.summary
        now = step.now_ns
        res = pipe.finish(step.frames, step.sets, step.board, sol)
        self._last_now = now
        s.steps += 1
        s.frames += len(step.frames)
        s.arrival_sets += len(res.arrival_sets)
        s.board_events += len(res.board_events)
        s.tracks_updated += len(res.tracks)
        if res.solutions is not None:
            s.solved += len(res.solved_sets)
            s.solved_ok += int(np.count_nonzero(res.solutions.ok))
            self._solutions.add(res.solved_sets, res.solutions)
        if writer is not None:
            writer.write_step(res, now)
        # The queries of the tracker (outputs, scene) run with or without OUT: the tracker
        # drops timed-out tracks when asked, so the same queries keep the same tracks.
        if self._outputs is not None:
            target = self._autopilot.target
            for name, buf in self._outputs.poll(pipe, now, target[0] if target else None):
                if writer is not None:
                    writer.write_mavlink("tx", buf, name, now)
        if self._next_scene is None or now >= self._next_scene:
            tracks_now = pipe.tracks(now)
            if writer is not None:
                writer.write_scene(tracks_now, pipe.receivers_m, now)
            self._next_scene = now + SCENE_INTERVAL_NS
        if writer is not None and (self._next_diag is None or now >= self._next_diag):
            if self._next_diag is not None:
                writer.write_diagnostics(self.counters(), now, {"replay": 1})
            self._next_diag = now + DIAG_INTERVAL_NS


# ---------------------------------------------------------------------- the whole replay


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


def _out_metadata(inputs: Sequence[Path], cfg: Config, method: str) -> dict[str, str]:
    md: dict[str, str] = {}
    md.update(read_metadata(inputs[0]).get("run", {}) if inputs else {})
    md.update(
        {
            "replay_of": ",".join(p.name for p in inputs),
            "replay_solver": method,
            "replay_software_version": __version__,
            "config": json.dumps(config_to_dict(cfg), sort_keys=True),
            "config_source": cfg.source,
        }
    )
    return md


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
    writer: RecordingFile | None = None
    if out is not None:
        md = _out_metadata(inputs, cfg, method)
        out.parent.mkdir(parents=True, exist_ok=True)
        writer = open_recording(out, md, cfg.recording)
    r = Replayer(cfg, solver=method, writer=writer, mavlink_outputs=mavlink_outputs)
    try:
        for path in inputs:
            r.read(path)
        summary = r.finish()
    except BaseException:
        r.abort()
        raise
    if out is not None:
        summary.out = str(out)
    return summary
