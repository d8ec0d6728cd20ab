"""Neighbour state <-> payload bytes: the payload format 1 of protocol 2 (16 bytes).

Stage: pure codec (no state, no I/O). What uwb-companion puts in BEACON_PAYLOAD (our own state,
from our autopilot) and reads from a neighbour's ARRIVAL_PAYLOAD. The wire format
(``../shared/specs/uwb-can-protocol.md``, "Neighbour state, payload format 1"), little-endian:

| bytes | field | wire | record (:class:`~uwb_companion.model.NeighbourState`) |
|---|---|---|---|
| 0 | format | u8 = 1 | |
| 1 | flags | u8 | ``flags`` (:class:`~uwb_companion.model.NeighbourStateFlag`) |
| 2-5 | altitude | i32, mm, up | ``altitude_m`` |
| 6-11 | velocity | 3 x i16, cm/s, NED | ``velocity_ned_m_s`` |
| 12-13 | heading | u16, cdeg, 0-35999 | ``heading_rad`` in [0, 2π) |
| 14-15 | age | u16, ms (65535 = older) | ``age_ms`` |

- :func:`encode_neighbour_state` rounds to the wire's resolution (1 mm, 1 cm/s, 0.01°),
  saturates at the wire's range (altitude ±2,147 km, velocity ±327.67 m/s), normalises the
  heading to 0-35999 cdeg, and never raises for a valid record: a non-finite field is sent as 0
  with its valid bit cleared (a NaN altitude is not an altitude).
- :func:`decode_neighbour_state` raises only :class:`~uwb_companion.errors.DecodeError`: shorter
  than 16 bytes, an unknown format byte, a heading beyond 35999. Bytes after the 16th are ignored
  (classic CAN carries payloads in 6-byte segments, so a 16-byte payload arrives as 18 bytes,
  zero-padded). The caller counts the error and keeps the packet's timestamps.
- :func:`decode_neighbour_states` decodes a batch of packets' payloads at once into columns
  (:class:`~uwb_companion.model.NeighbourStates`): the same values and the same errors as
  :func:`decode_neighbour_state` payload by payload, counted instead of raised (the pipeline's
  path: one numpy pass instead of a record per packet).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from typing import Any, Final, NamedTuple

import numpy as np
import numpy.typing as npt

from uwb_companion.errors import DecodeError
from uwb_companion.model import Float64Array, NeighbourState, NeighbourStateFlag, NeighbourStates

__all__ = [
    "NEIGHBOUR_STATE_FORMAT",
    "NEIGHBOUR_STATE_LENGTH",
    "DecodedStates",
    "decode_neighbour_state",
    "decode_neighbour_states",
    "encode_neighbour_state",
    "payload_format",
]

NEIGHBOUR_STATE_FORMAT: Final = 1
"""Byte 0 of a neighbour-state payload."""
NEIGHBOUR_STATE_LENGTH: Final = 16

# format u8, flags u8, altitude_mm i32, velocity_ned_cm_s 3 x i16, heading_cdeg u16, age_ms u16
_STATE: Final = struct.Struct("<BBi3hHH")
assert _STATE.size == NEIGHBOUR_STATE_LENGTH
_STATE_DTYPE: Final = np.dtype(
    [
        ("format", "u1"),
        ("flags", "u1"),
        ("altitude_mm", "<i4"),
        ("velocity_ned_cm_s", "<i2", (3,)),
        ("heading_cdeg", "<u2"),
        ("age_ms", "<u2"),
    ]
)
assert _STATE_DTYPE.itemsize == NEIGHBOUR_STATE_LENGTH

_ONE_LENGTH: Final = frozenset((NEIGHBOUR_STATE_LENGTH,))
_FORMAT_BYTE: Final = bytes((NEIGHBOUR_STATE_FORMAT,))
_I32_MIN: Final = -(1 << 31)
_I32_MAX: Final = (1 << 31) - 1
_I16_MIN: Final = -(1 << 15)
_I16_MAX: Final = (1 << 15) - 1
_CDEG_PER_TURN: Final = 36_000
_CDEG_PER_RAD: Final = 18_000 / math.pi


def _saturate(value: float, lo: int, hi: int) -> int:
    """``round(value)`` clamped to [lo, hi] (``value`` finite)."""
    if value <= lo:
        return lo
    if value >= hi:
        return hi
    return round(value)


def encode_neighbour_state(state: NeighbourState) -> bytes:
    """The 16-byte payload (format 1) of ``state``; never raises for a valid record.

    Values are rounded to the wire's resolution and saturated at its range; a non-finite
    altitude, velocity component or heading is sent as 0 with its valid bit cleared.
    """
    flags = state.flags
    alt = state.altitude_m
    if math.isfinite(alt):
        alt_mm = _saturate(alt * 1000.0, _I32_MIN, _I32_MAX)
    else:
        alt_mm = 0
        flags &= ~int(NeighbourStateFlag.ALTITUDE_VALID)
    vel = state.velocity_ned_m_s
    if all(math.isfinite(v) for v in vel):
        vel_cm_s = [_saturate(v * 100.0, _I16_MIN, _I16_MAX) for v in vel]
    else:
        vel_cm_s = [0, 0, 0]
        flags &= ~int(NeighbourStateFlag.VELOCITY_VALID)
    hdg = state.heading_rad
    if math.isfinite(hdg):
        # round first, then wrap: 359.996° is 0 cdeg, not 36000
        hdg_cdeg = round(math.fmod(hdg, math.tau) * _CDEG_PER_RAD) % _CDEG_PER_TURN
    else:
        hdg_cdeg = 0
        flags &= ~int(NeighbourStateFlag.HEADING_VALID)
    return _STATE.pack(
        NEIGHBOUR_STATE_FORMAT, int(flags), alt_mm, *vel_cm_s, hdg_cdeg, state.age_ms
    )


def payload_format(payload: bytes) -> int | None:
    """Byte 0 of a payload (its format), ``None`` for an empty payload."""
    return payload[0] if payload else None


def decode_neighbour_state(payload: bytes) -> NeighbourState:
    """A format-1 payload -> :class:`NeighbourState` (SI units). Raises only DecodeError.

    Raises :class:`DecodeError` for a payload shorter than 16 bytes, a format byte other than 1,
    or a heading beyond 35999 cdeg; bytes after the 16th (classic padding) are ignored.
    """
    n = len(payload)
    if n < NEIGHBOUR_STATE_LENGTH:
        raise DecodeError(
            f"neighbour state [{bytes(payload).hex()}]: {n} bytes, expected at least "
            f"{NEIGHBOUR_STATE_LENGTH}"
        )
    fmt, flags, alt_mm, vn, ve, vd, hdg_cdeg, age_ms = _STATE.unpack_from(payload)
    if fmt != NEIGHBOUR_STATE_FORMAT:
        raise DecodeError(
            f"neighbour state [{bytes(payload[:16]).hex()}]: format {fmt}, expected "
            f"{NEIGHBOUR_STATE_FORMAT}"
        )
    if hdg_cdeg >= _CDEG_PER_TURN:
        raise DecodeError(
            f"neighbour state [{bytes(payload[:16]).hex()}]: heading {hdg_cdeg} cdeg, "
            "expected 0-35999"
        )
    return NeighbourState(
        flags=flags,
        altitude_m=alt_mm / 1000.0,
        velocity_ned_m_s=(vn / 100.0, ve / 100.0, vd / 100.0),
        heading_rad=hdg_cdeg / _CDEG_PER_RAD,
        age_ms=age_ms,
    )


class DecodedStates(NamedTuple):
    """What :func:`decode_neighbour_states` found in a batch of packets' payloads."""

    states: NeighbourStates | None
    """The columns (``None`` when no packet carried a payload: protocol 1)."""
    payloads: int
    """Packets that carried a payload."""
    unknown_format: int
    """Payloads empty or of a format other than 1 (not decoded)."""
    invalid: int
    """Format-1 payloads that do not decode (:func:`decode_neighbour_state` raises)."""


