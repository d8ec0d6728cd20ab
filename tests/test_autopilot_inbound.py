"""The pure inbound decoder, and the one-source property: the link live and replay from the
link's recording make the same samples and the same counters."""

from __future__ import annotations

import math
from typing import Literal

from hypothesis import given
from hypothesis import strategies as st

from uwb_companion.autopilot_inbound import (
    AutopilotIdentity,
    Heartbeat,
    InboundDecoder,
    Sample,
    parse,
)
from uwb_companion.config import MavlinkConfig
from uwb_companion.io.mavlink_link import AutopilotLink
from uwb_companion.model import AltitudeSample, AttitudeSample, OwnPositionSample, Track
from uwb_companion.outputs import _dialect as dialect
from uwb_companion.replay import RecordedAutopilot

_MS = 1_000_000
nan = float("nan")


class _Recording:
    """LinkEvents that keeps the samples and what the recorder would store (``/mavlink/rx``)."""

    def __init__(self) -> None:
        self.samples: list[Sample] = []
        self.rx: list[tuple[str, bytes, int]] = []

    def on_attitude(self, s: AttitudeSample) -> None:
        self.samples.append(s)

    def on_local_position(self, s: OwnPositionSample) -> None:
        self.samples.append(s)

    def on_altitude(self, s: AltitudeSample) -> None:
        self.samples.append(s)

    def on_raw(
        self, direction: Literal["rx", "tx"], data: bytes, name: str, host_time_ns: int
    ) -> None:
        if direction == "rx":
            self.rx.append((name, data, host_time_ns))

    def on_link_state(self, alive: bool) -> None:
        del alive


class _NoTracks:
    def tracks(self, now_ns: int) -> list[Track]:
        del now_ns
        return []


def _key(s: Sample) -> tuple[object, ...]:
    # NaN != NaN: compare the text of the fields
    return (type(s).__name__, repr(s))


def _pack(codec: dialect.MAVLink, msg: dialect.MAVLink_message) -> bytes:
    buf = bytes(msg.pack(codec))
    codec.seq = (codec.seq + 1) % 256
    return buf


