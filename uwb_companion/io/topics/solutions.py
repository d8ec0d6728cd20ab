"""``/uwb/solutions``: the solver's answer for one packet (ros1 encoding).

Stage: pure codec. :func:`solution_records` builds whole MCAP Message records (the floats of
all rows laid out by one numpy call), :func:`encode_solution` is the per-row reference;
:func:`solution_rows` is the message as JSON (format-1 recordings, export).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Sequence
from itertools import repeat
from typing import Any, Final

import numpy as np

from uwb_companion.io.mcap_wire import MESSAGE_BODY as _MSG_BODY
from uwb_companion.io.mcap_wire import MESSAGE_HEAD
from uwb_companion.io.mcap_wire import OP_MESSAGE as _OP_MESSAGE
from uwb_companion.io.ros1_topics import Ros1Codec, Ros1Field, Ros1Spec
from uwb_companion.io.topics import TOPIC_SOLUTIONS
from uwb_companion.io.topics._rows import payloads as _payloads
from uwb_companion.io.topics._rows import publish_times as _publish_times
from uwb_companion.model import ArrivalSet, Solutions

__all__ = [
    "SOLUTIONS_CODEC",
    "decode_solution",
    "encode_solution",
    "encode_solutions",
    "solution_records",
    "solution_rows",
    "step_solution_records",
]

_F = Ros1Field

SOLUTIONS_CODEC: Final = Ros1Codec(
    Ros1Spec(
        topic=TOPIC_SOLUTIONS,
        schema_name="uwb_companion/Solution",
        comment=(
            "uwb_companion/Solution: the solver's answer for one packet (log_time = host_time_ns).",
            "Body FRD, metres; NaN where undefined. covariance_m2: 3x3, row-major.",
        ),
        fields=(
            _F(name="emitter_id", type="uint16"),
            _F(name="seq", type="uint8"),
            _F(name="host_time_ns", type="int64"),
            _F(name="ok", type="bool"),
            _F(name="range_valid", type="bool"),
            _F(name="receivers_used", type="int32"),
            _F(name="position_m", type="float64", shape=(3,)),
            _F(name="direction", type="float64", shape=(3,)),
            _F(name="range_m", type="float64"),
            _F(name="range_std_m", type="float64"),
            _F(name="angle_std_rad", type="float64"),
            _F(name="residual_s", type="float64"),
            _F(name="covariance_m2", type="float64", shape=(3, 3)),
        ),
        keys=(
            "emitter_id",
            "seq",
            "host_time_ns",
            "ok",
            "position_m",
            "direction",
            "range_m",
            "range_std_m",
            "range_valid",
            "angle_std_rad",
            "residual_s",
            "receivers_used",
            "covariance_m2",
        ),
    )
)
_SOLUTION_RECORD_HEAD: Final = SOLUTIONS_CODEC.record_head()  # the scalars before position_m
_SOLUTION_FLOATS: Final = 19  # position_m .. covariance_m2: one float64 block per row
_SOLUTION_PAYLOAD: Final = SOLUTIONS_CODEC.head
_SOLUTION_RECORD: Final = struct.Struct(f"{_SOLUTION_RECORD_HEAD.format}{8 * _SOLUTION_FLOATS}s")
"""The whole record: the head, then the row's float block as bytes."""
_encode_solution: Final = SOLUTIONS_CODEC.encode
_F64_LE: Final = np.dtype("<f8")
if _SOLUTION_PAYLOAD.size != _SOLUTION_RECORD_HEAD.size - MESSAGE_HEAD.size + 8 * _SOLUTION_FLOATS:
    raise ImportError("io/topics/solutions: /uwb/solutions' float block is not the spec's")


def encode_solution(a: ArrivalSet, sol: Solutions, i: int) -> bytes:
    """The ``/uwb/solutions`` payload of row ``i`` of ``sol`` (answering ``a``): the per-row
    reference encoder."""
    return _encode_solution(
        a.emitter_id,
        a.seq,
        a.host_time_ns,
        sol.ok[i],
        sol.range_valid[i],
        int(sol.receivers_used[i]),
        sol.position_m[i],
        sol.direction[i],
        sol.range_m[i],
        sol.range_std_m[i],
        sol.angle_std_rad[i],
        sol.residual_s[i],
        sol.covariance_m2[i],
    )


def solution_records(
    sets: Sequence[ArrivalSet],
    sol: Solutions,
    channel_id: int,
    sequence: int,
    publish_time_ns: int | Sequence[int],
) -> list[bytes]:
    """The MCAP Message records of the solved packets (row i of ``sol`` answers
    ``sets[i]``); payloads as :func:`encode_solution`. ``publish_time_ns``: one for all, or
    one per row. The floats of all rows are laid out by one numpy call; each record is one
    ``struct`` call (its row of floats as bytes)."""
    out: list[bytes] = []
    _append_records(out, sets, sol, channel_id, sequence, _publish_times(publish_time_ns))
    return out


