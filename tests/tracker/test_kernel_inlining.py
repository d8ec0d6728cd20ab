"""The tracker kernels' per-component helpers: inlined into their callers (``@jit(inline=True)``,
still cached) and, for the Joseph-form and copy helpers, working on the stacks and an index
instead of a view of one component (docs/tracker.md, "Cost": the views' reference counts were
28 % of the compiled code's samples)."""

from __future__ import annotations

from typing import Any

import numpy as np

from uwb_companion._jit import jit
from uwb_companion.tracker.kernels import _ekf, _fuse, _own, _track
from uwb_companion.tracker.kernels._layout import STATE_DIM

_INLINED: tuple[Any, ...] = (  # the dispatchers (typed as their functions)
    _ekf._a_minus_khp,
    _ekf._minus_mkt,
    _ekf._symmetrise,
    _ekf._normalise,
    _ekf._finite_state,
    _ekf._inv3,
    _ekf._commit,
    _ekf._predict,
    _track._note_own,
    _own._bracket,
    _own._own_velocity_at,
    _fuse._known_range_rate,
)


def _twice(x: float) -> float:
    return 2.0 * x


def test_jit_inline_option_inlines_and_keeps_the_cache() -> None:
    inlined, plain = jit(inline=True)(_twice), jit(_twice)
    assert inlined.targetoptions["inline"] == "always"  # type: ignore[attr-defined]
    assert "inline" not in plain.targetoptions  # type: ignore[attr-defined]
    for d in (inlined, plain):
        assert type(d._cache).__name__ == "FunctionCache"  # type: ignore[attr-defined]
        assert d(1.5) == 3.0


def test_per_component_helpers_are_inlined() -> None:
    for d in _INLINED:
        assert d.targetoptions.get("inline") == "always", d.py_func.__name__
    assert "inline" not in _ekf._bearing_update.targetoptions  # type: ignore[attr-defined]


def test_joseph_helpers_write_only_the_indexed_component() -> None:
    rng = np.random.default_rng(4)
    n, k, d = 3, 1, 2
    P = rng.normal(size=(n, STATE_DIM, STATE_DIM))
    K = rng.normal(size=(STATE_DIM, STATE_DIM))
    HP = rng.normal(size=(STATE_DIM, STATE_DIM))
    M = rng.normal(size=(STATE_DIM, STATE_DIM))
    Pn = np.full((n, STATE_DIM, STATE_DIM), 7.0)
    _ekf._a_minus_khp(P, K, HP, d, Pn, k)
    a = P[k] - K[:, :d] @ HP[:d]
    np.testing.assert_allclose(Pn[k], a, rtol=1e-12, atol=1e-12)
    assert (Pn[0] == 7.0).all()
    assert (Pn[2] == 7.0).all()
    _ekf._minus_mkt(Pn, k, M, K, d)
    j = a - M[:, :d] @ K[:, :d].T
    upper = np.triu(j)
    np.testing.assert_allclose(Pn[k], upper + np.triu(upper, 1).T, rtol=1e-12, atol=1e-12)
    assert (Pn[0] == 7.0).all()


def test_commit_copies_the_kept_components_in_order() -> None:
    rng = np.random.default_rng(5)
    nc = 4
    x, P, lw = np.zeros((nc, STATE_DIM)), np.zeros((nc, STATE_DIM, STATE_DIM)), np.zeros(nc)
    xn = rng.normal(size=(nc, STATE_DIM))
    Pn = rng.normal(size=(nc, STATE_DIM, STATE_DIM))
    lwn = np.log(np.array([0.1, 0.2, 0.3, 0.4]))
    keep = np.array([True, False, True, True])
    assert _ekf._commit(x, P, lw, nc, xn, Pn, lwn, keep) == 3
    assert (x[:3] == xn[keep]).all()
    assert (P[:3] == Pn[keep]).all()
    np.testing.assert_allclose(np.exp(lw[:3]), np.array([0.1, 0.3, 0.4]) / 0.8, rtol=1e-12)
