"""Message builders: ``Track`` -> MAVLink messages of the generated dialect (pure).

Inputs are tracks in body FRD (metres) and times already in the autopilot's clock
(``time_boot_ms``/``time_usec``, the caller converts with TIMESYNC). Outputs are message objects
of :mod:`uwb_companion.outputs._dialect`, ready for ``msg.pack(mav)``, or (``*_fields``, what the
scheduler plans) their :data:`Fields`, framed by :func:`pack_fields` without building them.

**The distance sent** (both obstacle messages) is :func:`distance_sent_m`: the track's
``range_lower_m``, the one-sided lower confidence bound of its range at
``[tracker].distance_probability`` (0.99) that the tracker computes for every track, observable
or not (the wavefront's curvature bounds a far neighbour from below). Neither message has an
uncertainty field, so we send the distance the neighbour is beyond with that probability. A
bound below ``min_distance`` is sent as ``min_distance + 1 cm`` (:data:`MIN_DISTANCE_MARGIN_M`),
never as the minimum itself: PX4 brakes only for bins with ``bin_distance > min_distance``
(``CollisionPrevention::_getVelocityCompensationAcceleration``) and a float32 or centimetre
rounding must not push a distance onto (or below) the minimum. ``range_valid`` only sets the
RANGE_VALID flag of UWB_NEIGHBOUR.

What the autopilots do with them (read from their sources; docs/mavlink.md, and the models in
``tests/ardupilot_proximity.py`` and ``tests/px4_collision.py``):

- OBSTACLE_DISTANCE_3D (ArduPilot AP_Proximity_MAV, PRX1_TYPE=2): only MAV_FRAME_BODY_FRD is
  used; x, y, z and min/max in metres (float); a vector whose length is outside
  [min_distance, max_distance] or zero is dropped; messages sharing one time_boot_ms form one
  scan, committed to the boundary when the next scan starts.
- OBSTACLE_DISTANCE (PX4 collision prevention, also ArduPilot): 72 bins of 5°, distances and
  min/max in **centimetres** (uint16); bin ``j`` is centred on ``j·5°`` clockwise from the nose
  (angle_offset 0); ``max_distance + 1`` means "nothing in this bin" (PX4: out of range = free;
  ArduPilot: above max = face cleared); 65535 means "unknown" and is never sent.

Invariants: every distance sent lies in ``(min, max]`` (strictly above the minimum, in float32
metres and in integer centimetres); no NaN reaches the wire (a track with a non-finite position
is skipped).

**The frame** of a built message is :func:`pack`, of its fields :func:`pack_fields`: the bytes
``msg.pack(mav)`` returns (MAVLink 2, signed when ``mav`` signs), made from the generated class's
own tables (``fieldnames``, ``ordered_fieldnames``, ``array_lengths``, ``unpacker``,
``crc_extra``, ``id``) without the generated ``_pack``'s per-message header, CRC and buffer
objects. Messages with character fields go through the generated ``pack`` (``pack_fields``
refuses them). ``tests/outputs/test_pack.py`` holds both byte-equal to the generated one for
every message of the dialect.
"""

from __future__ import annotations

import hashlib
import math
import operator
import struct
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any, Final, NamedTuple

import numpy as np

from uwb_companion.config import ObstacleDistance3dConfig, ObstacleDistanceConfig
from uwb_companion.model import Track
from uwb_companion.outputs import _dialect as dialect

__all__ = [
    "DIALECT_VERSION",
    "FLAG_AUTOPILOT_TIME",
    "FLAG_COASTING",
    "FLAG_RANGE_VALID",
    "FLAG_TRACKED",
    "MIN_DISTANCE_MARGIN_M",
    "OBSTACLE_BINS",
    "OBSTACLE_BIN_DEG",
    "Fields",
    "bin_half_width_rad",
    "distance_sent_m",
    "obstacle_distance",
    "obstacle_distance_3d",
    "obstacle_distance_3d_fields",
    "obstacle_distance_3d_keepalive",
    "obstacle_distance_3d_keepalive_fields",
    "obstacle_distance_bins_cm",
    "obstacle_distance_fields",
    "pack",
    "pack_fields",
    "threat_order",
    "track_is_finite",
    "uwb_neighbour",
    "uwb_neighbour_fields",
]

