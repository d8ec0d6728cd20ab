"""``uwb-companion capacity``: swarm size limits (the paper's Table 1) and the UWB frame time.

Without DW1000 options the frame time is the paper's 137.4 µs, so the table is Table 1
exactly. With any of ``--payload``, ``--prf``, ``--preamble``, ``--data-rate`` the frame time is
computed for that configuration (DW1000 User Manual formula; see
:mod:`uwb_companion.solver.capacity`); ``--frame-us`` sets it directly.
"""

from __future__ import annotations

import argparse
import json
import math

from uwb_companion.solver import capacity as cap

__all__ = ["add_arguments", "run"]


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


def run(args: argparse.Namespace) -> int:
    """Print the table (or JSON); 0 on success, 2 on a bad option value."""
    try:
        frame_s, source = _frame_s(args)
    except ValueError as exc:
        print(f"uwb-companion capacity: {exc}")
        return 2
    rows = cap.table1(frame_s, args.control_frequency)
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
    return 0
