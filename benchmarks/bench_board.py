"""Board link benchmarks: decode + assemble, the reader through the virtual bus, slcan over a pty.

Run: ``.venv/bin/python benchmarks/bench_board.py`` (``--quick`` for a short run; ``--stages``
for the per-stage CPU µs per packet of protocol 2 alone, the figures old vs new trees compare;
``--live N`` for N runs of the reader thread's CPU fed by ``simulate --slcan-pty`` alone).

Targets (issue 3):

- decode and assemble >= 50,000 frames/s on one core; ``Assembler.push_many`` (the pipeline's
  batch path) <= 4 CPU µs per FD packet in steps of 20-2,000 frames;
- reader end to end through the virtual bus >= 20,000 frames/s, memory bounded under overload;
- slcan over a pty >= 5,000 FD frames/s (stock python-can 4.6 shown for comparison);
- the reader thread's share of a core at the daemon's 5,500 packets/s (one FD frame each), fed
  by ``uwb-companion simulate --slcan-pty`` in its own process, as in ``bench_daemon.py``: the
  reader competes with the control path for the GIL, so it should stay <= 3 % of a core.

Figures are medians of a few repeats; the machine is shared, so expect ±20 %.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import itertools
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from tempfile import TemporaryDirectory

import can
import numpy as np
import psutil
from can.interfaces.slcan import slcanBus
from can.interfaces.virtual import VirtualBus

from uwb_companion.board import Assembler, codec
from uwb_companion.config import CanConfig
from uwb_companion.io.can_bus import CanReader
from uwb_companion.io.slcan import FastSlcanBus
from uwb_companion.model import ArrivalSet, RawCanFrame
from uwb_companion.sim.slcan_pty import SlcanPtyPeer

BASE = 0x300
REPO = Path(__file__).resolve().parent.parent


def _sets(n: int, seed: int = 1) -> list[ArrivalSet]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        mask = 0b11111 if i % 4 else 0xFF
        ref = int(rng.integers(0, 1 << 40))
        ticks = tuple(
            (ref + int(rng.integers(0, 3000))) % (1 << 40) if mask >> k & 1 else 0 for k in range(8)
        )
        out.append(
            ArrivalSet(
                emitter_id=1 + i % 20,
                seq=i & 0xFF,
                host_time_ns=i * 100_000,
                rx_mask=mask,
                ticks=ticks,
                rx_power_dbm=(-80.0,) * 8,
                fp_power_dbm=(-85.0,) * 8,
                board_seq=i & 0xFF,
            )
        )
    return out


def _fd_frames(sets: list[ArrivalSet]) -> list[RawCanFrame]:
    return [
        RawCanFrame(
            arbitration_id=BASE,
            data=codec.encode_arrival_fd(s),
            host_time_ns=s.host_time_ns,
            is_fd=True,
            bitrate_switch=True,
        )
        for s in sets
    ]


def _classic_frames(sets: list[ArrivalSet]) -> list[RawCanFrame]:
    return [
        RawCanFrame(arbitration_id=BASE + off, data=data, host_time_ns=s.host_time_ns)
        for s in sets
        for off, data in codec.encode_arrival_classic(s)
    ]


def bench_assemble(n_sets: int, repeats: int) -> None:
    sets = _sets(n_sets)
    for name, frames in (("FD", _fd_frames(sets)), ("classic", _classic_frames(sets))):
        rates = []
        cpu_rates = []
        for _ in range(repeats):
            asm = Assembler()
            gc.collect()
            t0 = time.perf_counter()
            c0 = time.thread_time()
            out = 0
            for f in frames:
                out += len(asm.push(f))
            cpu = time.thread_time() - c0
            dt = time.perf_counter() - t0
            assert out == n_sets, (name, out, asm.counters())
            rates.append(len(frames) / dt)
            cpu_rates.append(len(frames) / cpu)
        med = statistics.median(rates)
        cpu_med = statistics.median(cpu_rates)
        print(
            f"decode+assemble {name:8s}: {cpu_med:10,.0f} frames/s per CPU-second "
            f"({cpu_med * n_sets / len(frames):,.0f} sets/s), wall {med:,.0f} frames/s "
            "(push, one frame per call; target >= 50,000 frames/s on one core)"
        )
    bench_assemble_batches(sets, repeats)


def bench_assemble_batches(sets: list[ArrivalSet], repeats: int) -> None:
    """``Assembler.push_many`` (the pipeline's path) in steps of 20-2,000 FD frames, against
    ``push`` one frame at a time, on the same frames (CPU µs per frame, medians)."""
    frames = _fd_frames(sets)
    n = len(frames)
    for batch in (1, 20, 200, 2000):
        cpu_us = []
        for _ in range(repeats):
            asm = Assembler()
            chunks = [frames[i : i + batch] for i in range(0, n, batch)]
            gc.collect()
            out = 0
            c0 = time.thread_time()
            if batch == 1:
                for f in frames:
                    out += len(asm.push(f))
            else:
                for chunk in chunks:
                    out += len(asm.push_many(chunk))
            cpu_us.append((time.thread_time() - c0) / n * 1e6)
            assert out == n, (batch, out, asm.counters())
        how = "push     " if batch == 1 else f"push_many {batch:5,d} frames/call"
        print(
            f"decode+assemble FD {how:27s}: {statistics.median(cpu_us):5.2f} CPU µs/frame"
            + ("" if batch == 1 else " (target <= 4 µs per FD packet)")
        )


async def _reader_virtual(
    n: int, queue: int, consumer_sleep_s: float
) -> tuple[float, dict[str, int], float]:
    channel = f"bench-{time.monotonic_ns()}"
    cfg = CanConfig(interface="virtual", channel=channel, fd=True, rx_queue_frames=queue)
    tx = VirtualBus(channel=channel, protocol=can.CanProtocol.CAN_FD)
    msg = can.Message(
        arbitration_id=BASE, data=bytes(64), is_fd=True, bitrate_switch=True, is_extended_id=False
    )
    proc = psutil.Process()
    rss0 = proc.memory_info().rss
    peak = rss0

    def send() -> None:
        for _ in range(n):
            tx.send(msg)

    try:
        async with CanReader(cfg) as reader:
            th = threading.Thread(target=send)
            t0 = time.perf_counter()
            th.start()
            got = 0
            while True:
                try:
                    async with asyncio.timeout(1.0):
                        got += len(await reader.get_batch())
                except TimeoutError:
                    break
                if consumer_sleep_s:
                    # a stalled consumer: the loop itself blocks (on purpose)
                    time.sleep(consumer_sleep_s)  # noqa: ASYNC251
                    peak = max(peak, proc.memory_info().rss)
                if (
                    reader.counters()["frames"] >= n
                    and got + reader.counters()["dropped_overflow"] >= n
                ):
                    break
            dt = time.perf_counter() - t0
            th.join()
            c = reader.counters()
    finally:
        tx.shutdown()
    peak = max(peak, proc.memory_info().rss)
    return c["frames"] / dt, c, (peak - rss0) / 1e6


async def _reader_prefilled(n: int) -> float:
    """Reader capacity: the bus already holds ``n`` frames when the reader starts."""
    channel = f"bench-pre-{time.monotonic_ns()}"
    cfg = CanConfig(interface="virtual", channel=channel, fd=True, rx_queue_frames=n)
    rx = VirtualBus(channel=channel, protocol=can.CanProtocol.CAN_FD)
    tx = VirtualBus(channel=channel, protocol=can.CanProtocol.CAN_FD)
    msg = can.Message(
        arbitration_id=BASE, data=bytes(64), is_fd=True, bitrate_switch=True, is_extended_id=False
    )
    for _ in range(n):
        tx.send(msg)
    tx.shutdown()
    t0 = time.perf_counter()
    async with CanReader(cfg, bus_factory=lambda _cfg: rx) as reader:
        got = 0
        async with asyncio.timeout(60):
            while got < n:
                got += len(await reader.get_batch())
        dt = time.perf_counter() - t0
    return n / dt


def bench_reader(n: int, repeats: int) -> None:
    rates = []
    c: dict[str, int] = {}
    for _ in range(repeats):
        rate, c, _ = asyncio.run(_reader_virtual(n, 65_536, 0.0))
        rates.append(rate)
    print(
        f"reader virtual bus, live: {statistics.median(rates):10,.0f} frames/s end to end "
        f"(target >= 20,000; dropped {c['dropped_overflow']}, batches {c['batches']})"
    )
    pre = statistics.median(asyncio.run(_reader_prefilled(n)) for _ in range(repeats))
    print(
        f"reader virtual, prefilled: {pre:9,.0f} frames/s (the reader's own capacity; the live "
        "figure above is bounded by VirtualBus.send in the same process)"
    )
    rate, c, rss_mb = asyncio.run(_reader_virtual(n * 2, 4096, 0.3))
    print(
        f"reader overload         : consumer blocks the loop 300 ms per batch, queue 4096: "
        f"dropped {c['dropped_overflow']:,} of {c['frames']:,}, high water "
        f"{c['queue_high_water']}, RSS growth {rss_mb:.1f} MB (bounded)"
    )


async def _slcan_fast(n: int, peer: SlcanPtyPeer, frames: list[RawCanFrame]) -> tuple[float, float]:
    """(frames/s, CPU µs per frame of the reader thread + the loop, the pty writer left out)."""
    cfg = CanConfig(interface="slcan", channel=peer.path, fd=True)
    async with CanReader(cfg) as reader:
        while True:
            if peer.channel_open:
                break
            await asyncio.sleep(0.005)

        writer_cpu_s = [0.0]

        def write() -> None:
            c0 = time.thread_time()
            for i in range(0, n, 500):
                peer.write_frames(frames[i : i + 500])
            writer_cpu_s[0] = time.thread_time() - c0

        t0 = time.perf_counter()
        cpu0 = time.process_time()
        th = threading.Thread(target=write)
        th.start()
        got = 0
        async with asyncio.timeout(60):
            while got < n:
                got += len(await reader.get_batch())
        dt = time.perf_counter() - t0
        cpu = time.process_time() - cpu0
        th.join()
    return n / dt, (cpu - writer_cpu_s[0]) / n * 1e6


def _slcan_stock(n: int, peer: SlcanPtyPeer, frames: list[RawCanFrame]) -> float:
    bus = slcanBus(channel=peer.path, sleep_after_open=0, bitrate=1_000_000)
    try:
        while not peer.channel_open:
            time.sleep(0.005)

        def write() -> None:
            for i in range(0, n, 500):
                peer.write_frames(frames[i : i + 500])

        t0 = time.perf_counter()
        th = threading.Thread(target=write)
        th.start()
        got = 0
        deadline = time.monotonic() + 60
        while got < n and time.monotonic() < deadline:
            if bus.recv(0.5) is not None:
                got += 1
        dt = time.perf_counter() - t0
        th.join()
    finally:
        with contextlib.suppress(can.CanError):
            bus.shutdown()
    return got / dt


def bench_slcan(n: int, n_stock: int, repeats: int) -> None:
    frames = _fd_frames(_sets(max(n, n_stock)))
    with TemporaryDirectory() as tmp:
        rates = []
        cpus = []
        for _ in range(repeats):
            with SlcanPtyPeer(link_path=Path(tmp) / "tty", write_timeout_s=10.0) as peer:
                rate, cpu_us = asyncio.run(_slcan_fast(n, peer, frames))
            rates.append(rate)
            cpus.append(cpu_us)
        print(
            f"slcan pty FastSlcanBus  : {statistics.median(rates):10,.0f} FD frames/s "
            f"(target >= 5,000), {statistics.median(cpus):.1f} CPU µs/frame "
            "(reader thread + event loop: process_time less the writer's thread_time)"
        )
        with SlcanPtyPeer(link_path=Path(tmp) / "tty", write_timeout_s=30.0) as peer:
            stock = _slcan_stock(n_stock, peer, frames)
        print(f"slcan pty stock 4.6.1   : {stock:10,.0f} FD frames/s (for comparison)")


def _protocol2_frames(n_packets: int, seed: int = 2) -> list[RawCanFrame]:
    """The daemon's stream at 5,000 packets/s (protocol 2): BOARD_INFO v2, BOARD_STATUS, then
    per packet one ARRIVAL_FD (5 receivers) and its FD ARRIVAL_PAYLOAD (a neighbour state)."""
    from uwb_companion.board import payload as pl
    from uwb_companion.model import BoardInfo, BoardStatus, NeighbourState

    info = BoardInfo(
        host_time_ns=0, protocol_version=2, receiver_count=5, firmware=(1, 2, 3), own_id=99
    )
    status = BoardStatus(
        host_time_ns=0, board_time_ticks=1, rx_healthy=0x1F, flags=1, temperature_c=30
    )
    out = [
        RawCanFrame(
            arbitration_id=BASE + codec.BOARD_INFO_OFFSET,
            data=codec.encode_board_info(info),
            host_time_ns=0,
        ),
        RawCanFrame(
            arbitration_id=BASE + codec.BOARD_STATUS_OFFSET,
            data=codec.encode_board_status(status),
            host_time_ns=0,
        ),
    ]
    rng = np.random.default_rng(seed)
    for s in _sets(n_packets, seed):
        five = dataclasses.replace(s, rx_mask=0b11111, ticks=(*s.ticks[:5], 0, 0, 0))
        state = NeighbourState(
            flags=7,
            altitude_m=float(rng.uniform(0, 100)),
            velocity_ned_m_s=(1.0, -2.0, 0.5),
            heading_rad=float(rng.uniform(0, 6)),
            age_ms=20,
        )
        payload = codec.encode_arrival_payload_fd(
            s.emitter_id, s.seq, pl.encode_neighbour_state(state)
        )
        for aid, data in ((BASE, codec.encode_arrival_fd(five)), (BASE + 5, payload)):
            out.append(
                RawCanFrame(
                    arbitration_id=aid,
                    data=data,
                    host_time_ns=s.host_time_ns,
                    is_fd=True,
                    bitrate_switch=True,
                )
            )
    return out


def _stand_in_bus(chunks: list[bytes]) -> FastSlcanBus:
    """A FastSlcanBus without a port: its reads return ``chunks``, then nothing (as
    tests/io/test_can_bus_slcan.py drives the parser)."""
    bus = FastSlcanBus.__new__(FastSlcanBus)
    bus._init_parser()  # noqa: SLF001
    bus.serialPortOrig = None
    it = iter(chunks)

    def read_chunk(_port: object, _fd: object, _deadline: object) -> bytes:
        return next(it, b"")

    bus._read_chunk = read_chunk  # type: ignore[method-assign,assignment]  # noqa: SLF001
    return bus


def bench_stages(n_packets: int, repeats: int, step_packets: int = 50) -> None:
    """Per-stage CPU µs per packet (protocol 2, offline, medians): the slcan parser on reads of
    ~33 frames cut anywhere (as the pty delivers them at 5,000 packets/s), ``push_many`` and
    ``flush`` in steps of ``step_packets`` packets, ``to_solver_input`` and
    ``decode_neighbour_states`` of each step's sets. Outputs are kept through each timing, as
    the daemon's records live on (their deallocation is another stage's cost). Run it from an
    old tree too (``cd OLD && PYTHONPATH=. python /this/file --stages``): it uses only APIs
    both have."""
    from uwb_companion.board import to_solver_input
    from uwb_companion.board.payload import decode_neighbour_states
    from uwb_companion.sim.slcan_pty import format_slcan_frame

    frames = _protocol2_frames(n_packets)
    stream = b"".join(format_slcan_frame(f) for f in frames)
    rng = np.random.default_rng(3)
    cuts = np.cumsum(rng.integers(1500, 4400, size=len(stream) // 1500 + 2))
    bounds = [0, *[int(c) for c in cuts if c < len(stream)], len(stream)]
    chunks = [stream[a:b] for a, b in itertools.pairwise(bounds)]
    step = 2 * step_packets
    steps = [frames[i : i + step] for i in range(0, len(frames), step)]
    offsets = np.zeros(5)
    figures: dict[str, list[float]] = {}

    def add(name: str, cpu_s: float) -> None:
        figures.setdefault(name, []).append(cpu_s / n_packets * 1e6)

    for _ in range(repeats):
        bus = _stand_in_bus(chunks)
        gc.collect()
        c0 = time.thread_time()
        read = [bus.recv_frames(4096, 0) for _ in chunks]  # kept: the records live on
        add("slcan parse (2 frames)", time.thread_time() - c0)
        got = sum(map(len, read))
        assert got == len(frames), (got, len(frames))
        assert bus.bad_lines == 0, bus.bad_lines
        del read
        asm = Assembler()
        all_sets: list[list[ArrivalSet]] = []
        gc.collect()
        c0 = time.thread_time()
        for chunk in steps:
            events = asm.push_many(chunk)
            events.extend(asm.flush(chunk[-1].host_time_ns + 10_000_000))
            all_sets.append([e for e in events if isinstance(e, ArrivalSet)])
        add("push_many + flush", time.thread_time() - c0)
        assert sum(map(len, all_sets)) == n_packets, asm.counters()
        assert asm.counters()["sets_with_payload"] == n_packets, asm.counters()
        gc.collect()
        c0 = time.thread_time()
        inputs = [to_solver_input(sets, offsets) for sets in all_sets]
        add("to_solver_input", time.thread_time() - c0)
        gc.collect()
        c0 = time.thread_time()
        states = [decode_neighbour_states([s.payload for s in sets]) for sets in all_sets]
        add("decode_neighbour_states", time.thread_time() - c0)
        del inputs, states
    total = 0.0
    for name, us in figures.items():
        med = statistics.median(us)
        total += med
        print(f"stage {name:25s}: {med:5.2f} CPU µs/packet (median of {repeats})")
    print(f"stage {'total':25s}: {total:5.2f} CPU µs/packet ({step_packets} packets a step)")


def _thread_cpu_s(native_id: int) -> tuple[float, float]:
    """(utime, stime) of one thread of this process, seconds (Linux ``/proc``)."""
    with open(f"/proc/self/task/{native_id}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    tick = os.sysconf("SC_CLK_TCK")
    return int(fields[11]) / tick, int(fields[12]) / tick


async def _slcan_live(sim: subprocess.Popen[str], link: Path, seconds: float) -> str:
    assert sim.stdout is not None
    line = await asyncio.to_thread(sim.stdout.readline)
    if not line.startswith("slcan pty:"):
        return f"simulate did not start ({line.strip()!r})"
    cfg = CanConfig(interface="slcan", channel=str(link), fd=True)
    async with CanReader(cfg) as reader:
        await asyncio.sleep(1.5)  # the swarm spins up
        tid = next(t.native_id for t in threading.enumerate() if t.name == "can-reader")
        assert tid is not None
        c0, cpu0, t0 = reader.counters(), _thread_cpu_s(tid), time.monotonic()
        async with asyncio.timeout(seconds + 5):
            while time.monotonic() - t0 < seconds:
                await reader.get_batch()
        c1, cpu1, dt = reader.counters(), _thread_cpu_s(tid), time.monotonic() - t0
    n = c1["frames"] - c0["frames"]
    reads = c1["batches"] - c0["batches"]
    user, system = cpu1[0] - cpu0[0], cpu1[1] - cpu0[1]
    cpu = user + system
    return (
        f"{n / dt:,.0f} frames/s in {reads / dt:,.0f} reads/s, reader thread "
        f"{cpu / dt:.1%} of a core ({cpu / max(n, 1) * 1e6:.1f} µs/frame; user "
        f"{user / dt:.1%}, system {system / dt:.1%}), dropped "
        f"{c1['dropped_overflow'] - c0['dropped_overflow']}"
    )


def bench_slcan_live(rate_hz: float, seconds: float) -> None:
    with TemporaryDirectory() as tmp:
        link = Path(tmp) / "tty-live"
        sim = subprocess.Popen(
            [
                sys.executable, "-m", "uwb_companion", "simulate", "--slcan-pty",
                "--slcan-link", str(link), "--neighbours", "20", "--rate-hz", str(rate_hz / 20),
                "--duration-s", str(seconds + 6),
            ],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
        )  # fmt: skip
        try:
            figures = asyncio.run(_slcan_live(sim, link, seconds))
        finally:
            sim.terminate()
            sim.wait(10)
    print(f"slcan live {rate_hz:,.0f} pkt/s : {figures}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short run")
    p.add_argument("--stages", action="store_true", help="only the per-stage CPU (protocol 2)")
    p.add_argument(
        "--live",
        type=int,
        metavar="N",
        help="only the slcan live figure (5,000 packets/s, protocol 2), N runs of 8 s",
    )
    args = p.parse_args()
    if args.stages:
        bench_stages(20_000, 7)
        return
    if args.live:
        for _ in range(args.live):
            bench_slcan_live(5_000, 8.0)
        return
    if args.quick:
        bench_assemble(20_000, 3)
        bench_reader(20_000, 1)
        bench_slcan(10_000, 1_000, 1)
        bench_slcan_live(5_500, 3.0)
    else:
        bench_assemble(100_000, 5)
        bench_reader(100_000, 3)
        bench_slcan(50_000, 3_000, 3)
        bench_slcan_live(5_500, 8.0)


if __name__ == "__main__":
    main()
