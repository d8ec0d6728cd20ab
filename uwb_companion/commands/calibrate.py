"""``uwb-companion calibrate``: per-receiver delay offsets from recordings.

Reads ``/uwb/can`` of one or more MCAP recordings (``.part`` files too), assembles the arrival
sets as the daemon does, and estimates the offsets (:mod:`uwb_companion.calibration`):

- surveyed: the emitter positions come from ``--truth FILE.csv`` (format in
  :mod:`uwb_companion.calibration.inputs`) or from the recordings' ``/sim/truth``;
- self-calibration (no survey): offsets jointly with the emitter directions.

Prints the offsets with their uncertainties, the residuals before and after, the condition
number and the ``[receivers]`` lines to paste; writes ``--out`` (a ``[receivers]`` fragment),
optionally edits ``--apply CONFIG`` in place and draws ``--plot PNG``. Refuses (exit 1, a clear
message) when the data cannot determine the offsets.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from uwb_companion.board import Assembler
from uwb_companion.calibration import (
    CalibrationError,
    CalibrationOptions,
    CalibrationResult,
    calibrate_self,
    calibrate_surveyed,
)
from uwb_companion.calibration.inputs import (
    ArrivalArrays,
    arrival_arrays,
    match_sim_truth,
    parse_survey_csv,
    survey_positions,
)
from uwb_companion.calibration.report import (
    apply_to_config_text,
    format_report,
    offsets_toml,
)
from uwb_companion.config import load_config
from uwb_companion.errors import ConfigError, SourceError
from uwb_companion.extras import require_analysis
from uwb_companion.geometry import offsets_from_config, receivers_from_config
from uwb_companion.model import ArrivalSet

__all__ = ["add_arguments", "run"]

_logger = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Register the ``calibrate`` options."""
    parser.add_argument("inputs", nargs="+", metavar="IN.mcap", help="recordings (.mcap/.part)")
    parser.add_argument(
        "--truth",
        metavar="FILE.csv",
        help="survey: emitter positions in body FRD (time_s,x_m,y_m,z_m[,emitter_id]; "
        "see docs/calibration.md); without it /sim/truth is used when recorded",
    )
    parser.add_argument(
        "--config",
        metavar="FILE",
        help="config: receiver layout and the offsets in use (default: the --apply file, "
        "else the built-in defaults)",
    )
    parser.add_argument("--out", metavar="offsets.toml", required=True, help="output file")
    parser.add_argument(
        "--apply", metavar="CONFIG", help="write the offsets into this config file, in place"
    )
    parser.add_argument(
        "--refine-positions",
        action="store_true",
        help="also refine the receiver positions (with a prior of --position-prior-m)",
    )
    parser.add_argument("--plot", metavar="PNG", help="residuals per receiver against direction")
    parser.add_argument(
        "--mode",
        choices=["auto", "surveyed", "self"],
        default="auto",
        help="auto (default): surveyed when a survey (--truth or /sim/truth) exists, else self",
    )
    parser.add_argument(
        "--emitter",
        type=int,
        action="append",
        metavar="ID",
        help="use only this emitter (repeatable; default: all)",
    )
    parser.add_argument(
        "--range-model",
        choices=["per-emitter", "far"],
        default="per-emitter",
        help="self-calibration: one unknown range per emitter (a hovering neighbour; default) "
        "or plane waves (far field)",
    )
    parser.add_argument(
        "--range-m",
        type=float,
        metavar="R",
        help="self-calibration: the neighbour's range is known (metres): near-field model with "
        "this range for every packet (overrides --range-model)",
    )
    parser.add_argument(
        "--window-s",
        type=float,
        default=1.0,
        help="self-calibration: direction model per window of this length (0 = per packet)",
    )
    parser.add_argument("--robust", choices=["tukey", "huber", "none"], default="tukey")
    parser.add_argument("--min-packets", type=int, default=50)
    parser.add_argument("--max-condition", type=float, default=1e6)
    parser.add_argument(
        "--max-std-ticks",
        type=float,
        default=2.0,
        help="refuse when an offset's std exceeds this (default 2 ticks)",
    )
    parser.add_argument("--position-prior-m", type=float, default=0.02)
    parser.add_argument(
        "--truth-max-gap-s",
        type=float,
        default=0.5,
        help="survey rows further apart than this leave the packets between them unused",
    )


