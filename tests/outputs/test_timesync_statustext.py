"""TIMESYNC offset estimation and STATUSTEXT limiting (pure)."""

from __future__ import annotations

from uwb_companion.outputs import StatustextLimiter, TimesyncEstimator, dialect, statustext_messages


def test_round_trip_offset_min_rtt() -> None:
    est = TimesyncEstimator()
    offset = -5_000_000_000  # autopilot booted 5 s after our clock's origin... any value
    host = 10_000_000_000
    for rtt in (40_000_000, 4_000_000, 20_000_000):
        _, ts1 = est.request(host)
        # reply stamped at the midpoint plus an asymmetric delay of 1 ms
        tc1 = host + rtt // 2 + offset + 1_000_000
        assert est.on_reply(tc1, ts1, host + rtt)
        host += 100_000_000
    assert est.synced
    assert est.rtt_ns == 4_000_000
    assert est.offset_ns is not None
    assert abs(est.offset_ns - offset) <= 1_000_001
    assert est.to_host_ns(est.to_autopilot_ns(123) or 0) == 123


def test_unmatched_and_slow_replies_ignored() -> None:
    est = TimesyncEstimator(max_rtt_ns=100)
    assert not est.on_reply(5, 777, 1000)
    _, ts1 = est.request(0)
    assert not est.on_reply(5, ts1, 1000)
    c = est.counters()
    assert c["timesync_unmatched"] == 1
    assert c["timesync_slow"] == 1
    assert not est.synced


def test_passive_stamps_lower_bound_and_reboot() -> None:
    est = TimesyncEstimator()
    for lat in (9, 3, 7):
        est.on_stamp(1_000 + 100, 100 + lat)
    assert est.offset_ns == 1_000 - 3
    _, ts1 = est.request(0)
    est.on_reply(50_000_000_000 + 5, ts1, 10)
    _, ts1 = est.request(100)
    est.on_reply(5 + 100, ts1, 110)  # the autopilot rebooted: its clock went back 50 s
    assert est.counters()["timesync_resets"] == 1
    assert est.offset_ns == 0


def test_statustext_limiter() -> None:
    lim = StatustextLimiter(5.0)
    assert lim.allow("a", 0)
    assert not lim.allow("a", 4_000_000_000)
    assert lim.allow("b", 4_000_000_000)
    assert lim.allow("a", 5_000_000_000)
    assert lim.counters() == {"statustext_allowed": 3, "statustext_suppressed": 1}


def test_statustext_chunks() -> None:
    one = statustext_messages("UWB: board lost", severity=4, chunk_id=1)
    assert len(one) == 1
    assert one[0].id == 0
    long = statustext_messages("x" * 120, severity=4, chunk_id=7)
    assert [m.chunk_seq for m in long] == [0, 1, 2]
    assert {m.id for m in long} == {7}
    huge = statustext_messages("é" * 500, severity=4, chunk_id=1)
    assert len(huge) == 4
    assert huge[-1].text.endswith("...")
    mav = dialect.MAVLink(None, 1, 191)
    for m in huge:
        assert dialect.MAVLink(None, 0, 0).parse_buffer(m.pack(mav)) is not None
