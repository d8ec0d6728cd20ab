"""The batch record encoders of the recorder's hot path write exactly the records of the per-row
reference encoders (``encode_*`` under an MCAP Message head), on the inputs each fast path
takes and on those it must hand to the reference conversion (the golden replay tests rely on
the bytes)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.recording import fakes
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile
from uwb_companion.io.recorder import open_recording
from uwb_companion.io.topics.json_messages import plain
from uwb_companion.model import BoardInfo, BoardStatus, RawCanFrame, Solutions, Track


def _record(payload: bytes, cid: int, seq: int, t: int, pub: int) -> bytes:
    return sc.MESSAGE_HEAD.pack(0x05, 22 + len(payload), cid, seq, t, pub) + payload


@given(
    st.lists(st.tuples(st.integers(0, 5), st.integers(-2, 2)), min_size=1, max_size=5),
    st.integers(0, 2**32 - 40),
)
def test_step_solution_records_are_the_row_encoders_step_by_step(
    shapes: list[tuple[int, int]], sequence: int
) -> None:
    """Several steps' solutions, some with more rows than sets or more sets than rows (only
    the pairs are recorded), some with strided columns: each record is its row's reference
    record, sequences running on across the steps, each step's publish time."""
    rng = np.random.default_rng(len(shapes))
    steps: list[tuple[list[Any], Solutions, int]] = []
    expected: list[bytes] = []
    seq = sequence
    for k, (rows, extra) in enumerate(shapes):
        sol = fakes.solutions(rows, rng)
        if k % 2:  # strided views, as a caller may hand over
            sol = dataclasses.replace(
                sol,
                direction=np.asfortranarray(sol.direction),
                covariance_m2=sol.covariance_m2.transpose(0, 2, 1),
                range_m=np.repeat(sol.range_m, 2)[::2],
            )
        sets = [fakes.arrival(10 * k + i, 1000 * k + i) for i in range(max(0, rows + extra))]
        pub = 5000 + k
        steps.append((sets, sol, pub))
        for i, a in enumerate(sets[: min(len(sets), rows)]):
            expected.append(_record(sc.encode_solution(a, sol, i), 4, seq, a.host_time_ns, pub))
            seq += 1
    assert sc.step_solution_records(steps, 4, sequence) == expected


def _track_variants(t: Track) -> dict[str, Track]:
    pos = np.asarray(t.position_body_m, dtype=np.float64)
    cov = np.asarray(t.covariance_body_m2, dtype=np.float64)
    own = np.dtype(np.float64, metadata={"own": 1})  # equal to float64, another object
    return {
        "float64": t,
        "another float64 dtype object": dataclasses.replace(
            t,
            position_body_m=pos.astype(own),
            covariance_body_m2=cov.astype(own),
            position_ned_m=pos.astype(own),
            covariance_ned_m2=cov.astype(own),
        ),
        "mixed dtype objects": dataclasses.replace(t, position_ned_m=pos.astype(own)),
        "float32": dataclasses.replace(t, covariance_body_m2=cov.astype(np.float32)),
        "big-endian": dataclasses.replace(t, position_body_m=pos.astype(">f8")),
        "int64 of 24 bytes": dataclasses.replace(t, position_ned_m=np.array([1, -2, 3])),
        "fortran order": dataclasses.replace(t, covariance_ned_m2=np.asfortranarray(cov.T)),
        "strided": dataclasses.replace(t, position_body_m=np.repeat(pos, 2)[::2]),
        "a column": dataclasses.replace(t, position_body_m=pos.reshape(3, 1)),
        "tuples": dataclasses.replace(
            t,
            position_body_m=tuple(pos.tolist()),  # type: ignore[arg-type]
            covariance_ned_m2=tuple(map(tuple, cov.tolist())),  # type: ignore[arg-type]
        ),
    }


@pytest.mark.parametrize("kind", list(_track_variants(fakes.track(7, 1))))
def test_track_records_are_the_row_encoder_whatever_the_arrays(kind: str) -> None:
    t = _track_variants(fakes.track(0x123, 10_000))[kind]
    plain_track = fakes.track(0x124, 20_000)
    tracks = [plain_track, t, plain_track, t]
    assert sc.track_records(tracks, 5, 3, [1, 2, 3, 4]) == [
        _record(sc.encode_track(x), 5, 3 + i, x.host_time_ns, 1 + i) for i, x in enumerate(tracks)
    ]


