"""The ``uwb-companion`` command line: the only place with ``sys.exit``; it sets up logging
(``logging_setup``) before a subcommand runs.

Each subcommand lives in ``uwb_companion/commands/<name>.py`` with ``add_arguments(parser)`` and
``run(args) -> int``; modules are imported only for the subcommand that runs, so ``capacity``
does not pay for MAVLink or MCAP imports.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from typing import Final

from uwb_companion import __version__
from uwb_companion.errors import ConfigError, UwbCompanionError
from uwb_companion.logging_setup import setup_logging

__all__ = ["main"]

_logger = logging.getLogger(__name__)

# name -> (module under uwb_companion.commands, one-line help)
_COMMANDS: Final = {
    "run": ("run", "run the service: board link -> solver -> tracker -> autopilot link"),
    "demo": ("demo", "the whole daemon against the simulated board and a mock autopilot"),
    "simulate": ("simulate", "simulate the UWB board and swarm on a CAN bus or an slcan pty"),
    "replay": ("replay", "replay a recording's /uwb/can through the pipeline"),
    "inspect": ("inspect", "channels, counts, rates and faults of a recording"),
    "export": ("export", "export one topic of a recording to CSV"),
    "calibrate": ("calibrate", "estimate per-receiver delay offsets from recordings"),
    "campaign": ("campaign", "simulation campaign: the paper's figures and ours"),
    "capacity": ("capacity", "swarm capacity (the paper's Table 1) and UWB frame time"),
    "warm-up": (
        "warm_up",
        "compile the numba kernels once after an install",
    ),
}


def _parser() -> tuple[argparse.ArgumentParser, dict[str, argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(
        prog="uwb-companion",
        description="Direction and distance of swarm neighbours from UWB TDoA on one drone.",
    )
    parser.add_argument("--version", action="version", version=f"uwb-companion {__version__}")
    parser.add_argument(
        "--log-level",
        default=None,
        choices=["DEBUG", "INFO", "WARNING", "ERROR"],
        type=str.upper,
        help="log level (default: the config's [logging].level, else INFO)",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    subparsers: dict[str, argparse.ArgumentParser] = {}
    for name, (module, help_text) in _COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(command_module=module)
        subparsers[name] = p
        p.add_argument(
            "--log-level",
            default=argparse.SUPPRESS,
            choices=["DEBUG", "INFO", "WARNING", "ERROR"],
            type=str.upper,
            help=argparse.SUPPRESS,
        )
    return parser, subparsers


def main(argv: list[str] | None = None) -> None:
    """Entry point of the console script and of ``python -m uwb_companion``."""
    argv = sys.argv[1:] if argv is None else argv
    parser, subparsers = _parser()
    # Subcommand modules register their own options: import only the chosen one (the first
    # argument naming a command; no global option takes a command name as its value).
    chosen = next((a for a in argv if a in _COMMANDS), None)
    if chosen is None:
        parser.parse_args(argv)  # --help, --version, or usage and exit 2
        sys.exit(2)
    module = importlib.import_module(f"uwb_companion.commands.{_COMMANDS[chosen][0]}")
    module.add_arguments(subparsers[chosen])
    args = parser.parse_args(argv)
    setup_logging(args.log_level or "INFO")
    try:
        code = int(module.run(args))
    except ConfigError as exc:
        print(f"uwb-companion: configuration error: {exc}", file=sys.stderr)
        code = 2
    except UwbCompanionError as exc:
        _logger.error("%s", exc)  # noqa: TRY400 - the message is the report; no traceback
        code = 1
    except KeyboardInterrupt:
        code = 130
    sys.exit(code)