def step_solution_records(
    steps: Sequence[tuple[Sequence[ArrivalSet], Solutions, int]], channel_id: int, sequence: int
) -> list[bytes]:
    """The records of several steps' solutions ``(sets, sol, publish_time_ns)``, in order:
    those of :func:`solution_records` called once per step (no rows stacked first: one
    numpy layout per step, and nothing else of the steps' arrays copied)."""
    out: list[bytes] = []
    for sets, sol, pub in steps:
        sequence += _append_records(out, sets, sol, channel_id, sequence, repeat(pub))
    return out


def _append_records(
    out: list[bytes],
    sets: Sequence[ArrivalSet],
    sol: Solutions,
    channel_id: int,
    sequence: int,
    pubs: Iterable[int],
) -> int:
    """Append the records of ``min(len(sets), len(sol))`` rows to ``out``; returns the count."""
    n = min(len(sets), len(sol))
    if n == 0:
        return 0
    # rows without a set are not recorded (a slice of all rows is a view: no copy)
    floats = np.concatenate(
        (
            sol.position_m[:n],
            sol.direction[:n],
            sol.range_m[:n, None],
            sol.range_std_m[:n, None],
            sol.angle_std_rad[:n, None],
            sol.residual_s[:n, None],
            sol.covariance_m2[:n].reshape(n, 9),
        ),
        axis=1,
        dtype=_F64_LE,
    )
    ok = sol.ok[:n].tolist()
    valid = sol.range_valid[:n].tolist()
    used = sol.receivers_used[:n].tolist()
    if floats.shape != (n, _SOLUTION_FLOATS):
        raise ValueError(f"solution rows of {floats.shape[1]} floats, expected {_SOLUTION_FLOATS}")
    block = floats.tobytes()
    pack = _SOLUTION_RECORD.pack
    length = _MSG_BODY + _SOLUTION_PAYLOAD.size
    width = 8 * _SOLUTION_FLOATS
    append = out.append
    op = _OP_MESSAGE
    o = 0
    for a, k, v, u, pub in zip(
        sets if len(sets) == n else sets[:n],
        ok,
        valid,
        used,
        pubs,
        strict=False,  # the publish times may be an endless repeat
    ):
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
                k,
                v,
                u,
                block[o : o + width],
            )
        )
        o += width
        sequence += 1
    return n


def encode_solutions(sets: Sequence[ArrivalSet], sol: Solutions) -> list[tuple[int, bytes]]:
    """``(host_time_ns, encode_solution(sets[i], sol, i))`` of each solved packet."""
    return _payloads(sets, solution_records(sets, sol, 0, 0, 0))


def decode_solution(data: bytes) -> dict[str, Any]:
    """A ``/uwb/solutions`` payload -> the message as a dict (keys as :func:`solution_rows`,
    non-finite values ``None``); raises ``DecodeError`` if malformed."""
    return SOLUTIONS_CODEC.decode(data)


def solution_rows(sets: Sequence[ArrivalSet], sol: Solutions) -> list[dict[str, Any]]:
    """``/uwb/solutions`` messages, one per solved packet (row i of ``sol`` answers ``sets[i]``).

    Values are numpy rows and scalars (``encode_json`` writes them; NaN -> null)."""
    n = min(len(sets), len(sol))
    pos = np.ascontiguousarray(sol.position_m[:n], dtype=np.float64)
    cov = np.ascontiguousarray(sol.covariance_m2[:n], dtype=np.float64)
    direction = np.ascontiguousarray(sol.direction[:n], dtype=np.float64)
    rng = sol.range_m[:n].tolist()
    rstd = sol.range_std_m[:n].tolist()
    astd = sol.angle_std_rad[:n].tolist()
    resid = sol.residual_s[:n].tolist()
    rvalid = sol.range_valid[:n].tolist()
    ok = sol.ok[:n].tolist()
    used = sol.receivers_used[:n].tolist()
    return [
        {
            "emitter_id": sets[i].emitter_id,
            "seq": sets[i].seq,
            "host_time_ns": sets[i].host_time_ns,
            "ok": ok[i],
            "position_m": pos[i],
            "direction": direction[i],
            "range_m": rng[i],
            "range_std_m": rstd[i],
            "range_valid": rvalid[i],
            "angle_std_rad": astd[i],
            "residual_s": resid[i],
            "receivers_used": used[i],
            "covariance_m2": cov[i],
        }
        for i in range(n)
    ]