DIALECT_VERSION: Final = int(dialect.UWB_COMPANION_DIALECT_VERSION_CURRENT)
"""Version of our dialect (``UWB_COMPANION_DIALECT_VERSION`` in uwb_companion.xml)."""

OBSTACLE_BINS: Final = 72
OBSTACLE_BIN_DEG: Final = 5.0

MIN_DISTANCE_MARGIN_M: Final = 0.01
"""A distance bound below ``min_distance`` is sent as ``min_distance`` + this (1 cm: one unit
of OBSTACLE_DISTANCE, far above float32 resolution)."""

FLAG_RANGE_VALID: Final = int(dialect.UWB_NEIGHBOUR_FLAGS_RANGE_VALID)
FLAG_TRACKED: Final = int(dialect.UWB_NEIGHBOUR_FLAGS_TRACKED)
FLAG_COASTING: Final = int(dialect.UWB_NEIGHBOUR_FLAGS_COASTING)
FLAG_AUTOPILOT_TIME: Final = int(dialect.UWB_NEIGHBOUR_FLAGS_AUTOPILOT_TIME)

Fields = tuple[Any, ...]
"""A message's field values in the order of its class's constructor (``fieldnames``):
``cls(*fields)`` is the message, :func:`pack_fields` its frame without building it. The
builders return them with the field names beside; ``tests/outputs/test_messages.py`` checks
each builder's message against its fields by name."""

_U16_UNKNOWN: Final = 65535
_SENSOR_UNKNOWN: Final = int(dialect.MAV_DISTANCE_SENSOR_UNKNOWN)
_FRAME_BODY_FRD: Final = int(dialect.MAV_FRAME_BODY_FRD)
_OBSTACLE_DISTANCE_3D: Final = dialect.MAVLink_obstacle_distance_3d_message
_OBSTACLE_DISTANCE: Final = dialect.MAVLink_obstacle_distance_message
_UWB_NEIGHBOUR: Final = dialect.MAVLink_uwb_neighbour_message
# Float32 on the wire: keep a margin so the vector's length, recomputed in float32 by the
# autopilot, still lies below max.
_REL_MARGIN: Final = 1e-5


def _xyz(track: Track) -> tuple[float, float, float]:
    x, y, z = track.position_body_m.tolist()
    return (float(x), float(y), float(z))


def track_is_finite(track: Track) -> bool:
    """True when the position and range can be sent (no NaN or inf)."""
    x, y, z = track.position_body_m.tolist()
    isfinite = math.isfinite
    return isfinite(x) and isfinite(y) and isfinite(z) and isfinite(track.range_m)


def _lower_m(track: Track) -> float:
    """``range_lower_m``; a non-finite or negative bound says nothing: 0."""
    lower = track.range_lower_m
    return lower if math.isfinite(lower) and lower > 0.0 else 0.0


def distance_sent_m(track: Track, min_distance_m: float) -> float:
    """The distance both obstacle messages carry for ``track`` (metres).

    ``Track.range_lower_m`` (the range exceeds it with probability
    ``[tracker].distance_probability``), raised to ``min_distance_m + 1 cm`` when it is below
    that: a neighbour whose range nothing bounds may be touching us, but the minimum itself is
    skipped by PX4. Whether the range is observable (``range_valid``) does not matter here: the
    bound already says how far the neighbour surely is.
    """
    return max(_lower_m(track), min_distance_m + MIN_DISTANCE_MARGIN_M)


def threat_order(tracks: Iterable[Track]) -> list[Track]:
    """Tracks, most threatening first: smallest distance bound (``range_lower_m``), then id.

    Tracks carry no relative velocity (the tracker's state stays internal), so threat is the
    distance the neighbour is surely beyond: the one that may be closest goes first.
    """
    return sorted(tracks, key=_threat_key)


def _threat_key(t: Track) -> tuple[float, int]:
    lower = t.range_lower_m  # _lower_m, inline (called for every track of every cycle)
    return (lower if math.isfinite(lower) and lower > 0.0 else 0.0, t.emitter_id)


