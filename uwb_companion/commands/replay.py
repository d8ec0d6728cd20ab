"""``uwb-companion replay IN.mcap [...] [--out OUT.mcap] [--solver ...] [--config FILE]``.

The command: its arguments and its printing. The replay itself is the library
:mod:`uwb_companion.replay` (a recording's ``/uwb/can`` through the daemon's ``Pipeline``,
exactly; every derived channel to OUT; ``.part`` and truncated files accepted).

The config is, in order: ``--config FILE``, the config recorded in the input's metadata, the
defaults. The summary gives packets, solves, fault counters and, when ``/sim/truth`` is present,
the direction and range errors against it.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from uwb_companion.errors import SourceError
from uwb_companion.replay import replay, resolve_config
from uwb_companion.solver import FLIGHT_METHODS

__all__ = ["add_arguments", "run"]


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
        choices=FLIGHT_METHODS,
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
