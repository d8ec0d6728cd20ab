"""Hostile-input figures of issue 14, re-measured.

Run:  .venv/bin/python benchmarks/bench_hostile.py [--only spoof|flood|slcan|recovery]

1. spoof: a real autopilot (pymavlink codec on a UDP socket) talks to the link's udpin port;
   a spoofer on another port sends HEARTBEAT(sysid 1, comp 1) every 10 ms for 3 s. Reported:
   the real autopilot's OBSTACLE_DISTANCE_3D rate before and during, what the spoofer got;
2. flood: 100,000 packets signed with random wrong keys (random sysid/compid/link id, high
   timestamps) sent over UDP to a signed link in ~12 s, genuine signed ATTITUDE_QUATERNION at
   50 Hz beside them. Reported: log lines (all loggers, INFO and up), RSS growth, genuine samples
   delivered and rejected;
3. slcan: a 200 MiB run without ``\\r`` through FastSlcanBus's line reader (64 KiB reads), then
   a valid line. Reported: RSS growth, the buffer's peak, counters;
4. recovery: a recording of the recorder (fakes), made a ``.part``; one chunk length corrupted,
   and one chunk's header smashed; and the same in the closed file read by the reader.
"""

from __future__ import annotations

import argparse
import asyncio
import dataclasses
import logging
import os
import socket
import struct
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.io.test_mavlink_link import Events, Peer, Tracks, free_udp_port, link_cfg, running
from tests.outputs.helpers import make_track
from uwb_companion.io.mavlink_link import AutopilotLink, NullEvents
from uwb_companion.model import AttitudeSample
from uwb_companion.outputs import dialect

_EPOCH_10US = 1_420_070_400 * 100_000


