"""UWB hub board CAN protocol (versions 1 and 2): payload bytes <-> records, and the frame table.

Stage: pure codec (no state, no I/O). ``config/uwb_board.dbc`` is the reference description of
every frame; this module is the hot path (``struct``), and ``tests/board/test_dbc.py`` checks
the two agree on random frames, so the simulator (which encodes with this module) and the
daemon (which decodes with it) cannot drift from the spec.

Identifiers are ``base_id + offset`` (11-bit, ``base_id`` default 0x300); the offsets are the
``*_OFFSET`` constants, and :data:`FRAMES` is the table of every frame by offset (name, length,
direction, the protocol version that introduced it): the assembler's dispatch, the DBC test and
``inspect`` derive from it. All multi-byte fields are little-endian; ``u40`` is 5 bytes.

Protocol 2 adds the payloads (the UWB packet's own bytes, see :mod:`~uwb_companion.board.payload`
for the neighbour-state format): ARRIVAL_PAYLOAD (board -> us, right after the packet's frames;
one FD frame, or 1-4 classic segments of 6 payload bytes) and BEACON_PAYLOAD (us -> board, the
payload of our own beacons; one FD frame, or 1-5 classic segments of 7 bytes).

- Decoders take the payload bytes and raise only :class:`~uwb_companion.errors.DecodeError`
  (wrong length, a field outside its range). They never look at the identifier: the assembler
  dispatches on it.
- Encoders take records or values and raise ``ValueError`` for out-of-range input (a caller
  bug); the bytes they produce always decode back to the same values.

Units: timestamps in DW1000 ticks (40-bit, wrapping), powers in dBm (``-128`` on the wire =
unknown = NaN in records), temperature in °C, intervals in ms.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Final, NamedTuple

import numpy as np
import numpy.typing as npt

from uwb_companion.config import BoardConfig
from uwb_companion.errors import DecodeError
from uwb_companion.model import MAX_RECEIVERS, ArrivalSet, BoardInfo, BoardStatus

__all__ = [
    "ARRIVAL_DELTA_OFFSETS",
    "ARRIVAL_FD_LENGTH",
    "ARRIVAL_FD_OFFSET",
    "ARRIVAL_HEAD_OFFSET",
    "ARRIVAL_PAYLOAD_OFFSET",
    "BEACON_CONFIG_OFFSET",
    "BEACON_PAYLOAD_OFFSET",
    "BOARD_INFO_OFFSET",
    "BOARD_STATUS_OFFSET",
    "CLASSIC_LENGTH",
    "DELTA_PER_PART",
    "FD_LENGTHS",
    "FRAMES",
    "MAX_ARRIVAL_PAYLOAD_CLASSIC",
    "MAX_ARRIVAL_PAYLOAD_FD",
    "MAX_BEACON_PAYLOAD",
    "MAX_DELTA_PARTS",
    "MAX_OFFSET",
    "PROTOCOL_VERSION",
    "PROTOCOL_VERSIONS",
    "UNKNOWN_POWER_DBM",
    "ArrivalDelta",
    "ArrivalFd",
    "ArrivalHead",
    "ArrivalPayload",
    "ArrivalPayloadSegment",
    "BeaconConfig",
    "BeaconPayloadSegment",
    "FdColumns",
    "FdFields",
    "FrameSpec",
    "beacon_config_from",
    "classic_parts_needed",
    "decode_arrival_delta",
    "decode_arrival_fd",
    "decode_arrival_head",
    "decode_arrival_payload_fd",
    "decode_arrival_payload_segment",
    "decode_beacon_config",
    "decode_beacon_payload_fd",
    "decode_beacon_payload_segment",
    "decode_board_info",
    "decode_board_status",
    "encode_arrival_classic",
    "encode_arrival_delta",
    "encode_arrival_fd",
    "encode_arrival_head",
    "encode_arrival_payload",
    "encode_arrival_payload_fd",
    "encode_arrival_payload_segments",
    "encode_beacon_config",
    "encode_beacon_payload",
    "encode_beacon_payload_fd",
    "encode_beacon_payload_segments",
    "encode_board_info",
    "encode_board_status",
    "fd_length",
    "unpack_arrival_fd",
    "unpack_arrival_fd_many",
]

PROTOCOL_VERSION: Final = 2
"""The newest protocol version this codec speaks (BOARD_INFO ``protocol_version``)."""
PROTOCOL_VERSIONS: Final = (1, 2)
"""Every version this codec speaks: 1 (timestamps only) and 2 (1 + payloads)."""

ARRIVAL_FD_OFFSET: Final = 0x00
ARRIVAL_HEAD_OFFSET: Final = 0x01
ARRIVAL_DELTA_OFFSETS: Final = (0x02, 0x03, 0x04)
"""DELTA part k is ``base_id + ARRIVAL_DELTA_OFFSETS[k]``."""
BOARD_STATUS_OFFSET: Final = 0x10
BOARD_INFO_OFFSET: Final = 0x11
BEACON_CONFIG_OFFSET: Final = 0x20
ARRIVAL_PAYLOAD_OFFSET: Final = 0x05
"""Protocol 2: the payload of the packet just reported (board -> us)."""
BEACON_PAYLOAD_OFFSET: Final = 0x21
"""Protocol 2: the payload of our own beacons (us -> board)."""

ARRIVAL_FD_LENGTH: Final = 64
CLASSIC_LENGTH: Final = 8
"""Every classic frame of the protocol (HEAD, DELTA, STATUS, INFO, BEACON_CONFIG) is 8 bytes."""
DELTA_PER_PART: Final = 3
MAX_DELTA_PARTS: Final = 3
UNKNOWN_POWER_DBM: Final = -128
"""The wire value of an unknown power; records hold NaN instead."""
MAX_ARRIVAL_PAYLOAD_FD: Final = 60
MAX_ARRIVAL_PAYLOAD_CLASSIC: Final = 24
"""4 segments of 6 bytes."""
MAX_BEACON_PAYLOAD: Final = 32
FD_LENGTHS: Final = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
"""The payload lengths a CAN FD frame can have (DLC 0-15)."""
_ARRIVAL_SEGMENT_BYTES: Final = 6
_BEACON_SEGMENT_BYTES: Final = 7
_MAX_ARRIVAL_SEGMENTS: Final = 4
_MAX_BEACON_SEGMENTS: Final = 5


@dataclass(frozen=True, slots=True, kw_only=True)
class FrameSpec:
    """One frame of the protocol: ``base_id + offset``.

    ``length``: the payload length (``None``: variable, FD frames rounded up to a valid DLC);
    ``fd``: sent as CAN FD only (ARRIVAL_FD) or on both kinds of bus (``None``: FD on an FD
    bus, classic segments on a classic one); ``to_board``: companion -> board; ``version``:
    the protocol version that introduced it.
    """

    offset: int
    name: str
    length: int | None
    fd: bool | None
    to_board: bool
    version: int


FRAMES: Final = {
    f.offset: f
    for f in (
        FrameSpec(offset=0x00, name="ARRIVAL_FD", length=64, fd=True, to_board=False, version=1),
        FrameSpec(offset=0x01, name="ARRIVAL_HEAD", length=8, fd=False, to_board=False, version=1),
        FrameSpec(
            offset=0x02, name="ARRIVAL_DELTA0", length=8, fd=False, to_board=False, version=1
        ),
        FrameSpec(
            offset=0x03, name="ARRIVAL_DELTA1", length=8, fd=False, to_board=False, version=1
        ),
        FrameSpec(
            offset=0x04, name="ARRIVAL_DELTA2", length=8, fd=False, to_board=False, version=1
        ),
        FrameSpec(
            offset=0x05, name="ARRIVAL_PAYLOAD", length=None, fd=None, to_board=False, version=2
        ),
        FrameSpec(offset=0x10, name="BOARD_STATUS", length=8, fd=False, to_board=False, version=1),
        FrameSpec(offset=0x11, name="BOARD_INFO", length=8, fd=False, to_board=False, version=1),
        FrameSpec(offset=0x20, name="BEACON_CONFIG", length=8, fd=False, to_board=True, version=1),
        FrameSpec(
            offset=0x21, name="BEACON_PAYLOAD", length=None, fd=None, to_board=True, version=2
        ),
    )
}
"""Every frame of the protocol by offset (the one list the assembler, DBC test and tools use)."""
MAX_OFFSET: Final = max(FRAMES)
"""The highest offset in use: ``base_id`` can be at most ``0x7FF - MAX_OFFSET``."""

_U40_MAX: Final = (1 << 40) - 1
_I16_MIN: Final = -(1 << 15)
_I16_MAX: Final = (1 << 15) - 1

# ARRIVAL_FD: emitter_id u16, seq u8, rx_mask u8, then per slot: ts as u32 (low) + u8 (high),
# rx_power i8, fp_power i8; board_seq u8; 3 reserved bytes.
_FD: Final = struct.Struct("<HBB" + "IBbb" * MAX_RECEIVERS + "B3x")
# ARRIVAL_HEAD: emitter_id u16, seq u8, ts_ref u32 (low) + u8 (high).
_HEAD: Final = struct.Struct("<HBIB")
# ARRIVAL_DELTA: seq u8, rx_mask u8, 3 x i16.
_DELTA: Final = struct.Struct("<BB3h")
# BOARD_STATUS: board_time u32 (low) + u8 (high), rx_healthy u8, flags u8, temperature i8.
_STATUS: Final = struct.Struct("<IBBBb")
# BOARD_INFO: protocol_version u8, receiver_count u8, firmware 3 x u8, own_id u16, reserved.
_INFO: Final = struct.Struct("<BB3BHx")
# BEACON_CONFIG: interval_ms u16, own_id u16, tx_power u8, 3 reserved bytes.
_BEACON: Final = struct.Struct("<HHB3x")

_NAN: Final = math.nan


@dataclass(frozen=True, slots=True, kw_only=True)
class ArrivalFd:
    """A decoded ARRIVAL_FD payload (slots outside ``rx_mask`` are zeroed / NaN)."""

    emitter_id: int
    seq: int
    rx_mask: int
    ticks: tuple[int, ...]
    rx_power_dbm: tuple[float, ...]
    fp_power_dbm: tuple[float, ...]
    board_seq: int


@dataclass(frozen=True, slots=True, kw_only=True)
class ArrivalHead:
    """A decoded ARRIVAL_HEAD payload: ``ts_ref_ticks`` is the lowest receiver's timestamp."""

    emitter_id: int
    seq: int
    ts_ref_ticks: int


