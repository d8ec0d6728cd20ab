"""The conservative distance (``range_lower_m``), the payload sources, and our own state from
the first position sample on (issue 13, items 4-6)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from uwb_companion.config import TrackerConfig
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    NeighbourState,
    NeighbourStateFlag,
    OwnPositionSample,
    RangeSource,
    Solutions,
    Track,
)
from uwb_companion.tracker import Tracker
from uwb_companion.tracker import kernels as kn

from .synth import concat, solutions

_SIGMA_RHO = 1.85  # the solver's per-packet inverse-range std at dw1000-measured noise, 5 rx


def _with_rho(sol: Solutions, true_range_m: float, rng: np.random.Generator) -> Solutions:
    n = len(sol)
    return dataclasses.replace(
        sol,
        inverse_range_per_m=1.0 / true_range_m + rng.normal(0.0, _SIGMA_RHO, size=n),
        inverse_range_std_per_m=np.full(n, _SIGMA_RHO),
    )


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def test_far_static_neighbours_are_bounded_by_the_packets_curvature() -> None:
    """No parallax, no payload: after 2 s of packets without curvature a neighbour at 3-10 m
    is bounded well above 0.6 m, and never above its range."""
    rng = np.random.default_rng(7)
    for r in (3.0, 6.0, 10.0):
        trk = Tracker(TrackerConfig())
        p = np.array([[r * 0.8, r * 0.6, 0.0]])
        lows = []
        tr = None
        for k in range(21):
            sol = _with_rho(solutions(p, rng, angle_std_rad=0.1), r, rng)
            (tr,) = trk.update([3], [k * 100_000_000], sol)
            lows.append(tr.range_lower_m)
        assert tr is not None
        assert 0.6 < lows[-1] < r
        assert all(lo <= r for lo in lows)
        assert tr.range_sources & RangeSource.CURVATURE
        assert not tr.range_valid
        assert trk.counters()["fused_curvature"] == 21


def test_without_curvature_the_bound_is_the_priors_minimum() -> None:
    rng = np.random.default_rng(8)
    trk = Tracker(TrackerConfig())
    out = [
        trk.update([3], [k * 100_000_000], solutions(np.array([[6.0, 0, 0]]), rng))
        for k in range(21)
    ]
    (tr,) = out[-1]
    assert tr.range_lower_m == 0.5  # range_prior_min_m: nothing measured the range
    assert tr.range_sources == 0


def test_near_neighbour_curvature_bound_stays_below_the_truth() -> None:
    """Many flights at 1 m: the bound exceeds the truth in about 1 % of the outputs at most."""
    rng = np.random.default_rng(9)
    over = total = 0
    for _ in range(40):
        trk = Tracker(TrackerConfig())
        for k in range(30):
            sol = _with_rho(
                solutions(np.array([[0.0, 1.0, 0.0]]), rng, angle_std_rad=0.1), 1.0, rng
            )
            (tr,) = trk.update([3], [k * 100_000_000], sol)
            over += tr.range_lower_m > 1.0
            total += 1
    assert over / total <= 0.02


def _rho_flights(
    start_m: np.ndarray, vel_m_s: np.ndarray, sigma_rho: float, flights: int, seed: int
) -> tuple[int, int, list[float]]:
    """Seeded 3 s flights of packets with Gaussian inverse-range noise ``sigma_rho`` (no
    parallax, no payload): (outputs above the truth, outputs, the bounds at the end)."""
    rng = np.random.default_rng(seed)
    over = total = 0
    last: list[float] = []
    for _ in range(flights):
        trk = Tracker(TrackerConfig())
        tr = None
        for k in range(31):
            p = start_m + vel_m_s * (k * 0.1)
            r = float(np.linalg.norm(p))
            sol = dataclasses.replace(
                solutions(p[None, :], rng, angle_std_rad=0.02),
                inverse_range_per_m=np.array([1.0 / r + rng.normal(0.0, sigma_rho)]),
                inverse_range_std_per_m=np.array([sigma_rho]),
            )
            trk.update([3], [k * 100_000_000], sol)
            (tr,) = trk.tracks(k * 100_000_000)
            over += tr.range_lower_m > r
            total += 1
        assert tr is not None
        last.append(tr.range_lower_m)
    return over, total, last


def test_packets_that_say_farther_than_the_prior_do_not_send_its_far_end() -> None:
    """A neighbour at 30 m whose inverse ranges average just below zero (σ_ρ 0.5 /m at 2-tick
    noise, and a bias of −0.06 /m: the solver has up to that in some directions, measured):
    the bound stays far below the truth (it used to jump to range_prior_max_m, 50 m, once the
    filter's upper quantile of ρ fell below 1/50 m)."""
    rng = np.random.default_rng(21)
    for _ in range(5):
        trk = Tracker(TrackerConfig())
        for k in range(31):
            sol = dataclasses.replace(
                solutions(np.array([[18.0, 24.0, 0.0]]), rng, angle_std_rad=0.02),
                inverse_range_per_m=np.array([1.0 / 30.0 - 0.06 + rng.normal(0.0, 0.5)]),
                inverse_range_std_per_m=np.array([0.5]),
            )
            trk.update([3], [k * 100_000_000], sol)
            (tr,) = trk.tracks(k * 100_000_000)
            assert tr.range_lower_m < 10.0


def test_a_closing_neighbour_without_payload_stays_bounded_below_its_range() -> None:
    """A neighbour closing from 6 m to 1.5 m at 1.5 m/s, curvature only (σ_ρ 0.5 /m): the
    inverse-range filter's estimate lags, and its random walk's rate, taken at that (far)
    estimate, used to let it lock on a far range (≈ 10 % of outputs above the truth)."""
    over, total, _ = _rho_flights(
        np.array([6.0, 0.0, 0.0]), np.array([-1.5, 0.0, 0.0]), 0.5, 40, 22
    )
    assert over / total <= 0.015


def _hub_state(vel: tuple[float, float, float], alt: float, age_ms: int = 20) -> NeighbourState:
    return NeighbourState(
        flags=int(NeighbourStateFlag.ALTITUDE_VALID | NeighbourStateFlag.VELOCITY_VALID),
        altitude_m=alt,
        velocity_ned_m_s=vel,
        heading_rad=0.0,
        age_ms=age_ms,
    )


def test_a_moving_neighbours_reported_velocity_makes_its_range_observable() -> None:
    """We hover; the neighbour crosses at 2 m/s and reports its velocity: the bearing rate
    gives the range (VELOCITY), its bound is honest and useful."""
    rng = np.random.default_rng(11)
    trk = Tracker(TrackerConfig())
    v = np.array([0.0, 2.0, 0.0])
    p = np.zeros(3)
    tr = None
    for k in range(31):
        t = k * 0.1
        p = np.array([6.0, -3.0, 0.0]) + v * t
        sol = solutions(p[None, :], rng, angle_std_rad=0.01)
        (tr,) = trk.update([5], [int(t * 1e9)], sol, [_hub_state((0.0, 2.0, 0.0), 0.0)])
    r = float(np.linalg.norm(p))
    assert tr is not None
    assert abs(tr.range_m - r) < 0.15 * r
    assert 0.6 * r < tr.range_lower_m < r
    assert tr.range_sources & RangeSource.VELOCITY
    assert trk.counters()["fused_payload_velocity"] == 31


def test_payload_altitude_gives_the_range_and_a_contradicting_payload_is_gated() -> None:
    rng = np.random.default_rng(12)
    cfg = TrackerConfig(payload_altitude_std_m=0.2)
    good, wrong = Tracker(cfg), Tracker(cfg)
    p = np.array([[5.0, 0.0, -3.0]])  # 3 m above us (NED down = -3)

    for trk in (good, wrong):
        for k in range(31):
            trk.push_altitude(AltitudeSample(host_time_ns=k * 100_000_000, altitude_m=10.0))
    g = b = None
    for k in range(31):
        t = k * 100_000_000
        (g,) = good.update(
            [4], [t], solutions(p, rng, angle_std_rad=0.03), [_hub_state((0, 0, 0), 13.0)]
        )
        (b,) = wrong.update(
            [4], [t], solutions(p, rng, angle_std_rad=0.03), [_hub_state((0, 0, 0), 60.0)]
        )
    r = float(np.linalg.norm(p))
    assert g is not None
    assert b is not None
    assert g.range_valid
    assert abs(g.range_m - r) < 0.1 * r
    assert g.range_sources & RangeSource.ALTITUDE
    assert g.range_lower_m < r
    assert wrong.counters()["gated_payload_altitude"] >= 25
    assert not b.range_sources & RangeSource.ALTITUDE
    # stale and invalid payloads are not used
    stale = Tracker(cfg)
    stale.update([4], [0], solutions(p, rng), [_hub_state((0, 0, 0), 13.0, age_ms=2000)])
    assert stale.counters()["stale_payload"] == 1
    assert stale.counters()["fused_payload_altitude"] == 0


def _started_in_flight(jump_at_s: float | None) -> tuple[Tracker, list[Track], np.ndarray]:
    """20 static neighbours at 2-9 m, packets from t = 0, our LOCAL_POSITION_NED (z = -10 m,
    hovering) only from t = 0.5 s on, optionally jumping by 6 m (an EKF reset) later."""
    rng = np.random.default_rng(13)
    trk = Tracker(TrackerConfig())
    dirs = rng.normal(size=(20, 3))
    dirs[:, 2] *= 0.3
    dirs /= np.linalg.norm(dirs, axis=1)[:, None]
    truth = dirs * rng.uniform(2.0, 9.0, size=(20, 1))
    ids = list(range(100, 120))
    out: list[Track] = []
    for k in range(41):  # 4 s at 10 Hz
        t = k * 100_000_000
        if t >= 500_000_000:
            z = -10.0 + (6.0 if jump_at_s is not None and t >= jump_at_s * 1e9 else 0.0)
            trk.push_position(
                OwnPositionSample(
                    host_time_ns=t, position_ned_m=(0.0, 0.0, z), velocity_ned_m_s=(0.0, 0.0, 0.0)
                )
            )
        sol = concat([solutions(truth[i : i + 1], rng, angle_std_rad=0.05) for i in range(20)])
        trk.update(ids, [t + i for i in range(20)], sol)
        out = trk.tracks(t + 20)
    return trk, out, truth


def test_started_in_flight_no_position_is_not_the_origin() -> None:
    """Issue 13, item 5: the first LOCAL_POSITION_NED (z = -10 m) arriving after packets is
    not a 10 m jump of ours (false parallax): every neighbour stays, in its direction, none
    with a valid range beyond 1.5x its truth."""
    trk, out, truth = _started_in_flight(None)
    assert len(out) == 20
    for tr, p in zip(out, truth, strict=True):
        assert _angle_deg(tr.position_ned_m, p) < 3.0
        assert not (tr.range_valid and tr.range_m > 1.5 * np.linalg.norm(p))
    assert trk.counters()["own_position_resets"] == 0


def test_a_reset_of_the_local_frame_is_detected_and_not_parallax() -> None:
    trk, out, truth = _started_in_flight(2.0)
    assert trk.counters()["own_position_resets"] == 1
    assert len(out) == 20
    for tr, p in zip(out, truth, strict=True):
        assert _angle_deg(tr.position_ned_m, p) < 3.0
        assert not (tr.range_valid and tr.range_m > 1.5 * np.linalg.norm(p))


def _ground_flight(
    own_landed: bool | None, neighbour_landed: bool, seconds: float, seed: int
) -> tuple[Tracker, list[float]]:
    """A static neighbour at 1.8 m at our altitude, curvature only (σ_ρ 1.85 /m, dw1000), 10 Hz,
    its payload saying LANDED or not (no altitude or velocity in it), our attitude saying
    ``own_landed``: the bounds at every packet."""
    rng = np.random.default_rng(seed)
    trk = Tracker(TrackerConfig())
    p = np.array([[1.08, 1.44, 0.0]])
    flags = int(NeighbourStateFlag.LANDED) if neighbour_landed else 0
    st = NeighbourState(
        flags=flags, altitude_m=0.0, velocity_ned_m_s=(0, 0, 0), heading_rad=0.0, age_ms=20
    )
    lows = []
    for k in range(int(seconds * 10) + 1):
        t = k * 100_000_000
        trk.push_attitude(
            AttitudeSample(host_time_ns=t, q_body_to_ned=(1.0, 0.0, 0.0, 0.0), landed=own_landed)
        )
        sol = _with_rho(solutions(p, rng, angle_std_rad=0.1), 1.8, rng)
        trk.update([3], [t], sol, [st])
        (tr,) = trk.tracks(t)
        lows.append(tr.range_lower_m)
    return trk, lows


def test_on_the_ground_with_a_landed_neighbour_the_curvature_bound_accumulates() -> None:
    """Both landed: the inverse-range walk at landed_range_rate_std_m_s, so 30 s of packets
    bound a neighbour at 1.8 m above ArduPilot's 0.6 m pre-arm line (in flight the walk keeps
    the bound near 0.6 m at dw1000 noise), never above the truth; only both drones' landed
    states slow it (ours alone, or the neighbour's alone, give the flight bound exactly)."""
    flying = [_ground_flight(None, False, 30.0, s)[1] for s in range(100, 120)]
    ground = []
    for s in range(100, 120):
        trk, lows = _ground_flight(True, True, 30.0, s)
        ground.append(lows)
        assert trk.counters()["landed_packets"] == len(lows)
    assert float(np.median([f[-1] for f in flying])) < 0.8
    assert float(np.median([g[-1] for g in ground])) > 1.0
    assert min(g[-1] for g in ground) > 0.8
    over = sum(lo > 1.8 for g in ground for lo in g)
    assert over <= 0.015 * sum(len(g) for g in ground)
    for own, theirs in ((True, False), (False, True), (None, True)):
        trk, lows = _ground_flight(own, theirs, 5.0, 3)
        assert lows == _ground_flight(None, False, 5.0, 3)[1]
        assert trk.counters()["landed_packets"] == 0


def test_an_altitude_range_in_the_offsets_tail_is_not_over_reported_nor_valid() -> None:
    """A neighbour 10 m away, 1.4 m below us (elevation −8°), whose barometer reads 1.4 m low
    against ours (2.8σ of payload_altitude_std_m): the altitude says 2.8 m below, so ≈ 20 m.
    The mixture's narrow components had the truth's component at weight < 1e-3 and sent ≈ 10.7
    m; the altitude-only bound (Fieller, the offset's prior std) stays below the truth, and the
    range (≈ 1.9× the truth) is not called valid."""
    rng = np.random.default_rng(31)
    trk = Tracker(TrackerConfig())
    p = np.array([[9.9, 0.0, 1.4]])
    r = float(np.linalg.norm(p))
    tr = None
    for k in range(61):
        t = k * 100_000_000
        trk.push_altitude(AltitudeSample(host_time_ns=t, altitude_m=100.0))
        st = _hub_state((0.0, 0.0, 0.0), 100.0 - 1.4 - 1.4)
        sol = dataclasses.replace(
            solutions(p, rng, angle_std_rad=0.03),
            inverse_range_per_m=np.array([1.0 / r + rng.normal(0.0, 0.5)]),
            inverse_range_std_per_m=np.array([0.5]),
        )
        trk.update([4], [t], sol, [st])
        (tr,) = trk.tracks(t)
        assert tr.range_lower_m < r
        if k >= 10:
            assert not (tr.range_valid and tr.range_m > 1.5 * r)
    assert tr is not None
    assert tr.range_sources & RangeSource.ALTITUDE
    assert tr.range_m > 1.5 * r  # the altitude does say ≈ 2× (the offset is unobservable)


def test_a_neighbours_landed_report_holds_through_missing_payloads_for_a_second() -> None:
    """Packets without a (usable) payload within 1 s of a LANDED one are still landed; a
    payload with flags but without LANDED ends it at once; nothing is landed without our own
    landed state."""
    rng = np.random.default_rng(5)
    p = np.array([[2.0, 0.0, 0.0]])
    landed = NeighbourState(
        flags=int(NeighbourStateFlag.LANDED),
        altitude_m=0.0,
        velocity_ned_m_s=(0, 0, 0),
        heading_rad=0.0,
        age_ms=20,
    )
    flying = dataclasses.replace(landed, flags=int(NeighbourStateFlag.ALTITUDE_VALID))
    empty = dataclasses.replace(landed, flags=0)
    plan = [landed] * 5 + [None, empty] * 3 + [None] * 8 + [landed, flying, None, None]
    # the last LANDED at 0.4 s: landed up to 1.4 s (index 14), then not
    expect = [True] * 15 + [False] * 4 + [True, False, False, False]
    for own in (True, None):
        trk = Tracker(TrackerConfig())
        got = []
        for k, st in enumerate(plan):
            t = k * 100_000_000
            trk.push_attitude(
                AttitudeSample(host_time_ns=t, q_body_to_ned=(1.0, 0, 0, 0), landed=own)
            )
            before = trk.counters()["landed_packets"]
            sol = _with_rho(solutions(p, rng, angle_std_rad=0.05), 2.0, rng)
            trk.update([3], [t], sol, [st])
            got.append(trk.counters()["landed_packets"] > before)
        assert got == (expect if own else [False] * len(plan))


def test_noisy_zero_velocity_reports_are_not_parallax() -> None:
    """A static neighbour at 2 m reporting its (zero) velocity with 0.1 m/s of noise, we static:
    the integrated noise is no baseline, so VELOCITY never claims the range (it did: the
    mixture's outward-drifting bound was then sent, above the truth)."""
    rng = np.random.default_rng(17)
    p = np.array([[1.2, 1.6, 0.0]])
    r = 2.0
    over = total = 0
    for _ in range(6):
        trk = Tracker(TrackerConfig())
        for k in range(201):
            t = k * 100_000_000
            v = rng.normal(0.0, 0.1, 3)
            st = NeighbourState(
                flags=int(NeighbourStateFlag.VELOCITY_VALID),
                altitude_m=0.0,
                velocity_ned_m_s=(float(v[0]), float(v[1]), float(v[2])),
                heading_rad=0.0,
                age_ms=20,
            )
            sol = dataclasses.replace(
                solutions(p, rng, angle_std_rad=0.02),
                inverse_range_per_m=np.array([1.0 / r + rng.normal(0.0, 0.5)]),
                inverse_range_std_per_m=np.array([0.5]),
            )
            trk.update([3], [t], sol, [st])
            (tr,) = trk.tracks(t)
            assert not tr.range_sources & RangeSource.VELOCITY
            over += tr.range_lower_m > r
            total += 1
    assert over <= 0.015 * total


def test_rows_whose_std_tracks_their_error_do_not_bias_the_curvature_bound() -> None:
    """The solver's inverse ranges at dw1000 noise come in two populations: rows its LM ends
    inside (smaller σ_w, ρ̂ too high) and rows at the w = 0 bound (larger σ_w, ρ̂ too low).
    Here, deterministically, 23 of 40 rows +1.36 /m at σ_w 2.16 and 17 at −1.84 /m at 2.76:
    their mean is the truth. Weighted each by its own σ_w the filter sat +0.36 /m above it
    (so its bound low); each at the larger of its σ_w² and the packets' typical one, +0.21."""
    rng = np.random.default_rng(11)
    r = 9.0
    trk = Tracker(TrackerConfig())
    p = np.array([[r * 0.8, r * 0.6, 0.0]])
    pattern = [(k * 23) % 40 < 23 for k in range(40)]
    errs = []
    for k in range(400):
        err, sw = (1.36, 2.16) if pattern[k % 40] else (-1.84, 2.76)
        sol = dataclasses.replace(
            solutions(p, rng, angle_std_rad=0.05),
            inverse_range_per_m=np.array([1.0 / r + err]),
            inverse_range_std_per_m=np.array([sw]),
        )
        trk.update([3], [k * 100_000_000], sol)
        if k >= 200:
            errs.append(float(trk._OS[trk._slot[3], kn.O_RHO]) - 1.0 / r)
    assert float(np.mean(errs)) < 0.28
    (tr,) = trk.tracks(400 * 100_000_000)
    assert 0.6 < tr.range_lower_m < r


def test_a_valid_row_with_a_loose_range_is_fused_as_its_inverse_range_not_a_position() -> None:
    """A row at 1.5 m whose inverse range came out 2.4σ high is 'valid' at σ_r/r 0.24 with
    its range at 0.67 ± 0.16 m, 5σ from the truth in range: fused as a position it pulled the
    track to 0.7 m and its bound below ArduPilot's 0.6 m. Taken as its direction and inverse
    range (Gaussian in ρ), the track stays near its range."""
    rng = np.random.default_rng(12)
    r, sw = 1.54, 0.36
    trk = Tracker(TrackerConfig())
    u = np.array([0.8, 0.6, 0.0])
    for k in range(40):
        sol = dataclasses.replace(
            solutions(u[None, :] * r, rng, angle_std_rad=0.02),
            inverse_range_per_m=np.array([1.0 / r + rng.normal(0.0, sw)]),
            inverse_range_std_per_m=np.array([sw]),
        )
        trk.update([3], [k * 100_000_000], sol)
    bad_rho = 1.0 / r + 2.4 * sw
    bad_r = 1.0 / bad_rho
    sol = solutions(u[None, :] * bad_r, rng, angle_std_rad=0.02, range_std_m=sw / bad_rho**2)
    sol = dataclasses.replace(
        sol,
        position_m=u[None, :] * bad_r,
        range_m=np.array([bad_r]),
        range_valid=np.array([True]),
        inverse_range_per_m=np.array([bad_rho]),
        inverse_range_std_per_m=np.array([sw]),
    )
    (tr,) = trk.update([3], [40 * 100_000_000], sol)
    assert tr.range_m > 1.2
    assert tr.range_lower_m > 0.6
    assert trk.counters()["fused_position"] == 0


def _collision_course(flights: int, seed: int) -> tuple[int, int]:
    """Seeded flights of a neighbour flying straight at us (we hover, our LOCAL_POSITION_NED
    says so) from 8 m at 2 m/s to 1.2 m, reporting its velocity (0.1 m/s of noise); packets at
    10 Hz with Gaussian inverse-range noise 0.36 /m (2 ticks at 1.5 m). Outputs half-way between
    packets too. Returns (outputs above the truth, outputs)."""
    rng = np.random.default_rng(seed)
    u = np.array([0.6, -0.8, 0.0])
    over = total = 0
    for _ in range(flights):
        trk = Tracker(TrackerConfig())
        for k in range(35):
            t_ns = k * 100_000_000
            trk.push_position(
                OwnPositionSample(
                    host_time_ns=t_ns, position_ned_m=(0.0, 0.0, 0.0), velocity_ned_m_s=(0, 0, 0)
                )
            )
            r = 8.0 - 2.0 * k * 0.1
            v = -2.0 * u + rng.normal(0.0, 0.1, 3)
            sol = dataclasses.replace(
                solutions((u * r)[None, :], rng, angle_std_rad=0.02),
                inverse_range_per_m=np.array([1.0 / r + rng.normal(0.0, 0.36)]),
                inverse_range_std_per_m=np.array([0.36]),
            )
            trk.update([3], [t_ns], sol, [_hub_state((float(v[0]), float(v[1]), 0.0), 0.0)])
            for h_ns, r_h in ((0, r), (50_000_000, r - 0.1)):
                (tr,) = trk.tracks(t_ns + h_ns)
                over += tr.range_lower_m > r_h
                total += 1
    return over, total


def test_a_neighbour_on_a_collision_course_reporting_its_velocity_stays_bounded() -> None:
    """Its reported velocity less ours, along the bearing, is the range rate: the curvature
    filter drifts with it. Without it the filter lagged the closing neighbour (its walk's rate
    at its own lagging ρ̂), and the bound went above the truth in the last metres: 33 of 2,800
    outputs here before (1.2 %; 3.2 % in bench_distance's approach-payload row at 2 ticks,
    which also stops at 1 m), 4 with the drift."""
    over, total = _collision_course(40, 31)
    assert over <= 0.005 * total


def test_a_neighbour_that_sets_off_has_its_velocity_reports_accepted_again() -> None:
    """Static 2 s at 8 m, then straight at us at 2 m/s at once, reporting its velocity: the
    bearing does not change, and the motion model (0.3 m/s² of acceleration noise) cannot
    follow the start, so the track's narrow velocity gated every later report, true as they
    were (20 of 20 in the last second). After ``reinit_after_gated`` gated reports in a row
    the velocity is the report's, and the later reports are fused."""
    rng = np.random.default_rng(41)
    trk = Tracker(TrackerConfig())
    u = np.array([0.8, 0.6, 0.0])
    gated_late = fused_late = 0
    for k in range(40):
        t = k * 0.1
        v = -2.0 * u if t >= 2.0 else np.zeros(3)
        p = u * (8.0 - 2.0 * max(t - 2.0, 0.0))
        sol = solutions(p[None, :], rng, angle_std_rad=0.01)
        before = trk.counters()
        trk.update([5], [int(t * 1e9)], sol, [_hub_state((float(v[0]), float(v[1]), 0.0), 0.0)])
        after = trk.counters()
        if t >= 3.0:
            gated_late += after["gated_payload_velocity"] - before["gated_payload_velocity"]
            fused_late += after["fused_payload_velocity"] - before["fused_payload_velocity"]
    assert trk.counters()["reinitialised_velocity"] >= 1
    assert fused_late >= 8
    assert gated_late <= 2


def test_a_static_neighbour_reporting_a_sideways_velocity_keeps_its_direction() -> None:
    """A static neighbour reporting 5 m/s across the line of sight (a broken or lying payload):
    the reports are gated, and the velocity re-initialisation after gated reports takes only
    their component along the line of sight, so the direction the bearings give stays."""
    rng = np.random.default_rng(43)
    trk = Tracker(TrackerConfig())
    p = np.array([[4.8, 3.6, 0.0]])
    worst = 0.0
    for k in range(60):
        t_ns = k * 100_000_000
        sol = solutions(p, rng, angle_std_rad=0.01)
        (tr,) = trk.update([5], [t_ns], sol, [_hub_state((-3.0, 4.0, 0.0), 0.0)])
        if k >= 10:
            worst = max(worst, _angle_deg(tr.direction_body, p[0]))
    assert trk.counters()["reinitialised_velocity"] >= 1
    assert worst < 3.0


def test_an_altitude_fix_at_a_low_elevation_does_not_report_the_drifted_mixture() -> None:
    """A static neighbour 6 m away, 0.2 m below us (elevation 1.9°), its barometer 0.5 m off
    (1σ of payload_altitude_std_m: the altitude says 0.7 m below, ≈ 21 m), bearings of 0.08 rad
    per packet (dw1000-like). The altitude's `σ_alt / (r sin el)`, taken at the mixture's
    range drifted outwards under bearings, said "measured", and the track reported that
    mixture's range: 2.95× the truth (median over 1-2.5 s, 5 flights). The elevation is not
    known to within itself, so the range reported is the range-evidence weights' (1.5×); the
    bound sent is the same either way."""
    down_m, off_m = 0.2, 0.5
    p = np.array([[6.0, 0.0, down_m]])
    r = float(np.linalg.norm(p))
    ratios: list[float] = []
    for seed in range(5):
        rng = np.random.default_rng(40 + seed)
        trk = Tracker(TrackerConfig())
        st = dataclasses.replace(
            _hub_state((0.0, 0.0, 0.0), 100.0 - down_m - off_m),
            flags=int(NeighbourStateFlag.ALTITUDE_VALID),
        )
        for k in range(26):
            t = k * 100_000_000
            trk.push_altitude(AltitudeSample(host_time_ns=t, altitude_m=100.0))
            sol = dataclasses.replace(
                solutions(p, rng, angle_std_rad=0.08),
                inverse_range_per_m=np.array([1.0 / r + rng.normal(0.0, _SIGMA_RHO)]),
                inverse_range_std_per_m=np.array([_SIGMA_RHO]),
            )
            trk.update([4], [t], sol, [st])
            (tr,) = trk.tracks(t)
            assert tr.range_lower_m < r
            if k >= 10:
                ratios.append(tr.range_m / r)
    assert float(np.median(ratios)) < 2.0


def _curvature_only(
    r_of_k: list[float], flights: int, seed: int, sw: float, after_k: int = 0
) -> list[tuple[float, float]]:
    """Seeded flights of a neighbour without payloads at ``r_of_k[k]`` (packet k at 10 Hz;
    a constant bearing, Gaussian inverse-range noise ``sw`` /m): the curvature alone. Returns
    (sent bound, truth) at every packet from ``after_k`` on and half-way to the next (the truth
    there linear between the packets')."""
    rng = np.random.default_rng(seed)
    u = np.array([0.6, -0.8, 0.0])
    out: list[tuple[float, float]] = []
    for _ in range(flights):
        trk = Tracker(TrackerConfig())
        for k, r in enumerate(r_of_k):
            t_ns = k * 100_000_000
            sol = dataclasses.replace(
                solutions((u * r)[None, :], rng, angle_std_rad=0.02),
                inverse_range_per_m=np.array([1.0 / r + rng.normal(0.0, sw)]),
                inverse_range_std_per_m=np.array([sw]),
            )
            trk.update([3], [t_ns], sol)
            if k < after_k:
                continue
            r_next = r_of_k[min(k + 1, len(r_of_k) - 1)]
            for h_ns, r_h in ((0, r), (50_000_000, 0.5 * (r + r_next))):
                (tr,) = trk.tracks(t_ns + h_ns)
                out.append((tr.range_lower_m, r_h))
    return out


def test_a_neighbour_on_a_collision_course_without_payloads_stays_bounded() -> None:
    """Static 1 s at 8 m, then straight at us at 2 m/s (twice ``range_rate_std_m_s``), stopping
    at 1 m; no payloads, 0.45 /m of inverse-range noise (bench_distance's approach rows at 2
    ticks). The filter's walk at its own lagging ρ̂ (at least 0.5 /m) let the bound run above
    the truth in the last metre and at the stop: 95 of 4,800 outputs here (2.0 %; 3.2 % in
    bench_distance's approach-no-payload row). Its rate at ``max(ρ̂, 0.8 /m) − σ``: 35."""
    course = [min(8.0, max(8.0 - 2.0 * (k * 0.1 - 1.0), 1.0)) for k in range(60)]
    out = _curvature_only(course, 40, 31, 0.45)
    over = sum(b > r for b, r in out)
    assert over <= 0.01 * len(out)


def test_a_static_neighbour_near_us_is_not_blocked_by_its_own_excursions() -> None:
    """Static at 1.54 m, no payloads, 0.36 /m of noise (2 ticks): after 2 s its bound below
    ArduPilot's 0.6 m in 62 of 3,200 outputs with the walk's rate at ρ̂ (a noise excursion
    towards near ranges widened its own bound: rate ∝ ρ̂²), 9 at ``max(ρ̂, 0.8 /m) − σ``."""
    out = _curvature_only([1.54] * 60, 40, 31, 0.36, after_k=20)
    blocked = sum(b < 0.6 for b, _ in out)
    assert blocked <= 0.01 * len(out)
    assert sum(b > r for b, r in out) <= 0.005 * len(out)