def test_link_and_replay_make_the_same_samples_and_counters() -> None:
    """A scripted autopilot (HEARTBEATs, TIMESYNC replies, every sample message, bad values,
    a GCS and a foreign system, a corrupted packet): the link's samples live equal the samples
    replay makes from what the link recorded, and the decoder's counters agree."""
    clock = [0]
    events = _Recording()
    link = AutopilotLink(
        MavlinkConfig(url="udpin:127.0.0.1:0"), _NoTracks(), events, clock=lambda: clock[0]
    )
    replayed = RecordedAutopilot(0, 191)
    ap = dialect.MAVLink(None, 1, 1)
    gcs = dialect.MAVLink(None, 255, 190)
    other = dialect.MAVLink(None, 7, 1)
    boot_offset_ns = 5_000 * _MS  # the autopilot booted 5 s before our clock's zero
    ours = dialect.MAVLink(None, 1, 191)

    def at(t_ms: int, codec: dialect.MAVLink, msg: dialect.MAVLink_message) -> None:
        clock[0] = t_ms * _MS
        link._on_data(link._main, _pack(codec, msg))

    def request(t_ms: int) -> None:
        """Our TIMESYNC request at t (live: the tick sends it; replay: /mavlink/tx)."""
        link.timesync.request(t_ms * _MS)
        replayed.sent(_pack(ours, dialect.MAVLink_timesync_message(tc1=0, ts1=t_ms * _MS)))

    q = dialect.MAVLink_attitude_quaternion_message
    att = dialect.MAVLink_attitude_message
    pos = dialect.MAVLink_local_position_ned_message
    alt = dialect.MAVLink_altitude_message
    hb = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3)
    at(1, gcs, hb)  # a GCS claiming to be an autopilot: never the target
    at(2, other, q(10, 1.0, 0.0, 0.0, 0.0, 0, 0, 0))  # before any autopilot: foreign
    at(3, ap, hb)
    for i in range(40):
        t = 10 + 25 * i
        boot_ms = (t * _MS + boot_offset_ns) // _MS
        if i % 10 == 0:
            request(t)
            reply_tc1 = t * _MS + boot_offset_ns + 2 * _MS
            at(t + 4, ap, dialect.MAVLink_timesync_message(tc1=reply_tc1, ts1=t * _MS))
        at(t + 5, ap, q(boot_ms, 0.9, 0.1, 0.0, 0.1 * (i % 3), 0, 0, 0))
        at(t + 6, ap, att(boot_ms, 0.1, 0.2, 0.3, 0, 0, 0))  # quaternion preferred: unused
        at(t + 7, ap, pos(boot_ms, 1.0 * i, 2.0, -3.0, 0.5, 0.0, nan if i == 7 else 0.1))
        amsl = nan if i % 4 == 1 else 100.0 + i
        rel = nan if i % 4 == 3 else 3.0
        at(t + 8, ap, alt((t * _MS + boot_offset_ns) // 1000, 0.0, amsl, 50.0, rel, 0.0, 0.0))
        at(t + 9, other, q(boot_ms, 1.0, 0.0, 0.0, 0.0, 0, 0, 0))
    # after 0.5 s without a quaternion, ATTITUDE is used; then a stale mapped stamp
    at(2_000, ap, att((2_000 * _MS + boot_offset_ns) // _MS, 0.1, 0.2, 0.3, 0, 0, 0))
    at(2_100, ap, att((1_000 * _MS + boot_offset_ns) // _MS, 0.1, 0.2, 0.3, 0, 0, 0))
    at(2_200, ap, alt(0, 0.0, nan, nan, nan, 0.0, 0.0))  # nothing known: invalid
    clock[0] = 2_300 * _MS
    link._on_data(link._main, b"\xfd\x09\x00\x00\x00\x01\x01\x1e\x00\x00" + b"\x00" * 11)

    samples: list[Sample] = []
    for name, data, t_ns in events.rx:
        samples.extend(replayed.received(name, data, t_ns))
    assert [_key(s) for s in samples] == [_key(s) for s in events.samples]
    kinds = {type(s) for s in samples}
    assert kinds == {AttitudeSample, OwnPositionSample, AltitudeSample}
    live = link.counters()
    rep = replayed.counters()
    shared = (
        "rx_attitude_samples",
        "rx_position_samples",
        "rx_altitude_samples",
        "rx_invalid_values",
        "rx_stamp_implausible",
        "rx_foreign",
        "rx_messages",
    )
    assert {k: live.get(k, 0) for k in shared} == {k: rep.get(k, 0) for k in shared}
    assert rep["rx_invalid_values"] == 2  # the NaN velocity, the empty ALTITUDE
    assert rep["rx_stamp_implausible"] == 1
    assert link.timesync.synced
    assert replayed.decoder.timesync.synced
    # the stamps are the autopilot's time mapped to ours (the replies' offset is exact here):
    # each quaternion was stamped 5 ms before it was received
    atts = [s for s in samples if isinstance(s, AttitudeSample)]
    assert [a.host_time_ns for a in atts[:40]] == [(10 + 25 * i) * _MS for i in range(40)]
    assert [a.host_time_ns for a in atts[40:]] == [2_000 * _MS, 2_100 * _MS]  # stale: receipt


def test_the_link_and_replay_carry_the_autopilots_landed_state() -> None:
    """Live, the link hands HEARTBEAT and EXTENDED_SYS_STATE to the decoder, so the attitude
    samples (beacon's LANDED bit, the tracker's landed walk) carry the landed state; replay of
    the same bytes gives the same. Fails while the link did not decode the landed state."""
    clock = [0]
    events = _Recording()
    link = AutopilotLink(
        MavlinkConfig(url="udpin:127.0.0.1:0"), _NoTracks(), events, clock=lambda: clock[0]
    )
    assert dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE in {s.msg_id for s in link._streams}
    replayed = RecordedAutopilot(0, 191)
    ap = dialect.MAVLink(None, 1, 1)
    q = dialect.MAVLink_attitude_quaternion_message
    armed = dialect.MAV_MODE_FLAG_SAFETY_ARMED

    def at(t_ms: int, msg: dialect.MAVLink_message) -> None:
        clock[0] = t_ms * _MS
        link._on_data(link._main, _pack(ap, msg))

    at(1, dialect.MAVLink_heartbeat_message(2, 3, armed, 0, dialect.MAV_STATE_ACTIVE, 3))
    at(2, q(2, 1.0, 0.0, 0.0, 0.0, 0, 0, 0))
    at(3, dialect.MAVLink_extended_sys_state_message(0, dialect.MAV_LANDED_STATE_ON_GROUND))
    at(4, q(4, 1.0, 0.0, 0.0, 0.0, 0, 0, 0))
    assert [s.landed for s in events.samples if isinstance(s, AttitudeSample)] == [False, True]
    samples: list[Sample] = []
    for name, data, t_ns in events.rx:
        samples.extend(replayed.received(name, data, t_ns))
    assert [_key(s) for s in samples] == [_key(s) for s in events.samples]


def test_altitude_keeps_the_three_references() -> None:
    d = InboundDecoder()
    alt = dialect.MAVLink_altitude_message
    [a] = d.feed(alt(0, 0.0, nan, 12.5, 2.0, 0.0, 0.0), 7)
    assert isinstance(a, AltitudeSample)
    assert a.host_time_ns == 7  # no time_usec: the receive time
    assert (a.altitude_m, a.local_m, a.relative_m) == (12.5, 12.5, 2.0)
    assert math.isnan(a.amsl_m)
    assert math.isnan(a.reference_m("amsl"))  # the pipeline counts it, not a local fallback
    [b] = d.feed(alt(0, 0.0, 101.0, float("inf"), nan, 0.0, 0.0), 8)
    assert isinstance(b, AltitudeSample)
    assert (b.altitude_m, b.amsl_m) == (101.0, 101.0)
    assert math.isnan(b.local_m)
    assert math.isnan(b.relative_m)
    assert d.feed(alt(0, 0.0, nan, nan, float("-inf"), 0.0, 0.0), 9) == []
    assert d.counters() == {"rx_altitude_samples": 2, "rx_invalid_values": 1}


def test_attitude_is_used_only_without_a_recent_quaternion() -> None:
    d = InboundDecoder()
    q = dialect.MAVLink_attitude_quaternion_message(1, 2.0, 0.0, 0.0, 0.0, 0, 0, 0)
    att = dialect.MAVLink_attitude_message(1, 0.0, 0.0, 0.0, 0, 0, 0)
    [s] = d.feed(q, 0)
    assert isinstance(s, AttitudeSample)
    assert s.q_body_to_ned == (1.0, 0.0, 0.0, 0.0)  # normalised
    assert d.feed(att, 499_999_999) == []
    assert len(d.feed(att, 500_000_000)) == 1


def _ids(ident: AutopilotIdentity) -> tuple[int | None, int | None, int]:
    return ident.system, ident.component, ident.our_system_id


def _target(r: RecordedAutopilot) -> tuple[int, int] | None:
    return r.target


def test_identity_never_learns_a_gcs_and_a_configured_sysid_waits_for_its_own() -> None:
    ident = AutopilotIdentity(0)
    assert ident.our_system_id == 1
    assert ident.heartbeat(255, 1) is Heartbeat.GCS
    assert _ids(ident) == (None, None, 1)
    assert ident.heartbeat(4, 1) is Heartbeat.LEARNED
    assert _ids(ident) == (4, 1, 4)
    assert ident.heartbeat(4, 1) is Heartbeat.SEEN
    assert not ident.is_target(4, 2)
    fixed = AutopilotIdentity(9)
    assert fixed.heartbeat(4, 1) is Heartbeat.SEEN
    assert fixed.component is None
    assert fixed.heartbeat(9, 2) is Heartbeat.LEARNED
    assert fixed.is_target(9, 2)


def test_a_record_the_link_rejected_is_not_parsed_again() -> None:
    ap = dialect.MAVLink(None, 1, 1)
    r = RecordedAutopilot()
    hb = _pack(ap, dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 3, 3))
    q = _pack(ap, dialect.MAVLink_attitude_quaternion_message(1, 1.0, 0.0, 0.0, 0.0, 0, 0, 0))
    assert r.received("BAD_DATA", hb, 1) == []
    assert _target(r) is None
    assert r.received("HEARTBEAT", hb, 2) == []
    assert _target(r) == (1, 1)
    assert len(r.received("ATTITUDE_QUATERNION", q, 3)) == 1
    assert r.counters()["rx_bad_data"] == 1


@given(st.binary(max_size=300))
def test_parse_never_raises(data: bytes) -> None:
    codec = dialect.MAVLink(None, 0, 0)
    codec.robust_parsing = True
    for _ in range(2):  # the codec's state after any input is a state it can go on from
        msgs = parse(codec, data)
        assert msgs is None or all(isinstance(m, dialect.MAVLink_message) for m in msgs)


_f = st.floats(width=32, allow_nan=True, allow_infinity=True)
_ms = st.integers(0, 2**32 - 1)
_sample_messages = st.one_of(
    st.builds(dialect.MAVLink_attitude_quaternion_message, _ms, _f, _f, _f, _f, _f, _f, _f),
    st.builds(dialect.MAVLink_attitude_message, _ms, _f, _f, _f, _f, _f, _f),
    st.builds(dialect.MAVLink_local_position_ned_message, _ms, _f, _f, _f, _f, _f, _f),
    st.builds(dialect.MAVLink_altitude_message, st.integers(0, 2**64 - 1), _f, _f, _f, _f, _f, _f),
)


@given(st.lists(_sample_messages, max_size=20), st.integers(0, 2**62))
def test_any_sample_message_gives_finite_samples_or_a_count(
    msgs: list[dialect.MAVLink_message], t0: int
) -> None:
    d = InboundDecoder()
    n = 0
    for i, m in enumerate(msgs):
        for s in d.feed(m, t0 + i * 1_000_000):
            n += 1
            if isinstance(s, AttitudeSample):
                assert all(math.isfinite(v) for v in s.q_body_to_ned)
            elif isinstance(s, OwnPositionSample):
                assert all(math.isfinite(v) for v in (*s.position_ned_m, *s.velocity_ned_m_s))
            else:
                assert any(math.isfinite(v) for v in (s.amsl_m, s.local_m, s.relative_m))
    c = d.counters()
    kinds = ("rx_attitude_samples", "rx_position_samples", "rx_altitude_samples")
    assert sum(c.get(k, 0) for k in kinds) == n


def _landed_after(d: InboundDecoder, msg: dialect.MAVLink_message, t_ns: int) -> bool | None:
    """Feed ``msg`` at ``t_ns``, then a quaternion 1 ms later: the landed state it carries."""
    assert d.feed(msg, t_ns) == []
    q = dialect.MAVLink_attitude_quaternion_message(0, 1.0, 0.0, 0.0, 0.0, 0, 0, 0)
    [a] = d.feed(q, t_ns + _MS)
    assert isinstance(a, AttitudeSample)
    return a.landed


def test_landed_state_from_extended_sys_state_else_heartbeat() -> None:
    """EXTENDED_SYS_STATE's landed_state wins while fresh; HEARTBEAT (disarmed, or STANDBY as
    ArduCopter sends on the ground even armed) is the fallback; both go stale after 3 s."""
    d = InboundDecoder(landed_state=True)
    hb = dialect.MAVLink_heartbeat_message
    ess = dialect.MAVLink_extended_sys_state_message
    armed = dialect.MAV_MODE_FLAG_SAFETY_ARMED | dialect.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    q = dialect.MAVLink_attitude_quaternion_message(0, 1.0, 0.0, 0.0, 0.0, 0, 0, 0)
    [a] = d.feed(q, 0)
    assert isinstance(a, AttitudeSample)
    assert a.landed is None  # nothing known yet
    assert _landed_after(d, hb(2, 3, armed, 0, dialect.MAV_STATE_ACTIVE, 3), 10 * _MS) is False
    assert _landed_after(d, hb(2, 3, armed, 0, dialect.MAV_STATE_STANDBY, 3), 20 * _MS) is True
    assert _landed_after(d, hb(2, 3, 0, 0, dialect.MAV_STATE_ACTIVE, 3), 30 * _MS) is True
    assert _landed_after(d, hb(2, 3, armed, 0, dialect.MAV_STATE_ACTIVE, 3), 40 * _MS) is False
    on_ground = ess(0, dialect.MAV_LANDED_STATE_ON_GROUND)
    assert _landed_after(d, on_ground, 50 * _MS) is True  # over the armed, active HEARTBEAT
    undefined = ess(0, dialect.MAV_LANDED_STATE_UNDEFINED)
    assert _landed_after(d, undefined, 60 * _MS) is True  # no information: kept
    for state in (
        dialect.MAV_LANDED_STATE_TAKEOFF,
        dialect.MAV_LANDED_STATE_IN_AIR,
        dialect.MAV_LANDED_STATE_LANDING,
    ):
        assert _landed_after(d, ess(0, state), 70 * _MS) is False
    # the HEARTBEAT stale (> 3 s), the EXTENDED_SYS_STATE refreshed: still used
    assert _landed_after(d, on_ground, 3_100 * _MS) is True
    # both stale: unknown
    [a] = d.feed(q, 7_000 * _MS)
    assert isinstance(a, AttitudeSample)
    assert a.landed is None
    # a GCS-type HEARTBEAT (MAV_AUTOPILOT_INVALID) says nothing
    gcs = hb(6, dialect.MAV_AUTOPILOT_INVALID, 0, 0, dialect.MAV_STATE_STANDBY, 3)
    assert _landed_after(d, gcs, 7_100 * _MS) is None
    assert d.counters()["rx_landed_states"] == 4 + 2 + 3 + 1


def test_landed_state_is_off_by_default() -> None:
    """Without ``landed_state`` the decoder ignores HEARTBEAT and EXTENDED_SYS_STATE: the link
    does not hand them to it, so replay (which feeds every target message) must not use them
    either, or it would see a landed state the live daemon did not."""
    d = InboundDecoder()
    hb = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, dialect.MAV_STATE_STANDBY, 3)
    ess = dialect.MAVLink_extended_sys_state_message(0, dialect.MAV_LANDED_STATE_ON_GROUND)
    assert _landed_after(d, hb, 0) is None
    assert _landed_after(d, ess, 10 * _MS) is None
    assert "rx_landed_states" not in d.counters()