def obstacle_distance_3d(
    track: Track, *, time_boot_ms: int, cfg: ObstacleDistance3dConfig
) -> dialect.MAVLink_obstacle_distance_3d_message | None:
    """OBSTACLE_DISTANCE_3D for one neighbour, or ``None`` when it is beyond ``max_distance``.

    The vector points at the neighbour (body FRD) with length :func:`distance_sent_m`;
    ``obstacle_id`` is the neighbour id. ``None`` also for a non-finite track.
    """
    f = obstacle_distance_3d_fields(track, time_boot_ms=time_boot_ms, cfg=cfg)
    return None if f is None else _OBSTACLE_DISTANCE_3D(*f)


def obstacle_distance_3d_fields(
    track: Track, *, time_boot_ms: int, cfg: ObstacleDistance3dConfig
) -> Fields | None:
    """:func:`obstacle_distance_3d`'s :data:`Fields` (what the scheduler plans and sends)."""
    x, y, z = _xyz(track)
    n = math.sqrt(x * x + y * y + z * z)
    if not (math.isfinite(n) and math.isfinite(track.range_m)):
        return None
    min_m = cfg.min_distance_m
    max_m = cfg.max_distance_m
    d = distance_sent_m(track, min_m)
    if d > max_m:
        return None
    d = min(d, max_m * (1.0 - _REL_MARGIN))
    if n > 0.0:
        scale = d / n
        ux, uy, uz = x * scale, y * scale, z * scale
    else:  # no direction: straight ahead, as Track.direction_body does
        ux, uy, uz = d, 0.0, 0.0
    return (
        int(time_boot_ms) & 0xFFFFFFFF,  # time_boot_ms
        _SENSOR_UNKNOWN,  # sensor_type
        _FRAME_BODY_FRD,  # frame
        int(track.emitter_id) & 0xFFFF,  # obstacle_id
        ux,  # x
        uy,  # y
        uz,  # z
        float(min_m),  # min_distance
        float(max_m),  # max_distance
    )


def obstacle_distance_3d_keepalive(
    *, time_boot_ms: int, cfg: ObstacleDistance3dConfig
) -> dialect.MAVLink_obstacle_distance_3d_message:
    """The keepalive sent in a cycle without any neighbour in range.

    A zero vector in MAV_FRAME_BODY_FRD with a new time_boot_ms. AP_Proximity_MAV refreshes its
    ``_last_update_ms`` before any validity check (so "PRX1: No Data" never appears), commits
    the previous scan (its new time_boot_ms starts a scan), then drops the zero vector:
    nothing false enters the boundary. obstacle_id 65535. Faces of neighbours that left are
    not cleared by it: ArduPilot times them out (1 s, checked every 750 ms).
    """
    return _OBSTACLE_DISTANCE_3D(
        *obstacle_distance_3d_keepalive_fields(time_boot_ms=time_boot_ms, cfg=cfg)
    )


def obstacle_distance_3d_keepalive_fields(
    *, time_boot_ms: int, cfg: ObstacleDistance3dConfig
) -> Fields:
    """:func:`obstacle_distance_3d_keepalive`'s :data:`Fields`."""
    return (
        int(time_boot_ms) & 0xFFFFFFFF,  # time_boot_ms
        _SENSOR_UNKNOWN,  # sensor_type
        _FRAME_BODY_FRD,  # frame
        _U16_UNKNOWN,  # obstacle_id
        0.0,  # x
        0.0,  # y
        0.0,  # z
        float(cfg.min_distance_m),  # min_distance
        float(cfg.max_distance_m),  # max_distance
    )


def _cm(x_m: float) -> int:
    return round(x_m * 100.0)


def bin_half_width_rad(track: Track, cfg: ObstacleDistanceConfig) -> float:
    """Half the azimuth span a neighbour covers in the 72-bin map (radians, up to π).

    A body of radius ``safety_radius_m`` at the horizontal distance it is sent at,
    ``ρ = distance_sent · cos(elevation)``, spans ``asin(R/ρ)`` (all around when ``R >= ρ``);
    the direction's own uncertainty widens that by ``angle_k_sigma · angle_std``.
    """
    x, y, z = _xyz(track)
    cos_el = math.hypot(x, y) / max(math.sqrt(x * x + y * y + z * z), 1e-12)
    rho = distance_sent_m(track, cfg.min_distance_m) * cos_el
    if cfg.safety_radius_m >= rho:
        return math.pi
    angle_std = track.angle_std_rad if math.isfinite(track.angle_std_rad) else math.pi
    half = math.asin(cfg.safety_radius_m / rho) + cfg.angle_k_sigma * max(angle_std, 0.0)
    return min(half, math.pi)


