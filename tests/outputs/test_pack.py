"""messages.pack: the generated ``msg.pack(mav)``'s bytes for every message of the dialect."""

from __future__ import annotations

import random
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.outputs.helpers import make_track
from uwb_companion.config import ObstacleDistance3dConfig, ObstacleDistanceConfig
from uwb_companion.outputs import dialect
from uwb_companion.outputs import messages as m

KEY = bytes(range(100, 132))


def codec(*, signed: bool, seq: int = 42, timestamp: int = 123_456, link_id: int = 3) -> Any:
    mav = dialect.MAVLink(None, 7, 191)
    mav.seq = seq
    if signed:
        mav.signing.secret_key = KEY
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = timestamp
        mav.signing.link_id = link_id
    return mav


def assert_same_frame(
    msg: dialect.MAVLink_message, fields: tuple[Any, ...] | None = None, **kw: Any
) -> None:
    """pack(msg) and, with ``fields`` (``type(msg)(*fields)`` is ``msg``), pack_fields: the
    generated ``msg.pack``'s bytes."""
    a, b = codec(**kw), codec(**kw)
    expected = msg.pack(a)
    assert m.pack(msg, b) == expected
    assert b.signing.timestamp == a.signing.timestamp  # signing moved on alike
    assert b.seq == a.seq  # left to the caller, as msg.pack leaves it
    if fields is not None:
        c = codec(**kw)
        assert m.pack_fields(type(msg), fields, c) == expected
        assert c.signing.timestamp == a.signing.timestamp


def _value(base: str, rng: random.Random) -> Any:
    if base in ("float", "double"):
        return rng.choice([0.0, -0.0, rng.uniform(-1e6, 1e6), float("nan"), float("inf")])
    bits = int("".join(c for c in base if c.isdigit()))
    if rng.random() < 0.3:
        return 0  # trailing zeros: the payload is trimmed
    if base.startswith("u"):
        return rng.randrange(0, 1 << bits)
    return rng.randrange(-(1 << (bits - 1)), 1 << (bits - 1))


def random_fields(cls: type[dialect.MAVLink_message], rng: random.Random) -> tuple[Any, ...]:
    """Random values for ``cls(*fields)`` (its constructor's order)."""
    kw: dict[str, Any] = {}
    for name, ftype in zip(cls.fieldnames, cls.fieldtypes, strict=True):
        n = cls.array_lengths[cls.ordered_fieldnames.index(name)]
        if ftype.startswith("char"):
            kw[name] = bytes(rng.choice(b"abc") for _ in range(rng.randrange(max(n, 1) + 1)))
        elif n:
            kw[name] = [_value(ftype, rng) for _ in range(n)]
        else:
            kw[name] = _value(ftype, rng)
    return tuple(kw[name] for name in cls.fieldnames)


@pytest.mark.parametrize("signed", [False, True])
def test_every_message_of_the_dialect(signed: bool) -> None:
    rng = random.Random(16)
    classes = list(dialect.mavlink_map.values())
    assert len(classes) > 250
    for cls in classes:
        text = any(t.startswith("char") for t in cls.fieldtypes)
        for _ in range(3):
            fields = random_fields(cls, rng)
            assert_same_frame(cls(*fields), None if text else fields, signed=signed)
        zeros = tuple(  # an all-zero payload keeps one byte
            v if isinstance(v, bytes) else [0] * len(v) if isinstance(v, list) else 0
            for v in random_fields(cls, random.Random(0))
        )
        assert_same_frame(cls(*zeros), None if text else zeros, signed=signed)
        if text:  # pack() falls back to the generated pack; pack_fields refuses
            with pytest.raises(ValueError, match="character fields"):
                m.pack_fields(cls, zeros, codec(signed=signed))


def test_sequence_ids_and_link_id_go_into_the_frame() -> None:
    msg = dialect.MAVLink_timesync_message(tc1=5, ts1=6)
    for seq in (0, 1, 255):
        for link_id in (0, 1, 255):
            assert_same_frame(msg, signed=True, seq=seq, link_id=link_id, timestamp=2**47)
        assert_same_frame(msg, signed=False, seq=seq)


def test_signing_without_a_key_raises() -> None:
    mav = codec(signed=True)
    mav.signing.secret_key = None
    with pytest.raises(ValueError, match="secret_key"):
        m.pack(dialect.MAVLink_timesync_message(tc1=5, ts1=6), mav)


finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e4, max_value=1e4)


@given(
    xyz=st.tuples(finite, finite, finite),
    lower=st.floats(allow_nan=True, allow_infinity=True),
    emitter=st.integers(0, 0xFFFF),
    boot_ms=st.integers(0, 2**40),
    now_ns=st.integers(-(2**40), 2**62),
    coasting=st.booleans(),
    range_valid=st.booleans(),
    signed=st.booleans(),
    seq=st.integers(0, 255),
)
def test_the_messages_we_send(
    xyz: tuple[float, float, float],
    lower: float,
    emitter: int,
    boot_ms: int,
    now_ns: int,
    coasting: bool,
    range_valid: bool,
    signed: bool,
    seq: int,
) -> None:
    t = make_track(emitter, xyz, range_lower_m=lower, coasting=coasting, range_valid=range_valid)
    c3, c2 = ObstacleDistance3dConfig(), ObstacleDistanceConfig()
    out: list[tuple[Any, tuple[Any, ...] | None]] = [
        (
            m.obstacle_distance_3d(t, time_boot_ms=boot_ms, cfg=c3),
            m.obstacle_distance_3d_fields(t, time_boot_ms=boot_ms, cfg=c3),
        ),
        (
            m.obstacle_distance_3d_keepalive(time_boot_ms=boot_ms, cfg=c3),
            m.obstacle_distance_3d_keepalive_fields(time_boot_ms=boot_ms, cfg=c3),
        ),
        (
            m.obstacle_distance([t], time_usec=boot_ms * 1000, cfg=c2),
            m.obstacle_distance_fields([t], time_usec=boot_ms * 1000, cfg=c2),
        ),
        (
            m.uwb_neighbour(t, time_usec=boot_ms * 1000, now_ns=now_ns, autopilot_time=coasting),
            m.uwb_neighbour_fields(
                t, time_usec=boot_ms * 1000, now_ns=now_ns, autopilot_time=coasting
            ),
        ),
    ]
    for msg, fields in out:
        assert (msg is None) == (fields is None)
        if msg is not None:
            assert_same_frame(msg, fields, signed=signed, seq=seq)
