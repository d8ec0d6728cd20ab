from __future__ import annotations

import contextlib
import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from tests.recording import fakes
from uwb_companion.errors import DecodeError
from uwb_companion.io import schemas as sc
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


def test_json_messages_are_strict_json_and_match_their_schema_keys() -> None:
    rng = np.random.default_rng(0)
    s = fakes.step(0, 10, rng)
    rows = sc.solution_rows(s.solved_sets, s.solutions)  # type: ignore[arg-type]
    msgs = {
        sc.TOPIC_SOLUTIONS: rows[0],
        sc.TOPIC_ARRIVALS: sc.arrival_to_dict(s.arrival_sets[0]),
        sc.TOPIC_TRACKS: sc.track_to_dict(s.tracks[0]),
    }
    for topic, msg in msgs.items():
        text = sc.encode_json(msg).decode()
        assert "NaN" not in text
        json.loads(text)
        schema = json.loads(sc.CHANNELS[topic].schema_data)
        assert set(schema["required"]) == set(msg)
    arrival = json.loads(sc.encode_json(msgs[sc.TOPIC_ARRIVALS]))
    assert arrival["rx_power_dbm"][2] is None  # NaN -> null


def test_every_topic_has_a_channel_spec() -> None:
    assert set(sc.CHANNELS) == set(sc.ALL_TOPICS)
    for spec in sc.CHANNELS.values():
        if spec.schema_encoding == "jsonschema":
            json.loads(spec.schema_data)
        else:
            assert spec.schema_encoding == "ros1msg"
            assert b"uint8[] data" in spec.schema_data


def test_scene_ellipsoid_follows_the_covariance() -> None:
    t = fakes.track(7, 123_000_000_000)
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # 90 deg about z
    cov = R @ np.diag([4.0, 1.0, 0.25]) @ R.T
    t = dataclasses.replace(t, covariance_body_m2=cov)
    msg = sc.scene_update([t], np.eye(3), t.host_time_ns)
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
    msg = sc.scene_update([fakes.track(1, 5)], np.eye(3), 5)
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


@given(frames)
def test_batched_can_encoder_matches_encode_can(frame: RawCanFrame) -> None:
    assert sc.encode_can_frames([frame, frame]) == [(frame.host_time_ns, sc.encode_can(frame))] * 2


@given(st.lists(_floats_any, min_size=33, max_size=33), st.integers(1, 6))
def test_batched_json_encoders_match_the_row_encoders(vals: list[float], n: int) -> None:
    """encode_solutions / encode_tracks / encode_arrivals write exactly the bytes of
    encode_json on the dict builders (the golden replay tests rely on the bytes)."""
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
    rows = sc.solution_rows(s.solved_sets, sol)
    assert sc.encode_solutions(s.solved_sets, sol) == [
        (r["host_time_ns"], sc.encode_json(r)) for r in rows
    ]
    trk = dataclasses.replace(
        s.tracks[0],
        position_body_m=v[17:20],
        covariance_body_m2=v[20:29].reshape(3, 3),
        position_ned_m=tuple(v[29:32].tolist()),  # type: ignore[arg-type]
        covariance_ned_m2=v[20:29].reshape(3, 3).T,  # not C-contiguous
        range_m=float(v[32]),
    )
    assert sc.encode_tracks([trk]) == [(trk.host_time_ns, sc.encode_json(sc.track_to_dict(trk)))]
    assert sc.encode_arrivals(s.arrival_sets) == [
        (a.host_time_ns, sc.encode_json(sc.arrival_to_dict(a))) for a in s.arrival_sets
    ]
