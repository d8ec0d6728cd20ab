from __future__ import annotations

import contextlib
import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.recording import fakes
from uwb_companion.errors import DecodeError
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile
from uwb_companion.io.recorder import open_recording
from uwb_companion.io.scene import scene_update
from uwb_companion.model import RawCanFrame

frames = st.builds(
    RawCanFrame,
    arbitration_id=st.integers(0, (1 << 29) - 1),
    data=st.binary(max_size=64),
    host_time_ns=st.integers(0, 2**63 - 1),
    is_fd=st.booleans(),
    is_extended_id=st.booleans(),
    is_error_frame=st.booleans(),
    is_remote_frame=st.booleans(),
    bitrate_switch=st.booleans(),
)


@given(frames)
def test_can_record_round_trips(frame: RawCanFrame) -> None:
    data = sc.encode_can(frame)
    assert len(data) == 9 + len(frame.data)
    assert sc.decode_can(data, frame.host_time_ns) == frame


@given(st.binary(max_size=100))
def test_can_decoder_raises_only_decode_error(data: bytes) -> None:
    with contextlib.suppress(DecodeError):
        sc.decode_can(data, 0)


@given(st.text(max_size=40), st.binary(max_size=300))
def test_mavlink_record_round_trips(name: str, data: bytes) -> None:
    assert sc.decode_mavlink(sc.encode_mavlink(name, data)) == (name, data)


@given(st.binary(max_size=100))
def test_mavlink_decoder_raises_only_decode_error(data: bytes) -> None:
    with contextlib.suppress(DecodeError):
        sc.decode_mavlink(data)


def _ros1_fields(spec: sc.ChannelSpec) -> list[str]:
    lines = spec.schema_data.decode().splitlines()
    return [ln.split()[1] for ln in lines if ln.strip() and not ln.startswith("#")]


def test_binary_records_decode_to_the_dicts_of_the_json_format() -> None:
    """/uwb/arrivals, /uwb/solutions, /uwb/tracks decode to exactly the dicts the JSON of
    format-1 recordings gives (NaN -> None), with every schema field."""
    rng = np.random.default_rng(0)
    s = fakes.step(0, 10, rng)
    sol = s.solutions
    assert sol is not None
    cases = [
        (
            sc.TOPIC_ARRIVALS,
            sc.encode_arrival(s.arrival_sets[0]),
            sc.arrival_to_dict(s.arrival_sets[0]),
        ),
        (
            sc.TOPIC_SOLUTIONS,
            sc.encode_solution(s.solved_sets[0], sol, 0),
            sc.solution_rows(s.solved_sets, sol)[0],
        ),
        (sc.TOPIC_TRACKS, sc.encode_track(s.tracks[0]), sc.track_to_dict(s.tracks[0])),
    ]
    for topic, data, row in cases:
        spec = sc.CHANNELS[topic]
        assert spec.message_encoding == "ros1"
        got = sc.decode_message(topic, "ros1", data, 0)
        legacy = sc.decode_message(topic, "json", sc.encode_json(row), 0)
        assert got == legacy
        assert list(got) == list(legacy)  # same key order: export's columns
        assert set(_ros1_fields(spec)) - {"present"} == set(got)
    arrival = sc.decode_arrival(cases[0][1])
    assert arrival["rx_power_dbm"][2] is None  # NaN -> None
    assert arrival["fp_power_dbm"] is None  # not carried
    assert arrival["payload"] is None