def _read_sets(
    paths: list[Path], base_id: int, head_timeout_ns: int
) -> tuple[list[ArrivalSet], list[int], int, dict[str, int]]:
    """Arrival sets of every recording (assembled as the daemon does), the index of the file
    each came from, the host time of the first CAN frame, and the assembler's counters."""
    from uwb_companion.io.mcap_source import read_can_frames

    sets: list[ArrivalSet] = []
    source: list[int] = []
    first_ns: int | None = None
    counters: dict[str, int] = {}
    for k, p in enumerate(paths):
        asm = Assembler(base_id=base_id, head_timeout_ns=head_timeout_ns)
        last = 0
        got: list[ArrivalSet] = []
        for fr in read_can_frames(p):
            if first_ns is None:
                first_ns = fr.host_time_ns
            last = fr.host_time_ns
            got.extend(e for e in asm.push(fr) if isinstance(e, ArrivalSet))
        got.extend(e for e in asm.flush(last + head_timeout_ns + 1) if isinstance(e, ArrivalSet))
        sets.extend(got)
        source.extend([k] * len(got))
        for name, v in asm.counters().items():
            counters[name] = counters.get(name, 0) + int(v)
    return sets, source, (first_ns if first_ns is not None else 0), counters


def _read_truth(paths: list[Path]) -> list[dict[str, Any]]:
    from uwb_companion.io.mcap_source import read_topic

    out: list[dict[str, Any]] = []
    for p in paths:
        out.extend(m for _, m in read_topic(p, "/sim/truth") if isinstance(m, dict))
    return out


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def run(args: argparse.Namespace) -> int:
    """Run the calibration; 0 = written, 1 = refused or input error."""
    if args.plot:  # before any work: the plot needs matplotlib ([analysis] extra)
        require_analysis("calibrate --plot", ("matplotlib",))
    paths = [Path(p) for p in args.inputs]
    for p in paths:
        if not p.is_file():
            raise SourceError(f"{p}: no such recording")
    # The layout and the offsets in use come from --config, else from the file --apply edits,
    # else from the config recorded in the first recording (as replay does).
    if args.config or args.apply:
        cfg = load_config(args.config or args.apply)
    else:
        from uwb_companion.replay import resolve_config

        cfg = resolve_config(paths, None)
    receivers = receivers_from_config(cfg.receivers)
    initial = offsets_from_config(cfg.receivers)
    s = receivers.shape[0]
    layout = "positions_m" if cfg.receivers.positions_m else f"{cfg.receivers.layout} layout"
    print(
        f"config {cfg.source}: {s} receivers ({layout}), offsets in use "
        + (", ".join(f"{v:g}" for v in initial) if cfg.receivers.offsets_ticks else "none")
    )
    sets, source, start_ns, counters = _read_sets(
        paths, cfg.can.base_id, int(cfg.board.head_timeout_ms * 1e6)
    )
    if args.emitter:
        keep = set(args.emitter)
        source = [k for k, a in zip(source, sets, strict=True) if a.emitter_id in keep]
        sets = [a for a in sets if a.emitter_id in keep]
    print(
        f"read {len(paths)} recording(s): {counters.get('frames', 0)} CAN frames, "
        f"{len(sets)} arrival sets"
        + (
            f" from emitter(s) {', '.join(map(str, sorted(set(args.emitter))))}"
            if args.emitter
            else ""
        )
    )
    faults = {
        k: v
        for k, v in counters.items()
        if v and not k.startswith(("frames", "sets")) and k not in ("other_id",)
    }
    if faults:
        print("board link faults: " + ", ".join(f"{k} {v}" for k, v in sorted(faults.items())))
    if not sets:
        print(
            "uwb-companion calibrate: refused: no arrival sets in the recording(s) "
            "(is /uwb/can recorded, and is [can].base_id right?)",
            file=sys.stderr,
        )
        return 1
    arrays = arrival_arrays(sets, s)
    emitters = _survey(args, paths, arrays, start_ns)
    mode = args.mode
    if mode == "auto":
        mode = "surveyed" if emitters is not None else "self"
    if mode == "surveyed" and emitters is None:
        print(
            "uwb-companion calibrate: refused: --mode surveyed needs --truth FILE.csv or a "
            "recording with /sim/truth",
            file=sys.stderr,
        )
        return 1
    if args.range_m is not None and not args.range_m > 0:
        raise ConfigError(f"--range-m must be > 0, got {args.range_m}")
    opts = CalibrationOptions(
        robust=args.robust,
        refine_positions=args.refine_positions,
        position_prior_m=args.position_prior_m,
        min_packets=args.min_packets,
        max_condition=args.max_condition,
        max_offset_std_ticks=args.max_std_ticks,
    )
    try:
        result = _calibrate(
            mode,
            arrays,
            np.asarray(source, dtype=np.int64),
            receivers,
            emitters,
            initial,
            opts,
            args,
        )
    except CalibrationError as exc:
        print(f"uwb-companion calibrate: refused: {exc}", file=sys.stderr)
        print(f"condition number: {exc.condition_number:.3g}", file=sys.stderr)
        return 1
    print(format_report(result, positions=args.refine_positions))
    out = Path(args.out)
    _atomic_write(
        out,
        offsets_toml(result, positions=args.refine_positions, inputs=[str(p) for p in paths]),
    )
    print(f"\nwrote {out}")
    if args.apply:
        target = Path(args.apply)
        try:
            text = target.read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(
                f"{target}: cannot read the config to apply to: {exc.strerror}"
            ) from exc
        new = apply_to_config_text(
            text,
            result.offsets_ticks,
            positions_m=result.receivers_m if args.refine_positions else None,
            source=str(target),
        )
        load_config_text_check(new, target)
        _atomic_write(target, new)
        print(
            f"applied to {target} ([receivers] offsets_ticks"
            + (", positions_m)" if args.refine_positions else ")")
        )
    if args.plot:
        from uwb_companion.calibration.plot import plot_residuals

        png = plot_residuals(result, args.plot)
        print(f"plot: {png}")
    return 0


