"""MAVLink output benchmarks: encode+send rate, Track -> wire latency, serial budget, memory.

Run:  .venv/bin/python benchmarks/bench_mavlink.py [--quick]

1. encode + send: OBSTACLE_DISTANCE_3D built from a Track, framed as the link does
   (``messages.pack_fields``: the generated ``pack``'s bytes) and written to a UDP loopback
   socket, one core (target >= 20,000 messages/s), unsigned and signed;
   and through the whole AutopilotLink output path (scheduler, builders, pack, counters, UDP)
   with 500 neighbours in view and an unlimited budget;
2. latency from a Track handed to the scheduler to its bytes read back from loopback (median,
   p99), through the same path the link uses (OutputScheduler.poll -> pack -> UdpTransport);
3. what a 921,600-baud serial link allows (bytes per message, neighbours per cycle);
4. memory of the scheduler with 500 neighbours in view over many cycles (tracemalloc);
5. link loss and return: how long the link takes to notice a silent autopilot, and its return
   (target: within 2 s each), against a pymavlink-codec peer on UDP loopback.
6. the daemon's load (issue 16): 20 neighbours in view, the default outputs (OBSTACLE_DISTANCE_3D
   20 Hz, UWB_NEIGHBOUR 10 Hz: 600 messages/s) through ``send_due_outputs`` to UDP loopback, and
   60 ATTITUDE_QUATERNION/s in through the receive path: CPU ms per second of link time.
   ``--serial``: on a pty at 921600 baud instead (a flight controller's UART).
7. the link running in real time (its timer, HEARTBEAT, TIMESYNC) with a data source stepping
   every 4 ms and calling ``send_due_outputs``: the process's CPU % over 2-5 s.
   ``--repos OLD,NEW [--repeat 5]`` runs only this (with sections 1 and 2), each tree's own
   code in a child process, alternating, and prints the medians and new/old.

Old against new, one run (the ninth session's figures in docs/mavlink.md):
  git clone -q . /tmp/mav-old && git -C /tmp/mav-old checkout -q fe13dc7
  nice -n 10 .venv/bin/python benchmarks/bench_mavlink.py --repos /tmp/mav-old,. --repeat 5
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import os
import socket
import statistics
import subprocess
import sys
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

# The tree whose code is measured: --repo DIR (the children of --repos), else this one.
sys.path.insert(
    0,
    sys.argv[sys.argv.index("--repo") + 1]
    if "--repo" in sys.argv
    else str(Path(__file__).resolve().parent.parent),
)

from tests.outputs.helpers import make_track
from uwb_companion.config import MavlinkConfig, ObstacleDistance3dConfig
from uwb_companion.io.transports import UdpTransport, parse_url
from uwb_companion.model import Track
from uwb_companion.outputs import OutputScheduler, dialect, messages, obstacle_distance_3d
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
    # the link's own encoder: the builder's fields framed by pack_fields since the ninth
    # session, the built message's generated pack before (a --repos tree without it)
    fields_of = getattr(messages, "obstacle_distance_3d_fields", None)
    pack_fields = getattr(messages, "pack_fields", None)
    od3 = dialect.MAVLink_obstacle_distance_3d_message
    t0 = time.perf_counter()
    for k in range(n):
        if fields_of is None or pack_fields is None:
            msg = obstacle_distance_3d(tracks[k % 100], time_boot_ms=k, cfg=cfg)
            assert msg is not None
            buf = msg.pack(mav)
        else:
            fields = fields_of(tracks[k % 100], time_boot_ms=k, cfg=cfg)
            assert fields is not None
            buf = pack_fields(od3, fields, mav)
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
    # the link's own encoder: pack_fields since the ninth session, msg.pack before (--repos)
    pack_fields: Callable[..., bytes] | None = getattr(messages, "pack_fields", None)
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
            buf = (
                it.message.pack(mav)
                if pack_fields is None
                else pack_fields(it.message_type, it.fields, mav)
            )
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


async def daemon_load(seconds: float, *, serial: bool = False) -> dict[str, float]:
    """Section 6 with this tree's code: CPU ms per second of link time, out and in; on UDP
    loopback, or with ``serial`` on a pty (``DEVICE:921600``, as a flight controller's UART)."""
    import tty

    from uwb_companion.io.mavlink_link import AutopilotLink, NullEvents
    from uwb_companion.io.transports import make_transport
    from uwb_companion.outputs import dialect as d

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    url = f"udpout:127.0.0.1:{rx.getsockname()[1]}"
    master = slave = -1
    if serial:
        master, slave = os.openpty()
        tty.setraw(master)
        os.set_blocking(master, False)
        url = f"{os.ttyname(slave)}:921600"
    cfg = dataclasses.replace(MavlinkConfig(url=url, system_id=1), max_age_s=1e9)
    base = [make_track(i + 1, (3.0 + 0.7 * i, 1.0 - 0.1 * i, -0.5)) for i in range(20)]
    clock = [time.monotonic_ns()]
    current = [base]

    class Source:
        def tracks(self, now_ns: int) -> list[Track]:
            del now_ns
            return current[0]

    link = AutopilotLink(cfg, Source(), NullEvents(), clock=lambda: clock[0])
    tr = make_transport(url, lambda _b: None)
    await tr.open()
    link._main.transport = tr  # noqa: SLF001 - the output path without the tick loop
    link._running = True  # noqa: SLF001 - send_due_outputs runs only while running
    ap = d.MAVLink(None, 1, 1)

    def packed(msg: d.MAVLink_message) -> bytes:
        buf = msg.pack(ap)
        ap.seq = (ap.seq + 1) % 256
        return bytes(buf)

    link._on_data(link._main, packed(d.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)))  # noqa: SLF001
    inbound = [
        packed(d.MAVLink_attitude_quaternion_message(20 * k, 1.0, 0, 0, 0, 0, 0, 0, [0.0] * 4))
        for k in range(50)
    ]
    out_s = in_s = 0.0
    cycles = round(seconds * 20)
    for c in range(cycles):
        clock[0] += 50 * MS  # one OBSTACLE_DISTANCE_3D cycle each time, UWB_NEIGHBOUR every other
        now = clock[0]
        current[0] = [dataclasses.replace(t, host_time_ns=now, last_update_ns=now) for t in base]
        t0 = time.perf_counter()
        link.send_due_outputs(now)
        await asyncio.sleep(0)  # a write the transport queued for this loop pass goes too
        t1 = time.perf_counter()
        for k in range(3):  # 60 messages/s in
            link._on_data(link._main, inbound[(3 * c + k) % 50])  # noqa: SLF001
        t2 = time.perf_counter()
        out_s += t1 - t0
        in_s += t2 - t1
        with contextlib.suppress(BlockingIOError):
            while rx.recv(512):
                pass
        with contextlib.suppress(BlockingIOError, OSError):
            while serial and os.read(master, 65536):
                pass
    sent = link.counters()["tx_messages"]
    tr.close()
    rx.close()
    if serial:
        os.close(master)
        os.close(slave)
    return {
        "out_ms_s": out_s / seconds * 1e3,
        "in_ms_s": in_s / seconds * 1e3,
        "us_per_message_out": out_s / sent * 1e6,
        "messages_out_s": sent / seconds,
    }


