"""``uwb-companion run --config FILE``: the service.

Loads the TOML config (errors exit 2 naming file, key, value and expectation), applies the
command-line overrides and runs the daemon until SIGTERM/SIGINT.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import sys
from pathlib import Path

from uwb_companion.config import Config, load_config
from uwb_companion.errors import ConfigError

__all__ = ["add_arguments", "apply_overrides", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``run``."""
    parser.add_argument(
        "--config",
        type=Path,
        default=None,
        help="TOML config file (default: the built-in defaults, as config/default.toml)",
    )
    parser.add_argument(
        "--can", metavar="INTERFACE:CHANNEL", help="override [can] (e.g. slcan:/dev/ttyACM0)"
    )
    parser.add_argument("--mavlink", metavar="URL", help="override [mavlink].url")
    parser.add_argument("--record-dir", metavar="DIR", help="override [recording].dir")
    parser.add_argument(
        "--no-record", action="store_true", help="do not record (overrides [recording].enabled)"
    )
    parser.add_argument(
        "--check", action="store_true", help="validate the config, print it and exit"
    )


def apply_overrides(cfg: Config, args: argparse.Namespace) -> Config:
    """The command-line overrides on top of the file."""
    src = "command line"
    if getattr(args, "can", None):
        interface, sep, channel = str(args.can).partition(":")
        if not sep or interface not in ("socketcan", "virtual", "slcan") or not channel:
            raise ConfigError(
                f"{src}: --can must be INTERFACE:CHANNEL with INTERFACE one of socketcan, "
                f"virtual, slcan, got {args.can!r}"
            )
        cfg = dataclasses.replace(
            cfg,
            can=dataclasses.replace(cfg.can, interface=interface, channel=channel),  # type: ignore[arg-type]
        )
    if getattr(args, "mavlink", None):
        cfg = dataclasses.replace(cfg, mavlink=dataclasses.replace(cfg.mavlink, url=args.mavlink))
    if getattr(args, "record_dir", None):
        cfg = dataclasses.replace(
            cfg, recording=dataclasses.replace(cfg.recording, dir=args.record_dir)
        )
    if getattr(args, "no_record", False):
        cfg = dataclasses.replace(cfg, recording=dataclasses.replace(cfg.recording, enabled=False))
    if getattr(args, "log_level", None):
        cfg = dataclasses.replace(
            cfg, logging=dataclasses.replace(cfg.logging, level=args.log_level)
        )
    return cfg


def run(args: argparse.Namespace) -> int:
    """Run the daemon; returns its exit code."""
    from uwb_companion.logging_setup import setup_logging

    cfg = apply_overrides(load_config(args.config), args)
    try:
        setup_logging(
            cfg.logging.level, cfg.logging.file, cfg.logging.file_max_mb, cfg.logging.file_backups
        )
    except ConfigError as exc:
        raise ConfigError(f"{cfg.source}: {exc}") from exc
    from uwb_companion.daemon import Daemon  # heavy imports only when running

    daemon = Daemon(cfg)
    daemon.check()  # URLs, signing key, allowed messages, CAN rates: exit 2 now, not later
    if args.check:
        import json

        from uwb_companion.config import config_to_dict

        print(json.dumps(config_to_dict(cfg), indent=2))
        print(f"{cfg.source}: OK", file=sys.stderr)
        return 0
    return asyncio.run(daemon.run())
