#!/usr/bin/env python3
"""The board simulator on an slcan pty, with faults injected at run time from stdin.

For the SITL fault tests, which need to act while the daemon runs: ``simulate`` has no control
channel. It drives the same pieces as ``uwb-companion simulate --slcan-pty`` (``Swarm``,
``SimBoard``, ``SlcanPtyPeer``, ``run_sim_on_pty``) and reads one command per stdin line:

- ``garbage N``: N garbage frames (other ids, wrong lengths, bad payloads) on the bus;
- ``unplug`` / ``replug``: pull the adapter (the pty closes) / plug it back (a new pty, same link);
- ``unlock`` / ``lock``: BOARD_STATUS says the clock is not locked / locked again;
- ``quit``: stop (as does SIGTERM).

It prints ``ready PATH`` once the pty exists, and ``ok CMD`` after each command.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import signal
import sys
import threading

import numpy as np

from uwb_companion.config import Config
from uwb_companion.geometry import receivers_from_config
from uwb_companion.sim.board import SimBoard, run_sim_on_pty
from uwb_companion.sim.slcan_pty import SlcanPtyPeer
from uwb_companion.sim.swarm import Swarm


async def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--link", required=True)
    p.add_argument("--classic", action="store_true")
    p.add_argument("--neighbours", type=int, default=3)
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--seed", type=int, default=5)
    args = p.parse_args()
    cfg = Config()
    sim = dataclasses.replace(
        cfg.sim,
        neighbours=args.neighbours,
        rate_hz=args.rate_hz,
        seed=args.seed,
        motion="static",
        own_motion="static",
        fd=not args.classic,
    )
    receivers = receivers_from_config(cfg.receivers)
    swarm = Swarm(sim, receivers, rng=np.random.default_rng(args.seed))
    board = SimBoard(
        base_id=cfg.can.base_id,
        fd=not args.classic,
        receiver_count=len(receivers),
        own_id=0,
        rng=np.random.default_rng(args.seed + 1),
        clock=swarm.clock,
    )
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    peer = SlcanPtyPeer(link_path=args.link)
    path = peer.open()
    print(f"ready {path}", flush=True)

    def control() -> None:
        for raw in sys.stdin:
            words = raw.split()
            if not words:
                continue
            cmd = words[0]
            if cmd == "garbage":
                loop.call_soon_threadsafe(board.inject_garbage, int(words[1]))
            elif cmd == "unplug":
                peer.unplug()
            elif cmd == "replug":
                peer.replug()
            elif cmd == "unlock":
                loop.call_soon_threadsafe(board.set_clock_locked, False)
            elif cmd == "lock":
                loop.call_soon_threadsafe(board.set_clock_locked, True)
            elif cmd == "quit":
                loop.call_soon_threadsafe(stop.set)
            print(f"ok {cmd}", flush=True)
        loop.call_soon_threadsafe(stop.set)

    threading.Thread(target=control, daemon=True).start()
    try:
        await run_sim_on_pty(peer, swarm, board, None, stop=stop)
    finally:
        peer.close()
    return 0


if __name__ == "__main__":
    sys.exit(asyncio.run(main()))