def load_config_text_check(text: str, target: Path) -> None:
    """The edited config must still load (same rules as ``run --check``)."""
    import tomllib

    from uwb_companion.config import parse_config

    parse_config(tomllib.loads(text), str(target))


def _survey(
    args: argparse.Namespace, paths: list[Path], arrays: ArrivalArrays, start_ns: int
) -> np.ndarray[Any, np.dtype[np.float64]] | None:
    if args.mode == "self":
        return None
    if args.truth:
        tp = Path(args.truth)
        try:
            text = tp.read_text(encoding="utf-8")
        except OSError as exc:
            raise SourceError(f"{tp}: cannot read the survey: {exc.strerror}") from exc
        survey = parse_survey_csv(text, str(tp))
        pos = survey_positions(
            survey,
            arrays.emitter_ids,
            arrays.host_time_ns,
            start_ns=start_ns,
            max_gap_s=args.truth_max_gap_s,
        )
        covered = int(np.all(np.isfinite(pos), axis=1).sum())
        print(f"survey {tp}: {survey.times.shape[0]} rows, covers {covered} of {len(arrays)} sets")
        return pos
    truth = _read_truth(paths)
    if not truth:
        return None
    pos = match_sim_truth(truth, arrays)
    covered = int(np.all(np.isfinite(pos), axis=1).sum())
    print(f"/sim/truth: {len(truth)} messages, matched {covered} of {len(arrays)} sets")
    return pos if covered else None


def _calibrate(
    mode: str,
    arrays: ArrivalArrays,
    source: np.ndarray[Any, np.dtype[np.int64]],
    receivers: np.ndarray[Any, np.dtype[np.float64]],
    emitters: np.ndarray[Any, np.dtype[np.float64]] | None,
    initial: np.ndarray[Any, np.dtype[np.float64]],
    opts: CalibrationOptions,
    args: argparse.Namespace,
) -> CalibrationResult:
    if mode == "surveyed":
        if emitters is None:
            raise CalibrationError("no survey")
        return calibrate_surveyed(
            arrays.ticks, receivers, emitters, initial_offsets_ticks=initial, options=opts
        )
    # Recordings of different runs may overlap in host time: direction windows and ranges are
    # per (recording, emitter), keyed recording << 16 | emitter_id.
    t0 = int(arrays.host_time_ns.min())
    times_s = (arrays.host_time_ns - t0).astype(np.float64) * 1e-9
    return calibrate_self(
        arrays.ticks,
        receivers,
        emitter_ids=(source << 16) | arrays.emitter_ids,
        times_s=times_s,
        window_s=args.window_s,
        range_model="known" if args.range_m is not None else args.range_model,
        ranges_m=args.range_m,
        initial_offsets_ticks=initial,
        options=opts,
    )
