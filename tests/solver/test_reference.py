"""The independent reference solver (range scan + Levenberg-Marquardt): exact recovery in every
geometry, honest covariances, bad rows as values."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import Float64Array, Solutions
from uwb_companion.solver.reference import candidates_m, solve_scan_lm
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

C = SPEED_OF_LIGHT_M_S

CUBE_M: Float64Array = np.array(
    [[i, j, k] for i in (-0.2, 0.2) for j in (-0.2, 0.2) for k in (-0.2, 0.2)]
)
"""8 receivers on the corners of a 0.4 m cube, centred on the body origin."""
PENTAGON_M: Float64Array = np.array(
    [[0.2 * math.cos(a), 0.2 * math.sin(a), 0.0] for a in np.arange(5) * 2 * math.pi / 5]
    + [[0.0, 0.0, -0.15]]
)
"""A 0.4 m pentagon plus one receiver above it (5 coplanar ones alone would leave a mirror)."""
ROOM_M: Float64Array = np.array(
    [[i, j, k] for i in (0.0, 6.0) for j in (0.0, 6.0) for k in (0.0, 3.0)]
)
"""8 anchors on the corners of a 6 × 6 × 3 m room (a fixed array; the world frame)."""


def _arrivals(
    rng: np.random.Generator, receivers_m: Float64Array, emitters_m: Float64Array
) -> Float64Array:
    """Noise-free arrival times with a random origin per row (an unknown emission time)."""
    d = np.linalg.norm(emitters_m[:, None, :] - receivers_m[None, :, :], axis=2)
    out: Float64Array = d / C + rng.uniform(0.0, 1e-3, (emitters_m.shape[0], 1))
    return out


def _ball(rng: np.random.Generator, n: int, lo_m: float, hi_m: float) -> Float64Array:
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    out: Float64Array = u * rng.uniform(lo_m, hi_m, (n, 1))
    return out


def _check_fields(sol: Solutions, max_range_m: float) -> None:
    """Every ok row: finite, symmetric PSD covariance, consistent spreads within the prior."""
    ok = sol.ok
    for name in ("position_m", "covariance_m2", "direction", "range_m", "range_std_m"):
        assert np.isfinite(getattr(sol, name)[ok]).all(), name
    assert np.isfinite(sol.angle_std_rad[ok]).all()
    assert (sol.angle_std_rad[ok] > 0.0).all()
    assert (sol.angle_std_rad[ok] <= math.pi).all()
    cov = sol.covariance_m2[ok]
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=0.0, rtol=0.0)
    if ok.any():
        assert (np.linalg.eigvalsh(cov)[:, 0] > 0.0).all()
    np.testing.assert_allclose(np.linalg.norm(sol.direction[ok], axis=1), 1.0, rtol=1e-12)
    assert (sol.range_m[ok] <= max_range_m * (1 + 1e-12)).all()
    assert not (sol.range_valid & ~sol.ok).any()
    assert (sol.range_std_m[sol.range_valid] < 0.3 * sol.range_m[sol.range_valid]).all()
    bad = ~ok
    assert np.isnan(sol.position_m[bad]).all()
    assert np.isnan(sol.covariance_m2[bad]).all()


@pytest.mark.parametrize(
    ("receivers_m", "lo_m", "hi_m", "tol_m"),
    [
        pytest.param(CUBE_M, 0.0, 0.15, 1e-6, id="cube-inside"),
        pytest.param(CUBE_M, 0.4, 1.0, 1e-5, id="cube-near"),
        pytest.param(CUBE_M, 3.0, 20.0, 2e-3, id="cube-far"),
        pytest.param(PENTAGON_M, 0.0, 0.15, 1e-6, id="pentagon-inside"),
        pytest.param(PENTAGON_M, 0.4, 2.0, 1e-4, id="pentagon-near"),
        pytest.param(thomson_layout_m(5, 0.2), 0.0, 0.15, 1e-6, id="bipyramid-inside"),
        pytest.param(thomson_layout_m(6, 0.2), 2.0, 10.0, 2e-3, id="octahedron-far"),
    ],
)
def test_noise_free_recovery_on_body(
    receivers_m: Float64Array, lo_m: float, hi_m: float, tol_m: float
) -> None:
    rng = np.random.default_rng(7)
    x = _ball(rng, 40, lo_m, hi_m)
    sol = solve_scan_lm(_arrivals(rng, receivers_m, x), receivers_m, sigma_s=0.3e-10)
    assert sol.ok.all()
    err = np.linalg.norm(sol.position_m - x, axis=1)
    assert err.max() < tol_m, err.max()
    _check_fields(sol, 50.0)
    assert (sol.receivers_used == receivers_m.shape[0]).all()
    assert (sol.residual_s < 1e-12).all()


def test_noise_free_recovery_in_a_room() -> None:
    """Fixed anchors, the tag inside the room and just outside it: position = world position."""
    rng = np.random.default_rng(8)
    x = np.concatenate(
        [rng.uniform([0.2, 0.2, 0.1], [5.8, 5.8, 2.9], (40, 3)), rng.uniform(-2.0, 8.0, (10, 3))]
    )
    sol = solve_scan_lm(_arrivals(rng, ROOM_M, x), ROOM_M, sigma_s=0.05 / C)
    assert sol.ok.all()
    assert np.linalg.norm(sol.position_m - x, axis=1).max() < 1e-6
    assert sol.range_valid.all()  # a room-size array fixes every range
    _check_fields(sol, 50.0)


def test_room_with_missing_anchors() -> None:
    """Any 5 of 8 anchors still fix the tag; 3 give ok False and NaN fields."""
    rng = np.random.default_rng(9)
    x = rng.uniform([0.5, 0.5, 0.3], [5.5, 5.5, 2.7], (30, 3))
    t = _arrivals(rng, ROOM_M, x)
    for row in range(30):
        t[row, rng.choice(8, 3, replace=False)] = np.nan
    t[:5] = np.nan
    t[:5, 5:] = _arrivals(rng, ROOM_M, x[:5])[:, 5:]  # 3 left
    sol = solve_scan_lm(t, ROOM_M, sigma_s=0.05 / C)
    assert not sol.ok[:5].any()
    assert (sol.receivers_used[:5] == 3).all()
    assert sol.ok[5:].all()
    assert np.linalg.norm(sol.position_m[5:] - x[5:], axis=1).max() < 1e-6
    _check_fields(sol, 50.0)


def test_noise_is_honest_in_a_room() -> None:
    """5 cm of timestamp noise: the error's Mahalanobis norm² averages ~3 (3 axes)."""
    rng = np.random.default_rng(10)
    x = rng.uniform([0.5, 0.5, 0.3], [5.5, 5.5, 2.7], (300, 3))
    sigma_m = 0.05
    t = _arrivals(rng, ROOM_M, x) + rng.normal(size=(300, 8)) * sigma_m / C
    sol = solve_scan_lm(t, ROOM_M, sigma_s=sigma_m / C)
    e = sol.position_m - x
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(sol.covariance_m2), e)
    assert 2.5 < float(nees.mean()) < 3.5
    assert float(np.median(np.linalg.norm(e, axis=1))) < 0.1