def rss_mb(field: str = "VmRSS") -> float:
    """Resident set size (``VmHWM``: its peak), MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024
    return float("nan")


class Counting(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.n = 0
        self.bytes = 0

    def emit(self, record: logging.LogRecord) -> None:
        self.n += 1
        self.bytes += len(self.format(record)) + 1


class _AttitudeOnly(NullEvents):
    """Keeps the attitude samples only (not every raw message, as the tests' Events does)."""

    def __init__(self) -> None:
        self.attitude: list[AttitudeSample] = []

    def on_attitude(self, s: AttitudeSample) -> None:
        self.attitude.append(s)


async def spoof() -> None:
    port = free_udp_port()
    link = AutopilotLink(link_cfg(port), Tracks([make_track(3, (2.0, 1.0, 0.0))]), Events())
    real = Peer(port, sysid=1)
    spoofer = Peer(port, sysid=1)

    async def talk(seconds: float, *, spoofing: bool) -> None:
        end = time.monotonic() + seconds
        next_hb = 0.0
        while time.monotonic() < end:
            if time.monotonic() >= next_hb:
                real.heartbeat()
                next_hb = time.monotonic() + 0.5
            if spoofing:
                spoofer.heartbeat()
            real.drain()
            spoofer.drain(reply=False)
            await asyncio.sleep(0.01)

    async with running(link):
        await talk(1.0, spoofing=False)
        n0 = len(real.of("OBSTACLE_DISTANCE_3D"))
        await talk(3.0, spoofing=False)
        before = (len(real.of("OBSTACLE_DISTANCE_3D")) - n0) / 3.0
        n1 = len(real.of("OBSTACLE_DISTANCE_3D"))
        await talk(3.0, spoofing=True)
        during = (len(real.of("OBSTACLE_DISTANCE_3D")) - n1) / 3.0
    c = link.counters()
    print(
        f"spoof: real autopilot OBSTACLE_DISTANCE_3D {before:.1f}/s before, {during:.1f}/s "
        f"during 3 s of spoofed HEARTBEATs ({100 * during / before:.0f} %); spoofer received "
        f"{len(spoofer.received)} messages; rx_other_address {c.get('rx_other_address', 0)}, "
        f"STATUSTEXT to the real one: {[m.text for m in real.of('STATUSTEXT')]}"
    )
    real.close()
    spoofer.close()


async def flood(n: int = 100_000, seconds: float = 12.0) -> None:
    key = os.urandom(32)
    port = free_udp_port()
    with tempfile.TemporaryDirectory() as d:
        kf = Path(d) / "k"
        kf.write_bytes(key)
        cfg = dataclasses.replace(link_cfg(port), signing_key_file=str(kf))
        events = _AttitudeOnly()
        link = AutopilotLink(cfg, Tracks(), events)
        real = Peer(port, sysid=1, key=key)
        attacker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        # the forged packets, made beforehand (pymavlink's packing is the slow part)
        forged = []
        now10 = time.time_ns() // 10_000 - _EPOCH_10US
        for i in range(n):
            c = dialect.MAVLink(None, 1 + i % 254, 1 + (i // 254) % 254)
            c.signing.secret_key = os.urandom(32)
            c.signing.sign_outgoing = True
            c.signing.link_id = i % 256
            c.signing.timestamp = now10 + 10**8 + i
            forged.append(
                bytes(
                    dialect.MAVLink_attitude_quaternion_message(
                        1, 1.0, 0.0, 0.0, 0.0, 0, 0, 0
                    ).pack(c)
                )
            )
        handler = Counting()
        root = logging.getLogger()
        root.addHandler(handler)
        old_level = root.level
        root.setLevel(logging.INFO)
        try:
            async with running(link):
                for _ in range(20):
                    real.heartbeat()
                    real.drain()
                    await asyncio.sleep(0.02)
                rss0 = rss_mb()
                handler.n = handler.bytes = 0
                t0 = time.monotonic()
                sent = 0
                genuine = 0
                next_q = t0
                while sent < n:
                    target = min(n, int((time.monotonic() - t0) / seconds * n) + 1)
                    while sent < target:
                        attacker.sendto(forged[sent], ("127.0.0.1", port))
                        sent += 1
                    if time.monotonic() >= next_q:
                        real.send(
                            dialect.MAVLink_attitude_quaternion_message(
                                genuine, 1.0, 0.0, 0.0, 0.0, 0, 0, 0
                            )
                        )
                        real.heartbeat() if genuine % 25 == 0 else None
                        genuine += 1
                        next_q += 0.02
                    real.drain()
                    await asyncio.sleep(0.001)
                await asyncio.sleep(0.3)
                took = time.monotonic() - t0
                rss1 = rss_mb()
        finally:
            root.removeHandler(handler)
            root.setLevel(old_level)
            attacker.close()
            real.close()
    c = link.counters()
    print(
        f"flood: {n} forged packets in {took:.1f} s: {handler.n} log lines ({handler.bytes} B), "
        f"RSS {rss0:.1f} -> {rss1:.1f} MB ({rss1 - rss0:+.1f}); rx_bad_signature "
        f"{c.get('rx_bad_signature', 0)} (some datagrams dropped by the kernel under load: "
        f"{n - c.get('rx_bad_signature', 0)}); signing streams {c.get('signing.streams')}; "
        f"genuine ATTITUDE_QUATERNION sent {genuine}, delivered {len(events.attitude)}; "
        f"signing.old_timestamp {c.get('signing.old_timestamp')}, rx_good_signatures "
        f"{c.get('rx_good_signatures')}"
    )


def slcan(total_mib: int = 200) -> None:
    from tests.io.test_can_bus_slcan import _fd64_line, _stand_in_bus

    chunk = b"A" * 65536
    count = total_mib * 16
    rss0 = rss_mb()
    hwm0 = rss_mb("VmHWM")

    # one 64 KiB object referenced count times: the list costs 8 bytes per read
    bus = _stand_in_bus([chunk] * count + [b"\r" + _fd64_line(0x300, fill=1)])
    peak = 0
    got = 0
    for _ in range(count + 4):
        got += len(bus.recv_frames(64, 0))
        peak = max(peak, len(bus._rxbuf))  # noqa: SLF001 - what is measured
    rss1 = rss_mb()
    hwm1 = rss_mb("VmHWM")
    print(
        f"slcan: {total_mib} MiB without \\r: RSS {rss0:.1f} -> {rss1:.1f} MB "
        f"({rss1 - rss0:+.1f}), peak RSS {hwm0:.1f} -> {hwm1:.1f} MB, buffer peak {peak} B, "
        f"bad_lines {bus.bad_lines}, "
        f"long_lines {getattr(bus, 'long_lines', None)}, frames after it {got}"
    )


def recovery() -> None:
    from tests.recording import fakes
    from uwb_companion.io.mcap_source import McapFile, recover_part

    logging.getLogger("uwb_companion").setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory() as d:
        dd = Path(d)
        path = fakes.multi_chunk_recording(
            dd,
            steps=150,
            seed=3,
            chunk_kib=16,
            pause_every=5,
            pause_s=0.02,
            metadata={"bench": "hostile"},
        )
        full = path.read_bytes()
        total = McapFile(path).scan()
        start = struct.unpack_from("<Q", full, len(full) - 28)[0]
        data = full[:start]
        chunks = []
        pos = 8
        while pos + 9 <= len(data):
            op, length = struct.unpack_from("<BQ", data, pos)
            if op == 0x06:
                chunks.append(pos)
            pos += 9 + length
        victim = chunks[len(chunks) // 5]

        def damaged(buf: bytes, how: str) -> bytes:
            b = bytearray(buf)
            if how == "length":
                struct.pack_into("<Q", b, victim + 1, 2**40)
            else:
                b[victim + 1 : victim + 57] = bytes((37 * i + 11) & 0xFF for i in range(56))
            return bytes(b)

        for how in ("length", "smash"):
            part = dd / f"{how}.mcap.part"
            part.write_bytes(damaged(data, how))
            res = recover_part(part)
            got = McapFile(res.output).scan() if res.output else 0
            print(
                f"recovery ({how} of chunk {len(chunks) // 5} of {len(chunks)}): {got} of "
                f"{total} messages recovered ({100 * got / total:.1f} %), skipped "
                f"{getattr(res, 'skipped_bytes', '?')} B, original kept: "
                f"{kept.name if (kept := getattr(res, 'kept', None)) else 'no'}"
            )
            closed = dd / f"{how}-closed.mcap"
            closed.write_bytes(damaged(full, how))
            mf = McapFile(closed)
            n = mf.scan()
            print(
                f"closed file ({how}): {n} of {total} messages read "
                f"({100 * n / total:.1f} %), complete {mf.complete}, chunk index used "
                f"{getattr(mf, 'used_chunk_index', '?')}, repaired lengths "
                f"{getattr(mf, 'repaired_lengths', '?')}"
            )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", choices=["spoof", "flood", "slcan", "recovery"])
    args = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, stream=open(os.devnull, "w"))  # noqa: SIM115
    if args.only in (None, "spoof"):
        asyncio.run(spoof())
    if args.only in (None, "flood"):
        asyncio.run(flood())
    if args.only in (None, "slcan"):
        slcan()
    if args.only in (None, "recovery"):
        recovery()


if __name__ == "__main__":
    main()