def obstacle_distance_bins_cm(tracks: Iterable[Track], cfg: ObstacleDistanceConfig) -> list[int]:
    """The 72 distances (cm) of OBSTACLE_DISTANCE from the tracks.

    Bin ``j`` is centred on azimuth ``j·5°`` (body FRD, clockwise from the nose). A neighbour
    covers every bin whose 5° span meets its azimuth ± :func:`bin_half_width_rad`; each covered
    bin holds the smallest :func:`distance_sent_m` (cm, rounded down, at least ``min + 1``).
    Neighbours more than ``max_elevation_deg`` above or below the body XY plane, or beyond
    ``max_distance``, are left out. Empty bins hold ``max + 1``.
    """
    min_cm = _cm(cfg.min_distance_m)
    max_cm = _cm(cfg.max_distance_m)
    empty = max_cm + 1
    bins = np.full(OBSTACLE_BINS, empty, dtype=np.int64)
    centres_deg = np.arange(OBSTACLE_BINS, dtype=np.float64) * OBSTACLE_BIN_DEG
    for t in tracks:
        if not track_is_finite(t):
            continue
        x, y, z = _xyz(t)
        rho = math.hypot(x, y)
        elevation_deg = math.degrees(math.atan2(-z, rho))
        if abs(elevation_deg) > cfg.max_elevation_deg:
            continue
        d_m = distance_sent_m(t, cfg.min_distance_m)
        if d_m > cfg.max_distance_m:
            continue
        # Rounded down (a bin never claims more room than the bound) and above the minimum.
        d_cm = min(max(math.floor(d_m * 100.0 + 1e-6), min_cm + 1), max_cm)
        half_deg = math.degrees(bin_half_width_rad(t, cfg))
        if half_deg >= 180.0:
            bins = np.minimum(bins, d_cm)
            continue
        az_deg = math.degrees(math.atan2(y, x)) % 360.0
        sep = np.abs((centres_deg - az_deg + 180.0) % 360.0 - 180.0)
        covered = sep <= half_deg + OBSTACLE_BIN_DEG / 2.0
        bins = np.where(covered, np.minimum(bins, d_cm), bins)
    return [int(v) for v in bins]


def obstacle_distance(
    tracks: Sequence[Track], *, time_usec: int, cfg: ObstacleDistanceConfig
) -> dialect.MAVLink_obstacle_distance_message:
    """OBSTACLE_DISTANCE (72 × 5°, MAV_FRAME_BODY_FRD, cm) from the tracks."""
    return _OBSTACLE_DISTANCE(*obstacle_distance_fields(tracks, time_usec=time_usec, cfg=cfg))


def obstacle_distance_fields(
    tracks: Sequence[Track], *, time_usec: int, cfg: ObstacleDistanceConfig
) -> Fields:
    """:func:`obstacle_distance`'s :data:`Fields`."""
    return (
        int(time_usec) & 0xFFFFFFFFFFFFFFFF,  # time_usec
        _SENSOR_UNKNOWN,  # sensor_type
        obstacle_distance_bins_cm(tracks, cfg),  # distances
        int(OBSTACLE_BIN_DEG),  # increment
        _cm(cfg.min_distance_m),  # min_distance
        _cm(cfg.max_distance_m),  # max_distance
        float(OBSTACLE_BIN_DEG),  # increment_f
        0.0,  # angle_offset
        _FRAME_BODY_FRD,  # frame
    )


def _f32(x: float) -> float:
    return float(x) if math.isfinite(x) else math.nan


def uwb_neighbour(
    track: Track, *, time_usec: int, now_ns: int, autopilot_time: bool
) -> dialect.MAVLink_uwb_neighbour_message:
    """UWB_NEIGHBOUR: the full estimate (body FRD) with the covariance's upper triangle."""
    return _UWB_NEIGHBOUR(
        *uwb_neighbour_fields(
            track, time_usec=time_usec, now_ns=now_ns, autopilot_time=autopilot_time
        )
    )


