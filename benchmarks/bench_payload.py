"""Protocol 2 (payloads): CAN bus load, and the latency the assembler's wait for a payload adds.

Run: ``.venv/bin/python benchmarks/bench_payload.py`` (``--quick`` for a short run).

1. Bus load (``uwb_companion.board.bustime``): the fraction of a 1 Mbit/s classic bus and of a
   1/5 Mbit/s FD bus that the board's frames take, with and without a 16-byte neighbour-state
   payload (format 1) on every packet, at the paper's pure-ALOHA ceiling (1,338 packets/s heard)
   and at 5,500 packets/s (FD). Worst-case bit stuffing and no stuffing bound the truth.
2. Latency: a simulated swarm (every neighbour but one carrying payloads, some stale or missing)
   through the simulated board; every frame is stamped with the time its last bit leaves the
   bus (frames serialised at their bus time), read by a host that polls every
   ``--read-ms`` (USB adapters batch about 1 ms) and steps the assembler on each read, or every
   5 ms when nothing arrives (the daemon's ``flush_period_s``). The figure is, per set, the step
   time it came out minus its read time: 0 for protocol 1 (a set comes out in the step that
   reads its last frame), the extra latency for protocol 2.
3. Assembler CPU with payloads: ``push`` and ``push_many`` (20 / 200 / 2,000 frames per call)
   on FD and classic frames, every packet with a 16-byte payload, against the same packets
   without (CPU µs per packet, medians).
"""

from __future__ import annotations

import argparse
import gc
import statistics
import time
from dataclasses import replace

import numpy as np

from uwb_companion.board import Assembler, bustime, codec
from uwb_companion.board.payload import encode_neighbour_state
from uwb_companion.config import SimConfig
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import ArrivalSet, BoardInfo, NeighbourState, RawCanFrame
from uwb_companion.sim.board import SimBoard
from uwb_companion.sim.swarm import Swarm

BASE = 0x300
IDLE_STEP_NS = 5_000_000


def bus_loads() -> None:
    print("CAN bus load, 16-byte payload (format 1) on every packet; worst-case / no stuffing")
    print(f"{'bus':8s} {'packets/s':>9s} {'rx':>3s} {'payload':>8s} {'us/packet':>10s}  load")
    for fd, rate in ((False, 1338), (True, 1338), (True, 5500)):
        for rx in (4, 5, 8) if not fd else (5,):
            for pay in (None, 16):
                worst = bustime.bus_load(rate, rx, pay, fd=fd)
                best = bustime.bus_load(rate, rx, pay, fd=fd, worst=False)
                us = bustime.packet_bus_s(rx, pay, fd=fd) * 1e6
                print(
                    f"{'FD' if fd else 'classic':8s} {rate:9,d} {rx:3d} {pay or 0:8d} {us:10.1f}"
                    f"  {worst:6.1%} / {best:6.1%}"
                )
    for fd in (True, False):
        for pay in (None, 16):
            cap = 1.0 / bustime.packet_bus_s(5, pay, fd=fd)
            cap_best = 1.0 / bustime.packet_bus_s(5, pay, fd=fd, worst=False)
            print(
                f"bus capacity {'FD' if fd else 'classic'}, 5 receivers, payload {pay or 0:2d} B: "
                f"{cap:,.0f} - {cap_best:,.0f} packets/s"
            )


def _bus_stamped(frames: list[RawCanFrame], start_ns: int, fd: bool) -> tuple[list[int], int]:
    """The time each frame's last bit leaves the bus (frames back to back from ``start_ns``)."""
    out = []
    t = start_ns
    for f in frames:
        if fd and f.is_fd:
            t += round(bustime.can_fd_frame_s(len(f.data)) * 1e9)
        else:
            t += round(bustime.can_classic_frame_s(len(f.data)) * 1e9)
        out.append(t)
    return out, t


