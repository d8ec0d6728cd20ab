"""``uwb-companion capacity``: swarm size limits (the paper's Table 1) and the UWB frame time.

Without DW1000 options the frame time is the paper's 137.4 µs, so the table is Table 1
exactly. With any of ``--payload``, ``--prf``, ``--preamble``, ``--data-rate`` the frame time is
computed for that configuration (DW1000 User Manual formula; see
:mod:`uwb_companion.solver.capacity`); ``--frame-us`` sets it directly.

``--can`` adds the board link: the CAN bus load of the packets heard at the UWB channel's pure
ALOHA ceiling (and at ``--can-rate``), FD and classic, with ``--receivers`` receivers and a
``--can-payload``-byte payload per packet (protocol 2; 0 = none), worst-case bit stuffing and
none (:mod:`uwb_companion.board.bustime`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from dataclasses import dataclass

from uwb_companion.board import bustime
from uwb_companion.solver import capacity as cap

__all__ = ["CanLoad", "add_arguments", "can_loads", "run"]


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from exc
    if not v > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return v


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of the ``capacity`` subcommand."""
    parser.add_argument(
        "--control-frequency",
        type=_positive_float,
        default=10.0,
        metavar="HZ",
        help="position updates each UAV needs per second (default 10, as the paper)",
    )
    parser.add_argument(
        "--payload",
        type=int,
        default=None,
        metavar="BYTES",
        help="MAC frame length in bytes (header + payload + FCS), 1-1023; computes the frame time",
    )
    parser.add_argument(
        "--prf",
        type=int,
        choices=cap.PRFS_MHZ,
        default=None,
        metavar="MHZ",
        help="pulse repetition frequency, 16 or 64 MHz (default 64 when computing)",
    )
    parser.add_argument(
        "--preamble",
        type=int,
        choices=cap.PREAMBLE_LENGTHS,
        default=None,
        metavar="SYMBOLS",
        help="preamble length in symbols (default 128 when computing)",
    )
    parser.add_argument(
        "--data-rate",
        type=int,
        choices=cap.DATA_RATES_KBPS,
        default=None,
        metavar="KBPS",
        help="data rate: 110, 850 or 6800 kb/s (default 6800 when computing)",
    )
    parser.add_argument(
        "--frame-us",
        type=_positive_float,
        default=None,
        metavar="US",
        help="use this frame time in microseconds (overrides the DW1000 options)",
    )
    parser.add_argument(
        "--can",
        action="store_true",
        help="also the CAN bus load of the board's frames (FD and classic) at these rates",
    )
    parser.add_argument(
        "--can-payload",
        type=int,
        default=16,
        metavar="BYTES",
        help="payload per packet on CAN (protocol 2), 0-24 bytes; 0 = none (default 16)",
    )
    parser.add_argument(
        "--can-rate",
        type=_positive_float,
        default=5500.0,
        metavar="PACKETS_S",
        help="a second packet rate for the CAN figures (default 5500)",
    )
    parser.add_argument(
        "--receivers", type=int, default=5, metavar="N", help="receivers on the board, 4-8"
    )
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")


def _frame_s(args: argparse.Namespace) -> tuple[float, str]:
    if args.frame_us is not None:
        return args.frame_us * 1e-6, "given"
    if all(v is None for v in (args.payload, args.prf, args.preamble, args.data_rate)):
        return cap.PAPER_FRAME_S, "the paper's: 20-byte payload with security"
    payload = 20 if args.payload is None else args.payload
    prf = 64 if args.prf is None else args.prf
    plen = 128 if args.preamble is None else args.preamble
    rate = 6800 if args.data_rate is None else args.data_rate
    frame = cap.frame_time_s(
        payload_bytes=payload, prf_mhz=prf, preamble_length=plen, data_rate_kbps=rate
    )
    return frame, f"DW1000: {payload} B, PRF {prf} MHz, preamble {plen}, {rate} kb/s"


@dataclass(frozen=True, slots=True, kw_only=True)
class CanLoad:
    """The CAN bus load of a packet rate: worst-case bit stuffing and none."""

    bus: str
    packets_per_s: float
    load_worst: float
    load_no_stuffing: float
    capacity_worst: float
    capacity_no_stuffing: float


def can_loads(rates: list[float], receivers: int, payload_bytes: int | None) -> list[CanLoad]:
    """Bus load of ``rates`` packets/s on FD and classic CAN (``payload_bytes`` per packet)."""
    out: list[CanLoad] = []
    for fd in (True, False):
        per = bustime.packet_bus_s(receivers, payload_bytes, fd=fd)
        per_best = bustime.packet_bus_s(receivers, payload_bytes, fd=fd, worst=False)
        out += [
            CanLoad(
                bus="fd" if fd else "classic",
                packets_per_s=rate,
                load_worst=rate * per,
                load_no_stuffing=rate * per_best,
                capacity_worst=1.0 / per,
                capacity_no_stuffing=1.0 / per_best,
            )
            for rate in rates
        ]
    return out


def run(args: argparse.Namespace) -> int:
    """Print the table (or JSON); 0 on success, 2 on a bad option value."""
    try:
        frame_s, source = _frame_s(args)
    except ValueError as exc:
        print(f"uwb-companion capacity: {exc}")
        return 2
    if not 4 <= args.receivers <= 8 or not 0 <= args.can_payload <= 24:
        print(
            "uwb-companion capacity: --receivers must be 4-8 and --can-payload 0-24, got "
            f"{args.receivers} and {args.can_payload}"
        )
        return 2
    rows = cap.table1(frame_s, args.control_frequency)
    aloha_rate = cap.ALOHA_EFFICIENCY / frame_s
    can = (
        can_loads([aloha_rate, args.can_rate], args.receivers, args.can_payload or None)
        if args.can
        else None
    )
    if args.json:
        print(
            json.dumps(
                {
                    "rows": [
                        {
                            "method": r.method,
                            "anchors": r.anchors,
                            "transmissions": r.transmissions,
                            "aloha": r.aloha,
                            "max": r.max,
                        }
                        for r in rows
                    ],
                    "frame_s": frame_s,
                }
                | ({"can": [dataclasses.asdict(c) for c in can]} if can is not None else {})
            )
        )
        return 0
    rate = 1.0 / frame_s
    print(f"Frame time {frame_s * 1e6:.2f} us ({source})")
    print(
        f"Frame rate {math.floor(rate)}/s at most, "
        f"{math.floor(rate * cap.ALOHA_EFFICIENCY)}/s with pure ALOHA (1/2e); "
        f"control frequency {args.control_frequency:g} Hz"
    )
    print()
    width = max(len(r.method) for r in rows)
    print(f"{'Method':<{width}}  Anchors  Transmissions  ALOHA    Max")
    for r in rows:
        print(
            f"{r.method:<{width}}  {r.anchors:>7}  {r.transmissions:>13}  {r.aloha:>5}  {r.max:>5}"
        )
    if can is not None:
        pay = f"{args.can_payload}-byte payload" if args.can_payload else "no payload"
        print()
        print(
            f"CAN bus load, {args.receivers} receivers, {pay} per packet "
            "(worst-case bit stuffing / none):"
        )
        for c in can:
            print(
                f"  {'FD 1/5 Mbit/s' if c.bus == 'fd' else 'classic 1 Mbit/s':16s} "
                f"{c.packets_per_s:>7,.0f} packets/s: {c.load_worst:6.1%} / "
                f"{c.load_no_stuffing:6.1%} (bus capacity {c.capacity_worst:,.0f}-"
                f"{c.capacity_no_stuffing:,.0f} packets/s)"
            )
    return 0
