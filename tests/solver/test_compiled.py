"""The compiled per-row kernel gives, to the bit, what the Python reference gives."""

from __future__ import annotations

import dataclasses
from typing import Any, cast

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.solver.simdata import simulate
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import Solutions
from uwb_companion.solver import solve, warm_up
from uwb_companion.solver._compiled import solve_rows
from uwb_companion.solver.default import solve_default, solve_reference
from uwb_companion.timebase import TICK_S


def _assert_same(a: Solutions, b: Solutions) -> None:
    for f in dataclasses.fields(Solutions):
        np.testing.assert_array_equal(
            getattr(a, f.name), getattr(b, f.name), err_msg=f.name, strict=True
        )


def _layout(s: int) -> np.ndarray:
    if s in (4, 5, 6, 8):
        return thomson_layout_m(s, 0.25)
    v = np.random.default_rng(s).normal(size=(s, 3))
    out: np.ndarray = 0.3 * v / np.linalg.norm(v, axis=1, keepdims=True) + 0.02
    return out


def _messy(s: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rec = _layout(s)
    p = simulate(
        rng,
        rec,
        n,
        range_m=(0.3, 15.0),
        noise_ticks=6.0,
        miss_probability=0.1,
        nlos_fraction=0.06,
        nlos_delay_m=0.5,
    )
    garbage = rng.normal(size=(12, s)) * rng.choice([1e-12, 1e-6, 1.0, 1e3], size=(12, 1))
    garbage[0] = 0.0
    garbage[1, 0] = np.inf
    garbage[2, :2] = -np.inf
    garbage[3] = 5.0
    return np.concatenate([p.arrivals_s, garbage]), rec


@pytest.mark.parametrize("s", [4, 5, 6, 7, 8, 12])
@pytest.mark.parametrize(
    ("reject", "max_range_m", "sigma_ticks"), [(True, 50.0, 6.0), (False, 5.0, 1.0)]
)
def test_compiled_matches_reference(
    s: int, reject: bool, max_range_m: float, sigma_ticks: float
) -> None:
    """Noisy, NLOS, missing and garbage rows; both reference back-ends (one by one, batched)."""
    t, rec = _messy(s, 300, 40 + s)
    kw = {
        "sigma_s": sigma_ticks * TICK_S,
        "max_range_m": max_range_m,
        "reject_outliers": reject,
    }
    compiled = solve_default(t, rec, **kw)  # type: ignore[arg-type]
    with np.errstate(all="ignore"):
        batched = solve_reference(t, rec, **kw)  # type: ignore[arg-type]
    _assert_same(compiled, batched)
    for i in range(0, t.shape[0], 23):
        _assert_same(
            solve_default(t[i : i + 1], rec, **kw),  # type: ignore[arg-type]
            solve_reference(t[i : i + 1], rec, **kw),  # type: ignore[arg-type]
        )


def test_layout_of_inputs_does_not_matter() -> None:
    """Fortran-ordered, strided, read-only and unaligned inputs give the same rows, through
    the one compiled signature (another would mean a compilation mid-flight)."""
    t, rec = _messy(6, 60, 3)
    base = solve(t, rec, sigma_s=6 * TICK_S)
    _assert_same(solve(np.asfortranarray(t), np.asfortranarray(rec), sigma_s=6 * TICK_S), base)
    wide = np.repeat(t, 2, axis=1)[:, ::2]
    _assert_same(solve(wide, rec, sigma_s=6 * TICK_S), base)
    frozen_t, frozen_rec = t.copy(), rec.copy()
    frozen_t.flags.writeable = False
    frozen_rec.flags.writeable = False
    _assert_same(solve(frozen_t, frozen_rec, sigma_s=6 * TICK_S), base)
    raw = np.zeros(t.size * 8 + 1, dtype=np.uint8)
    unaligned = np.frombuffer(raw.data, dtype=np.float64, count=t.size, offset=1).reshape(t.shape)
    assert not unaligned.flags.aligned
    unaligned[...] = t
    _assert_same(solve(unaligned, rec, sigma_s=6 * TICK_S), base)
    # numpy scalars, ints for floats: converted, not another signature
    odd: dict[str, Any] = {
        "sigma_s": np.float32(6 * TICK_S),
        "max_range_m": 50,
        "reject_outliers": 0,
    }
    assert np.array_equal(solve(t, rec, **odd).ok, base.ok)
    solve(t, rec, sigma_s=6 * TICK_S, range_valid_max_rel_std=1)
    assert len(cast(Any, solve_rows).signatures) == 1


def test_overflowing_rows_never_raise_or_warn() -> None:
    """Arrival times so large that their differences overflow: ok = False, no exception."""
    rec = thomson_layout_m(5, 0.25)
    t = np.array(
        [
            [1e300, 0.0, 0.0, 0.0, 0.0],
            [1e308, -1e308, 1e308, -1e308, 0.0],
            [np.inf, 1e300, 1.0, 2.0, 3.0],
            [5e-324, 0.0, 5e-324, 0.0, 5e-324],
        ]
    )
    sol = solve(t, rec, sigma_s=TICK_S)
    assert sol.receivers_used[2] == 4
    _assert_ok_rows_sane(sol)
    # squares overflow (the reference raised ZeroDivisionError on these): not ok
    huge = np.random.default_rng(1).normal(size=(20, 8)) * 1e200
    sol = solve(huge, thomson_layout_m(8, 0.25), sigma_s=TICK_S)
    assert not sol.ok.any()
    assert (sol.receivers_used == 8).all()


@settings(max_examples=30)
@given(
    seed=st.integers(0, 2**32 - 1),
    exponent=st.integers(-300, 300),
    s=st.sampled_from([4, 5, 8]),
)
def test_extreme_scales_never_raise(seed: int, exponent: int, s: int) -> None:
    rng = np.random.default_rng(seed)
    t = rng.normal(size=(4, s)) * 10.0**exponent
    sol = solve(t, thomson_layout_m(s, 0.25), sigma_s=TICK_S)
    _assert_ok_rows_sane(sol)


def _assert_ok_rows_sane(sol: Solutions) -> None:
    ok = sol.ok
    np.testing.assert_allclose(np.linalg.norm(sol.direction[ok], axis=1), 1.0, atol=1e-6)
    assert np.all(np.isfinite(sol.covariance_m2[ok]))
    assert np.all(np.isfinite(sol.range_std_m[ok]) & np.isfinite(sol.angle_std_rad[ok]))
    assert np.all(sol.range_m[ok] > 0.0)
    assert not np.any(np.isfinite(sol.direction[~ok]))


def test_warm_up_is_idempotent() -> None:
    warm_up()
    warm_up()
