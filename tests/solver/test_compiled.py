"""The compiled kernel against its own code interpreted, and against the independent oracle.

The default method's maths is written once (``solver/_compiled.py``). Its oracles: the same
code run by the Python interpreter (``NUMBA_DISABLE_JIT=1``, in a subprocess: numba reads the
variable at import) must give the compiled results to the bit, and the small independent
textbook solver ``solver/reference.py`` (range scan + Levenberg-Marquardt) must agree within
a tolerance where the solution is unique.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.solver.simdata import simulate
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import Solutions
from uwb_companion.solver import solve, warm_up
from uwb_companion.solver._compiled import CONSISTENT_SIGMA2, _prior_spread, solve_rows
from uwb_companion.solver.bounds import angle_error_rad
from uwb_companion.solver.reference import solve_scan_lm
from uwb_companion.timebase import TICK_S

_INTERPRETED = """
import pickle, sys
import numpy as np
from uwb_companion.solver import solve
jobs = pickle.loads(sys.stdin.buffer.read())
out = []
for t, rec, kw in jobs:
    with np.errstate(all="ignore"):
        out.append(solve(t, rec, **kw))
sys.stdout.buffer.write(pickle.dumps(out))
"""


def _interpreted(jobs: list[tuple[np.ndarray, np.ndarray, dict[str, Any]]]) -> list[Solutions]:
    """``solve`` of each job with the kernel's code run by the Python interpreter."""
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    root = Path(__file__).resolve().parents[2]
    env["PYTHONPATH"] = os.pathsep.join([str(root), env.get("PYTHONPATH", "")])
    proc = subprocess.run(
        [sys.executable, "-c", _INTERPRETED],
        input=pickle.dumps(jobs),
        capture_output=True,
        env=env,
        timeout=600,
        check=True,
    )
    out: list[Solutions] = pickle.loads(proc.stdout)
    return out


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
        range_m=(0.03, 15.0),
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


def test_compiled_is_its_own_code_interpreted() -> None:
    """Noisy, NLOS, missing, inside-the-hull and garbage rows, 4-12 receivers, both outlier
    settings and two range limits: compiled = interpreted, to the bit, on every field."""
    jobs: list[tuple[np.ndarray, np.ndarray, dict[str, Any]]] = []
    for s in (4, 5, 6, 7, 8, 12):
        for reject, max_range_m, sigma_ticks in ((True, 50.0, 6.0), (False, 5.0, 1.0)):
            t, rec = _messy(s, 25, 40 + s)
            kw: dict[str, Any] = {
                "sigma_s": sigma_ticks * TICK_S,
                "max_range_m": max_range_m,
                "reject_outliers": reject,
            }
            jobs.append((t, rec, kw))
    room = _room()
    rng = np.random.default_rng(3)
    room_kw: dict[str, Any] = {"sigma_s": 0.05 / 299_792_458.0}
    jobs.append((_room_arrivals(rng, room, 25), room, room_kw))
    for (t, rec, kw), interpreted in zip(jobs, _interpreted(jobs), strict=True):
        _assert_same(solve(t, rec, **kw), interpreted)


def _room() -> np.ndarray:
    """Eight anchors at the corners of a 8 m × 7 m × 3 m room (the UTIL / Loco geometry)."""
    corners = [[x, y, z] for x in (-4.0, 4.0) for y in (-3.5, 3.5) for z in (0.2, 3.0)]
    out: np.ndarray = np.array(corners) + np.array([0.1, -0.05, 0.0])
    return out


def _room_arrivals(rng: np.random.Generator, room: np.ndarray, n: int) -> np.ndarray:
    x = rng.uniform([-3.5, -3.0, 0.3], [3.5, 3.0, 2.7], size=(n, 3))
    d = np.linalg.norm(x[:, None, :] - room[None], axis=2)
    out: np.ndarray = (d + rng.normal(size=d.shape) * 0.05) / 299_792_458.0
    return out


