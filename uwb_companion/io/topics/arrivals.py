"""``/uwb/arrivals``: the receive timestamps of one UWB packet (ros1 encoding).

Stage: pure codec. :func:`arrival_records` builds whole MCAP Message records,
:func:`encode_arrival` is the per-set reference they match byte for byte (property-tested);
:func:`arrival_to_dict` is the message as JSON (format-1 recordings, export).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Final

from uwb_companion.io.mcap_wire import OP_MESSAGE as _OP_MESSAGE
from uwb_companion.io.ros1_topics import Ros1Codec, Ros1Field, Ros1Spec
from uwb_companion.io.topics import TOPIC_ARRIVALS
from uwb_companion.io.topics._rows import payloads as _payloads
from uwb_companion.io.topics._rows import publish_times as _publish_times
from uwb_companion.model import ArrivalSet

__all__ = [
    "ARRIVALS_CODEC",
    "arrival_records",
    "arrival_to_dict",
    "decode_arrival",
    "encode_arrival",
    "encode_arrivals",
]

_F = Ros1Field

ARRIVALS_CODEC: Final = Ros1Codec(
    Ros1Spec(
        topic=TOPIC_ARRIVALS,
        schema_name="uwb_companion/ArrivalSet",
        comment=(
            "uwb_companion/ArrivalSet: the receive timestamps of one UWB packet (log_time ="
            " host_time_ns).",
            "ticks: raw 40-bit RX timestamps per receiver, 0 = none. Powers in dBm, NaN = unknown.",
            "present: bit 0 rx_power_dbm, bit 1 fp_power_dbm, bit 2 board_seq, bit 3 payload"
            " carried",
            "(else null). payload: the UWB packet's payload (protocol 2's ARRIVAL_PAYLOAD), raw"
            " bytes.",
        ),
        fields=(
            _F(name="emitter_id", type="uint16"),
            _F(name="seq", type="uint8"),
            _F(name="host_time_ns", type="int64"),
            _F(name="rx_mask", type="uint8"),
            _F(name="unhealthy_mask", type="uint8"),
            _F(name="present", type="uint8"),
            _F(name="board_seq", type="uint32", present_bit=2),
            _F(name="ticks", type="uint64", shape=(8,)),
            _F(name="rx_power_dbm", type="float64", variable=True, present_bit=0),
            _F(name="fp_power_dbm", type="float64", variable=True, present_bit=1),
            # format 3 (protocol 2): the records of format 2 end after fp_power_dbm
            _F(name="payload", type="uint8", variable=True, present_bit=3, since_format=3),
        ),
        keys=(
            "emitter_id",
            "seq",
            "host_time_ns",
            "rx_mask",
            "unhealthy_mask",
            "ticks",
            "rx_power_dbm",
            "fp_power_dbm",
            "board_seq",
            "payload",
        ),
    )
)
_arrival_structs: Final = ARRIVALS_CODEC.structs
_encode_arrival: Final = ARRIVALS_CODEC.encode
"""``(record, payload)`` structs per (len(rx_power_dbm), len(fp_power_dbm), len(payload)); in
practice a few shapes: 8 and 8 powers or none, no payload or 16 / 18 bytes."""


def encode_arrival(a: ArrivalSet) -> bytes:
    """The ``/uwb/arrivals`` payload of one arrival set (the per-row reference encoder)."""
    return _encode_arrival(
        a.emitter_id,
        a.seq,
        a.host_time_ns,
        a.rx_mask,
        a.unhealthy_mask,
        a.board_seq,
        a.ticks,
        a.rx_power_dbm,
        a.fp_power_dbm,
        a.payload,
    )


def arrival_records(
    sets: Sequence[ArrivalSet],
    channel_id: int,
    sequence: int,
    publish_time_ns: int | Sequence[int],
) -> list[bytes]:
    """The MCAP Message records of arrival sets; payloads as
    :func:`encode_arrival`. ``publish_time_ns``: one for all, or one per set."""
    out: list[bytes] = []
    append = out.append
    structs = _arrival_structs
    # the record structs of this call's shapes, by (powers, powers, payload length): the FD
    # board's sets carry 8 and 8 powers, with protocol 2 a payload of 16 or 18 bytes too
    shapes: dict[tuple[int, int, int], tuple[Callable[..., bytes], int]] = {}
    get = shapes.get
    op = _OP_MESSAGE
    for a, pub in zip(sets, _publish_times(publish_time_ns), strict=False):
        rx = a.rx_power_dbm
        fp = a.fp_power_dbm
        bs = a.board_seq
        pay = a.payload
        if rx is not None and fp is not None and bs is not None and pay is not None:
            present = 15
        else:
            present = 0
            if bs is None:
                bs = 0
            else:
                present = 4
            if rx is None:
                rx = ()
            else:
                present |= 1
            if fp is None:
                fp = ()
            else:
                present |= 2
            if pay is None:
                pay = b""
            else:
                present |= 8
        nrx = len(rx)
        nfp = len(fp)
        npay = len(pay)
        shape = (nrx, nfp, npay)
        known = get(shape)
        if known is None:
            rec_struct = structs(nrx, nfp, npay)[0]
            known = shapes[shape] = (rec_struct.pack, rec_struct.size - 9)
        pack, length = known
        t = a.host_time_ns
        append(
            pack(
                op,
                length,
                channel_id,
                sequence,
                t,
                pub,
                a.emitter_id,
                a.seq,
                t,
                a.rx_mask,
                a.unhealthy_mask,
                present,
                bs,
                *a.ticks,
                nrx,
                *rx,
                nfp,
                *fp,
                npay,
                pay,
            )
        )
        sequence += 1
    return out


def encode_arrivals(sets: Sequence[ArrivalSet]) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_arrival(a))`` of each arrival set."""
    return _payloads(sets, arrival_records(sets, 0, 0, 0))


def decode_arrival(data: bytes) -> dict[str, Any]:
    """A ``/uwb/arrivals`` payload -> the message as a dict (keys as :func:`arrival_to_dict`,
    non-finite powers ``None``, the payload in hex or ``None``); raises ``DecodeError`` if
    malformed. Records of recordings before protocol 2 end after ``fp_power_dbm`` (no payload
    field): they decode with ``payload`` ``None``."""
    return ARRIVALS_CODEC.decode(data)


def arrival_to_dict(a: ArrivalSet) -> dict[str, Any]:
    """``/uwb/arrivals`` message."""
    return {
        "emitter_id": a.emitter_id,
        "seq": a.seq,
        "host_time_ns": a.host_time_ns,
        "rx_mask": a.rx_mask,
        "unhealthy_mask": a.unhealthy_mask,
        "ticks": a.ticks,
        "rx_power_dbm": a.rx_power_dbm,
        "fp_power_dbm": a.fp_power_dbm,
        "board_seq": a.board_seq,
        "payload": None if a.payload is None else a.payload.hex(),
    }
