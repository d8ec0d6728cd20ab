"""The default method on simulated packets: accuracy, honesty, robustness, determinism."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from tests.solver.simdata import simulate
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import Solutions
from uwb_companion.solver import solve
from uwb_companion.solver.bounds import (
    angle_error_rad,
    direction_crlb_known_range_rad2,
    direction_nees,
)
from uwb_companion.timebase import (
    SPEED_OF_LIGHT_M_S,
    TICK_S,
    WRAP_TICKS,
    wrap_diff_ticks_array,
)


def _assert_rows_equal(a: Solutions, b: Solutions, rows: np.ndarray) -> None:
    for f in dataclasses.fields(Solutions):
        np.testing.assert_array_equal(
            getattr(a, f.name)[rows], getattr(b, f.name), err_msg=f.name, strict=True
        )


@pytest.mark.parametrize(("s", "shift_m"), [(4, 0.0), (5, 0.0), (6, 0.05), (8, 0.0)])
def test_rows_do_not_depend_on_their_batch(s: int, shift_m: float) -> None:
    """Bit-identical per row: alone, in small and large batches, in any order."""
    rng = np.random.default_rng(11)
    rec = thomson_layout_m(s, 0.25) + shift_m
    p = simulate(
        rng,
        rec,
        300,
        range_m=(0.3, 12.0),
        noise_ticks=8.0,
        miss_probability=0.08,
        nlos_fraction=0.05,
        nlos_delay_m=0.4,
    )
    t = p.arrivals_s
    t[5, :] = np.nan
    full = solve(t, rec, sigma_s=8 * TICK_S)
    for i in range(0, 300, 7):
        _assert_rows_equal(full, solve(t[i : i + 1], rec, sigma_s=8 * TICK_S), np.array([i]))
    for sl in (slice(3, 11), slice(10, 19), slice(50, 173)):
        rows = np.arange(300)[sl]
        _assert_rows_equal(full, solve(t[sl], rec, sigma_s=8 * TICK_S), rows)
    perm = rng.permutation(300)
    _assert_rows_equal(full, solve(t[perm], rec, sigma_s=8 * TICK_S), perm)


@pytest.mark.parametrize(("s", "radius"), [(5, 0.25), (6, 0.25), (8, 0.25), (6, 0.4), (8, 0.4)])
def test_direction_accuracy_near_cramer_rao(s: int, radius: float) -> None:
    rng = np.random.default_rng(s)
    rec = thomson_layout_m(s, radius)
    sigma = 5.0 * TICK_S
    for band in ((1.0, 3.0), (3.0, 10.0)):
        p = simulate(rng, rec, 2000, range_m=band, noise_ticks=5.0)
        sol = solve(p.arrivals_s, rec, sigma_s=sigma)
        assert sol.ok.all()
        rms = np.sqrt(np.mean(angle_error_rad(sol.direction, p.directions) ** 2))
        crlb = np.sqrt(np.mean(direction_crlb_known_range_rad2(p.emitters_m, rec, sigma)))
        assert rms < 1.2 * crlb, (band, rms / crlb)


@pytest.mark.parametrize("s", [5, 6, 8])
def test_covariance_is_honest(s: int) -> None:
    """Normalised squared direction error ≈ χ²(2): mean ≈ 2, and the 95 % quantile ≈ 6."""
    rng = np.random.default_rng(100 + s)
    rec = thomson_layout_m(s, 0.25)
    p = simulate(rng, rec, 3000, range_m=(1.0, 10.0), noise_ticks=5.0)
    sol = solve(p.arrivals_s, rec, sigma_s=5.0 * TICK_S)
    nees = direction_nees(sol, p.directions)
    assert 1.7 < float(np.mean(nees)) < 2.3
    assert 4.9 < float(np.quantile(nees, 0.95)) < 7.5


def test_range_std_is_honest_where_valid() -> None:
    """Near field, low noise: the range is observable, and its std holds (a linearisation of
    r = 1/w, so slightly optimistic near the validity limit)."""
    rng = np.random.default_rng(3)
    rec = thomson_layout_m(8, 0.25)
    p = simulate(rng, rec, 2000, range_m=(0.5, 2.0), noise_ticks=1.0)
    sol = solve(p.arrivals_s, rec, sigma_s=TICK_S)
    valid = sol.range_valid
    assert valid.mean() > 0.5
    z = (sol.range_m - p.ranges_m) / sol.range_std_m
    assert 0.6 < float(np.mean(z[valid] ** 2)) < 2.0
    assert 0.6 < float(np.mean(z**2)) < 1.6


def test_four_receivers_widen_the_covariance() -> None:
    rng = np.random.default_rng(4)
    rec = thomson_layout_m(4, 0.25)
    p = simulate(rng, rec, 2000, range_m=(1.0, 10.0), noise_ticks=4.0)
    sol = solve(p.arrivals_s, rec, sigma_s=4.0 * TICK_S)
    assert sol.ok.all()
    nees = direction_nees(sol, p.directions)
    # never over-confident; conservative where the second root is consistent
    assert float(np.mean(nees)) < 2.3
    rms = np.sqrt(np.mean(angle_error_rad(sol.direction, p.directions) ** 2))
    crlb = np.sqrt(np.mean(direction_crlb_known_range_rad2(p.emitters_m, rec, 4.0 * TICK_S)))
    assert rms < 1.3 * crlb


def test_four_receivers_covariance_is_not_conservative() -> None:
    """Four receivers fit exactly, so the inverse range ``w`` is the data's noisiest
    coordinate (σ_w 0.5-25 /m); its spread couples into the direction (``g gᵀ C_ww``). Under
    a flat prior on ``w`` the direction's covariance was too large on far emitters (NEES mean
    1.5); with the range prior (uniform in range) in ``C_ww`` it is honest: mean 2 ± 0.3,
    by band too, and the tail still covered."""
    rng = np.random.default_rng(41)
    rec = thomson_layout_m(4, 0.25)
    p = simulate(rng, rec, 6000, range_m=(0.05, 10.0), noise_ticks=2.0)
    sol = solve(p.arrivals_s, rec, sigma_s=2.0 * TICK_S, max_range_m=50.0)
    nees = direction_nees(sol, p.directions)
    assert sol.ok.all()
    assert 1.7 < float(np.mean(nees)) < 2.3
    assert float(np.mean(nees > 13.8)) <= 0.003
    for lo, hi in ((0.25, 1.0), (1.0, 3.0), (3.0, 10.0)):
        band = (p.ranges_m >= lo) & (p.ranges_m < hi)
        assert 1.65 < float(np.mean(nees[band])) < 2.35, (lo, hi)


def test_five_of_six_receivers_far_emitters_are_not_left_on_the_sphere() -> None:
    """The octahedron with one receiver missed (a square pyramid): where the cheapest start
    (a root) leads the exterior fit onto the receivers' sphere, the plane wave's fit is taken
    if it fits as well. Without that retry 0.44 % of these 2-10 m rows were reported on the
    sphere, 6-10° off, and 0.43 % were beyond χ²₂ 13.8 (with it: 0.19 % and 0.23 %)."""
    rng = np.random.default_rng(61)
    rec = thomson_layout_m(6, 0.25)
    p = simulate(rng, rec, 20000, range_m=(2.0, 10.0), noise_ticks=2.0)
    t = p.arrivals_s.copy()
    t[np.arange(len(t)), rng.integers(0, 6, len(t))] = np.nan
    sol = solve(t, rec, sigma_s=2.0 * TICK_S, max_range_m=50.0)
    nees = direction_nees(sol, p.directions)
    assert sol.ok.all()
    assert float(np.mean(sol.range_m < 0.26)) < 0.003
    assert float(np.mean(nees > 13.8)) < 0.003


def test_four_receivers_noise_free_pick_the_far_root() -> None:
    rng = np.random.default_rng(44)
    rec = thomson_layout_m(4, 0.25)
    p = simulate(rng, rec, 1000, range_m=(1.5, 10.0), noise="none")
    sol = solve(p.arrivals_s, rec, sigma_s=0.01 * TICK_S)
    err = angle_error_rad(sol.direction, p.directions)
    # the truth is the pick, or the other root, which then widens the reported std
    assert np.mean(err < 1e-4) > 0.9
    assert np.mean((err < 1e-4) | (err < 3.0 * sol.angle_std_rad)) > 0.99


@pytest.mark.parametrize("s", [6, 8])
def test_nlos_receiver_is_rejected(s: int) -> None:
    rng = np.random.default_rng(7)
    rec = thomson_layout_m(s, 0.25)
    sigma = 3.0 * TICK_S
    clean = simulate(rng, rec, 1000, noise_ticks=3.0)
    t = clean.arrivals_s.copy()
    bad_rx = rng.integers(0, s, 1000)
    t[np.arange(1000), bad_rx] += 0.30 / SPEED_OF_LIGHT_M_S  # 30 cm NLOS excess path
    robust = solve(t, rec, sigma_s=sigma)
    naive = solve(t, rec, sigma_s=sigma, reject_outliers=False)
    ref = solve(clean.arrivals_s, rec, sigma_s=sigma)
    assert np.mean(robust.receivers_used == s - 1) > 0.95
    e_rob = angle_error_rad(robust.direction, clean.directions)
    e_naive = angle_error_rad(naive.direction, clean.directions)
    e_ref = angle_error_rad(ref.direction, clean.directions)
    assert np.median(e_rob) < 1.3 * np.median(e_ref)
    assert np.median(e_naive) > 3.0 * np.median(e_ref)
    if s == 8:
        assert np.sqrt(np.mean(e_rob**2)) < 1.3 * np.sqrt(np.mean(e_ref**2))
    else:
        # the octahedron's antipodal pairs: dropping the NLOS receiver or its opposite fit
        # about as well; a few percent of packets take the wrong one
        assert np.mean(e_rob > 5 * np.sqrt(np.mean(e_ref**2))) < 0.08
    # on clean data hardly any receiver is dropped
    assert np.mean(ref.receivers_used == s) > 0.99


def test_five_receivers_nlos_prior() -> None:
    rng = np.random.default_rng(8)
    rec = thomson_layout_m(5, 0.25)
    clean = simulate(rng, rec, 1000, noise_ticks=2.0)
    t = clean.arrivals_s.copy()
    t[:, 2] += 0.5 / SPEED_OF_LIGHT_M_S
    robust = solve(t, rec, sigma_s=2.0 * TICK_S)
    naive = solve(t, rec, sigma_s=2.0 * TICK_S, reject_outliers=False)
    e_rob = np.sqrt(np.mean(angle_error_rad(robust.direction, clean.directions) ** 2))
    e_naive = np.sqrt(np.mean(angle_error_rad(naive.direction, clean.directions) ** 2))
    assert e_rob < e_naive


def test_range_is_clamped_and_flagged() -> None:
    rng = np.random.default_rng(9)
    rec = thomson_layout_m(5, 0.25)
    far = simulate(rng, rec, 500, range_m=(30.0, 200.0), noise_ticks=10.0)
    sol = solve(far.arrivals_s, rec, sigma_s=10 * TICK_S, max_range_m=20.0)
    assert sol.ok.all()
    assert np.all(sol.range_m <= 20.0)
    assert not sol.range_valid.any()
    assert np.all(np.isfinite(sol.covariance_m2))
    near = simulate(rng, rec, 500, range_m=(0.5, 1.0), noise_ticks=1.0)
    sol = solve(near.arrivals_s, rec, sigma_s=1 * TICK_S)
    assert sol.range_valid.mean() > 0.5
    ok = sol.range_valid
    assert np.all(sol.range_std_m[ok] < 0.3 * sol.range_m[ok])


def test_always_a_direction_with_missing_receivers() -> None:
    rng = np.random.default_rng(10)
    rec = thomson_layout_m(8, 0.25)
    p = simulate(rng, rec, 3000, range_m=(0.3, 15.0), noise_ticks=10.0, miss_probability=0.1)
    sol = solve(p.arrivals_s, rec, sigma_s=10 * TICK_S)
    heard = np.isfinite(p.arrivals_s).sum(axis=1)
    assert np.array_equal(sol.ok, heard >= 4)
    assert np.all(np.isfinite(sol.direction[sol.ok]))
    np.testing.assert_allclose(np.linalg.norm(sol.direction[sol.ok], axis=1), 1.0, atol=1e-12)
    assert np.all(np.isfinite(sol.covariance_m2[sol.ok]))
    assert np.all(np.isfinite(sol.angle_std_rad[sol.ok]))


def test_sets_straddling_the_40_bit_wrap() -> None:
    """Raw wrapped ticks -> wrap-aware differences -> seconds: same as without the wrap."""
    rng = np.random.default_rng(12)
    rec = thomson_layout_m(6, 0.25)
    p = simulate(rng, rec, 200, noise="none")
    d = np.linalg.norm(p.emitters_m[:, None, :] - rec[None], axis=2)
    true_ticks = np.round(d / SPEED_OF_LIGHT_M_S / TICK_S).astype(np.int64)
    # each set straddles 2^40: its first arrival before the wrap, its last after
    lo, hi = true_ticks.min(axis=1, keepdims=True), true_ticks.max(axis=1, keepdims=True)
    start = WRAP_TICKS - lo - rng.integers(1, 1 + (hi - lo))
    raw = (start + true_ticks) % WRAP_TICKS
    assert np.any(raw.min(axis=1) < 100)
    assert np.any(raw.max(axis=1) > WRAP_TICKS - 100)
    rel = wrap_diff_ticks_array(raw, raw[:, :1]).astype(np.float64) * TICK_S
    a = solve(rel, rec, sigma_s=0.3 * TICK_S)
    b = solve(true_ticks.astype(np.float64) * TICK_S, rec, sigma_s=0.3 * TICK_S)
    np.testing.assert_allclose(a.direction, b.direction, atol=1e-9)
    assert a.ok.all()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"sigma_s": 0.0}, "sigma_s"),
        ({"sigma_s": float("nan")}, "sigma_s"),
        ({"sigma_s": 1e-10, "max_range_m": -1.0}, "max_range_m"),
        ({"sigma_s": 1e-10, "max_range_m": float("inf")}, "finite"),
        ({"sigma_s": 1e-10, "method": "simplex"}, "method"),
    ],
)
def test_bad_arguments_raise(kwargs: dict[str, object], match: str) -> None:
    rec = thomson_layout_m(5, 0.25)
    with pytest.raises(ValueError, match=match):
        solve(np.zeros((2, 5)), rec, **kwargs)  # type: ignore[arg-type]


def test_shape_mismatch_raises() -> None:
    rec = thomson_layout_m(5, 0.25)
    with pytest.raises(ValueError, match="shape"):
        solve(np.zeros((2, 4)), rec, sigma_s=1e-10)
    with pytest.raises(ValueError, match="receivers_m"):
        solve(np.zeros((2, 3)), rec[:3], sigma_s=1e-10)


def test_one_dimensional_input_is_one_packet() -> None:
    rec = thomson_layout_m(5, 0.25)
    d = np.linalg.norm(np.array([2.0, 1.0, 0.0]) - rec, axis=1)
    sol = solve(d / SPEED_OF_LIGHT_M_S, rec, sigma_s=TICK_S)
    assert len(sol) == 1
    assert sol.ok[0]


def test_empty_batch() -> None:
    rec = thomson_layout_m(5, 0.25)
    sol = solve(np.zeros((0, 5)), rec, sigma_s=TICK_S)
    assert len(sol) == 0
    assert sol.covariance_m2.shape == (0, 3, 3)


@pytest.mark.parametrize(("s", "radius_m"), [(5, 0.4), (6, 0.25), (8, 0.25)])
def test_inside_the_hull_and_near_field_near_cramer_rao(s: int, radius_m: float) -> None:
    """Emitters inside the receivers' sphere and just outside it: the direction error within
    1.25x the known-range bound (the solver before issue 15 capped the range at the sphere:
    41 deg RMS at a5s5S40 0.05-0.4 m, 5x the bound)."""
    rng = np.random.default_rng(20 + s)
    rec = thomson_layout_m(s, radius_m)
    sigma = 2.0 * TICK_S
    for band in ((0.1 * radius_m, radius_m), (radius_m, 1.0)):
        p = simulate(rng, rec, 1500, range_m=band, noise_ticks=2.0)
        sol = solve(p.arrivals_s, rec, sigma_s=sigma)
        assert sol.ok.all()
        rms = np.sqrt(np.mean(angle_error_rad(sol.direction, p.directions) ** 2))
        crlb = np.sqrt(np.mean(direction_crlb_known_range_rad2(p.emitters_m, rec, sigma)))
        assert rms < 1.25 * crlb, (band, rms / crlb)
        nees = direction_nees(sol, p.directions)
        assert 1.6 < float(np.mean(nees)) < 2.4, band


def test_room_size_array_tag_inside() -> None:
    """Eight anchors fixed around a room, the tag anywhere inside (the UTIL / Loco
    Positioning geometry): 3-D error at the noise's level, every row ok, the covariance
    honest (position NEES ~ chi2 with 3 dof)."""
    room = np.array(
        [[x, y, z] for x in (-4.0, 4.0) for y in (-3.5, 3.5) for z in (0.2, 3.0)], dtype=float
    )
    rng = np.random.default_rng(31)
    x = rng.uniform([-3.5, -3.0, 0.3], [3.5, 3.0, 2.7], size=(2000, 3))
    d = np.linalg.norm(x[:, None, :] - room[None], axis=2)
    sigma_m = 0.05
    t = (d + rng.normal(size=d.shape) * sigma_m) / SPEED_OF_LIGHT_M_S
    sol = solve(t, room, sigma_s=sigma_m / SPEED_OF_LIGHT_M_S)
    assert sol.ok.all()
    err = sol.position_m - x
    assert np.median(np.linalg.norm(err, axis=1)) < 0.1
    nees = np.einsum("ni,nij,nj->n", err, np.linalg.inv(sol.covariance_m2), err)
    assert 2.6 < float(np.mean(nees)) < 3.4
    assert sol.range_valid.mean() > 0.99


@pytest.mark.parametrize(("s", "miss"), [(4, 0.0), (5, 0.1), (6, 0.1), (8, 0.0)])
def test_covariance_is_usable_on_every_row(s: int, miss: float) -> None:
    """Finite, symmetric PSD; angle_std_rad > 0 and the angular block's largest axis; the
    range std within what the prior [0, max_range_m] allows (before issue 15: range stds up
    to 1e13 m, tangential eigenvalues of ±1e10, angle_std_rad = sqrt(trace / 2))."""
    rng = np.random.default_rng(50 + s)
    rec = thomson_layout_m(s, 0.25)
    p = simulate(rng, rec, 3000, range_m=(0.05, 30.0), noise_ticks=4.0, miss_probability=miss)
    max_range_m = 20.0
    sol = solve(p.arrivals_s, rec, sigma_s=4.0 * TICK_S, max_range_m=max_range_m)
    ok = sol.ok
    cov = sol.covariance_m2[ok]
    assert np.isfinite(cov).all()
    np.testing.assert_array_equal(cov, np.swapaxes(cov, 1, 2))
    eig = np.linalg.eigvalsh(cov)
    assert np.all(eig[:, 0] >= -1e-9 * eig[:, -1])
    u = sol.direction[ok]
    r = sol.range_m[ok]
    proj = np.eye(3)[None] - u[:, :, None] * u[:, None, :]
    block = proj @ cov @ proj / (r * r)[:, None, None]
    largest = np.sqrt(np.linalg.eigvalsh(block)[:, -1])
    a = sol.angle_std_rad[ok]
    assert np.all(a > 0.0)
    np.testing.assert_allclose(a, largest, rtol=1e-6)
    assert np.all(sol.range_std_m[ok] <= 0.5 * max_range_m * (1 + 1e-12))
    assert np.all(np.isfinite(sol.inverse_range_per_m[ok]))
    assert np.all(np.isfinite(sol.inverse_range_std_per_m[ok]))
    assert np.all(sol.inverse_range_std_per_m[ok] > 0.0)


def test_four_coplanar_receivers_report_the_mirror_ambiguity() -> None:
    """The octahedron's square (its two poles missed): the emitter and its mirror image in
    the square's plane fit alike, so the row says so (the covariance covers both; before,
    11 % of such rows were > 20 deg off with NEES ~ 9). Until the seventh session the start
    for a singular receiver spread fell back to (1, 0, 0): this square's fits were in no
    basin and their covariance said nothing (NEES mean 5e-22, every error "covered"). A
    mirror image more than 90° away (an emitter near the square's normal) is beyond what a
    tangent-plane covariance can hold, so coverage is counted against the nearer of the
    emitter and its mirror, and the NEES (tangent-plane projection) on every row."""
    rng = np.random.default_rng(61)
    rec = thomson_layout_m(6, 0.25)
    normal = np.cross(rec[2] - rec[0], rec[3] - rec[0])
    in_plane = np.abs((rec - rec.mean(axis=0)) @ normal) < 1e-9
    assert in_plane.sum() == 4
    p = simulate(rng, rec, 2000, range_m=(0.5, 10.0), noise_ticks=2.0)
    t = p.arrivals_s.copy()
    t[:, ~in_plane] = np.nan
    sol = solve(t, rec, sigma_s=2.0 * TICK_S)
    assert sol.ok.all()
    nees = direction_nees(sol, p.directions)
    assert 1.5 < float(np.mean(nees)) < 2.3
    assert float(np.mean(nees > 13.8)) < 0.005
    mirror = p.directions - 2.0 * (p.directions @ normal)[:, None] * normal / (normal @ normal)
    err = np.minimum(
        angle_error_rad(sol.direction, p.directions), angle_error_rad(sol.direction, mirror)
    )
    assert np.mean(err < 3.0 * sol.angle_std_rad) > 0.99
    assert float(np.median(sol.angle_std_rad)) < 1.0  # the covariance says something


def test_four_receivers_far_emitters_reported_near_are_covered() -> None:
    """Four receivers, emitters 4-10 m: ~9 % of rows take the near root (the data favour it,
    the far one censored at the plane wave by Δχ² 6-14). The far root widens the covariance by
    its posterior weight under the range prior, so these rows' direction errors are covered:
    ≤ 0.2 % of rows beyond χ²₂ 13.8 (before: 0.5 %, NEES up to 39)."""
    rng = np.random.default_rng(5)
    rec = thomson_layout_m(4, 0.25)
    p = simulate(rng, rec, 4000, range_m=(4.0, 10.0), noise_ticks=2.0)
    sol = solve(p.arrivals_s, rec, sigma_s=2.0 * TICK_S, max_range_m=50.0)
    nees = direction_nees(sol, p.directions)
    assert sol.ok.all()
    assert np.mean(sol.range_m < 1.0) > 0.05  # the near root is still reported on these rows
    assert np.mean(nees > 13.8) <= 0.002
    assert float(np.max(nees)) < 20.0


def test_five_receivers_far_emitters_reported_near_do_not_claim_their_range() -> None:
    """Five receivers, emitters 3-10 m: some rows are reported near (0.3-1.2 m) with a small
    range std, the far solution found by the near-field alias search at Δχ² 4-25. That alias
    widens the covariance by its likelihood, so those rows' range is not called valid: valid
    ranges below half the truth 0.375 % of rows before, 0.065 % now."""
    rng = np.random.default_rng(71)
    rec = thomson_layout_m(5, 0.25)
    p = simulate(rng, rec, 20000, range_m=(3.0, 10.0), noise_ticks=2.0)
    sol = solve(p.arrivals_s, rec, sigma_s=2.0 * TICK_S, max_range_m=50.0)
    assert sol.ok.all()
    assert float(np.mean(sol.range_valid & (sol.range_m < 0.5 * p.ranges_m))) < 0.0015