@pytest.mark.parametrize(
    "sizes",
    [
        {"position_body_m": 9, "covariance_body_m2": 3},
        {"position_ned_m": 9, "covariance_ned_m2": 3},
        {"covariance_body_m2": 6, "covariance_ned_m2": 12},
        {"covariance_ned_m2": 12},
    ],
)
def test_track_records_refuse_what_the_row_encoder_refuses(sizes: dict[str, int]) -> None:
    """Arrays of the wrong sizes (some of the right byte count in all) are a bug upstream: no
    record is made of them (the recording file then skips and counts the row)."""
    t = fakes.track(1, 5)
    arrays: dict[str, Any] = {k: np.zeros(n) for k, n in sizes.items()}
    bad = dataclasses.replace(t, **arrays)
    with pytest.raises(ValueError, match="reshape"):
        sc.encode_track(bad)
    with pytest.raises(ValueError, match="reshape"):
        sc.track_records([t, bad], 5, 0, 0)


@given(st.binary(max_size=64), st.booleans())
def test_can_records_of_every_length_and_any_buffer(data: bytes, as_bytearray: bool) -> None:
    """Each data length has its own record format; data that is not ``bytes`` (a reused
    buffer) is written through the per-row path, to the same bytes."""
    frame = RawCanFrame(arbitration_id=0x301, data=data, host_time_ns=77, is_fd=True)
    assert sc.can_records([frame] * 3, 2, 9, 100) == [
        _record(sc.encode_can(frame), 2, 9 + i, 77, 100) for i in range(3)
    ]
    if as_bytearray:
        loose = dataclasses.replace(frame, data=bytearray(data))  # type: ignore[arg-type]
        assert sc.encode_can(loose) == sc.encode_can(frame)


def test_can_frames_of_a_reused_buffer_are_recorded_as_bytes(tmp_path: Path) -> None:
    frames = [
        RawCanFrame(arbitration_id=0x300, data=bytes(range(n)), host_time_ns=10 + n)
        for n in (0, 8, 64)
    ]
    loose = [dataclasses.replace(fr, data=bytearray(fr.data)) for fr in frames]  # type: ignore[arg-type]
    got = []
    for i, fs in enumerate((frames, loose)):
        f = open_recording(tmp_path / f"{i}.mcap", {})
        f.write_frames(fs, 1000)
        f.finish(fsync=False)
        assert f.encode_errors == 0
        got.append([(m.sequence, m.data) for m in McapFile(tmp_path / f"{i}.mcap").messages()])
    assert got[0] == got[1]
    assert [d for _, d in got[0]] == [sc.encode_can(fr) for fr in frames]


@given(
    st.integers(0, 2**63 - 1),
    st.integers(0, (1 << 40) - 1),
    st.integers(0, 255),
    st.integers(0, 255),
    st.integers(-128, 127),
    st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)),
)
def test_board_reports_are_their_plain_fields(
    t_ns: int, ticks: int, healthy: int, flags: int, temp: int, fw: tuple[int, int, int]
) -> None:
    """``board_event_to_dict``'s per-type field list gives the message the generic
    ``plain`` of the dataclass gives (same keys, order, values: the same JSON bytes)."""
    reports = [
        BoardStatus(
            host_time_ns=t_ns,
            board_time_ticks=ticks,
            rx_healthy=healthy,
            flags=flags,
            temperature_c=temp,
        ),
        BoardInfo(
            host_time_ns=t_ns, protocol_version=flags, receiver_count=healthy, firmware=fw, own_id=7
        ),
    ]
    for ev in reports:
        generic = {"type": type(ev).__name__, **plain(ev)}
        got = sc.board_event_to_dict(ev)
        assert list(got.items()) == list(generic.items())
        assert sc.encode_json(got) == sc.encode_json(generic)


@given(
    st.lists(
        st.tuples(
            st.sampled_from(["rx", "tx"]),
            st.binary(max_size=300),
            st.sampled_from(["HEARTBEAT", "OBSTACLE_DISTANCE_3D", ""]) | st.text(max_size=30),
            st.integers(0, 2**64 - 1),
        ),
        max_size=12,
    ),
    st.integers(0, 2**32 - 13),
    st.integers(0, 2**32 - 13),
)
def test_mavlink_records_are_the_row_encoder_packet_by_packet(
    packets: list[tuple[str, bytes, str, int]], n_rx: int, n_tx: int
) -> None:
    """``mavlink_records``: each packet's record is ``encode_mavlink`` under its Message head
    (rx and tx each on its channel with its own running sequence), as ``mavlink_record``."""
    expected = []
    seq = {"rx": n_rx, "tx": n_tx}
    cid = {"rx": 7, "tx": 8}
    for direction, data, name, t in packets:
        payload = sc.encode_mavlink(name, data)
        expected.append(_record(payload, cid[direction], seq[direction], t, t))
        assert sc.mavlink_record(name, data, cid[direction], seq[direction], t, t) == expected[-1]
        seq[direction] += 1
    got = sc.mavlink_records(packets, 7, 8, n_rx, n_tx)
    assert got == (expected, seq["rx"], seq["tx"])
