"""``uwb-companion simulate``: play the UWB hub board and a swarm on a CAN bus or an slcan pty.

Shell: builds the swarm and the board from the config's ``[sim]``/``[can]``/``[receivers]``
(command-line options override), then paces them in real time:

- ``--interface virtual|socketcan|slcan --channel X``: frames go to that python-can bus (a
  virtual bus only reaches the same process; socketcan ``can0``/``vcan0``; slcan a serial port).
- ``--slcan-pty``: plays a USB-CAN (slcan) adapter on a pseudo-terminal. The first stdout line is
  ``slcan pty: /dev/pts/N`` (flushed); a separate daemon connects with ``[can] interface =
  "slcan"``, ``channel`` = that path (or ``--slcan-link PATH``, a stable symlink to it).

``--protocol 2`` (the default, ``[sim].protocol``) reports each packet's payload (the
neighbour's state, with a real swarm's errors) and takes the companion's BEACON_PAYLOAD;
``--protocol 1`` is the timestamps-only board. ``--truth-csv FILE`` writes the ground truth of
every packet. SIGTERM / SIGINT stop it cleanly
(exit 0); a second signal cancels at once.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import csv
import logging
import math
import signal
import sys
from pathlib import Path
from typing import IO, Any

import numpy as np

from uwb_companion.config import Config, config_to_dict, load_config, parse_config
from uwb_companion.errors import ConfigError
from uwb_companion.geometry import azimuth_elevation_rad, receivers_from_config
from uwb_companion.sim.board import SimBoard, SimStep, run_sim_on_bus, run_sim_on_pty
from uwb_companion.sim.noise import NOISE_KINDS
from uwb_companion.sim.swarm import SimPacket, Swarm

_logger = logging.getLogger(__name__)

TRUTH_COLUMNS = (
    "time_ns",
    "emitter_id",
    "seq",
    "lost",
    "collided",
    "rx_mask",
    "nlos_mask",
    "x_body_m",
    "y_body_m",
    "z_body_m",
    "n_rel_m",
    "e_rel_m",
    "d_rel_m",
    "range_m",
    "azimuth_deg",
    "elevation_deg",
    "own_qw",
    "own_qx",
    "own_qy",
    "own_qz",
    "own_n_m",
    "own_e_m",
    "own_d_m",
)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``simulate``."""
    parser.add_argument("--config", type=Path, default=None, help="TOML config (default: built-in)")
    out = parser.add_argument_group("output")
    out.add_argument(
        "--interface",
        choices=["virtual", "socketcan", "slcan"],
        default=None,
        help="python-can interface (default: [can].interface)",
    )
    out.add_argument("--channel", default=None, help="bus channel (default: [can].channel)")
    out.add_argument(
        "--slcan-pty",
        action="store_true",
        help="play an slcan USB-CAN adapter on a pty; prints 'slcan pty: PATH' first",
    )
    out.add_argument(
        "--slcan-link",
        type=Path,
        default=None,
        help="with --slcan-pty: a stable symlink to the pty",
    )
    mode = out.add_mutually_exclusive_group()
    mode.add_argument("--classic", action="store_true", help="classic CAN frames (HEAD + DELTA)")
    mode.add_argument("--fd", action="store_true", help="CAN FD frames (ARRIVAL_FD)")
    out.add_argument(
        "--protocol",
        type=int,
        choices=(1, 2),
        default=None,
        help="board protocol ([sim].protocol, 2): 2 reports each packet's payload (the "
        "neighbour's state) and takes our BEACON_PAYLOAD; 1 is the timestamps-only board",
    )
    out.add_argument("--truth-csv", type=Path, default=None, help="write per-packet truth here")
    sim = parser.add_argument_group("swarm and noise (override [sim])")
    sim.add_argument("--neighbours", type=int, default=None)
    sim.add_argument("--rate-hz", type=float, default=None, help="packets/s per neighbour")
    sim.add_argument(
        "--duration-s", type=float, default=None, help="stop after this long (default: a signal)"
    )
    sim.add_argument("--seed", type=int, default=None)
    sim.add_argument("--noise", choices=list(NOISE_KINDS), default=None)
    sim.add_argument("--noise-ticks", type=float, default=None, help="uniform a / gaussian σ")
    sim.add_argument("--nlos-fraction", type=float, default=None)
    sim.add_argument("--packet-loss", type=float, default=None)
    sim.add_argument("--miss-probability", type=float, default=None)
    sim.add_argument("--collisions", action="store_true", default=None, help="ALOHA collisions")
    sim.add_argument(
        "--motion", choices=["static", "hover", "circle", "random-walk", "mixed"], default=None
    )
    sim.add_argument(
        "--own-motion", choices=["static", "hover", "yaw-sweep", "circle"], default=None
    )
    sim.add_argument(
        "--step-ms", type=float, default=5.0, help="pacing step, ms (frames go out per step)"
    )


def _config(args: argparse.Namespace) -> Config:
    cfg = load_config(args.config)
    sim_over: dict[str, Any] = {}
    for name in (
        "neighbours",
        "rate_hz",
        "seed",
        "noise",
        "noise_ticks",
        "nlos_fraction",
        "packet_loss",
        "miss_probability",
        "collisions",
        "motion",
        "own_motion",
        "protocol",
    ):
        v = getattr(args, name)
        if v is not None:
            sim_over[name] = v
    if args.classic:
        sim_over["fd"] = False
    elif args.fd:
        sim_over["fd"] = True
    can_over: dict[str, Any] = {}
    if args.interface is not None:
        can_over["interface"] = args.interface
    if args.channel is not None:
        can_over["channel"] = args.channel
    # Through the loader again, so options get the config's checks and messages.
    table = config_to_dict(cfg)
    table["sim"].update(sim_over)
    table["can"].update(can_over)
    table["can"]["fd"] = table["sim"]["fd"]
    return parse_config(table, f"{cfg.source} + command line")


