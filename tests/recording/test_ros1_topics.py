"""``io/ros1_topics.py``: the schema text, struct layout, encoder and decoder derived from one
field specification. The layout is checked with an independent ros1 decoder (mcap-ros1-support
reading the derived ``ros1msg`` text); the texts of our topics are those of the committed
recordings; decoders raise only ``DecodeError``."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.records import Schema
from mcap_ros1.decoder import DecoderFactory

from uwb_companion.errors import DecodeError
from uwb_companion.io import schemas as sc
from uwb_companion.io.ros1_topics import Ros1Codec, Ros1Field, Ros1Spec
from uwb_companion.io.topics.arrivals import ARRIVALS_CODEC
from uwb_companion.io.topics.can_frames import CAN_CODEC
from uwb_companion.io.topics.mavlink_packets import MAVLINK_CODEC
from uwb_companion.io.topics.solutions import SOLUTIONS_CODEC
from uwb_companion.io.topics.steps import STEPS_CODEC
from uwb_companion.io.topics.tracks import TRACKS_CODEC

_DATA = Path(__file__).parent / "data"
F = Ros1Field

_SPEC = Ros1Spec(
    topic="/test/every_kind",
    schema_name="uwb_companion/EveryKind",
    comment=("every kind of field the codecs derive", ""),
    fields=(
        F(name="ident", type="uint16"),
        F(name="flag", type="bool"),
        F(name="present", type="uint8"),
        F(name="level", type="int32", present_bit=1),
        F(name="gain", type="float32"),
        F(name="ticks", type="uint64", shape=(3,)),
        F(name="m", type="float64", shape=(2, 2)),
        F(name="label", type="string"),
        F(name="counts", type="int16", variable=True),
        F(name="blob", type="uint8", variable=True, present_bit=0, since_format=2),
    ),
)
_CODEC = Ros1Codec(_SPEC)

_f64 = st.floats(allow_nan=True, allow_infinity=True)
_values = st.fixed_dictionaries(
    {
        "ident": st.integers(0, 2**16 - 1),
        "flag": st.booleans(),
        "level": st.none() | st.integers(-(2**31), 2**31 - 1),
        "gain": st.sampled_from([0.0, 1.5, -2.25, math.inf]),  # exact in float32
        "ticks": st.lists(st.integers(0, 2**64 - 1), min_size=3, max_size=3),
        "m": st.lists(_f64, min_size=4, max_size=4),
        "label": st.text(max_size=8),
        "counts": st.lists(st.integers(-(2**15), 2**15 - 1), max_size=5),
        "blob": st.none() | st.binary(max_size=8),
    }
)


def _fin(x: float) -> float | None:
    return x if math.isfinite(x) else None


def test_the_schema_text_is_derived_from_the_fields() -> None:
    assert _CODEC.msg_text == (
        "# every kind of field the codecs derive\n#\n"
        "uint16 ident\nbool flag\nuint8 present\nint32 level\nfloat32 gain\nuint64[3] ticks\n"
        "float64[4] m\nstring label\nint16[] counts\nuint8[] blob\n"
    )


@given(_values)
def test_encode_then_decode_and_an_independent_ros1_decoder_agree(values: dict[str, Any]) -> None:
    data = _CODEC.encode(**values)
    got = _CODEC.decode(data)
    m = values["m"]
    assert got == {
        "ident": values["ident"],
        "flag": values["flag"],
        "level": values["level"],
        "gain": _fin(values["gain"]),
        "ticks": values["ticks"],
        "m": [[_fin(m[0]), _fin(m[1])], [_fin(m[2]), _fin(m[3])]],
        "label": values["label"],
        "counts": values["counts"],
        "blob": None if values["blob"] is None else values["blob"].hex(),
    }
    schema = Schema(id=1, name=_SPEC.schema_name, encoding="ros1msg", data=_CODEC.msg_text.encode())
    decoder = DecoderFactory().decoder_for("ros1", schema)
    assert decoder is not None
    theirs = decoder(data)
    assert theirs.present == (values["blob"] is not None) | (values["level"] is not None) << 1
    assert theirs.level == (values["level"] or 0)
    assert list(theirs.ticks) == values["ticks"]
    assert theirs.label == values["label"]
    assert list(theirs.counts) == values["counts"]
    assert bytes(theirs.blob) == (values["blob"] or b"")
    assert [_fin(x) for x in theirs.m] == [_fin(x) for x in m]


def test_a_record_of_an_older_format_decodes_without_its_newer_field() -> None:
    values = {
        "ident": 1,
        "flag": True,
        "level": None,
        "gain": 0.0,
        "ticks": [1, 2, 3],
        "m": [0.0] * 4,
        "label": "x",
        "counts": [],
        "blob": None,
    }
    data = _CODEC.encode(**values)
    assert _CODEC.decode(data[:-4]) == _CODEC.decode(data)  # no blob field at all
    with pytest.raises(DecodeError, match="/test/every_kind"):
        _CODEC.decode(data[:-5])


_OURS = {
    sc.TOPIC_CAN: CAN_CODEC,
    sc.TOPIC_ARRIVALS: ARRIVALS_CODEC,
    sc.TOPIC_SOLUTIONS: SOLUTIONS_CODEC,
    sc.TOPIC_TRACKS: TRACKS_CODEC,
    sc.TOPIC_MAVLINK_RX: MAVLINK_CODEC,
    sc.TOPIC_MAVLINK_TX: MAVLINK_CODEC,
    sc.TOPIC_STEPS: STEPS_CODEC,
}


@given(st.binary(max_size=300))
def test_every_derived_decoder_raises_only_decode_error(data: bytes) -> None:
    for codec in (*_OURS.values(), _CODEC):
        with contextlib.suppress(DecodeError):
            codec.decode(data)


def test_the_derived_texts_are_those_of_the_committed_recording() -> None:
    with (_DATA / "format2-ros1.mcap").open("rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    seen = 0
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        if schema.encoding != "ros1msg":
            continue
        if channel.topic == sc.TOPIC_ARRIVALS:  # format 3 added the payload field
            continue
        seen += 1
        assert schema.data.decode() == _OURS[channel.topic].msg_text, channel.topic
        assert sc.CHANNELS[channel.topic].schema_data == schema.data
    assert seen >= 4


@pytest.mark.parametrize(
    ("fields", "match"),
    [
        ((F(name="a", type="uint8", variable=True), F(name="b", type="uint8")), "after"),
        ((F(name="a", type="uint8"), F(name="a", type="uint8")), "duplicate"),
        ((F(name="a", type="uint8", present_bit=0),), "present"),
        (
            (F(name="a", type="uint8", since_format=2), F(name="b", type="uint8", variable=True)),
            "last",
        ),
    ],
)
def test_an_inconsistent_specification_is_refused(
    fields: tuple[Ros1Field, ...], match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        Ros1Spec(topic="/t", schema_name="t/T", comment=(), fields=fields)


def test_an_unknown_type_or_a_name_the_generated_code_cannot_take_is_refused() -> None:
    with pytest.raises(ValueError, match="primitive"):
        F(name="a", type="float16")
    for name in ("len", "_head", "class", "a-b"):
        with pytest.raises(ValueError, match="identifier"):
            F(name=name, type="uint8")