def _state_columns(
    rec: npt.NDArray[np.void],
) -> tuple[npt.NDArray[Any], Float64Array, Float64Array, Float64Array, npt.NDArray[Any]]:
    """Format-1 records (``_STATE_DTYPE``) in the model's units: flags, altitude (m), NED
    velocity (m/s), heading (rad), age (ms); the divisions of :func:`decode_neighbour_state`."""
    return (
        rec["flags"],
        rec["altitude_mm"] / 1000.0,
        rec["velocity_ned_cm_s"] / 100.0,
        rec["heading_cdeg"] / _CDEG_PER_RAD,
        rec["age_ms"],
    )


def decode_neighbour_states(payloads: Sequence[bytes | None]) -> DecodedStates:
    """:func:`decode_neighbour_state` of each packet's payload (``None``: none) at once.

    Row i of the columns is ``decode_neighbour_state(payloads[i])`` where that is a format-1
    payload that decodes (the same floats: the same divisions of the same integers), else
    absent; the payloads of another format and those that do not decode are counted, never
    raised. Never raises.
    """
    n = len(payloads)
    if n and None not in payloads and set(map(len, payloads)) == _ONE_LENGTH:  # type: ignore[arg-type]
        # the common batch: every packet carried a 16-byte payload (FD); format 1 throughout
        buf = b"".join(payloads)  # type: ignore[arg-type]
        if buf[::NEIGHBOUR_STATE_LENGTH] == _FORMAT_BYTE * n:
            rec = np.frombuffer(buf, dtype=_STATE_DTYPE)
            if bool((rec["heading_cdeg"] < _CDEG_PER_TURN).all()):
                # the columns NeighbourStates.empty(n) holds (int64 flags and ages)
                flags, alt, vel, hdg, age = _state_columns(rec)
                states = NeighbourStates(
                    present=np.ones(n, dtype=np.bool_),
                    flags=flags.astype(np.int64),
                    altitude_m=alt,
                    velocity_ned_m_s=vel,
                    heading_rad=hdg,
                    age_ms=age.astype(np.int64),
                )
                return DecodedStates(states, n, 0, 0)
    rows: list[int] = []
    chunks: list[bytes] = []
    carried = unknown = invalid = 0
    for i, p in enumerate(payloads):
        if p is None:
            continue
        carried += 1
        if not p or p[0] != NEIGHBOUR_STATE_FORMAT:
            unknown += 1
        elif len(p) < NEIGHBOUR_STATE_LENGTH:
            invalid += 1
        else:
            rows.append(i)
            chunks.append(p[:NEIGHBOUR_STATE_LENGTH])
    if not carried:
        return DecodedStates(None, 0, 0, 0)
    states = NeighbourStates.empty(len(payloads))
    if chunks:
        rec = np.frombuffer(b"".join(chunks), dtype=_STATE_DTYPE)
        good = rec["heading_cdeg"] < _CDEG_PER_TURN
        invalid += len(chunks) - int(np.count_nonzero(good))
        idx = np.array(rows, dtype=np.int64)[good]
        rec = rec[good]
        states.present[idx] = True
        (
            states.flags[idx],
            states.altitude_m[idx],
            states.velocity_ned_m_s[idx],
            states.heading_rad[idx],
            states.age_ms[idx],
        ) = _state_columns(rec)
    return DecodedStates(states, carried, unknown, invalid)