def test_unobservable_range_is_bounded_and_not_valid() -> None:
    """Far from a small array with noise, the range is not known: its std stays within what
    the prior [0, max_range_m] allows (the uniform's max_range_m / √12 from the data, at most
    max_range_m / 2 once widened by an alternative root: no distribution on [0, R] spreads
    more), the angular block stays finite, and range_valid is false."""
    rng = np.random.default_rng(11)
    x = _ball(rng, 60, 25.0, 40.0)
    t = _arrivals(rng, CUBE_M, x) + rng.normal(size=(60, 8)) * 0.05 / C
    sol = solve_scan_lm(t, CUBE_M, sigma_s=0.05 / C, max_range_m=50.0)
    assert sol.ok.all()
    _check_fields(sol, 50.0)
    assert (sol.range_std_m <= 25.0 * (1 + 1e-9)).all()
    assert np.median(sol.range_std_m) <= 50.0 / math.sqrt(12.0) * (1 + 1e-9)
    assert sol.range_valid.mean() < 0.05
    cos = np.sum(sol.direction * x / np.linalg.norm(x, axis=1, keepdims=True), axis=1)
    angle = np.arccos(np.clip(cos, -1.0, 1.0))
    assert float(np.median(angle)) < 0.2  # the direction is still there


def test_four_receivers_ambiguity_is_reported() -> None:
    """Four receivers fit two roots exactly: either the pick is right, or the covariance is
    widened to cover the truth (and the range is not claimed valid)."""
    rng = np.random.default_rng(12)
    rec = thomson_layout_m(4, 0.2)
    x = _ball(rng, 60, 0.3, 2.0)
    sol = solve_scan_lm(_arrivals(rng, rec, x), rec, sigma_s=0.05 / C)
    assert sol.ok.all()
    _check_fields(sol, 50.0)
    e = sol.position_m - x
    wrong = np.linalg.norm(e, axis=1) > 1e-4
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(sol.covariance_m2), e)
    assert (nees[wrong] < 9.0).all()
    assert not sol.range_valid[wrong].any()