def uwb_neighbour_fields(
    track: Track, *, time_usec: int, now_ns: int, autopilot_time: bool
) -> Fields:
    """:func:`uwb_neighbour`'s :data:`Fields`."""
    x, y, z = _xyz(track)
    (c00, c01, c02), (_, c11, c12), (_, _, c22) = track.covariance_body_m2.tolist()
    flags = FLAG_TRACKED
    if track.range_valid:
        flags |= FLAG_RANGE_VALID
    if track.coasting:
        flags |= FLAG_COASTING
    if autopilot_time:
        flags |= FLAG_AUTOPILOT_TIME
    age_ms = min(max((now_ns - track.last_update_ns) // 1_000_000, 0), 0xFFFF)
    f32 = _f32
    return (
        int(time_usec) & 0xFFFFFFFFFFFFFFFF,  # time_usec
        int(track.emitter_id) & 0xFFFF,  # neighbour_id
        f32(x),  # x
        f32(y),  # y
        f32(z),  # z
        [f32(c00), f32(c01), f32(c02), f32(c11), f32(c12), f32(c22)],  # covariance
        f32(math.atan2(y, x)),  # azimuth
        f32(math.atan2(-z, math.hypot(x, y))),  # elevation
        f32(track.range_m),  # range
        f32(track.range_std_m),  # range_std
        f32(track.angle_std_rad),  # angle_std
        flags,  # flags
        min(max(int(track.receivers_used), 0), 0xFF),  # receivers_used
        min(max(int(track.packets_fused), 0), 0xFFFFFFFF),  # packets_fused
        int(age_ms),  # age_ms
        DIALECT_VERSION,  # dialect_version
    )


# -- the frame ----------------------------------------------------------------------------

# the generated MAVLink_header.pack (v2) after its magic byte
_HEADER: Final = struct.Struct("<BBBBBBHB")
_CRC: Final = struct.Struct("<H")
_SIGN_LINK_TIMESTAMP: Final = struct.Struct("<BQ")  # 7 of its 9 bytes are sent
_MAGIC_V2: Final = bytes((dialect.PROTOCOL_MARKER_V2,))
_IFLAG_SIGNED: Final = int(dialect.MAVLINK_IFLAG_SIGNED)


def _payload_packer(cls: type[dialect.MAVLink_message]) -> Callable[[Fields], bytes] | None:
    """The generated ``pack``'s payload (untrimmed) for ``cls`` from its :data:`Fields`, made
    from its tables; ``None`` for a class with character fields (the generated code packs
    their ``_<name>_raw`` bytes)."""
    if any(t.startswith("char") for t in cls.fieldtypes):
        return None
    names: list[str] = list(cls.fieldnames)
    wire: list[int] = [names.index(n) for n in cls.ordered_fieldnames]  # fields -> wire order
    lengths: list[int] = list(cls.array_lengths)  # in wire order
    to_bytes: Callable[..., bytes] = cls.unpacker.pack
    if not any(lengths):
        if len(wire) == 1:
            return lambda f: to_bytes(f[0])
        in_wire_order = operator.itemgetter(*wire)
        return lambda f: to_bytes(*in_wire_order(f))
    arrays = [(i, n) for i, n in enumerate(lengths) if n]
    # the generated code passes v[0] .. v[n-1] of each array field (a shorter one raises
    # there, IndexError, and here, struct.error)
    if len(wire) > 1 and len(arrays) == 1:
        in_wire_order = operator.itemgetter(*wire)
        (a, na), b = arrays[0], arrays[0][0] + 1
        return lambda f: to_bytes(*(v := in_wire_order(f))[:a], *v[a][:na], *v[b:])

    def flat(f: Fields) -> bytes:
        vals = [f[i] for i in wire]
        out: list[Any] = []
        start = 0
        for i, n in arrays:
            out += vals[start:i]
            out += vals[i][:n]
            start = i + 1
        out += vals[start:]
        return to_bytes(*out)

    return flat


class _Frame(NamedTuple):
    """What the frame of one message class needs besides the codec."""

    fields_of: Callable[[dialect.MAVLink_message], Fields]  # a message's Fields
    payload: Callable[[Fields], bytes]
    crc_extra: bytes
    id_low: int  # msgid & 0xFFFF
    id_high: int  # msgid >> 16


def _frame_of(cls: type[dialect.MAVLink_message]) -> _Frame | None:
    payload = _payload_packer(cls)
    if payload is None:
        return None
    names = list(cls.fieldnames)
    if not names:
        fields_of: Callable[[dialect.MAVLink_message], Fields] = lambda _m: ()  # noqa: E731
    elif len(names) == 1:
        name = names[0]
        fields_of = lambda m: (getattr(m, name),)  # noqa: E731
    else:
        fields_of = operator.attrgetter(*names)
    msg_id = int(cls.id)
    return _Frame(fields_of, payload, bytes((int(cls.crc_extra),)), msg_id & 0xFFFF, msg_id >> 16)


_FRAMES: Final[Mapping[type[dialect.MAVLink_message], _Frame | None]] = types.MappingProxyType(
    {cls: _frame_of(cls) for cls in dialect.mavlink_map.values()}
)


def _crc(body: bytes) -> int:
    """The generated ``x25crc(frame[1:])`` then ``accumulate(crc_extra)``, over ``body``: the
    frame after its magic byte, with ``crc_extra`` appended."""
    fast = dialect.mcrf4xx  # fastcrc's CRC-16/MCRF4XX, None without fastcrc
    if fast is not None:
        v: int = fast(body, 0xFFFF)
        return v
    slow: int = dialect.x25crc(body).crc
    return slow


def pack(msg: dialect.MAVLink_message, mav: dialect.MAVLink) -> bytes:
    """``msg``'s MAVLink 2 frame under ``mav`` (its seq, ids, signing): ``msg.pack(mav)``'s bytes.

    As the generated ``pack``: the payload's trailing zeros are trimmed (one byte kept), the
    CRC covers header and payload and ``crc_extra``; when ``mav`` signs, link id, timestamp
    and the first 6 bytes of SHA-256(key + frame) follow and ``mav.signing.timestamp`` moves
    on by one. ``mav.seq`` is left to the caller (as ``msg.pack`` leaves it). Unlike
    ``msg.pack``, ``msg`` itself is not changed (its ``get_msgbuf()`` etc. stay unset).
    """
    frame = _FRAMES.get(type(msg))
    if frame is None:  # character fields, or not a class of the dialect
        out: bytes = msg.pack(mav)
        return out
    return _framed(frame, frame.payload(frame.fields_of(msg)), mav)


def pack_fields(
    message_type: type[dialect.MAVLink_message], fields: Fields, mav: dialect.MAVLink
) -> bytes:
    """``message_type(*fields).pack(mav)``'s bytes, without building the message (see
    :func:`pack`). ``ValueError`` for a class with character fields or not of the dialect."""
    frame = _FRAMES.get(message_type)
    if frame is None:
        raise ValueError(
            f"pack_fields: {message_type.__name__} has character fields or is not "
            "a message of the dialect; build it and use pack()"
        )
    return _framed(frame, frame.payload(fields), mav)


def _framed(frame_of: _Frame, payload: bytes, mav: dialect.MAVLink) -> bytes:
    payload = payload.rstrip(b"\0") or payload[:1]
    signing = mav.signing
    signed = bool(signing.sign_outgoing)
    body = _HEADER.pack(
        len(payload),
        _IFLAG_SIGNED if signed else 0,
        0,
        mav.seq,
        mav.srcSystem,
        mav.srcComponent,
        frame_of.id_low,
        frame_of.id_high,
    )
    body += payload
    frame = _MAGIC_V2 + body + _CRC.pack(_crc(body + frame_of.crc_extra))
    if signed:
        key = signing.secret_key
        if key is None:
            raise ValueError("MAVLink signing: sign_outgoing is set but secret_key is None")
        frame += _SIGN_LINK_TIMESTAMP.pack(signing.link_id, signing.timestamp)[:7]
        frame += hashlib.sha256(key + frame).digest()[:6]
        signing.timestamp += 1
    return frame
