"""Our ros1 records (/uwb/can, /uwb/arrivals, /uwb/solutions, /uwb/tracks, /mavlink/*) decode
with an independent reader: the mcap library plus mcap-ros1-support, driven by the ros1msg schema
embedded in the file, with chunk CRCs validated. What it decodes equals our own decoder's dicts."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap_ros1.decoder import DecoderFactory

from tests.recording.simrun import record_sim_run, sim_config
from uwb_companion.io.mcap_source import read_topic

_TOPICS = ("/uwb/can", "/uwb/arrivals", "/uwb/solutions", "/uwb/tracks", "/mavlink/rx")


def _same(ours: Any, theirs: Any) -> bool:
    if isinstance(ours, dict):
        return all(_same(v, getattr(theirs, k)) for k, v in ours.items() if hasattr(theirs, k))
    if isinstance(ours, list | tuple):
        flat = [x for row in ours for x in row] if ours and isinstance(ours[0], list) else ours
        return len(flat) == len(theirs) and all(
            _same(a, b) for a, b in zip(flat, theirs, strict=True)
        )
    if ours is None:  # our decoder gives non-finite floats, and an absent payload, as None
        if isinstance(theirs, bytes | list):
            return len(theirs) == 0
        return isinstance(theirs, float) and not math.isfinite(theirs)
    if isinstance(ours, str) and not isinstance(theirs, str):  # payloads: ours in hex
        return bytes(theirs) == bytes.fromhex(ours)
    if isinstance(ours, float):
        return float(theirs) == ours
    return bool(ours == theirs)


def test_ros1_records_decode_with_mcap_ros1_support(tmp_path: Path) -> None:
    path, _ = record_sim_run(tmp_path, sim_config(neighbours=3, rate_hz=20.0), duration_s=1.5)
    theirs: dict[str, list[Any]] = {t: [] for t in _TOPICS}
    with path.open("rb") as fh:
        reader = make_reader(fh, validate_crcs=True, decoder_factories=[DecoderFactory()])
        for _schema, channel, _message, decoded in reader.iter_decoded_messages(
            topics=_TOPICS, log_time_order=False
        ):
            theirs[channel.topic].append(decoded)
    for topic in _TOPICS:
        ours = [m for _t, m in read_topic(path, topic)]
        assert ours, topic
        assert len(ours) == len(theirs[topic]), topic
        shared = [k for k in ours[0] if hasattr(theirs[topic][0], k)]
        assert len(shared) >= 2, (topic, shared)  # the fields compared below
        for a, b in zip(ours, theirs[topic], strict=True):
            assert _same(a, b), (topic, a, b)
    # protocol 2: the simulated board sends the neighbours' payloads; "no payload" is the
    # present bit, not an empty field
    arrivals = list(
        zip(
            [m for _t, m in read_topic(path, "/uwb/arrivals")], theirs["/uwb/arrivals"], strict=True
        )
    )
    assert any(a["payload"] for a, _b in arrivals)
    assert all((a["payload"] is not None) == bool(b.present & 8) for a, b in arrivals)