def test_arrival_payload_round_trips_and_old_records_read() -> None:
    """The payload (protocol 2) is part of /uwb/arrivals, in hex; an empty payload is not "no
    payload"; records written before protocol 2 (no payload field) read with payload None."""
    rng = np.random.default_rng(1)
    a = fakes.step(0, 10, rng).arrival_sets[0]
    for pay in (None, b"", bytes.fromhex("0107a599010000f0ff05000600870505")):
        data = sc.encode_arrival(dataclasses.replace(a, payload=pay))
        got = sc.decode_arrival(data)
        assert got["payload"] == (None if pay is None else pay.hex())
        assert {k: v for k, v in got.items() if k != "payload"} == {
            k: v for k, v in sc.decode_arrival(sc.encode_arrival(a)).items() if k != "payload"
        }
    old = sc.encode_arrival(a)[:-4]  # format 2: the record ended after fp_power_dbm
    assert sc.decode_arrival(old) == sc.decode_arrival(sc.encode_arrival(a))
    with pytest.raises(DecodeError, match="expected"):
        sc.decode_arrival(sc.encode_arrival(dataclasses.replace(a, payload=b"abc"))[:-1])


@given(st.binary(max_size=300))
def test_arrival_decoder_raises_only_decode_error(data: bytes) -> None:
    with contextlib.suppress(DecodeError):
        sc.decode_arrival(data)


def test_every_topic_has_a_channel_spec() -> None:
    assert set(sc.CHANNELS) == set(sc.ALL_TOPICS)
    for spec in sc.CHANNELS.values():
        if spec.schema_encoding == "jsonschema":
            assert spec.message_encoding == "json"
            json.loads(spec.schema_data)
        else:
            assert spec.schema_encoding == "ros1msg"
            assert spec.message_encoding == "ros1"
            assert _ros1_fields(spec)
    for topic in (sc.TOPIC_CAN, sc.TOPIC_MAVLINK_RX, sc.TOPIC_MAVLINK_TX):
        assert b"uint8[] data" in sc.CHANNELS[topic].schema_data


@given(st.binary(max_size=400))
def test_binary_decoders_raise_only_decode_error(data: bytes) -> None:
    for topic in (sc.TOPIC_ARRIVALS, sc.TOPIC_SOLUTIONS, sc.TOPIC_TRACKS):
        with contextlib.suppress(DecodeError):
            sc.decode_message(topic, "ros1", data, 0)


def test_scene_ellipsoid_follows_the_covariance() -> None:
    t = fakes.track(7, 123_000_000_000)
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    cov = R @ np.diag([4.0, 1.0, 0.25]) @ R.T
    t = dataclasses.replace(t, covariance_body_m2=cov)
    msg = scene_update([t], np.eye(3), t.host_time_ns)
    assert msg["deletions"][0]["type"] == 1
    [rx, nb] = msg["entities"]
    assert len(rx["spheres"]) == 3
    sphere = nb["spheres"][0]
    size = sorted(sphere["size"].values())
    assert size == pytest.approx([1.0, 2.0, 4.0])  # 2 sigma axes: 2*sqrt(eig)
    q = sphere["pose"]["orientation"]
    w, x, y, z = q["w"], q["x"], q["y"], q["z"]
    M = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    axes = np.array([sphere["size"][k] for k in "xyz"]) / 2
    rebuilt = M @ np.diag(axes**2) @ M.T
    assert rebuilt == pytest.approx(cov, abs=1e-9)
    assert nb["timestamp"] == {"sec": 123, "nsec": 0}
    json.loads(sc.encode_json(msg))


def test_scene_matches_the_foxglove_sdk_schema() -> None:
    messages = pytest.importorskip("foxglove.messages")
    msg = scene_update([fakes.track(1, 5)], np.eye(3), 5)
    ent = msg["entities"][1]
    sp = ent["spheres"][0]
    fg = messages.SceneUpdate(
        entities=[
            messages.SceneEntity(
                frame_id=ent["frame_id"],
                id=ent["id"],
                frame_locked=ent["frame_locked"],
                spheres=[
                    messages.SpherePrimitive(
                        pose=messages.Pose(
                            position=messages.Vector3(**sp["pose"]["position"]),
                            orientation=messages.Quaternion(**sp["pose"]["orientation"]),
                        ),
                        size=messages.Vector3(**sp["size"]),
                        color=messages.Color(**sp["color"]),
                    )
                ],
                texts=[
                    messages.TextPrimitive(
                        **{k: v for k, v in tx.items() if k not in ("pose", "color")},
                        color=messages.Color(**tx["color"]),
                    )
                    for tx in ent["texts"]
                ],
            )
        ]
    )
    assert len(fg.encode()) > 0


