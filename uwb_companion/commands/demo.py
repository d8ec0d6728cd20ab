"""``uwb-companion demo``: the whole daemon on its embedded default, in one process.

- The board simulator (``[sim]``: 5 neighbours flying, our drone hovering) sends real CAN bytes,
  encoded by the daemon's own codec, on a python-can ``virtual`` bus. It speaks protocol 2 by
  default: each neighbour's packets carry its state (altitude, velocity, heading, with a real
  swarm's errors; one neighbour sends none), and it takes our own state (BEACON_PAYLOAD) from
  the daemon. ``--protocol 1`` plays the old board (timestamps only).
- A simulated autopilot (``uwb_companion.sim.autopilot``) on UDP loopback plays ArduPilot: it
  streams our simulated attitude and position and checks the proximity messages it receives.
- The daemon is the real one: CanReader -> Pipeline -> AutopilotLink, recording to ``logs/``.

It runs for ``--duration-s`` (20 s, from the daemon's start) or until Ctrl-C, shows a live
table, then a summary and the ``inspect`` and ``replay`` commands to try next. No hardware, no
root, loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import math
import os
import sys
import time
from collections import defaultdict, deque
from pathlib import Path
from typing import Any, TextIO

import can
import numpy as np

from uwb_companion.config import Config, load_config
from uwb_companion.geometry import quaternion_to_matrix, receivers_from_config
from uwb_companion.io.can_bus import message_to_frame, open_bus
from uwb_companion.model import AttitudeSample, OwnPositionSample, RangeSource, RawCanFrame
from uwb_companion.outputs.messages import distance_sent_m
from uwb_companion.pipeline import StepOutputs
from uwb_companion.sim.autopilot import SimAutopilot
from uwb_companion.sim.board import SimBoard
from uwb_companion.sim.swarm import SimPacket, Swarm

__all__ = ["DemoTruth", "add_arguments", "demo_config", "run"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``demo``."""
    parser.add_argument(
        "--duration-s",
        type=float,
        default=20.0,
        help="run time once the daemon is up (default 20 s)",
    )
    parser.add_argument(
        "--config", type=Path, default=None, help="start from this config instead of the defaults"
    )
    parser.add_argument("--neighbours", type=int, default=None, help="number of neighbours (5)")
    parser.add_argument("--seed", type=int, default=None, help="simulator seed")
    parser.add_argument("--classic", action="store_true", help="classic CAN frames instead of FD")
    parser.add_argument("--record-dir", default=None, help="where the recording goes (logs/)")
    parser.add_argument("--no-record", action="store_true", help="do not record")
    parser.add_argument(
        "--no-table", action="store_true", help="no live table (a line per second instead)"
    )
    parser.add_argument(
        "--protocol",
        type=int,
        choices=(1, 2),
        default=None,
        help="board protocol: 2 (default) carries each neighbour's state in its packets, "
        "1 timestamps only",
    )
    parser.add_argument(
        "--known-altitudes",
        action="store_true",
        help="also give the tracker the neighbours' true altitudes through the static "
        "[tracker].neighbour_altitude_m table (what a swarm holding assigned altitudes could do)",
    )


def demo_config(base: Config, args: argparse.Namespace, autopilot_port: int) -> Config:
    """The demo's embedded default: virtual bus, simulated autopilot on loopback."""
    sim = base.sim
    if args.neighbours is not None:
        sim = dataclasses.replace(sim, neighbours=args.neighbours)
    if args.seed is not None:
        sim = dataclasses.replace(sim, seed=args.seed)
    if args.protocol is not None:
        sim = dataclasses.replace(sim, protocol=args.protocol)
    fd = not args.classic
    sim = dataclasses.replace(sim, fd=fd)
    rec = base.recording
    if args.record_dir:
        rec = dataclasses.replace(rec, dir=args.record_dir)
    if args.no_record:
        rec = dataclasses.replace(rec, enabled=False)
    return dataclasses.replace(
        base,
        can=dataclasses.replace(
            base.can, interface="virtual", channel=f"uwb-demo-{os.getpid()}", fd=fd
        ),
        mavlink=dataclasses.replace(base.mavlink, url=f"udpout:127.0.0.1:{autopilot_port}"),
        recording=rec,
        sim=sim,
        daemon=dataclasses.replace(base.daemon, watchdog=False),
    )


