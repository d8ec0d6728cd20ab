"""Hypothesis properties of ``solve``: recovery, invariances, bad rows."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import Float64Array
from uwb_companion.solver import solve
from uwb_companion.solver.bounds import angle_error_rad
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S, TICK_S

SIGMA_TINY_S = 1e-3 * TICK_S

unit = st.tuples(
    st.floats(-1, 1, allow_nan=False), st.floats(-1, 1, allow_nan=False), st.floats(-1, 1)
).filter(lambda v: 0.2 < math.hypot(*v) <= 1.0)


def _arrivals(x: Float64Array, rec: Float64Array, t0_s: float) -> Float64Array:
    d = np.linalg.norm(x[None, :] - rec, axis=1)
    out: Float64Array = (t0_s + d / SPEED_OF_LIGHT_M_S)[None, :]
    return out


@settings(max_examples=150)
@given(
    v=unit,
    r=st.floats(0.5, 10.0),
    s=st.sampled_from([5, 6, 8]),
    radius=st.floats(0.15, 0.4),
    t0=st.floats(0.0, 10.0),
)
def test_noise_free_recovery(
    v: tuple[float, float, float], r: float, s: int, radius: float, t0: float
) -> None:
    u = np.array(v) / np.linalg.norm(v)
    rec = thomson_layout_m(s, radius)
    sol = solve(_arrivals(u * r, rec, t0), rec, sigma_s=SIGMA_TINY_S)
    assert sol.ok[0]
    assert angle_error_rad(sol.direction, u[None])[0] < 1e-4
    # float rounding of the input is the only error left: far below the reported std
    assert abs(sol.range_m[0] - r) < 0.2 * sol.range_std_m[0] + 1e-6
    assert sol.receivers_used[0] == s


@settings(max_examples=100)
@given(v=unit, r=st.floats(1.0, 10.0), radius=st.floats(0.15, 0.4))
def test_noise_free_four_receivers_truth_is_a_reported_root(
    v: tuple[float, float, float], r: float, radius: float
) -> None:
    """With 4 receivers the truth is the pick, or the covariance is widened to cover it."""
    u = np.array(v) / np.linalg.norm(v)
    rec = thomson_layout_m(4, radius)
    sol = solve(_arrivals(u * r, rec, 0.0), rec, sigma_s=SIGMA_TINY_S)
    assert sol.ok[0]
    err = angle_error_rad(sol.direction, u[None])[0]
    assert err < 1e-4 or err < 3.0 * sol.angle_std_rad[0]


@settings(max_examples=100)
@given(
    v=unit,
    r=st.floats(0.5, 10.0),
    s=st.sampled_from([4, 5, 6, 8]),
    offset=st.floats(-100.0, 100.0),
    seed=st.integers(0, 2**32 - 1),
)
def test_common_time_offset_is_absorbed(
    v: tuple[float, float, float], r: float, s: int, offset: float, seed: int
) -> None:
    u = np.array(v) / np.linalg.norm(v)
    rec = thomson_layout_m(s, 0.25)
    sigma = 2.0 * TICK_S
    rng = np.random.default_rng(seed)
    t = _arrivals(u * r, rec, 1.0) + rng.normal(size=(1, s)) * sigma
    a = solve(t, rec, sigma_s=sigma)
    b = solve(t + offset, rec, sigma_s=sigma)
    assert a.ok[0]
    assert b.ok[0]
    assume(abs(offset) > 0)
    # the offset costs float precision only; the solution moves by a sliver of its own std
    assert angle_error_rad(a.direction, b.direction)[0] <= 0.2 * a.angle_std_rad[0] + 1e-9


@settings(max_examples=100)
@given(
    v=unit,
    r=st.floats(0.5, 10.0),
    s=st.sampled_from([4, 5, 6, 8]),
    perm_seed=st.integers(0, 2**32 - 1),
)
def test_receiver_order_does_not_matter(
    v: tuple[float, float, float], r: float, s: int, perm_seed: int
) -> None:
    u = np.array(v) / np.linalg.norm(v)
    rec = thomson_layout_m(s, 0.25)
    rng = np.random.default_rng(perm_seed)
    sigma = 2.0 * TICK_S
    t = _arrivals(u * r, rec, 0.5) + rng.normal(size=(1, s)) * sigma
    perm = rng.permutation(s)
    a = solve(t, rec, sigma_s=sigma)
    b = solve(t[:, perm], rec[perm], sigma_s=sigma)
    assert a.ok[0]
    assert b.ok[0]
    assert angle_error_rad(a.direction, b.direction)[0] <= 0.2 * a.angle_std_rad[0] + 1e-9
    assert abs(a.range_m[0] - b.range_m[0]) <= 0.2 * a.range_std_m[0] + 1e-9
    assert a.receivers_used[0] == b.receivers_used[0]


@settings(max_examples=60)
@given(
    v=unit,
    r=st.floats(1.0, 8.0),
    shift=st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-0.1, 0.1)),
)
def test_translation_equivariance(
    v: tuple[float, float, float], r: float, shift: tuple[float, float, float]
) -> None:
    """Moving the array and the emitter together moves the estimated position with them."""
    u = np.array(v) / np.linalg.norm(v)
    rec = thomson_layout_m(6, 0.25)
    dt = np.array(shift)
    x = u * r
    a = solve(_arrivals(x, rec, 0.0), rec, sigma_s=SIGMA_TINY_S)
    b = solve(_arrivals(x + dt, rec + dt, 0.0), rec + dt, sigma_s=SIGMA_TINY_S)
    assert a.ok[0]
    assert b.ok[0]
    np.testing.assert_allclose(b.position_m[0], a.position_m[0] + dt, atol=1e-3 * r * r)


@given(
    n_missing=st.integers(0, 8),
    s=st.sampled_from([4, 5, 6, 8]),
    junk=st.sampled_from([np.nan, np.inf, -np.inf]),
)
def test_rows_with_fewer_than_four_receivers_are_not_ok(
    n_missing: int, s: int, junk: float
) -> None:
    rec = thomson_layout_m(s, 0.25)
    good = _arrivals(np.array([3.0, 1.0, -0.5]), rec, 0.0)
    bad = good.copy()
    bad[0, : min(n_missing, s)] = junk
    sol = solve(np.vstack([good, bad, good]), rec, sigma_s=TICK_S)
    assert sol.ok[0]
    assert sol.ok[2]
    expect_ok = s - min(n_missing, s) >= 4
    assert bool(sol.ok[1]) == expect_ok
    if not expect_ok:
        assert np.all(np.isnan(sol.direction[1]))
        assert not sol.range_valid[1]
    assert sol.receivers_used[1] == s - min(n_missing, s)


@settings(max_examples=40)
@given(
    s=st.sampled_from([4, 5, 6, 8]),
    seed=st.integers(0, 2**32 - 1),
    scale_s=st.sampled_from([1e-12, 1e-9, 1e-6, 1e-3, 1.0]),
    sigma_ticks=st.floats(0.01, 1000.0),
    nan_fraction=st.floats(0.0, 0.5),
)
def test_garbage_rows_never_raise_or_warn(
    s: int, seed: int, scale_s: float, sigma_ticks: float, nan_fraction: float
) -> None:
    """Arrival sets inconsistent with any emitter: no exception, no warning, finite output."""
    rng = np.random.default_rng(seed)
    rec = thomson_layout_m(s, 0.25)
    t = rng.normal(size=(8, s)) * scale_s
    t[rng.random((8, s)) < nan_fraction] = np.nan
    sol = solve(t, rec, sigma_s=sigma_ticks * TICK_S, max_range_m=30.0)
    heard = np.isfinite(t).sum(axis=1) >= 4
    assert np.array_equal(sol.ok, heard)
    assert np.all(np.isfinite(sol.direction[sol.ok]))
    assert np.all(np.isfinite(sol.covariance_m2[sol.ok]))
    assert np.all(sol.range_m[sol.ok] <= 30.0)
