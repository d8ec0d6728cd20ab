"""The error model: each component present with the right statistics; seeded; vectorised."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwb_companion.geometry import thomson_layout_m
from uwb_companion.sim import presets
from uwb_companion.sim.noise import (
    aloha_collided,
    noise_model,
    rx_power_dbm,
    simulate_arrivals_s,
    simulate_receptions,
    simulate_ticks,
)
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S, TICK_M, TICK_S, WRAP_TICKS, wrap_diff_ticks

RX = thomson_layout_m(5, 0.25)


def _emitters(n: int, seed: int = 0) -> np.ndarray:
    g = np.random.default_rng(seed)
    u = g.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    return u * g.uniform(1.0, 10.0, size=(n, 1))


def _true_ticks(e: np.ndarray) -> np.ndarray:
    out: np.ndarray = np.linalg.norm(e[:, None, :] - RX[None], axis=2) / TICK_M
    return out


def test_same_seed_same_arrivals_different_seed_different() -> None:
    e = _emitters(1000)
    m = noise_model("dw1000-measured", nlos_fraction=0.1, miss_probability=0.1)
    a = simulate_arrivals_s(e, RX, m, np.random.default_rng(7))
    b = simulate_arrivals_s(e, RX, m, np.random.default_rng(7))
    c = simulate_arrivals_s(e, RX, m, np.random.default_rng(8))
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(np.nan_to_num(a), np.nan_to_num(c))
    t1, r1 = simulate_ticks(e, RX, m, np.random.default_rng(7))
    t2, r2 = simulate_ticks(e, RX, m, np.random.default_rng(7))
    np.testing.assert_array_equal(t1, t2)
    np.testing.assert_array_equal(r1, r2)


def test_noise_free_toa_is_the_exact_flight_time() -> None:
    e = _emitters(500)
    m = noise_model("none", quantise=False)
    toa = simulate_arrivals_s(e, RX, m, np.random.default_rng(1), toa=True)
    exact = np.linalg.norm(e[:, None, :] - RX[None], axis=2) / SPEED_OF_LIGHT_M_S
    np.testing.assert_allclose(toa, exact, rtol=1e-12, atol=1e-18)


def test_noise_free_tdoa_is_exact_and_quantised_within_a_tick() -> None:
    e = _emitters(2000)
    true_tdoa = (_true_ticks(e) - _true_ticks(e)[:, :1]) * TICK_S
    exact = simulate_arrivals_s(
        e, RX, noise_model("none", quantise=False), np.random.default_rng(1)
    )
    np.testing.assert_allclose(exact - exact[:, :1], true_tdoa, rtol=0, atol=1e-6 * TICK_S)
    q = simulate_arrivals_s(e, RX, noise_model("none"), np.random.default_rng(1))
    err_ticks = (q - q[:, :1] - true_tdoa) / TICK_S
    assert np.max(np.abs(err_ticks)) <= 1.0 + 1e-6
    # whole ticks: every TDoA is an integer number of ticks
    d = (q - q[:, :1]) / TICK_S
    np.testing.assert_allclose(d, np.rint(d), atol=1e-4)


def test_quantisation_error_is_uniform_over_a_tick() -> None:
    e = _emitters(50_000)
    toa = simulate_arrivals_s(e, RX, noise_model("none"), np.random.default_rng(2), toa=True)
    err = toa / TICK_S - _true_ticks(e)
    assert np.max(np.abs(err)) <= 0.5 + 1e-6
    assert np.std(err) == pytest.approx(1 / math.sqrt(12), rel=0.02)


def test_uniform_errors_are_integers_in_plus_minus_a_with_the_paper_sigma() -> None:
    rec = simulate_receptions(
        _emitters(40_000), RX, noise_model("uniform", noise_ticks=4), np.random.default_rng(3)
    )
    err = rec.error_ticks
    assert set(np.unique(err).tolist()) == set(range(-4, 5))
    assert np.std(err) == pytest.approx(math.sqrt(4 * 5 / 3), rel=0.02)
    assert noise_model("uniform", noise_ticks=4).sigma_ticks == pytest.approx(math.sqrt(20 / 3))


def test_gaussian_sigma_and_the_reported_ticks_carry_it() -> None:
    e = _emitters(40_000)
    m = noise_model("gaussian", noise_ticks=5.0)
    toa = simulate_arrivals_s(e, RX, m, np.random.default_rng(4), toa=True)
    err = toa / TICK_S - _true_ticks(e)
    assert np.mean(err) == pytest.approx(0.0, abs=0.05)
    assert np.std(err) == pytest.approx(math.sqrt(25 + 1 / 12), rel=0.02)


def test_per_receiver_offsets_are_added() -> None:
    e = _emitters(20_000)
    off = np.array([0.0, 40.0, -25.0, 100.0, 7.0])
    m = noise_model("gaussian", noise_ticks=5.0)
    toa = simulate_arrivals_s(e, RX, m, np.random.default_rng(5), offsets_ticks=off, toa=True)
    mean_err = np.mean(toa / TICK_S - _true_ticks(e), axis=0)
    np.testing.assert_allclose(mean_err, off, atol=0.15)


def test_nlos_fraction_and_positive_gamma_excess() -> None:
    m = noise_model("none", nlos_fraction=0.2)
    rec = simulate_receptions(_emitters(50_000), RX, m, np.random.default_rng(6))
    assert rec.nlos.mean() == pytest.approx(0.2, abs=0.005)
    ex = rec.error_ticks[rec.nlos]
    assert np.all(ex > 0)
    assert np.all(rec.error_ticks[~rec.nlos] == 0)
    k, th = presets.NLOS_SHAPE, presets.NLOS_SCALE_TICKS
    gross = presets.NLOS_GROSS_FRACTION * presets.NLOS_GROSS_MAX_TICKS / 2
    assert np.mean(ex) == pytest.approx(k * th + gross, rel=0.03)
    assert np.median(ex) == pytest.approx(k * th, rel=0.03)


def test_misses_and_packet_loss() -> None:
    m = noise_model("gaussian", miss_probability=0.1, packet_loss=0.05)
    a = simulate_arrivals_s(_emitters(40_000), RX, m, np.random.default_rng(7))
    rows_lost = np.all(np.isnan(a), axis=1)
    assert rows_lost.mean() == pytest.approx(0.05 + 0.95 * 0.1**5, abs=0.005)
    per_rx = np.isnan(a[~rows_lost]).mean()
    assert per_rx == pytest.approx(0.1, abs=0.005)


def test_measured_preset_core_and_late_tail() -> None:
    m = noise_model("dw1000-measured", noise_ticks=123.0)  # noise_ticks ignored
    assert m.noise_ticks == presets.SIGMA_TICKS
    rec = simulate_receptions(_emitters(100_000), RX, m, np.random.default_rng(8))
    err = rec.error_ticks
    q = presets.TAIL_FRACTION
    mean = q * presets.TAIL_MEAN_TICKS
    assert np.mean(err) == pytest.approx(mean, abs=0.05)
    assert np.std(err) == pytest.approx(m.sigma_ticks, rel=0.02)
    # the tail: far more receptions beyond +4 σ than below -4 σ
    s = presets.SIGMA_TICKS
    assert np.mean(err > 4 * s) > 5 * np.mean(err < -4 * s)


def test_orientation_bias_is_static_per_direction_with_the_asked_rms() -> None:
    m = noise_model("none", quantise=False, orientation_bias_ticks=9.0, bias_seed=3)
    e = _emitters(20_000) * 100  # far: the direction is the same at every receiver
    r1 = simulate_receptions(e, RX, m, np.random.default_rng(1))
    r2 = simulate_receptions(e, RX, m, np.random.default_rng(2))
    np.testing.assert_allclose(r1.error_ticks, r2.error_ticks)
    assert np.sqrt(np.mean(r1.error_ticks**2)) == pytest.approx(9.0, rel=0.05)
    assert abs(np.mean(r1.error_ticks)) < 0.5
    other = simulate_receptions(e, RX, replace(m, bias_seed=4), np.random.default_rng(1))
    assert not np.allclose(other.error_ticks, r1.error_ticks)


def test_simulate_ticks_wraps_and_given_t0_gives_deterministic_quantisation() -> None:
    e = _emitters(100)
    m = noise_model("none")
    t0 = np.full(100, WRAP_TICKS - 20, dtype=np.int64)
    ticks, rec = simulate_ticks(e, RX, m, np.random.default_rng(1), t0_ticks=t0)
    assert rec.all()
    assert np.all((ticks >= 0) & (ticks < WRAP_TICKS))
    assert np.any(ticks < 1000)  # crossed the wrap (flight ≥ 1 m ≈ 213 ticks)
    again, _ = simulate_ticks(e, RX, m, np.random.default_rng(99), t0_ticks=t0)
    np.testing.assert_array_equal(ticks, again)
    expect = (t0[:, None] + np.rint(_true_ticks(e)).astype(np.int64)) % WRAP_TICKS
    np.testing.assert_array_equal(ticks, expect)


def test_aloha_collisions_pairs_and_poisson_statistics() -> None:
    hit = aloha_collided([0, 100_000, 500_000, 500_000, 900_000], 137_400)
    assert hit.tolist() == [True, True, True, True, False]
    g = np.random.default_rng(9)
    rate = 2000.0  # packets/s offered
    t = np.sort(g.uniform(0, 100e9, size=int(rate * 100))).astype(np.int64)
    frac = aloha_collided(t, 137_400).mean()
    assert frac == pytest.approx(1 - math.exp(-2 * rate * 137.4e-6), abs=0.01)


def test_rx_powers_fall_with_distance_and_first_path_is_lower() -> None:
    g = np.random.default_rng(10)
    d = np.array([1.0, 3.0, 10.0, 30.0]).repeat(2000)
    nlos = np.zeros(d.shape, dtype=bool)
    rx, fp = rx_power_dbm(d, nlos, noise_model("dw1000-measured"), g)
    means = rx.reshape(4, -1).mean(axis=1)
    assert np.all(np.diff(means) < -8)
    assert means[0] == pytest.approx(presets.RX_POWER_1M_DBM, abs=0.5)
    assert np.all(fp <= rx)
    assert np.mean(rx - fp) == pytest.approx(presets.FP_DIFF_LOS_DB[0], abs=0.3)
    rx_n, fp_n = rx_power_dbm(d, ~nlos, noise_model("dw1000-measured"), g)
    assert np.mean(rx_n - fp_n) == pytest.approx(presets.FP_DIFF_NLOS_DB[0], abs=0.3)
    assert np.all(rx == np.rint(rx))


def test_bad_model_values_are_rejected() -> None:
    with pytest.raises(ValueError, match="nlos_fraction"):
        noise_model("gaussian", nlos_fraction=1.5)
    with pytest.raises(ValueError, match="noise kind"):
        noise_model("pink")
    with pytest.raises(ValueError, match="offsets_ticks"):
        simulate_arrivals_s(
            _emitters(3), RX, noise_model("none"), np.random.default_rng(), np.zeros(2)
        )


@settings(max_examples=60)
@given(
    seed=st.integers(0, 2**32 - 1),
    count=st.sampled_from([4, 5, 6, 8]),
    radius=st.floats(0.05, 1.0),
    position=st.tuples(*[st.floats(-50.0, 50.0)] * 3),
    t0=st.integers(0, WRAP_TICKS - 1),
)
def test_property_noise_free_ticks_give_the_tdoa_within_a_tick(
    seed: int, count: int, radius: float, position: tuple[float, float, float], t0: int
) -> None:
    rx = thomson_layout_m(count, radius)
    e = np.array([position])
    ticks, received = simulate_ticks(
        e, rx, noise_model("none"), np.random.default_rng(seed), t0_ticks=np.array([t0])
    )
    assert received.all()
    d = np.linalg.norm(e - rx, axis=1) / TICK_M
    for i in range(1, count):
        diff = wrap_diff_ticks(int(ticks[0, i]), int(ticks[0, 0]))
        assert abs(diff - (d[i] - d[0])) <= 1.0 + 1e-6