@dataclass(frozen=True, slots=True, kw_only=True)
class ArrivalDelta:
    """A decoded ARRIVAL_DELTA payload (part ``part`` = 0, 1, 2)."""

    part: int
    seq: int
    rx_mask: int
    deltas_ticks: tuple[int, int, int]


@dataclass(frozen=True, slots=True, kw_only=True)
class BeaconConfig:
    """BEACON_CONFIG (companion -> board): ``tx_power`` in 0.5 dB steps (0-33)."""

    interval_ms: int
    own_id: int
    tx_power: int

    def __post_init__(self) -> None:
        if not 0 <= self.interval_ms <= 0xFFFF:
            raise ValueError(f"interval_ms must be a u16, got {self.interval_ms}")
        if not 0 <= self.own_id <= 0xFFFF:
            raise ValueError(f"own_id must be a u16, got {self.own_id}")
        if not 0 <= self.tx_power <= 33:
            raise ValueError(f"tx_power must be in [0, 33], got {self.tx_power}")


def beacon_config_from(cfg: BoardConfig) -> BeaconConfig:
    """The BEACON_CONFIG ``[board]`` asks for (``beacon_interval_ms``, ``own_id``, ``tx_power``)."""
    return BeaconConfig(
        interval_ms=cfg.beacon_interval_ms, own_id=cfg.own_id, tx_power=cfg.tx_power
    )