class DemoTruth:
    """The simulator's truth and the daemon's per-neighbour statistics, for the table."""

    def __init__(self, swarm: Swarm, t0_ns: int) -> None:
        self.swarm = swarm
        self.t0_ns = t0_ns
        self.solved: dict[int, deque[int]] = defaultdict(lambda: deque(maxlen=4096))
        self.packets: dict[int, int] = defaultdict(int)
        self.payloads: dict[int, int] = defaultdict(int)
        self.angle_err_deg: dict[int, list[float]] = defaultdict(list)
        self.range_err_m: dict[int, list[float]] = defaultdict(list)
        self.link_up_ns: int | None = None
        self.range_outputs: dict[int, int] = defaultdict(int)
        self.sent_ratio: dict[int, list[float]] = defaultdict(list)
        self.sent_over: dict[int, int] = defaultdict(int)
        self.sent_min_m: dict[int, float] = {}
        self.sources: dict[int, int] = defaultdict(int)
        self.board: SimBoard | None = None
        self.min_distance_m = 0.2

    def steady(self, now_ns: int) -> bool:
        """The tracker has had our attitude for 2 s: the summary's errors count from then."""
        return self.link_up_ns is not None and now_ns - self.link_up_ns >= 2_000_000_000

    def sim_ns(self, host_ns: int) -> int:
        return max(0, host_ns - self.t0_ns)

    def attitude(self, host_ns: int) -> AttitudeSample:
        a = self.swarm.own_attitude(self.sim_ns(host_ns))
        return AttitudeSample(host_time_ns=host_ns, q_body_to_ned=a.q_body_to_ned)

    def position(self, host_ns: int) -> OwnPositionSample:
        p = self.swarm.own_position(self.sim_ns(host_ns))
        return OwnPositionSample(
            host_time_ns=host_ns,
            position_ned_m=p.position_ned_m,
            velocity_ned_m_s=p.velocity_ned_m_s,
        )

    def truth_body_m(self, host_ns: int) -> dict[int, np.ndarray[Any, np.dtype[np.float64]]]:
        t = self.sim_ns(host_ns)
        r = quaternion_to_matrix(np.asarray(self.swarm.own_attitude(t).q_body_to_ned))
        return {k: r.T @ v for k, v in self.swarm.neighbour_positions_ned(t).items()}

    def observe(self, out: StepOutputs, now_ns: int) -> None:
        for s in out.solved_sets:
            self.solved[s.emitter_id].append(now_ns)
            self.packets[s.emitter_id] += 1
            if s.payload is not None:
                self.payloads[s.emitter_id] += 1


async def _simulate(
    cfg: Config, swarm: Swarm, truth: DemoTruth, record: Any, stop: asyncio.Event
) -> None:
    """Board simulator on the virtual bus, in real time (10 ms steps)."""
    board = SimBoard(
        base_id=cfg.can.base_id,
        fd=cfg.sim.fd,
        receiver_count=len(swarm.receivers_m),
        own_id=cfg.board.own_id,
        rng=np.random.default_rng(cfg.sim.seed + 1),
        clock=swarm.clock,
        protocol_version=cfg.sim.protocol,
    )
    truth.board = board
    bus = open_bus(cfg.can)  # the daemon's own explicit constructor (no ~/.canrc merge)
    try:
        while not stop.is_set():
            now = time.monotonic_ns()
            sim_now = truth.sim_ns(now)
            replies: list[RawCanFrame] = []
            while (msg := bus.recv(0)) is not None:  # what the daemon sends the board
                replies += board.handle_frame(message_to_frame(msg, sim_now), sim_now)
            packets: list[SimPacket] = swarm.advance(sim_now)
            for f in [*board.frames(packets, sim_now), *replies]:
                bus.send(
                    can.Message(
                        arbitration_id=f.arbitration_id,
                        data=f.data,
                        is_extended_id=False,
                        is_fd=f.is_fd,
                        bitrate_switch=f.bitrate_switch,
                    )
                )
            if record is not None and packets:
                # /sim/truth on the host clock, as every other topic (the swarm runs on sim
                # time from 0 = the demo's start)
                record([_on_host_clock(p, truth.t0_ns) for p in packets])
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(0.01):
                    await stop.wait()
    finally:
        bus.shutdown()