_floats_any = st.floats(allow_nan=True, allow_infinity=True, width=64) | st.sampled_from(
    [0.0, -0.0, 5e-324, 1e308, float("nan"), float("inf"), float("-inf")]
)


def _head(payload: bytes, cid: int, seq: int, t: int, pub: int) -> bytes:
    return sc.MESSAGE_HEAD.pack(0x05, 22 + len(payload), cid, seq, t, pub) + payload


@given(frames)
def test_batched_can_encoder_matches_encode_can(frame: RawCanFrame) -> None:
    assert sc.encode_can_frames([frame, frame]) == [(frame.host_time_ns, sc.encode_can(frame))] * 2
    recs = sc.can_records([frame, frame], 3, 7, 99)
    assert recs == [_head(sc.encode_can(frame), 3, 7 + i, frame.host_time_ns, 99) for i in (0, 1)]


@given(
    st.lists(_floats_any, min_size=33, max_size=33),
    st.integers(1, 6),
    st.sampled_from([None, 0, 3, 8]),
    st.booleans(),
)
def test_batched_record_encoders_match_the_row_encoders(
    vals: list[float], n: int, n_power: int | None, board_seq: bool
) -> None:
    """solution_records / track_records / arrival_records write exactly the MCAP records of
    the per-row reference encoders (the golden replay tests rely on the bytes), and decode to
    the values (non-finite -> None)."""
    rng = np.random.default_rng(n)
    s = fakes.step(3, 1000, rng, packets=n)
    sol = s.solutions
    assert sol is not None
    v = np.array(vals)
    sol = dataclasses.replace(
        sol,
        position_m=np.resize(v[:3], (n, 3)),
        covariance_m2=np.resize(v[3:12], (n, 3, 3)),
        direction=np.resize(v[12:15], (n, 3))[:, ::-1],  # a strided view
        range_m=np.resize(v[15:16], n),
        residual_s=np.resize(v[16:17], n),
    )
    recs = sc.solution_records(s.solved_sets, sol, 4, 10, 77)
    sets = s.solved_sets
    assert recs == [
        _head(sc.encode_solution(a, sol, i), 4, 10 + i, a.host_time_ns, 77)
        for i, a in enumerate(sets)
    ]
    legacy = [json.loads(sc.encode_json(r)) for r in sc.solution_rows(sets, sol)]
    assert [sc.decode_solution(p) for _, p in sc.encode_solutions(sets, sol)] == legacy
    trk = dataclasses.replace(
        s.tracks[0],
        position_body_m=v[17:20],
        covariance_body_m2=v[20:29].reshape(3, 3),
        position_ned_m=tuple(v[29:32].tolist()),  # type: ignore[arg-type]
        covariance_ned_m2=v[20:29].reshape(3, 3).T,  # not C-contiguous
        range_m=float(v[32]),
    )
    fast = dataclasses.replace(trk, position_ned_m=v[29:32], range_std_m=np.float64(v[0]))
    for t in (trk, fast):
        recs = sc.track_records([t, t], 5, 0, 1)
        assert recs == [_head(sc.encode_track(t), 5, i, t.host_time_ns, 1) for i in (0, 1)]
        legacy_t = json.loads(sc.encode_json(sc.track_to_dict(t)))
        assert sc.decode_track(sc.encode_tracks([t])[0][1]) == legacy_t
    powers = None if n_power is None else tuple(vals[:n_power])
    payloads = (None, b"", bytes(range(16)), bytes(range(1, 19)))  # protocol 2's payload
    arrivals = [
        dataclasses.replace(
            a,
            rx_power_dbm=powers,
            fp_power_dbm=a.rx_power_dbm,
            board_seq=a.board_seq if board_seq else None,
            payload=payloads[i % 4],
        )
        for i, a in enumerate(s.arrival_sets)
    ]
    recs = sc.arrival_records(arrivals, 6, 2, [3 + i for i in range(len(arrivals))])
    assert recs == [
        _head(sc.encode_arrival(a), 6, 2 + i, a.host_time_ns, 3 + i) for i, a in enumerate(arrivals)
    ]
    assert [sc.decode_arrival(p) for _, p in sc.encode_arrivals(arrivals)] == [
        json.loads(sc.encode_json(sc.arrival_to_dict(a))) for a in arrivals
    ]