@pytest.mark.parametrize(
    ("s", "radius_m", "range_m"),
    [(5, 0.4, (0.04, 0.4)), (6, 0.25, (0.03, 0.25)), (8, 0.25, (0.25, 1.0)), (6, 0.25, (1, 5))],
)
def test_agrees_with_the_independent_reference(
    s: int, radius_m: float, range_m: tuple[float, float]
) -> None:
    """Inside the hull, near and far: the kernel and the textbook scan + LM reach the same
    solution (to a fifth of its std) on almost every packet, and the kernel's fit is never
    worse beyond the LM's stopping tolerance, or the consistency margin where it prefers the
    exterior solution."""
    rng = np.random.default_rng(s)
    rec = thomson_layout_m(s, radius_m)
    p = simulate(rng, rec, 60, range_m=range_m, noise_ticks=2.0)
    sigma = 2.0 * TICK_S
    ours = solve(p.arrivals_s, rec, sigma_s=sigma)
    ref = solve_scan_lm(p.arrivals_s, rec, sigma_s=sigma)
    assert ours.ok.all()
    assert ref.ok.all()
    same = angle_error_rad(ours.direction, ref.direction) < 0.2 * ours.angle_std_rad
    assert same.mean() > 0.9
    # χ² = n (residual / σ)²: ours within the LM's stopping tolerance of the reference's, or,
    # where it keeps an exterior solution that fits as well (Δχ² ≤ 4: the farthest
    # consistent solution wins), within that; it then widens its covariance by the other
    chi2_ours = ours.receivers_used * (ours.residual_s / sigma) ** 2
    chi2_ref = ref.receivers_used * (ref.residual_s / sigma) ** 2
    assert np.all(chi2_ours <= chi2_ref + CONSISTENT_SIGMA2 + 0.1)
    assert np.mean(chi2_ours <= chi2_ref + 0.1) > 0.8


def test_room_array_agrees_with_the_reference() -> None:
    """Anchors fixed around a room, the tag inside: positions within a few cm of the
    reference's and of the truth's noise level."""
    room = _room()
    rng = np.random.default_rng(9)
    t = _room_arrivals(rng, room, 80)
    sigma = 0.05 / 299_792_458.0
    ours = solve(t, room, sigma_s=sigma)
    ref = solve_scan_lm(t, room, sigma_s=sigma)
    assert ours.ok.all()
    gap = np.linalg.norm(ours.position_m - ref.position_m, axis=1)
    assert np.median(gap) < 0.005
    assert np.mean(gap < 0.05) > 0.95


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


@pytest.mark.parametrize(
    ("mu", "sd", "w", "hi"),
    [
        (0.3, 0.9, 0.3, 4.0),  # a far emitter, four receivers: the prior dominates
        (-1.5, 2.0, 0.0, 4.0),  # censored at the plane wave
        (2.8, 0.38, 2.8, 4.0),  # near field: the likelihood dominates
        (1.0, 10.0, 0.6, 4.0),  # the data say nothing: the prior on [lo, hi]
        (12.0, 3.0, 12.0, 50.0),  # inside the array
        (0.5, 0.05, 0.52, 4.0),  # narrow
    ],
)
def test_prior_spread_is_the_posterior_second_moment(
    mu: float, sd: float, w: float, hi: float
) -> None:
    """``_prior_spread``: E[(W - w)²] under N(mu, sd²) × the range prior (∝ 1/W² on
    [1/50, hi]), against adaptive quadrature (scipy), to 1 % (or 1e-4 sd²)."""
    from scipy.integrate import quad

    lo = 1.0 / 50.0

    def dens(x: float) -> float:
        return float(np.exp(-0.5 * ((x - mu) / sd) ** 2) / (x * x))

    pts = [p for p in (mu, w) if lo < p < hi]
    z = quad(dens, lo, hi, points=pts or None, limit=200)[0]
    m2 = quad(lambda x: dens(x) * (x - w) ** 2, lo, hi, points=pts or None, limit=200)[0]
    want = min(m2 / z, sd * sd)
    got = _prior_spread(mu, sd * sd, w, lo, hi)
    assert abs(got - want) <= 0.01 * want + 1e-4 * sd * sd