async def realtime_cpu(seconds: float) -> float:
    """Section 7: the link running (its timer, HEARTBEAT, TIMESYNC) with a data source that
    steps every 4 ms and calls ``send_due_outputs`` (the daemon's data-aligned outputs), 20
    neighbours, UDP loopback: the process's CPU % of one core over ``seconds`` of wall time
    (the 4 ms driver included, the same for every tree)."""
    from uwb_companion.io.mavlink_link import AutopilotLink, NullEvents

    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.setblocking(False)
    cfg = MavlinkConfig(url=f"udpout:127.0.0.1:{rx.getsockname()[1]}", system_id=1)
    base = [make_track(i + 1, (3.0 + 0.7 * i, 1.0 - 0.1 * i, -0.5)) for i in range(20)]
    current = [base]

    class Source:
        def tracks(self, now_ns: int) -> list[Track]:
            del now_ns
            return current[0]

    link = AutopilotLink(cfg, Source(), NullEvents(), output_grace_s=0.01)
    stop = asyncio.Event()
    task = asyncio.create_task(link.run(stop))
    await asyncio.sleep(0.3)
    t0, c0 = time.monotonic(), time.process_time()
    while time.monotonic() - t0 < seconds:
        await asyncio.sleep(0.004)
        now = time.monotonic_ns()
        current[0] = [dataclasses.replace(t, host_time_ns=now, last_update_ns=now) for t in base]
        link.send_due_outputs(now)
        with contextlib.suppress(BlockingIOError):
            while rx.recv(512):
                pass
    cpu = 100.0 * (time.process_time() - c0) / (time.monotonic() - t0)
    stop.set()
    await task
    rx.close()
    return cpu