def _with_known_altitudes(cfg: Config, swarm: Swarm) -> Config:
    """``--known-altitudes``: give the tracker the altitudes of the neighbours that keep theirs
    (static, hover, circle) through the static ``[tracker].neighbour_altitude_m`` table, as a
    swarm holding assigned altitudes could (a real swarm's altitudes change in flight: with
    protocol 2 each neighbour's packets say its own)."""
    own_down = swarm.own_position(0).position_ned_m[2]
    rel = swarm.neighbour_positions_ned(0)
    known = {
        str(nid): cfg.sim.altitude_base_m - (own_down + float(rel[nid][2]))
        for nid, motion in swarm.motions.items()
        if motion in ("static", "hover", "circle")
    }
    tracker = dataclasses.replace(
        cfg.tracker,
        use_altitude=True,
        neighbour_altitude_m={**cfg.tracker.neighbour_altitude_m, **known},
    )
    return dataclasses.replace(cfg, tracker=tracker)


def _on_host_clock(p: SimPacket, t0_ns: int) -> SimPacket:
    host_ns = p.time_ns + t0_ns
    return dataclasses.replace(
        p, time_ns=host_ns, arrival=dataclasses.replace(p.arrival, host_time_ns=host_ns)
    )


_SOURCE_LETTERS: tuple[tuple[RangeSource, str], ...] = (
    (RangeSource.SOLVER, "S"),
    (RangeSource.CURVATURE, "C"),
    (RangeSource.PARALLAX, "P"),
    (RangeSource.ALTITUDE, "A"),
    (RangeSource.VELOCITY, "V"),
)


def range_source_text(bits: int) -> str:
    """``RangeSource`` bits as letters: S solver, C curvature, P parallax, A altitude,
    V velocity; "-" when only the prior speaks."""
    return "".join(ch for flag, ch in _SOURCE_LETTERS if bits & flag) or "-"


def _table(truth: DemoTruth, daemon: Any, now_ns: int, out: TextIO, clear: bool) -> None:
    tracks = {t.emitter_id: t for t in daemon.pipeline.tracks(now_ns)}
    if truth.link_up_ns is None and daemon.link is not None and daemon.link.alive:
        truth.link_up_ns = now_ns
    true_body = truth.truth_body_m(now_ns)
    min_m = truth.min_distance_m
    lines = [
        f"uwb-companion demo  t={truth.sim_ns(now_ns) / 1e9:5.1f} s   "
        f"autopilot link: {'up' if daemon.link is not None and daemon.link.alive else 'down'}",
        "",
        f"{'neighbour':>9} {'bearing':>8} {'elev':>6} {'range ± σ (m)':>16} {'from':>5} "
        f"{'sent (m)':>8} {'true (m)':>8} {'err (deg)':>9} {'rate (Hz)':>9} {'packets':>7} "
        f"{'payload':>7}",
    ]
    for nid in truth.swarm.neighbour_ids:
        tb = true_body.get(nid)
        stamps = truth.solved.get(nid, deque())
        rate = sum(1 for s in stamps if now_ns - s < 1_000_000_000)
        tr = tracks.get(nid)
        pay = f"{100.0 * truth.payloads.get(nid, 0) / max(truth.packets.get(nid, 0), 1):6.0f}%"
        if tr is None or tb is None:
            lines.append(
                f"{nid:>9} {'-':>8} {'-':>6} {'-':>16} {'-':>5} {'-':>8} "
                f"{np.linalg.norm(tb) if tb is not None else 0:8.2f} {'-':>9} {rate:9d} "
                f"{truth.packets.get(nid, 0):7d} {pay:>7}"
            )
            continue
        d = tr.direction_body
        bearing = math.degrees(math.atan2(d[1], d[0]))
        elev = math.degrees(math.atan2(-d[2], math.hypot(d[0], d[1])))
        t_dir = tb / np.linalg.norm(tb)
        err_deg = math.degrees(math.acos(float(np.clip(np.dot(d, t_dir), -1.0, 1.0))))
        true_r = float(np.linalg.norm(tb))
        r_err = tr.range_m - true_r
        sent = distance_sent_m(tr, min_m)
        if truth.steady(now_ns):
            truth.angle_err_deg[nid].append(err_deg)
            truth.range_outputs[nid] += 1
            truth.sent_ratio[nid].append(sent / true_r)
            truth.sent_over[nid] += sent > true_r
            truth.sent_min_m[nid] = min(truth.sent_min_m.get(nid, math.inf), sent)
            truth.sources[nid] |= tr.range_sources
            if tr.range_valid:
                truth.range_err_m[nid].append(r_err)
        rng_txt = (
            f"{tr.range_m:6.2f} ± {tr.range_std_m:5.2f}"
            if tr.range_valid
            else f"({tr.range_m:5.1f} ± {min(tr.range_std_m, 99):4.1f})"
        )
        lines.append(
            f"{nid:>9} {bearing:8.1f} {elev:6.1f} {rng_txt:>16} "
            f"{range_source_text(tr.range_sources):>5} {sent:8.2f} {true_r:8.2f} {err_deg:9.2f} "
            f"{rate:9d} {truth.packets.get(nid, 0):7d} {pay:>7}"
            + ("  coasting" if tr.coasting else "")
        )
    c = daemon.counters()
    lines.append("")
    lines.append(
        f"frames {c.get('pipeline.frames', 0)}  sets {c.get('pipeline.arrival_sets', 0)}  "
        f"CAN drops {c.get('can.dropped_overflow', 0)}  "
        f"MAVLink sent {c.get('mavlink.tx_messages', c.get('mavlink.sent', 0))}  "
        f"recording drops {c.get('recording.dropped', 0)}   "
        "(range in brackets: not yet observable; from: S solver, C curvature, P parallax, "
        "A altitude, V velocity; sent: the distance OBSTACLE_DISTANCE_3D carries)"
    )
    if clear:
        out.write("\x1b[H\x1b[2J" + "\n".join(lines) + "\n")
    else:
        rows = " ; ".join(" ".join(x.split()) for x in lines[3:-2])
        out.write(
            f"{lines[0]} | id bearing elev range±σ from sent_m true_m err° Hz packets payload: "
            f"{rows}\n"
        )
    out.flush()