def _check_length(what: str, data: bytes, expected: int) -> None:
    if len(data) != expected:
        raise DecodeError(
            f"{what} [{bytes(data[:16]).hex()}{'…' if len(data) > 16 else ''}]: "
            f"payload length {len(data)}, expected {expected}"
        )


def _power_wire(v: float) -> int:
    if math.isnan(v):
        return UNKNOWN_POWER_DBM
    iv = round(v)
    if not -127 <= iv <= 127:
        raise ValueError(f"power must be in [-127, 127] dBm or NaN (unknown), got {v}")
    return int(iv)


def classic_parts_needed(rx_mask: int) -> int:
    """DELTA frames that follow the HEAD of a packet with this mask (1 to 3)."""
    after_ref = max(rx_mask.bit_count() - 1, 0)
    return max(1, -(-after_ref // DELTA_PER_PART))


# --------------------------------------------------------------------------------- decoders


# per mask value: which slots are valid (tables keep the hot path free of bit loops)
_SLOT_ON: Final = tuple(tuple(bool(m >> i & 1) for i in range(MAX_RECEIVERS)) for m in range(256))
_TS_INDEX: Final = tuple(3 + 4 * i for i in range(MAX_RECEIVERS))
_POWER_DBM: Final = tuple(_NAN if v == UNKNOWN_POWER_DBM else float(v) for v in range(-128, 128))
"""i8 wire value + 128 -> dBm (NaN for -128, unknown)."""

FdFields = tuple[int, int, int, tuple[int, ...], tuple[float, ...], tuple[float, ...], int]
"""(emitter_id, seq, rx_mask, ticks, rx_power_dbm, fp_power_dbm, board_seq)."""


def unpack_arrival_fd(data: bytes) -> FdFields:
    """The fields of an ARRIVAL_FD payload as a plain tuple (the assembler's hot path).

    Same checks and values as :func:`decode_arrival_fd`; raises only :class:`DecodeError`.
    """
    if len(data) != ARRIVAL_FD_LENGTH:
        _check_length("ARRIVAL_FD", data, ARRIVAL_FD_LENGTH)
    v = _FD.unpack(data)
    pw = _POWER_DBM
    ticks: list[int] = []
    rxp: list[float] = []
    fpp: list[float] = []
    for j, on in zip(_TS_INDEX, _SLOT_ON[v[2]], strict=True):
        if on:
            ticks.append(v[j] | v[j + 1] << 32)
            rxp.append(pw[v[j + 2] + 128])
            fpp.append(pw[v[j + 3] + 128])
        else:
            ticks.append(0)
            rxp.append(_NAN)
            fpp.append(_NAN)
    return v[0], v[1], v[2], tuple(ticks), tuple(rxp), tuple(fpp), v[35]


class FdColumns(NamedTuple):
    """The fields of many ARRIVAL_FD payloads, one list per field (row k = payload k).

    Each row holds the values :func:`unpack_arrival_fd` gives for that payload.
    """

    emitter_id: list[int]
    seq: list[int]
    rx_mask: list[int]
    ticks: list[tuple[int, ...]]
    rx_power_dbm: list[tuple[float, ...]]
    fp_power_dbm: list[tuple[float, ...]]
    board_seq: list[int]


# ARRIVAL_FD as a numpy record (the layout of _FD): one row per payload
_FD_SLOT: Final = np.dtype([("lo", "<u4"), ("hi", "u1"), ("rxp", "u1"), ("fpp", "u1")])
_FD_DTYPE: Final = np.dtype(
    [
        ("emitter_id", "<u2"),
        ("seq", "u1"),
        ("rx_mask", "u1"),
        ("slot", _FD_SLOT, (MAX_RECEIVERS,)),
        ("board_seq", "u1"),
        ("reserved", "V3"),
    ]
)
assert _FD_DTYPE.itemsize == ARRIVAL_FD_LENGTH == _FD.size
_ON_TABLE: Final[npt.NDArray[np.intp]] = np.array(_SLOT_ON, dtype=np.intp)
"""mask -> 0/1 per slot (256, 8)."""
_POWER_OBJECTS: Final[npt.NDArray[np.object_]] = np.array(
    [_POWER_DBM[u ^ 0x80] for u in range(256)] + [_NAN], dtype=object
)
"""i8 wire value as u8 -> dBm, 256 -> NaN (a slot outside the mask): the float objects of
:data:`_POWER_DBM`, so a batch's powers are taken, not allocated (a float64 table and
``tolist`` made 16 new floats a payload: ~40 % of the powers' cost)."""
_BATCH_MIN: Final = 8
"""Below this many payloads, :func:`unpack_arrival_fd_many` decodes one by one (numpy's fixed
cost per call is larger than the per-payload saving)."""


def unpack_arrival_fd_many(payloads: Sequence[bytes]) -> FdColumns:
    """:func:`unpack_arrival_fd` of many payloads in one pass (the assembler's batch path).

    Same values as decoding each payload alone; raises only :class:`DecodeError` (a payload
    that is not 64 bytes, naming the first one).
    """
    n = len(payloads)
    if n < _BATCH_MIN:
        rows = [unpack_arrival_fd(p) for p in payloads]
        if not rows:
            return FdColumns([], [], [], [], [], [], [])
        return FdColumns(*(list(col) for col in zip(*rows, strict=True)))
    buf = b"".join(payloads)
    # every payload is 64 bytes iff the longest is and they add up to n * 64
    if len(buf) != n * ARRIVAL_FD_LENGTH or max(map(len, payloads)) != ARRIVAL_FD_LENGTH:
        for p in payloads:
            _check_length("ARRIVAL_FD", p, ARRIVAL_FD_LENGTH)
    rec = np.frombuffer(buf, dtype=_FD_DTYPE)
    masks = rec["rx_mask"]
    slot = rec["slot"]
    on = _ON_TABLE[masks]
    ticks = slot["hi"].astype(np.int64)
    ticks <<= 32
    ticks |= slot["lo"]
    ticks *= on
    return FdColumns(
        emitter_id=rec["emitter_id"].tolist(),
        seq=rec["seq"].tolist(),
        rx_mask=masks.tolist(),
        ticks=_rows(ticks),
        rx_power_dbm=_rows(_POWER_OBJECTS[np.where(on, slot["rxp"].astype(np.intp), 256)]),
        fp_power_dbm=_rows(_POWER_OBJECTS[np.where(on, slot["fpp"].astype(np.intp), 256)]),
        board_seq=rec["board_seq"].tolist(),
    )


def _rows(a: npt.NDArray[Any]) -> list[tuple[Any, ...]]:
    """The rows of a (n, 8) array as tuples of Python scalars (no per-row list)."""
    it = iter(a.ravel().tolist())
    return list(zip(*[it] * MAX_RECEIVERS, strict=True))


def decode_arrival_fd(data: bytes) -> ArrivalFd:
    """Decode an ARRIVAL_FD payload (64 bytes). Raises only :class:`DecodeError`."""
    emitter_id, seq, mask, ticks, rxp, fpp, board_seq = unpack_arrival_fd(data)
    return ArrivalFd(
        emitter_id=emitter_id,
        seq=seq,
        rx_mask=mask,
        ticks=ticks,
        rx_power_dbm=rxp,
        fp_power_dbm=fpp,
        board_seq=board_seq,
    )


def decode_arrival_head(data: bytes) -> ArrivalHead:
    """Decode an ARRIVAL_HEAD payload (8 bytes). Raises only :class:`DecodeError`."""
    _check_length("ARRIVAL_HEAD", data, CLASSIC_LENGTH)
    emitter_id, seq, lo, hi = _HEAD.unpack(data)
    return ArrivalHead(emitter_id=emitter_id, seq=seq, ts_ref_ticks=lo | hi << 32)


def decode_arrival_delta(data: bytes, part: int) -> ArrivalDelta:
    """Decode an ARRIVAL_DELTA payload of part ``part`` (8 bytes). Raises only DecodeError."""
    if not 0 <= part < MAX_DELTA_PARTS:
        raise DecodeError(f"ARRIVAL_DELTA part {part}: expected 0, 1 or 2")
    _check_length(f"ARRIVAL_DELTA{part}", data, CLASSIC_LENGTH)
    seq, mask, d0, d1, d2 = _DELTA.unpack(data)
    return ArrivalDelta(part=part, seq=seq, rx_mask=mask, deltas_ticks=(d0, d1, d2))


def decode_board_status(data: bytes, host_time_ns: int) -> BoardStatus:
    """Decode a BOARD_STATUS payload (8 bytes). Raises only :class:`DecodeError`."""
    _check_length("BOARD_STATUS", data, CLASSIC_LENGTH)
    lo, hi, healthy, flags, temp = _STATUS.unpack(data)
    return BoardStatus(
        host_time_ns=host_time_ns,
        board_time_ticks=lo | hi << 32,
        rx_healthy=healthy,
        flags=flags,
        temperature_c=temp,
    )


def decode_board_info(data: bytes, host_time_ns: int) -> BoardInfo:
    """Decode a BOARD_INFO payload (8 bytes). Raises only :class:`DecodeError`."""
    _check_length("BOARD_INFO", data, CLASSIC_LENGTH)
    version, count, major, minor, patch, own_id = _INFO.unpack(data)
    return BoardInfo(
        host_time_ns=host_time_ns,
        protocol_version=version,
        receiver_count=count,
        firmware=(major, minor, patch),
        own_id=own_id,
    )


def decode_beacon_config(data: bytes) -> BeaconConfig:
    """Decode a BEACON_CONFIG payload (8 bytes). Raises only :class:`DecodeError`."""
    _check_length("BEACON_CONFIG", data, CLASSIC_LENGTH)
    interval_ms, own_id, tx_power = _BEACON.unpack(data)
    try:
        return BeaconConfig(interval_ms=interval_ms, own_id=own_id, tx_power=tx_power)
    except ValueError as exc:
        raise DecodeError(f"BEACON_CONFIG [{bytes(data).hex()}]: {exc}") from exc


# --------------------------------------------------------------------------------- encoders


def _check_set(s: ArrivalSet) -> None:
    if s.rx_mask == 0:
        raise ValueError("an arrival set must have at least one receiver (rx_mask 0)")
    for i, t in enumerate(s.ticks):
        if s.rx_mask >> i & 1 and not 0 <= t <= _U40_MAX:
            raise ValueError(f"ticks[{i}] must be a u40, got {t}")


def encode_arrival_fd(s: ArrivalSet, *, board_seq: int | None = None) -> bytes:
    """Encode an ARRIVAL_FD payload (64 bytes).

    ``board_seq`` defaults to ``s.board_seq`` (0 when that is ``None``). Slots outside
    ``rx_mask`` are written as zeros; missing powers (``None`` or NaN) as -128 (unknown).
    """
    _check_set(s)
    bseq = board_seq if board_seq is not None else (s.board_seq or 0)
    if not 0 <= bseq <= 0xFF:
        raise ValueError(f"board_seq must be a u8, got {bseq}")
    values: list[int] = [s.emitter_id, s.seq, s.rx_mask]
    rxp = s.rx_power_dbm
    fpp = s.fp_power_dbm
    for i in range(MAX_RECEIVERS):
        if s.rx_mask >> i & 1:
            t = s.ticks[i]
            values += (
                t & 0xFFFFFFFF,
                t >> 32,
                _power_wire(rxp[i]) if rxp is not None else UNKNOWN_POWER_DBM,
                _power_wire(fpp[i]) if fpp is not None else UNKNOWN_POWER_DBM,
            )
        else:
            values += (0, 0, 0, 0)
    values.append(bseq)
    return _FD.pack(*values)


def encode_arrival_head(emitter_id: int, seq: int, ts_ref_ticks: int) -> bytes:
    """Encode an ARRIVAL_HEAD payload (8 bytes)."""
    if not 0 <= ts_ref_ticks <= _U40_MAX:
        raise ValueError(f"ts_ref_ticks must be a u40, got {ts_ref_ticks}")
    try:
        return _HEAD.pack(emitter_id, seq, ts_ref_ticks & 0xFFFFFFFF, ts_ref_ticks >> 32)
    except struct.error as exc:
        raise ValueError(f"ARRIVAL_HEAD emitter_id {emitter_id} / seq {seq}: {exc}") from exc


def encode_arrival_delta(seq: int, rx_mask: int, deltas_ticks: Sequence[int]) -> bytes:
    """Encode an ARRIVAL_DELTA payload (8 bytes); ``deltas_ticks`` has up to 3 i16 values."""
    if len(deltas_ticks) > DELTA_PER_PART:
        raise ValueError(f"a DELTA part holds at most 3 deltas, got {len(deltas_ticks)}")
    d = [*deltas_ticks, 0, 0, 0][:DELTA_PER_PART]
    try:
        return _DELTA.pack(seq, rx_mask, *d)
    except struct.error as exc:
        raise ValueError(f"ARRIVAL_DELTA seq {seq} mask {rx_mask:#04x} {d}: {exc}") from exc


def encode_arrival_classic(s: ArrivalSet) -> list[tuple[int, bytes]]:
    """Encode a set as classic frames: ``[(id offset, payload), ...]``, HEAD then DELTAs.

    The reference is the lowest receiver of the mask. As the board does, a receiver whose
    delta does not fit an i16 (|Δ| > 32767 ticks ≈ 0.5 µs) is left out of the mask. Deltas are
    wrap-aware (a set may straddle the 40-bit wrap). Powers and ``board_seq`` are not carried.
    """
    _check_set(s)
    idx = [i for i in range(MAX_RECEIVERS) if s.rx_mask >> i & 1]
    ref = idx[0]
    ts_ref = s.ticks[ref]
    mask = 1 << ref
    deltas: list[int] = []
    for i in idx[1:]:
        # wrap-aware difference: modulo 2^40, sign-extended at 2^39
        d = ((s.ticks[i] - ts_ref + (1 << 39)) & _U40_MAX) - (1 << 39)
        if _I16_MIN <= d <= _I16_MAX:
            mask |= 1 << i
            deltas.append(d)
    out = [(ARRIVAL_HEAD_OFFSET, encode_arrival_head(s.emitter_id, s.seq, ts_ref))]
    for k in range(classic_parts_needed(mask)):
        chunk = deltas[DELTA_PER_PART * k : DELTA_PER_PART * (k + 1)]
        out.append((ARRIVAL_DELTA_OFFSETS[k], encode_arrival_delta(s.seq, mask, chunk)))
    return out


def encode_board_status(status: BoardStatus) -> bytes:
    """Encode a BOARD_STATUS payload (8 bytes) from the record (``host_time_ns`` unused)."""
    t = status.board_time_ticks
    return _STATUS.pack(
        t & 0xFFFFFFFF, t >> 32, status.rx_healthy, status.flags, status.temperature_c
    )


def encode_board_info(info: BoardInfo) -> bytes:
    """Encode a BOARD_INFO payload (8 bytes) from the record (``host_time_ns`` unused)."""
    return _INFO.pack(info.protocol_version, info.receiver_count, *info.firmware, info.own_id)


def encode_beacon_config(cfg: BeaconConfig) -> bytes:
    """Encode a BEACON_CONFIG payload (8 bytes)."""
    return _BEACON.pack(cfg.interval_ms, cfg.own_id, cfg.tx_power)


# --------------------------------------------------------------------------------- protocol 2


@dataclass(frozen=True, slots=True, kw_only=True)
class ArrivalPayload:
    """A decoded FD ARRIVAL_PAYLOAD: the payload of packet (``emitter_id``, ``seq``)."""

    emitter_id: int
    seq: int
    payload: bytes


@dataclass(frozen=True, slots=True, kw_only=True)
class ArrivalPayloadSegment:
    """A decoded classic ARRIVAL_PAYLOAD segment: ``index`` of ``count``, 6 payload bytes."""

    seq: int
    index: int
    count: int
    chunk: bytes


@dataclass(frozen=True, slots=True, kw_only=True)
class BeaconPayloadSegment:
    """A decoded classic BEACON_PAYLOAD segment: ``index`` of ``count``, 7 payload bytes."""

    index: int
    count: int
    chunk: bytes


def fd_length(n: int) -> int:
    """The smallest CAN FD payload length (a valid DLC) that holds ``n`` bytes (n <= 64)."""
    for length in FD_LENGTHS:
        if length >= n:
            return length
    raise ValueError(f"a CAN FD frame holds at most 64 bytes, got {n}")


def _pad_fd(data: bytes) -> bytes:
    return data + bytes(fd_length(len(data)) - len(data))


def encode_arrival_payload_fd(emitter_id: int, seq: int, payload: bytes) -> bytes:
    """The FD ARRIVAL_PAYLOAD of a packet: 4-byte header + payload, zero-padded to a valid DLC."""
    n = len(payload)
    if n > MAX_ARRIVAL_PAYLOAD_FD:
        raise ValueError(f"an FD ARRIVAL_PAYLOAD holds at most 60 bytes, got {n}")
    if not 0 <= emitter_id <= 0xFFFF or not 0 <= seq <= 0xFF:
        raise ValueError(f"ARRIVAL_PAYLOAD emitter_id {emitter_id} / seq {seq} out of range")
    return _pad_fd(struct.pack("<HBB", emitter_id, seq, n) + bytes(payload))


def decode_arrival_payload_fd(data: bytes) -> ArrivalPayload:
    """Decode an FD ARRIVAL_PAYLOAD. Raises only :class:`DecodeError` (shorter than the 4-byte
    header, or a ``length`` beyond 60 or beyond the frame). Padding after the payload is ignored."""
    if len(data) < 4:
        raise DecodeError(
            f"ARRIVAL_PAYLOAD [{bytes(data).hex()}]: {len(data)} bytes, expected >= 4"
        )
    emitter_id, seq, n = struct.unpack_from("<HBB", data)
    if n > MAX_ARRIVAL_PAYLOAD_FD or 4 + n > len(data):
        raise DecodeError(
            f"ARRIVAL_PAYLOAD [{bytes(data[:16]).hex()}…]: length {n} beyond the frame of "
            f"{len(data)} bytes (at most {min(MAX_ARRIVAL_PAYLOAD_FD, len(data) - 4)})"
        )
    return ArrivalPayload(emitter_id=emitter_id, seq=seq, payload=bytes(data[4 : 4 + n]))


def _segments(payload: bytes, size: int, max_count: int, what: str) -> list[tuple[int, bytes]]:
    n = len(payload)
    count = -(-n // size)
    if not 1 <= count <= max_count:
        raise ValueError(f"{what} holds 1 to {size * max_count} bytes in segments, got {n}")
    padded = bytes(payload) + bytes(count * size - n)
    return [(k << 4 | count, padded[k * size : (k + 1) * size]) for k in range(count)]


def encode_arrival_payload_segments(seq: int, payload: bytes) -> list[bytes]:
    """The classic ARRIVAL_PAYLOAD segments of a packet (1-24 payload bytes): ⌈n/6⌉ frames of
    8 bytes (seq, index << 4 | count, 6 bytes; the last zero-padded)."""
    if not 0 <= seq <= 0xFF:
        raise ValueError(f"ARRIVAL_PAYLOAD seq must be a u8, got {seq}")
    segs = _segments(payload, _ARRIVAL_SEGMENT_BYTES, _MAX_ARRIVAL_SEGMENTS, "ARRIVAL_PAYLOAD")
    return [bytes((seq, ic)) + chunk for ic, chunk in segs]


def _segment_byte(what: str, data: bytes, b: int, max_count: int) -> tuple[int, int]:
    index, count = b >> 4, b & 0x0F
    if not 1 <= count <= max_count or index >= count:
        raise DecodeError(
            f"{what} [{bytes(data).hex()}]: segment {index} of {count}, expected index < count "
            f"<= {max_count}"
        )
    return index, count


def decode_arrival_payload_segment(data: bytes) -> ArrivalPayloadSegment:
    """Decode a classic ARRIVAL_PAYLOAD segment (8 bytes). Raises only :class:`DecodeError`
    (wrong length, a count outside 1-4, an index not below the count)."""
    _check_length("ARRIVAL_PAYLOAD segment", data, CLASSIC_LENGTH)
    index, count = _segment_byte("ARRIVAL_PAYLOAD segment", data, data[1], _MAX_ARRIVAL_SEGMENTS)
    return ArrivalPayloadSegment(seq=data[0], index=index, count=count, chunk=bytes(data[2:8]))


def encode_arrival_payload(
    emitter_id: int, seq: int, payload: bytes, *, fd: bool
) -> list[tuple[int, bytes]]:
    """ARRIVAL_PAYLOAD as the board sends it: ``[(offset, data), ...]``, one FD frame or the
    classic segments (a classic payload must be 1-24 bytes)."""
    if fd:
        return [(ARRIVAL_PAYLOAD_OFFSET, encode_arrival_payload_fd(emitter_id, seq, payload))]
    return [(ARRIVAL_PAYLOAD_OFFSET, d) for d in encode_arrival_payload_segments(seq, payload)]


def encode_beacon_payload_fd(payload: bytes) -> bytes:
    """The FD BEACON_PAYLOAD: length byte + payload (0-32 bytes), zero-padded to a valid DLC."""
    n = len(payload)
    if n > MAX_BEACON_PAYLOAD:
        raise ValueError(f"a BEACON_PAYLOAD holds at most 32 bytes, got {n}")
    return _pad_fd(bytes((n,)) + bytes(payload))


def decode_beacon_payload_fd(data: bytes) -> bytes:
    """Decode an FD BEACON_PAYLOAD -> the payload. Raises only :class:`DecodeError` (empty frame,
    or a length beyond 32 or beyond the frame)."""
    if not data:
        raise DecodeError("BEACON_PAYLOAD []: 0 bytes, expected >= 1")
    n = data[0]
    if n > MAX_BEACON_PAYLOAD or 1 + n > len(data):
        raise DecodeError(
            f"BEACON_PAYLOAD [{bytes(data[:16]).hex()}…]: length {n} beyond the frame of "
            f"{len(data)} bytes (at most {min(MAX_BEACON_PAYLOAD, len(data) - 1)})"
        )
    return bytes(data[1 : 1 + n])


def encode_beacon_payload_segments(payload: bytes) -> list[bytes]:
    """The classic BEACON_PAYLOAD segments (1-32 payload bytes): ⌈n/7⌉ frames of 8 bytes
    (index << 4 | count, 7 bytes; the last zero-padded)."""
    segs = _segments(payload, _BEACON_SEGMENT_BYTES, _MAX_BEACON_SEGMENTS, "BEACON_PAYLOAD")
    return [bytes((ic,)) + chunk for ic, chunk in segs]


def decode_beacon_payload_segment(data: bytes) -> BeaconPayloadSegment:
    """Decode a classic BEACON_PAYLOAD segment (8 bytes). Raises only :class:`DecodeError`."""
    _check_length("BEACON_PAYLOAD segment", data, CLASSIC_LENGTH)
    index, count = _segment_byte("BEACON_PAYLOAD segment", data, data[0], _MAX_BEACON_SEGMENTS)
    return BeaconPayloadSegment(index=index, count=count, chunk=bytes(data[1:8]))


def encode_beacon_payload(payload: bytes, *, fd: bool) -> list[tuple[int, bytes]]:
    """BEACON_PAYLOAD as the companion sends it: ``[(offset, data), ...]``, one FD frame or the
    classic segments (a classic payload must be 1-32 bytes). The daemon sends each with
    ``reader.send(base_id + offset, data, fd=fd)``."""
    if fd:
        return [(BEACON_PAYLOAD_OFFSET, encode_beacon_payload_fd(payload))]
    return [(BEACON_PAYLOAD_OFFSET, d) for d in encode_beacon_payload_segments(payload)]
