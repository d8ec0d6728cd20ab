"""MAVLink output benchmarks: encode+send rate, Track -> wire latency, serial budget, memory.

Run:  .venv/bin/python benchmarks/bench_mavlink.py [--quick]

1. encode + send: OBSTACLE_DISTANCE_3D built from a Track, packed by the generated dialect and
   written to a UDP loopback socket, one core (target >= 20,000 messages/s), unsigned and signed;
   and through the whole AutopilotLink output path (scheduler, builders, pack, counters, UDP)
   with 500 neighbours in view and an unlimited budget;
2. latency from a Track handed to the scheduler to its bytes read back from loopback (median,
   p99), through the same path the link uses (OutputScheduler.poll -> pack -> UdpTransport);
3. what a 921,600-baud serial link allows (bytes per message, neighbours per cycle);
4. memory of the scheduler with 500 neighbours in view over many cycles (tracemalloc);
5. link loss and return: how long the link takes to notice a silent autopilot, and its return
   (target: within 2 s each), against a pymavlink-codec peer on UDP loopback.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import os
import socket
import statistics
import sys
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.outputs.helpers import make_track
from uwb_companion.config import MavlinkConfig, ObstacleDistance3dConfig
from uwb_companion.io.transports import UdpTransport, parse_url
from uwb_companion.model import Track
from uwb_companion.outputs import OutputScheduler, dialect, obstacle_distance_3d
from uwb_companion.outputs.scheduler import wire_size_max

MS = 1_000_000


def encode_send_rate(n: int, *, signed: bool) -> float:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.connect(rx.getsockname())
    mav = dialect.MAVLink(None, 1, 191)
    if signed:
        mav.signing.secret_key = os.urandom(32)
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = 1
    cfg = ObstacleDistance3dConfig()
    tracks = [make_track(i, (2.0 + 0.01 * i, 1.0, -0.5)) for i in range(100)]
    t0 = time.perf_counter()
    for k in range(n):
        msg = obstacle_distance_3d(tracks[k % 100], time_boot_ms=k, cfg=cfg)
        assert msg is not None
        buf = msg.pack(mav)
        mav.seq = (mav.seq + 1) % 256
        with contextlib.suppress(BlockingIOError):  # receiver buffer full
            tx.send(buf)
    dt = time.perf_counter() - t0
    rx.close()
    tx.close()
    return n / dt


async def link_path_rate(cycles: int) -> float:
    from uwb_companion.io.mavlink_link import AutopilotLink, NullEvents

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    url = f"udpout:127.0.0.1:{rx.getsockname()[1]}"
    # max_age_s huge: the fixed tracks stay "fresh", so the loop times the link alone.
    cfg = dataclasses.replace(
        MavlinkConfig(url=url, system_id=1), link_budget_bytes_s=1e9, max_age_s=1e9
    )
    tracks = [make_track(i, (1.0 + 0.05 * i, 0.3, 0.0)) for i in range(500)]

    class Source:
        def tracks(self, now_ns: int) -> list[Track]:
            del now_ns
            return tracks

    link = AutopilotLink(cfg, Source(), NullEvents())
    tr = UdpTransport(parse_url(url), lambda _b: None)
    await tr.open()
    link._main.transport = tr  # noqa: SLF001 - drive the output path without the tick loop
    now = time.monotonic_ns()
    t0 = time.perf_counter()
    for _ in range(cycles):
        now += 50 * MS
        link._run_outputs(now)  # noqa: SLF001
    dt = time.perf_counter() - t0
    tr.close()
    rx.close()
    return link.counters()["tx_messages"] / dt


async def latency(n: int) -> tuple[float, float]:
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    port = rx.getsockname()[1]
    tr = UdpTransport(parse_url(f"udpout:127.0.0.1:{port}"), lambda _b: None)
    await tr.open()
    cfg = dataclasses.replace(MavlinkConfig(), link_budget_bytes_s=1e9)
    sched = OutputScheduler(cfg, start_ns=0)
    mav = dialect.MAVLink(None, 1, 191)
    track = make_track(5, (3.0, 0.0, 0.0))
    lat: list[float] = []
    t_sched = 0
    for _ in range(n):
        t_sched += 50 * MS  # one 3D cycle due each time
        t0 = time.perf_counter_ns()
        live = dataclasses.replace(track, host_time_ns=t_sched, last_update_ns=t_sched)
        items = sched.poll(
            t_sched, [live], time_boot_ms=t_sched // MS, time_usec=0, autopilot_time=True
        )
        for it in items:
            buf = it.message.pack(mav)
            mav.seq = (mav.seq + 1) % 256
            tr.write(buf)
        for _it in items:
            rx.recv(512)
        lat.append((time.perf_counter_ns() - t0) / 1e3)
    tr.close()
    rx.close()
    lat.sort()
    return statistics.median(lat), lat[int(0.99 * (len(lat) - 1))]


def serial_budget() -> None:
    baud = 921_600
    bytes_s = baud / 10  # 8N1
    cfg = MavlinkConfig()
    rate = cfg.obstacle_distance_3d.rate_hz
    for signed in (False, True):
        size = wire_size_max(dialect.MAVLink_obstacle_distance_3d_message, signed=signed)
        un = wire_size_max(dialect.MAVLink_uwb_neighbour_message, signed=signed)
        per_cycle_full = bytes_s / rate / size
        per_cycle_cfg = cfg.link_budget_bytes_s / rate / size
        print(
            f"  {'signed  ' if signed else 'unsigned'}: OBSTACLE_DISTANCE_3D {size} B, "
            f"UWB_NEIGHBOUR {un} B; at {rate:.0f} Hz the whole {bytes_s:.0f} B/s carries "
            f"{per_cycle_full:.0f} neighbours/cycle, the default budget "
            f"({cfg.link_budget_bytes_s:.0f} B/s) {per_cycle_cfg:.0f}"
        )


def memory(cycles: int) -> tuple[float, float]:
    sched = OutputScheduler(MavlinkConfig(), start_ns=0)
    tracks = [make_track(i, (1.0 + 0.05 * i, 0.3, 0.0)) for i in range(500)]
    t = 0
    tracemalloc.start()
    samples = []
    for k in range(cycles):
        live = [dataclasses.replace(x, host_time_ns=t, last_update_ns=t) for x in tracks]
        sched.poll(t, live, time_boot_ms=t // MS, time_usec=0, autopilot_time=True)
        t += 50 * MS
        if k in (cycles // 4, cycles - 1):
            samples.append(tracemalloc.get_traced_memory()[0] / 1024)
    tracemalloc.stop()
    return samples[0], samples[1]


def alive(link: object) -> bool:
    """``link.alive`` through a call (it changes while we wait)."""
    return bool(getattr(link, "alive", False))


async def loss_and_return() -> tuple[float, float]:
    from tests.io.test_mavlink_link import Events, Peer, Tracks, free_udp_port, pump
    from uwb_companion.io.mavlink_link import AutopilotLink

    port = free_udp_port()
    link = AutopilotLink(MavlinkConfig(url=f"udpin:127.0.0.1:{port}"), Tracks(), Events())
    stop = asyncio.Event()
    task = asyncio.create_task(link.run(stop))
    peer = Peer(port)
    try:
        await asyncio.sleep(0.2)  # the link binds its socket
        await pump(peer, 1.0)
        peer.heartbeat()  # the last message before the autopilot goes silent
        t0 = time.monotonic()
        while alive(link):
            await pump(peer, 0.01, heartbeat=False)
        lost_s = time.monotonic() - t0
        t1 = time.monotonic()
        while not alive(link):
            await pump(peer, 0.01)
        back_s = time.monotonic() - t1
    finally:
        stop.set()
        await task
        peer.close()
    return lost_s, back_s


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short run")
    args = p.parse_args()
    n = 20_000 if args.quick else 200_000
    print("1. encode + send OBSTACLE_DISTANCE_3D (one core, UDP loopback)")
    for signed in (False, True):
        runs = [encode_send_rate(n, signed=signed) for _ in range(1 if args.quick else 3)]
        print(
            f"  {'signed  ' if signed else 'unsigned'}: median {statistics.median(runs):,.0f} "
            f"messages/s (target >= 20,000)"
        )
    rate = asyncio.run(link_path_rate(10 if args.quick else 40))
    print(f"  whole AutopilotLink output path, 500 neighbours: {rate:,.0f} messages/s")
    med, p99 = asyncio.run(latency(500 if args.quick else 5000))
    print(
        "2. Track -> bytes on the wire (poll + build + pack + UDP): "
        f"median {med:.0f} us, p99 {p99:.0f} us"
    )
    print("3. 921,600 baud serial (92,160 B/s, 8N1)")
    serial_budget()
    first, last = memory(50 if args.quick else 400)
    print(
        f"4. scheduler memory, 500 neighbours: {first:.0f} KiB after 1/4 of the cycles, "
        f"{last:.0f} KiB at the end"
    )
    lost_s, back_s = asyncio.run(loss_and_return())
    print(
        f"5. link loss noticed {lost_s:.2f} s after the autopilot's last message, its return "
        f"after {back_s:.2f} s (target <= 2 s each)"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