def test_order_offset_and_translation_do_not_matter() -> None:
    """Noisy rows: a permutation of the receivers, a common time offset per row and a shift of
    the whole scene (receivers and emitter) give the same answer (shifted)."""
    rng = np.random.default_rng(14)
    x = rng.uniform([0.5, 0.5, 0.3], [5.5, 5.5, 2.7], (20, 3))
    t = _arrivals(rng, ROOM_M, x) + rng.normal(size=(20, 8)) * 0.05 / C
    base = solve_scan_lm(t, ROOM_M, sigma_s=0.05 / C)
    perm = rng.permutation(8)
    permuted = solve_scan_lm(t[:, perm], ROOM_M[perm], sigma_s=0.05 / C)
    np.testing.assert_allclose(permuted.position_m, base.position_m, atol=1e-7)
    np.testing.assert_allclose(permuted.covariance_m2, base.covariance_m2, atol=1e-9)
    offset = solve_scan_lm(t + rng.uniform(0.0, 1.0, (20, 1)), ROOM_M, sigma_s=0.05 / C)
    np.testing.assert_allclose(offset.position_m, base.position_m, atol=1e-6)
    shift = np.array([-2.0, 1.0, 0.5])
    moved = solve_scan_lm(t, ROOM_M + shift, sigma_s=0.05 / C)
    np.testing.assert_allclose(moved.position_m, base.position_m + shift, atol=1e-6)
    np.testing.assert_allclose(moved.covariance_m2, base.covariance_m2, rtol=1e-4, atol=1e-9)


def test_candidates_cover_the_hull_and_the_far_field() -> None:
    grid, shell = candidates_m(CUBE_M, 50.0)
    assert (grid.min(axis=0) < -0.2).all()
    assert (grid.max(axis=0) > 0.2).all()
    r = np.linalg.norm(shell, axis=1)
    assert r.min() < 0.5
    assert 40.0 < r.max() <= 50.0
    grid_room, shell_room = candidates_m(ROOM_M, 5.0)
    assert (np.linalg.norm(np.concatenate([grid_room, shell_room]), axis=1) <= 5.0).all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sigma_s": 0.0}, "sigma_s"),
        ({"sigma_s": math.nan}, "sigma_s"),
        ({"sigma_s": 1e-10, "max_range_m": -1.0}, "max_range_m"),
        ({"sigma_s": 1e-10, "max_range_m": math.nan}, "max_range_m"),
        ({"sigma_s": 1e-10, "range_valid_max_rel_std": 0.0}, "range_valid"),
    ],
)
def test_bad_arguments_raise(kwargs: dict[str, float], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        solve_scan_lm(np.zeros((1, 8)), CUBE_M, **kwargs)


def test_bad_shapes_raise() -> None:
    with pytest.raises(ValueError, match="receivers_m"):
        solve_scan_lm(np.zeros((1, 3)), CUBE_M[:3], sigma_s=1e-10)
    with pytest.raises(ValueError, match="arrivals_s"):
        solve_scan_lm(np.zeros((1, 7)), CUBE_M, sigma_s=1e-10)


def test_one_dimensional_input_is_one_packet() -> None:
    rng = np.random.default_rng(13)
    x = np.array([[1.0, 2.0, 1.5]])
    sol = solve_scan_lm(_arrivals(rng, ROOM_M, x)[0], ROOM_M, sigma_s=0.05 / C)
    assert len(sol) == 1
    np.testing.assert_allclose(sol.position_m, x, atol=1e-6)


_garbage = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e-6, 1e-6),
    st.just(math.nan),
)


@settings(max_examples=60, deadline=None)
@given(
    arrivals=hnp.arrays(np.float64, st.tuples(st.integers(1, 3), st.just(6)), elements=_garbage),
    room=st.booleans(),
)
def test_any_arrivals_give_finite_fields_or_not_ok(arrivals: Float64Array, room: bool) -> None:
    rec = ROOM_M[:6] if room else PENTAGON_M
    sol = solve_scan_lm(arrivals, rec, sigma_s=1e-10)
    assert len(sol) == arrivals.shape[0]
    _check_fields(sol, 50.0)
    usable = np.isfinite(arrivals).sum(axis=1)
    assert not sol.ok[usable < 4].any()
    assert (sol.receivers_used == usable).all()