async def _demo(args: argparse.Namespace) -> int:
    from uwb_companion.daemon import Daemon

    base = load_config(args.config)
    autopilot_holder: list[SimAutopilot] = []
    # The autopilot's port is needed for the daemon's config: bind it first.
    swarm_box: list[DemoTruth] = []

    def att(host_ns: int) -> AttitudeSample:
        return swarm_box[0].attitude(host_ns)

    def pos(host_ns: int) -> OwnPositionSample:
        return swarm_box[0].position(host_ns)

    autopilot = SimAutopilot(
        att, pos, altitude_base_m=base.sim.altitude_base_m, landed=base.sim.landed
    )
    await autopilot.start()
    autopilot_holder.append(autopilot)
    cfg = demo_config(base, args, autopilot.port)
    receivers = receivers_from_config(cfg.receivers)
    swarm = Swarm(cfg.sim, receivers, rng=np.random.default_rng(cfg.sim.seed))
    if args.known_altitudes:
        cfg = _with_known_altitudes(cfg, swarm)
    truth = DemoTruth(swarm, time.monotonic_ns())
    truth.min_distance_m = cfg.mavlink.obstacle_distance_3d.min_distance_m
    swarm_box.append(truth)
    tty = sys.stdout.isatty() and not args.no_table

    daemon_box: list[Any] = []

    async def simulate(stop: asyncio.Event) -> None:
        rec = daemon_box[0].recorder
        await _simulate(cfg, swarm, truth, rec.record_truth if rec is not None else None, stop)

    async def autopilot_task(stop: asyncio.Event) -> None:
        await autopilot.run(stop)

    async def display(stop: asyncio.Event) -> None:
        # from the daemon's start (its kernels warmed, this task started), not the swarm's: a
        # slow machine's warm-up no longer eats the demo (a 4 s demo then ended before the
        # autopilot's attitude had streamed)
        end_ns = time.monotonic_ns() + int(args.duration_s * 1e9)
        while not stop.is_set():
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0):
                    await stop.wait()
            now = time.monotonic_ns()
            _table(truth, daemon_box[0], now, sys.stdout, tty)
            if now >= end_ns:
                daemon_box[0].request_stop(f"demo duration {args.duration_s:g} s reached")

    daemon = Daemon(cfg, extra_tasks=(simulate, autopilot_task, display), observer=truth.observe)
    daemon_box.append(daemon)
    code = await daemon.run()
    _summary(truth, daemon, autopilot)
    return code


