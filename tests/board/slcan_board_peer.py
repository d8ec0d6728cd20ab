"""A board on a pty, in its own process: the far end of the cross-process slcan test.

``python -m tests.board.slcan_board_peer --link PATH --count N [--classic] [--seed S]`` plays a
USB slcan adapter (``SlcanPtyPeer``) at ``PATH`` (a symlink to the pty), prints ``READY PATH``,
waits for the host to open the channel, then sends BOARD_INFO, BOARD_STATUS and ``N`` arrival
sets (encoded with the board codec) and waits for a BEACON_CONFIG, which it prints as
``BEACON <hex>`` before exiting. :func:`expected_sets` gives the same sets to the test.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from uwb_companion.board import codec
from uwb_companion.model import ArrivalSet, BoardInfo, BoardStatus, RawCanFrame
from uwb_companion.sim.slcan_pty import SlcanPtyPeer

BASE = 0x300


def expected_sets(seed: int, count: int) -> list[ArrivalSet]:
    """``count`` seeded sets (some straddling the 40-bit wrap, varied masks)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(count):
        mask = int(rng.integers(1, 256))
        ref = int(rng.integers(0, 1 << 40)) if i % 5 else (1 << 40) - int(rng.integers(1, 3000))
        ticks = tuple(
            (ref + int(rng.integers(0, 30_000))) % (1 << 40) if mask >> k & 1 else 0
            for k in range(8)
        )
        powers = tuple(float(rng.integers(-110, -60)) for _ in range(8))
        out.append(
            ArrivalSet(
                emitter_id=int(rng.integers(1, 40)),
                seq=i & 0xFF,
                host_time_ns=0,
                rx_mask=mask,
                ticks=ticks,
                rx_power_dbm=powers,
                fp_power_dbm=powers,
                board_seq=i & 0xFF,
            )
        )
    return out


def frames_for(sets: list[ArrivalSet], fd: bool) -> list[RawCanFrame]:
    frames: list[RawCanFrame] = []
    for s in sets:
        if fd:
            frames.append(
                RawCanFrame(
                    arbitration_id=BASE,
                    data=codec.encode_arrival_fd(s),
                    host_time_ns=0,
                    is_fd=True,
                    bitrate_switch=True,
                )
            )
        else:
            frames += [
                RawCanFrame(arbitration_id=BASE + off, data=data, host_time_ns=0)
                for off, data in codec.encode_arrival_classic(s)
            ]
    return frames


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--link", required=True)
    p.add_argument("--count", type=int, default=1000)
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--classic", action="store_true")
    p.add_argument("--wait-s", type=float, default=20.0)
    args = p.parse_args(argv)
    with SlcanPtyPeer(link_path=args.link, write_timeout_s=5.0) as peer:
        print("READY", peer.path, flush=True)
        deadline = time.monotonic() + args.wait_s
        while not peer.channel_open:
            if time.monotonic() > deadline:
                print("TIMEOUT waiting for the host", flush=True)
                return 1
            time.sleep(0.005)
        info = BoardInfo(
            host_time_ns=0, protocol_version=1, receiver_count=8, firmware=(1, 2, 3), own_id=99
        )
        status = BoardStatus(
            host_time_ns=0, board_time_ticks=12345, rx_healthy=0xFF, flags=1, temperature_c=31
        )
        peer.write_frames(
            [
                RawCanFrame(
                    arbitration_id=BASE + 0x11, data=codec.encode_board_info(info), host_time_ns=0
                ),
                RawCanFrame(
                    arbitration_id=BASE + 0x10,
                    data=codec.encode_board_status(status),
                    host_time_ns=0,
                ),
            ]
        )
        frames = frames_for(expected_sets(args.seed, args.count), fd=not args.classic)
        for i in range(0, len(frames), 256):
            peer.write_frames(frames[i : i + 256])
        print("SENT", peer.counters().get("frames_written", 0), flush=True)
        while time.monotonic() < deadline:
            if peer.received:
                f = peer.received.popleft()
                print("BEACON", f"{f.arbitration_id:03X}", f.data.hex(), flush=True)
                return 0
            time.sleep(0.005)
        print("TIMEOUT waiting for BEACON_CONFIG", flush=True)
        return 1


if __name__ == "__main__":
    sys.exit(main())