async def child(seconds: float, *, serial: bool) -> dict[str, float]:
    """What a ``--repos`` child measures with its tree's code: section 6, the link output
    path with 500 neighbours (section 1) and Track -> wire latency (section 2)."""
    out = await daemon_load(seconds, serial=serial)
    out["encode_send_unsigned_s"] = encode_send_rate(50_000, signed=False)
    out["encode_send_signed_s"] = encode_send_rate(50_000, signed=True)
    out["path_500_messages_s"] = await link_path_rate(10)
    out["latency_median_us"], out["latency_p99_us"] = await latency(2000)
    out["realtime_cpu_percent"] = await realtime_cpu(2.0)
    return out


def compare_trees(repos: list[Path], repeat: int, seconds: float, *, serial: bool) -> None:
    """Section 6 for each tree in a child process, alternating; medians and new/old."""
    from benchmarks.bench_daemon import tree_label  # this tree's (the children run another's)

    runs: dict[Path, list[dict[str, float]]] = {r: [] for r in repos}
    for _ in range(repeat):
        for repo in repos:
            out = subprocess.run(
                [
                    sys.executable,
                    __file__,
                    "--load-only",
                    "--seconds",
                    str(seconds),
                    "--repo",
                    str(repo),
                    *(["--serial"] if serial else []),
                ],
                cwd=repo,
                check=True,
                capture_output=True,
                text=True,
            )
            runs[repo].append(json.loads(out.stdout.strip().splitlines()[-1]))
    base = repos[0]
    on = "a pty at 921600 baud" if serial else "UDP loopback"
    print(f"6. daemon load on {on}, {repeat} runs of {seconds:.0f} s each, medians:")
    for repo in repos:
        med = {k: statistics.median(r[k] for r in runs[repo]) for k in runs[repo][0]}
        base_med = {k: statistics.median(r[k] for r in runs[base]) for k in med}
        ratio = (
            ""
            if repo == base
            else (
                f"  (new/old: out {med['out_ms_s'] / base_med['out_ms_s']:.2f}, "
                f"in {med['in_ms_s'] / base_med['in_ms_s']:.2f})"
            )
        )
        print(
            f"  {tree_label(repo)}: out {med['out_ms_s']:.2f} ms/s "
            f"({med['us_per_message_out']:.1f} us/message, {med['messages_out_s']:.0f}/s), "
            f"in {med['in_ms_s']:.2f} ms/s{ratio}\n"
            f"    encode + send OBSTACLE_DISTANCE_3D {med['encode_send_unsigned_s']:,.0f} "
            f"messages/s unsigned, {med['encode_send_signed_s']:,.0f} signed; "
            f"link output path, 500 neighbours: {med['path_500_messages_s']:,.0f} messages/s;"
            f" Track -> wire (UDP): median {med['latency_median_us']:.0f} us, "
            f"p99 {med['latency_p99_us']:.0f} us\n"
            f"    7. the link running, data-aligned outputs every 4 ms: "
            f"{med['realtime_cpu_percent']:.2f} % CPU"
        )


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short run")
    p.add_argument("--repos", default="", help="OLD,NEW: section 6 only, each tree's code")
    p.add_argument("--repeat", type=int, default=5, help="runs per tree with --repos")
    p.add_argument("--seconds", type=float, default=10.0, help="section 6: link time per run")
    p.add_argument("--serial", action="store_true", help="section 6 on a pty, not UDP")
    p.add_argument("--load-only", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--repo", default="", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.load_only:
        print(json.dumps(asyncio.run(child(args.seconds, serial=args.serial))))
        return 0
    if args.repos:
        repos = [Path(r).resolve() for r in args.repos.split(",") if r]
        compare_trees(repos, args.repeat, args.seconds, serial=args.serial)
        return 0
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
    for serial in (False, True):
        load = asyncio.run(daemon_load(2.0 if args.quick else args.seconds, serial=serial))
        print(
            f"6. daemon load on {'a pty' if serial else 'UDP'}: out {load['out_ms_s']:.2f} ms/s "
            f"({load['us_per_message_out']:.1f} us/message, {load['messages_out_s']:.0f}/s), "
            f"in {load['in_ms_s']:.2f} ms/s"
        )
    cpu = asyncio.run(realtime_cpu(2.0 if args.quick else 5.0))
    print(f"7. the link running, data-aligned outputs every 4 ms: {cpu:.2f} % CPU")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