def latency(neighbours: int, rate_hz: float, fd: bool, seconds: float, read_ns: int) -> None:
    rx = thomson_layout_m(5, 0.25)
    cfg = SimConfig(neighbours=neighbours, rate_hz=rate_hz)
    for version in (1, 2):
        sw = Swarm(cfg, rx, rng=np.random.default_rng(5))
        board = SimBoard(BASE, fd, 5, 0, np.random.default_rng(5), clock=sw.clock,
                         protocol_version=version)  # fmt: skip
        stamped: list[RawCanFrame] = []
        bus_free = 0
        step = 200_000  # the board queues frames as packets arrive (0.2 ms)
        t = 0
        end = round(seconds * 1e9)
        while t < end:
            t += step
            frames = board.frames(sw.advance(t), t)
            times, bus_free = _bus_stamped(frames, max(bus_free, t), fd)
            stamped += [replace(f, host_time_ns=tt) for f, tt in zip(frames, times, strict=True)]
        # the host: reads every read_ns while frames come, else after IDLE_STEP_NS
        asm = Assembler(base_id=BASE)
        lat: list[int] = []
        i = 0
        now = 0
        with_payload = 0
        n = len(stamped)
        while i < n:
            nxt = now + read_ns
            batch_end = i
            while batch_end < n and stamped[batch_end].host_time_ns <= nxt:
                batch_end += 1
            if batch_end == i:
                now = max(now + IDLE_STEP_NS, nxt) if i < n else now + IDLE_STEP_NS
                events = asm.flush(now)
            else:
                now = nxt
                batch = [replace(f, host_time_ns=now) for f in stamped[i:batch_end]]
                i = batch_end
                events = asm.push_many(batch) + asm.flush(now)
            for e in events:
                if isinstance(e, ArrivalSet):
                    lat.append(now - e.host_time_ns)
                    with_payload += e.payload is not None
        events = asm.flush(now + IDLE_STEP_NS)
        lat += [now + IDLE_STEP_NS - e.host_time_ns for e in events if isinstance(e, ArrivalSet)]
        a = np.array(lat, dtype=np.float64) / 1e6
        c = asm.counters()
        print(
            f"latency {'FD' if fd else 'classic':7s} protocol {version}, {neighbours} x "
            f"{rate_hz:g} Hz, read every {read_ns / 1e6:g} ms: {len(lat):,} sets "
            f"({with_payload:,} with payload), extra latency median {np.median(a):.2f} ms, "
            f"p99 {np.percentile(a, 99):.2f} ms, max {a.max():.2f} ms, mean {a.mean():.3f} ms; "
            f"held {c['sets_held']:,}, released without payload {c['sets_no_payload']:,}, "
            f"payload faults {sum(v for k, v in c.items() if k.startswith('payload_')):,}"
        )


def _frame(off: int, data: bytes, t: int, fd: bool) -> RawCanFrame:
    return RawCanFrame(
        arbitration_id=BASE + off, data=data, host_time_ns=t, is_fd=fd, bitrate_switch=fd
    )


def _packets(n: int, fd: bool, payload: bytes | None) -> list[RawCanFrame]:
    rng = np.random.default_rng(1)
    info = BoardInfo(
        host_time_ns=0, protocol_version=2, receiver_count=8, firmware=(1, 0, 0), own_id=0
    )
    out = [_frame(codec.BOARD_INFO_OFFSET, codec.encode_board_info(info), 0, False)]
    for i in range(n):
        mask = 0b11111 if i % 4 else 0xFF
        ref = int(rng.integers(0, 1 << 40))
        ticks = tuple(
            (ref + int(rng.integers(0, 3000))) % (1 << 40) if mask >> k & 1 else 0 for k in range(8)
        )
        s = ArrivalSet(
            emitter_id=1 + i % 20,
            seq=i & 0xFF,
            host_time_ns=i * 100_000,
            rx_mask=mask,
            ticks=ticks,
            rx_power_dbm=(-80.0,) * 8,
            fp_power_dbm=(-85.0,) * 8,
            board_seq=i & 0xFF,
        )
        t = s.host_time_ns
        if fd:
            out.append(_frame(0, codec.encode_arrival_fd(s), t, True))
        else:
            out += [_frame(o, d, t, False) for o, d in codec.encode_arrival_classic(s)]
        if payload is not None:
            frames = codec.encode_arrival_payload(s.emitter_id, s.seq, payload, fd=fd)
            out += [_frame(o, d, t, fd) for o, d in frames]
    return out


def assembler_cpu(n: int, repeats: int) -> None:
    state = NeighbourState(
        flags=7, altitude_m=10.0, velocity_ned_m_s=(1.0, 2.0, 0.0), heading_rad=1.0, age_ms=5
    )
    pay = encode_neighbour_state(state)
    for fd in (True, False):
        for payload in (None, pay):
            frames = _packets(n, fd, payload)
            for batch in (1, 20, 200, 2000) if fd else (1,):
                cpu: list[float] = []
                for _ in range(repeats):
                    asm = Assembler(base_id=BASE)
                    gc.collect()
                    c0 = time.thread_time()
                    if batch == 1:
                        for f in frames:
                            asm.push(f)
                    else:
                        for k in range(0, len(frames), batch):
                            asm.push_many(frames[k : k + batch])
                    asm.flush(1 << 60)
                    cpu.append((time.thread_time() - c0) / n * 1e6)
                    assert asm.counters()["sets"] == n
                    assert asm.counters()["sets_with_payload"] == (n if payload else 0)
                how = "push" if batch == 1 else f"push_many {batch:5,d} frames/call"
                what = "16-byte payload" if payload else "no payload     "
                print(
                    f"assembler {'FD' if fd else 'classic':7s} {how:29s} {what}: "
                    f"{statistics.median(cpu):5.2f} CPU µs/packet"
                )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short run")
    p.add_argument("--read-ms", type=float, default=1.0, help="host read interval (1 ms)")
    args = p.parse_args()
    bus_loads()
    assembler_cpu(20_000 if args.quick else 50_000, 3 if args.quick else 5)
    seconds = 3.0 if args.quick else 10.0
    read_ns = round(args.read_ms * 1e6)
    for neighbours, rate, fd in ((5, 10.0, True), (5, 10.0, False), (60, 20.0, True),
                                 (60, 20.0, False), (250, 20.0, True)):  # fmt: skip
        latency(neighbours, rate, fd, seconds, read_ns)


if __name__ == "__main__":
    main()