class _TruthWriter:
    """Per-packet truth rows (the columns of :data:`TRUTH_COLUMNS`)."""

    def __init__(self, path: Path) -> None:
        try:
            self._f: IO[str] = path.open("w", newline="", encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{path}: cannot write the truth CSV: {exc.strerror}") from exc
        self._w = csv.writer(self._f)
        self._w.writerow(TRUTH_COLUMNS)
        self.rows = 0

    def write(self, packets: list[SimPacket]) -> None:
        for p in packets:
            b, n = p.position_body_m, p.position_ned_m
            az, el = azimuth_elevation_rad(b)
            self._w.writerow(
                (
                    p.time_ns,
                    p.emitter_id,
                    p.seq,
                    int(p.lost),
                    int(p.collided),
                    p.arrival.rx_mask,
                    p.nlos_mask,
                    *(f"{v:.6f}" for v in b),
                    *(f"{v:.6f}" for v in n),
                    f"{float(np.linalg.norm(b)):.6f}",
                    f"{math.degrees(float(az)):.4f}",
                    f"{math.degrees(float(el)):.4f}",
                    *(f"{v:.9f}" for v in p.own_q_body_to_ned),
                    *(f"{v:.6f}" for v in p.own_position_ned_m),
                )
            )
        self.rows += len(packets)

    def close(self) -> None:
        self._f.close()


async def _run(args: argparse.Namespace, cfg: Config) -> int:
    receivers = receivers_from_config(cfg.receivers)
    swarm = Swarm(cfg.sim, receivers, rng=np.random.default_rng(cfg.sim.seed))
    board = SimBoard(
        cfg.can.base_id,
        cfg.sim.fd,
        receivers.shape[0],
        cfg.board.own_id,
        np.random.default_rng([cfg.sim.seed, 1]),
        clock=swarm.clock,
        temperature_c=cfg.sim.temperature_c,
        protocol_version=cfg.sim.protocol,
    )
    truth = _TruthWriter(args.truth_csv) if args.truth_csv is not None else None

    def on_step(step: SimStep) -> None:
        if truth is not None and step.packets:
            truth.write(step.packets)

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    main_task = asyncio.current_task()
    signals = 0

    def on_signal(signame: str) -> None:
        nonlocal signals
        signals += 1
        _logger.info("simulate: %s, stopping", signame)
        stop.set()
        if signals > 1 and main_task is not None:
            main_task.cancel("second signal")

    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, on_signal, sig.name)
    step_s = args.step_ms / 1e3
    _logger.info(
        "simulate: %d neighbours at %g Hz, noise %s, %s frames, protocol %d, seed %d",
        cfg.sim.neighbours,
        cfg.sim.rate_hz,
        cfg.sim.noise,
        "FD" if cfg.sim.fd else "classic",
        cfg.sim.protocol,
        cfg.sim.seed,
    )
    counts: dict[str, int] = {}
    try:
        if args.slcan_pty:
            from uwb_companion.sim.slcan_pty import SlcanPtyPeer

            peer = SlcanPtyPeer(link_path=args.slcan_link)
            path = peer.open()
            try:
                print(f"slcan pty: {path}", flush=True)
                counts = await run_sim_on_pty(
                    peer, swarm, board, args.duration_s, stop=stop, step_s=step_s, on_step=on_step
                )
                counts.update({f"pty.{k}": v for k, v in peer.counters().items()})
            finally:
                peer.close()
        else:
            from uwb_companion.io.can_bus import open_bus

            if cfg.can.interface == "virtual":
                _logger.warning(
                    "simulate: a virtual bus only reaches this process (channel %r); use "
                    "--slcan-pty to feed a daemon in another process",
                    cfg.can.channel,
                )
            bus = open_bus(cfg.can)
            try:
                counts = await run_sim_on_bus(
                    bus, swarm, board, args.duration_s, stop=stop, step_s=step_s, on_step=on_step
                )
            finally:
                with contextlib.suppress(Exception):
                    bus.shutdown()
    finally:
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.remove_signal_handler(sig)
        if truth is not None:
            truth.close()
    c = swarm.counters()
    _logger.info(
        "simulate: done: %d packets emitted (%d heard, %d collided, %d lost), %d frames sent; %s",
        c["emitted"],
        c["heard"],
        c["collided"],
        c["lost"],
        counts.get("frames_sent", 0),
        ", ".join(f"{k} {v}" for k, v in sorted({**counts, **board.counters()}.items())),
    )
    return 0


def run(args: argparse.Namespace) -> int:
    """Entry point of ``simulate``."""
    cfg = _config(args)
    if args.slcan_link is not None and not args.slcan_pty:
        raise ConfigError("simulate: --slcan-link needs --slcan-pty")
    if args.duration_s is not None and not args.duration_s > 0:
        raise ConfigError(f"simulate: --duration-s must be > 0, got {args.duration_s}")
    if not args.step_ms > 0:
        raise ConfigError(f"simulate: --step-ms must be > 0, got {args.step_ms}")
    try:
        return asyncio.run(_run(args, cfg))
    except asyncio.CancelledError:
        print("simulate: cancelled by a second signal", file=sys.stderr)
        return 1
