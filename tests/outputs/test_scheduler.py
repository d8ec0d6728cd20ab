"""Output scheduler: rates, scan grouping, budget, nearest first, staleness, keepalive."""

from __future__ import annotations

import dataclasses
import tracemalloc
from collections.abc import Callable

from hypothesis import given
from hypothesis import strategies as st

from tests.ardupilot_proximity import ProximityMav
from tests.outputs.helpers import make_track
from uwb_companion.config import MavlinkConfig, ObstacleDistanceConfig, UwbNeighbourConfig
from uwb_companion.model import Track
from uwb_companion.outputs import (
    OUTPUTS,
    OutputKind,
    OutputScheduler,
    ScheduledMessage,
    dialect,
    enabled_rates_hz,
)

MS = 1_000_000


def cfg(**kw: object) -> MavlinkConfig:
    return dataclasses.replace(MavlinkConfig(), **kw)  # type: ignore[arg-type]


def run(
    sched: OutputScheduler,
    tracks_at: Callable[[int], list[Track]],
    t_end_ns: int,
    step_ns: int = MS,
) -> list[tuple[int, ScheduledMessage]]:
    out: list[tuple[int, ScheduledMessage]] = []
    t = 0
    while t <= t_end_ns:
        due = sched.poll(
            t, tracks_at(t), time_boot_ms=t // MS, time_usec=t // 1000, autopilot_time=True
        )
        out.extend((t, item) for item in due)
        t += step_ns
    return out


def no_tracks(_t: int) -> list[Track]:
    return []


def fields(item: ScheduledMessage) -> dict[str, object]:
    d: dict[str, object] = item.message.to_dict()
    return d