def test_a_bad_row_is_skipped_and_counted_not_the_step(tmp_path: Path) -> None:
    """An arrival set the encoder cannot write (a bug upstream) costs that row only."""
    rng = np.random.default_rng(1)
    s = fakes.step(0, 1000, rng, packets=3)
    bad = dataclasses.replace(s.arrival_sets[1], board_seq=-1)  # not a u32
    step = dataclasses.replace(s, arrival_sets=[s.arrival_sets[0], bad, s.arrival_sets[2]])
    f = open_recording(tmp_path / "x.mcap", {})
    f.write_step(step, 5000)
    f.finish(fsync=False)
    assert f.encode_errors == 1
    assert f.messages == 3 + 2 + 3 + 1
    seqs = [m.sequence for m in McapFile(tmp_path / "x.mcap").messages([sc.TOPIC_ARRIVALS])]
    assert seqs == [0, 1]


def test_the_scene_of_many_tracks_is_the_scene_of_each_track() -> None:
    """The ellipsoids of all tracks are computed at once: the same entities as one by one."""
    rng = np.random.default_rng(4)
    tracks = []
    for i in range(12):
        a = rng.normal(size=(3, 3))
        cov = a @ a.T + 0.01 * np.eye(3)
        tracks.append(
            dataclasses.replace(
                fakes.track(i, 7), position_body_m=rng.normal(size=3) * 5, covariance_body_m2=cov
            )
        )
    tracks.append(
        dataclasses.replace(fakes.track(99, 7), covariance_body_m2=np.full((3, 3), np.nan))
    )
    rx = np.eye(3)
    whole = scene_update(tracks, rx, 7)["entities"]
    single = [e for t in tracks for e in scene_update([t], rx, 7)["entities"][1:]]
    assert whole[1:] == single
    assert len(single) == 12


@given(
    st.lists(
        st.tuples(
            st.lists(st.floats(-3, 3), min_size=9, max_size=9),
            st.lists(st.floats(1e-3, 10.0), min_size=3, max_size=3),
        ),
        min_size=1,
        max_size=6,
    )
)
def test_every_scene_ellipsoid_is_a_proper_rotation_of_its_covariance(
    shapes: list[tuple[list[float], list[float]]],
) -> None:
    """Each neighbour's sphere: the rotation of its quaternion (a proper one, whatever the sign
    LAPACK gives the eigenvectors) times its semi-axes squared rebuilds the covariance."""
    tracks = []
    covs = []
    for i, (entries, axes) in enumerate(shapes):
        q_mat, _ = np.linalg.qr(np.array(entries).reshape(3, 3) + 4 * np.eye(3))
        cov = q_mat @ np.diag(np.square(axes)) @ q_mat.T
        covs.append(cov)
        tracks.append(dataclasses.replace(fakes.track(i, 5), covariance_body_m2=cov))
    entities = scene_update(tracks, np.eye(3), 5)["entities"][1:]
    assert len(entities) == len(tracks)
    for ent, cov in zip(entities, covs, strict=True):
        sphere = ent["spheres"][0]
        q = sphere["pose"]["orientation"]
        w, x, y, z = q["w"], q["x"], q["y"], q["z"]
        assert w * w + x * x + y * y + z * z == pytest.approx(1.0)
        m = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        half = np.array([sphere["size"][k] for k in "xyz"]) / 2
        assert m @ np.diag(half**2) @ m.T == pytest.approx(cov, abs=1e-9 * (1 + np.abs(cov).max()))