def _summary(truth: DemoTruth, daemon: Any, autopilot: SimAutopilot) -> None:
    print("\n== demo summary")
    c = daemon.counters()
    print(
        f"CAN frames {c.get('pipeline.frames', 0)}, "
        f"arrival sets {c.get('pipeline.arrival_sets', 0)}, "
        f"solved {c.get('pipeline.solved', 0)}, CAN drops {c.get('can.dropped_overflow', 0)}"
    )
    print(
        "autopilot received: "
        + ", ".join(
            f"{k[3:]} {v}" for k, v in sorted(autopilot.counts.items()) if k.startswith("rx.")
        )
    )
    print(
        f"ArduPilot proximity model: {autopilot.counts.get('proximity.accepted', 0)} "
        f"OBSTACLE_DISTANCE_3D accepted, {autopilot.counts.get('proximity.rejected', 0)} rejected"
    )
    print("errors against the truth, once the autopilot's attitude had streamed for 2 s")
    print(
        "(range: RMS over the outputs whose range was observable, and how often it was; sent: "
        "the distance OBSTACLE_DISTANCE_3D carried, against the true range):"
    )
    print(
        f"{'neighbour':>9} {'motion':>12} {'payload':>8} {'packets':>8} {'dir RMS (deg)':>14} "
        f"{'range RMS (m)':>14} {'range valid':>12} {'from':>5} {'sent/true':>10} "
        f"{'sent > true':>12} {'min sent (m)':>13}"
    )
    motions = truth.swarm.motions
    for nid in truth.swarm.neighbour_ids:
        a = truth.angle_err_deg.get(nid, [])
        r = truth.range_err_m.get(nid, [])
        a_rms = math.sqrt(sum(x * x for x in a) / len(a)) if a else float("nan")
        r_rms = math.sqrt(sum(x * x for x in r) / len(r)) if r else float("nan")
        n_out = truth.range_outputs.get(nid, 0)
        valid = f"{100.0 * len(r) / n_out:.0f} %" if n_out else "-"
        ratios = truth.sent_ratio.get(nid, [])
        med = f"{float(np.median(ratios)):.2f}" if ratios else "-"
        over = f"{100.0 * truth.sent_over.get(nid, 0) / n_out:.1f} %" if n_out else "-"
        n_pk = truth.packets.get(nid, 0)
        pay = f"{100.0 * truth.payloads.get(nid, 0) / n_pk:.0f} %" if n_pk else "-"
        print(
            f"{nid:>9} {motions.get(nid, '?'):>12} {pay:>8} {n_pk:8d} "
            f"{a_rms:14.2f} {r_rms:14.2f} {valid:>12} "
            f"{range_source_text(truth.sources.get(nid, 0)):>5} {med:>10} {over:>12} "
            f"{truth.sent_min_m.get(nid, math.nan):13.2f}"
        )
    all_ratios = [x for v in truth.sent_ratio.values() for x in v]
    if all_ratios:
        n_over = sum(truth.sent_over.values())
        print(
            f"distance sent: median {float(np.median(all_ratios)):.2f} of the true range, above "
            f"it in {100.0 * n_over / len(all_ratios):.2f} % of {len(all_ratios)} outputs "
            "(the obstacle messages carry the range's 99 % lower bound)"
        )
    board = truth.board
    if board is not None and board.protocol_version >= 2:
        own = board.own_payload
        print(
            "our own state at the board (BEACON_PAYLOAD): "
            + (f"{len(own)} bytes, in every beacon we emit" if own else "none received")
        )
    rec = daemon.recorder
    if rec is not None and rec.path is not None:
        path = str(rec.path)
        print(f"\nrecording: {path}")
        exe = _command_name()
        print("try next:")
        print(f"  {exe} inspect {path}")
        print(f"  {exe} replay {path} --out /tmp/replayed.mcap")
        print(f"  {exe} export {path} --topic /uwb/tracks --csv /tmp/tracks.csv")


def _command_name() -> str:
    """How to call us from the user's own shell: the venv's console script (relative when the
    venv is below the working directory), which works whether or not the venv is activated."""
    script = Path(sys.executable).parent / "uwb-companion"
    if not script.exists():
        return f"{sys.executable} -m uwb_companion"
    with contextlib.suppress(ValueError):
        return str(script.relative_to(Path.cwd()))
    return str(script)


def run(args: argparse.Namespace) -> int:
    """Run the demo."""
    return asyncio.run(_demo(args))
