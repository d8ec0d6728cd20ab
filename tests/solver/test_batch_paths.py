"""The default method's execution paths agree to the bit.

``solve`` runs one compiled function per row, so its rows cannot depend on the batch; these
tests check that anyway, and check the Python reference (``solve_reference``, the oracle the
compiled kernel is tested against in ``test_compiled.py``) the same way over its own paths:
the one-packet path (Python floats), the batched path ((s, N) arrays), its scalar LM tail and
its chunking of large batches."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np
import pytest

from tests.solver.simdata import simulate
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import Solutions
from uwb_companion.solver import _kernel, solve
from uwb_companion.solver.default import CHUNK_ROWS, SCALAR_ROWS, solve_reference
from uwb_companion.timebase import TICK_S

SIGMA_S = 6 * TICK_S
Solver = Callable[..., Solutions]


def _reference(t: np.ndarray, rec: np.ndarray, *, sigma_s: float) -> Solutions:
    return solve_reference(t, rec, sigma_s=sigma_s, max_range_m=50.0)


SOLVERS = pytest.mark.parametrize("solver", [solve, _reference], ids=["compiled", "reference"])


def _assert_rows_equal(a: Solutions, b: Solutions, rows: np.ndarray) -> None:
    for f in dataclasses.fields(Solutions):
        np.testing.assert_array_equal(
            getattr(a, f.name)[rows], getattr(b, f.name), err_msg=f.name, strict=True
        )


def _messy(s: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    rec = thomson_layout_m(s, 0.25)
    p = simulate(
        rng,
        rec,
        n,
        range_m=(0.3, 12.0),
        noise_ticks=6.0,
        miss_probability=0.1,
        nlos_fraction=0.06,
        nlos_delay_m=0.5,
    )
    return p.arrivals_s, rec


@SOLVERS
def test_chunked_batch_matches_rows_alone(solver: Solver) -> None:
    """A batch bigger than one chunk of the reference: rows on both sides of the chunk
    boundary, alone."""
    t, rec = _messy(6, CHUNK_ROWS + 300, 21)
    full = solver(t, rec, sigma_s=SIGMA_S)
    for i in (0, CHUNK_ROWS - 1, CHUNK_ROWS, CHUNK_ROWS + 299, *range(1, CHUNK_ROWS, 411)):
        _assert_rows_equal(full, solver(t[i : i + 1], rec, sigma_s=SIGMA_S), np.array([i]))
    sl = slice(CHUNK_ROWS - 40, CHUNK_ROWS + 40)
    _assert_rows_equal(full, solver(t[sl], rec, sigma_s=SIGMA_S), np.arange(t.shape[0])[sl])


@SOLVERS
@pytest.mark.parametrize("s", [4, 5, 8])
def test_every_batch_size_gives_the_same_rows(solver: Solver, s: int) -> None:
    """Batch sizes around the reference's scalar/batched switch and its LM's scalar tail."""
    t, rec = _messy(s, 200, 30 + s)
    full = solver(t, rec, sigma_s=SIGMA_S)
    sizes = (1, 2, SCALAR_ROWS, SCALAR_ROWS + 1, _kernel.LM_SCALAR_ROWS + 1, 37, 64)
    for n in sizes:
        for i0 in (0, 101):
            rows = np.arange(i0, i0 + n)
            _assert_rows_equal(full, solver(t[rows], rec, sigma_s=SIGMA_S), rows)


@SOLVERS
def test_few_good_rows_in_a_bigger_batch(solver: Solver) -> None:
    """A batch with at most SCALAR_ROWS usable rows among unusable ones (the batched entry
    point handing them to the one-packet path) and an all-bad batch."""
    t, rec = _messy(6, 40, 5)
    full = solver(t, rec, sigma_s=SIGMA_S)
    mixed = np.full_like(t, np.nan)
    good = np.array([3, 17, 30])
    mixed[good] = t[good]
    mixed[5, :3] = t[5, :3]  # three receivers: ok = False, receivers_used = 3
    sol = solver(mixed, rec, sigma_s=SIGMA_S)
    _assert_rows_equal(
        full,
        Solutions(**{f.name: getattr(sol, f.name)[good] for f in dataclasses.fields(Solutions)}),
        good,
    )
    assert not sol.ok[np.setdiff1d(np.arange(40), good)].any()
    assert sol.receivers_used[5] == 3
    assert sol.receivers_used[0] == 0
    assert np.isnan(sol.direction[5]).all()
    bad = solver(np.full((SCALAR_ROWS + 3, 6), np.nan), rec, sigma_s=SIGMA_S)
    assert not bad.ok.any()
    assert bad.direction.shape == (SCALAR_ROWS + 3, 3)
    small = solver(np.full((2, 6), np.nan), rec, sigma_s=SIGMA_S)
    for f in dataclasses.fields(Solutions):
        np.testing.assert_array_equal(
            getattr(small, f.name), getattr(bad, f.name)[:2], err_msg=f.name, strict=True
        )


def test_geometry_is_cached_per_layout() -> None:
    rec = thomson_layout_m(6, 0.25)
    g = _kernel.geometry_for(rec)
    assert _kernel.geometry_for(rec.copy()) is g
    moved = rec.copy()
    moved[2, 0] += 0.01
    g2 = _kernel.geometry_for(moved)
    assert g2 is not g
    assert g2.px == [float(v) for v in moved[:, 0]]
    assert not g.cx.flags.writeable
    t, _ = _messy(6, 10, 8)
    a = _reference(t, moved, sigma_s=SIGMA_S)
    b = _reference(t, rec, sigma_s=SIGMA_S)
    assert not np.array_equal(a.direction, b.direction)
    a = solve(t, moved, sigma_s=SIGMA_S)
    b = solve(t, rec, sigma_s=SIGMA_S)
    assert not np.array_equal(a.direction, b.direction)