def test_rates_and_scan_grouping() -> None:
    sched = OutputScheduler(cfg(), start_ns=0)
    tracks = [make_track(i, (2.0 + i, 0.5 * i, 0.0)) for i in range(3)]
    out = run(
        sched,
        lambda t: [dataclasses.replace(x, host_time_ns=t, last_update_ns=t) for x in tracks],
        1000 * MS,
    )
    three_d = [(t, i) for t, i in out if i.kind is OutputKind.OBSTACLE_DISTANCE_3D]
    cycles: dict[int, list[int]] = {}
    for t, i in three_d:
        cycles.setdefault(t, []).append(int(fields(i)["time_boot_ms"]))  # type: ignore[call-overload]
    assert len(cycles) == 21  # 20 Hz over [0, 1 s]
    stamps = [v[0] for v in cycles.values()]
    assert all(len(v) == 3 and len(set(v)) == 1 for v in cycles.values())
    assert len(set(stamps)) == len(stamps)
    neigh = [i for _, i in out if i.kind is OutputKind.UWB_NEIGHBOUR]
    assert len(neigh) == 3 * 11  # 10 Hz
    assert not [i for _, i in out if i.kind is OutputKind.OBSTACLE_DISTANCE]  # disabled default
    # ArduPilot takes every message, one scan per cycle, and stays healthy.
    ap = ProximityMav()
    verdicts = [ap.handle_obstacle_distance_3d(fields(i), now_ms=t // MS) for t, i in three_d]
    # The nearest comes first in each cycle, so later ones in the same sector are "farther".
    assert verdicts.count("used") == 21
    assert set(verdicts) == {"used", "farther_in_face"}
    # every cycle commits the previous scan, but the first (time_boot_ms 0 at 0 ms) finds the
    # stamp ArduPilot starts with (0) and starts none
    assert ap.scans == 20
    assert ap.status(1000) == "Good"
    assert len(ap.obstacles(1000)) == 1  # all three ahead: one face keeps the closest


def test_same_time_boot_ms_is_bumped() -> None:
    sched = OutputScheduler(cfg(), start_ns=0)
    a = sched.poll(0, [], time_boot_ms=5, time_usec=0, autopilot_time=False)
    b = sched.poll(50 * MS, [], time_boot_ms=5, time_usec=0, autopilot_time=False)
    ta = fields(a[0])["time_boot_ms"]
    tb = fields(b[0])["time_boot_ms"]
    assert ta != tb


def test_keepalive_without_neighbours() -> None:
    sched = OutputScheduler(cfg(), start_ns=0)
    out = run(sched, no_tracks, 2000 * MS)
    ap = ProximityMav()
    for t, i in out:
        assert i.kind is OutputKind.OBSTACLE_DISTANCE_3D
        assert i.emitter_id is None
        ap.handle_obstacle_distance_3d(fields(i), now_ms=1000 + t // MS)  # 0 means "never"
        assert ap.status(1000 + t // MS + 49) == "Good"
    assert sched.counters()["keepalive_obstacle_distance_3d"] == len(out) == 41


def test_a_track_predicted_to_now_is_stale_when_its_last_packet_is() -> None:
    # The tracker stamps host_time_ns with the query time; freshness is the last packet's age.
    sched = OutputScheduler(cfg(), start_ns=0)
    coasting = make_track(1, (2.0, 0.0, 0.0), host_time_ns=600 * MS, last_update_ns=0)
    out = sched.poll(600 * MS, [coasting], time_boot_ms=600, time_usec=0, autopilot_time=True)
    assert all(i.emitter_id is None for i in out)
    assert sched.counters()["dropped_stale"] == 1


def test_stale_tracks_not_sent() -> None:
    sched = OutputScheduler(cfg(), start_ns=0)
    old = make_track(1, (2.0, 0.0, 0.0), host_time_ns=0)
    out = sched.poll(600 * MS, [old], time_boot_ms=600, time_usec=0, autopilot_time=True)
    assert all(i.emitter_id is None for i in out)  # keepalive only
    assert sched.counters()["dropped_stale"] == 1


def test_budget_nearest_first_and_counted() -> None:
    budget = 2000.0  # bytes/s: about two 3D messages per 50 ms cycle
    sched = OutputScheduler(
        cfg(link_budget_bytes_s=budget, uwb_neighbour=UwbNeighbourConfig(enabled=False)),
        start_ns=0,
    )
    tracks = [make_track(i, (1.0 + i, 0.0, 0.0)) for i in range(50)]
    total = 0
    firsts = []
    t = 0
    for _ in range(200):
        live = [dataclasses.replace(x, host_time_ns=t, last_update_ns=t) for x in reversed(tracks)]
        out = sched.poll(t, live, time_boot_ms=t // MS, time_usec=0, autopilot_time=True)
        if out:
            firsts.append(out[0].emitter_id)
            assert [i.emitter_id for i in out] == sorted(i.emitter_id for i in out)  # type: ignore[type-var]
            total += sum(i.size_max for i in out)
        t += 50 * MS
    assert set(firsts) == {0}  # the nearest always goes
    seconds = 200 * 0.05
    assert total <= budget * seconds + budget * 0.25 + 200 * 42  # budget + burst + forced firsts
    c = sched.counters()
    assert c["dropped_budget_obstacle_distance_3d"] > 0
    assert c["sent_obstacle_distance_3d"] + c["dropped_budget_obstacle_distance_3d"] == 200 * 50


def test_separate_route_for_uwb_neighbour() -> None:
    sched = OutputScheduler(
        cfg(uwb_neighbour=UwbNeighbourConfig(url="udpout:127.0.0.1:14560")), start_ns=0
    )
    out = sched.poll(
        0,
        [make_track(1, (2.0, 0.0, 0.0))],
        time_boot_ms=0,
        time_usec=0,
        autopilot_time=True,
        main_link_up=False,
    )
    assert [i.route for i in out] == ["neighbour"]
    assert sched.counters()["skipped_link_down"] == 1


def test_obstacle_distance_output() -> None:
    sched = OutputScheduler(cfg(obstacle_distance=ObstacleDistanceConfig(enabled=True)), start_ns=0)
    out = sched.poll(
        0, [make_track(1, (2.0, 0.0, 0.0))], time_boot_ms=0, time_usec=9, autopilot_time=True
    )
    od = [i for i in out if i.kind is OutputKind.OBSTACLE_DISTANCE]
    assert len(od) == 1
    assert isinstance(od[0].message, dialect.MAVLink_obstacle_distance_message)


def test_memory_bounded_with_500_neighbours() -> None:
    sched = OutputScheduler(cfg(), start_ns=0)
    tracks = [make_track(i, (1.0 + i * 0.05, 0.3, 0.0)) for i in range(500)]
    t = 0

    def cycles(n: int) -> None:
        nonlocal t
        for _ in range(n):
            live = [dataclasses.replace(x, host_time_ns=t, last_update_ns=t) for x in tracks]
            sched.poll(t, live, time_boot_ms=t // MS, time_usec=0, autopilot_time=True)
            t += 50 * MS

    cycles(20)
    tracemalloc.start()
    cycles(5)
    first = tracemalloc.get_traced_memory()[0]
    cycles(40)
    current = tracemalloc.get_traced_memory()[0]
    tracemalloc.stop()
    assert current - first < 100_000  # nothing accumulates with time
    c = sched.counters()
    assert c["dropped_budget_obstacle_distance_3d"] > 0


@given(
    positions=st.lists(
        st.tuples(st.floats(-80, 80), st.floats(-80, 80), st.floats(-30, 30)),
        max_size=40,
    ),
    stds=st.floats(0.0, 5.0),
    budget=st.floats(500.0, 100_000.0),
    steps=st.lists(st.integers(1, 120), min_size=1, max_size=30),
)
def test_every_planned_obstacle_is_used_by_ardupilot(
    positions: list[tuple[float, float, float]], stds: float, budget: float, steps: list[int]
) -> None:
    sched = OutputScheduler(cfg(link_budget_bytes_s=budget), start_ns=0)
    tracks = [
        make_track(i, p, range_std_m=stds)
        for i, p in enumerate(positions)
        if sum(v * v for v in p) > 1e-6
    ]
    ap = ProximityMav()
    t_ms = 1000
    last_stamp = None
    for step in steps:
        t_ms += step
        t = t_ms * MS
        live = [dataclasses.replace(x, host_time_ns=t, last_update_ns=t) for x in tracks]
        out = sched.poll(t, live, time_boot_ms=t_ms, time_usec=t_ms * 1000, autopilot_time=True)
        od3 = [i for i in out if i.kind is OutputKind.OBSTACLE_DISTANCE_3D]
        if not od3:
            continue
        stamps = {int(i.message.time_boot_ms) for i in od3}
        assert len(stamps) == 1
        assert stamps != {last_stamp}
        last_stamp = stamps.pop()
        for i in od3:
            verdict = ap.handle_obstacle_distance_3d(i.message.to_dict(), now_ms=t_ms)
            assert verdict in ("used", "farther_in_face", "zero_vector")
            assert (verdict == "zero_vector") == (i.emitter_id is None)
        assert ap.status(t_ms) == "Good"


def test_the_outputs_table_matches_the_config() -> None:
    # every [mavlink.<section>] with a rate is an output of the table, and the other way round
    cfg = MavlinkConfig()
    sections = {
        f.name
        for f in dataclasses.fields(cfg)
        if dataclasses.is_dataclass(v := getattr(cfg, f.name)) and hasattr(v, "rate_hz")
    }
    assert {o.section for o in OUTPUTS} == sections
    assert [o.kind for o in OUTPUTS] == list(OutputKind)  # priority order: safety first
    assert enabled_rates_hz(cfg) == {
        OutputKind.OBSTACLE_DISTANCE_3D: 20.0,
        OutputKind.UWB_NEIGHBOUR: 10.0,
    }
    for o in OUTPUTS:
        assert o.message_type.unpacker.size > 0
        assert (o.build_all is None) == (o.shape != "map")
        assert (o.keepalive is None) == (o.shape != "scan")
    separate = MavlinkConfig(uwb_neighbour=UwbNeighbourConfig(url="udpout:127.0.0.1:1"))
    assert [o.route(separate) for o in OUTPUTS] == ["main", "main", "neighbour"]
    assert [o.route(cfg) for o in OUTPUTS] == ["main", "main", "main"]


def test_a_scheduled_message_is_an_identity_and_message_builds_afresh() -> None:
    # eq=False: two plans of the same fields are different items (hashable, by identity);
    # .message builds a new message at each access, so a change made to one is not kept.
    sched = OutputScheduler(cfg(), start_ns=0)
    a = sched.poll(0, [], time_boot_ms=5, time_usec=0, autopilot_time=False)[0]
    twin = dataclasses.replace(a)
    assert twin.fields == a.fields
    assert twin != a
    assert len({a, twin, a}) == 2
    msg = a.message
    assert msg is not a.message
    msg.time_boot_ms += 1
    assert a.message.time_boot_ms == msg.time_boot_ms - 1
