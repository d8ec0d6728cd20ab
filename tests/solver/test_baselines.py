"""The paper's baselines: Nelder-Mead on TDoA residuals, and ToA."""

from __future__ import annotations

import numpy as np

from tests.solver.simdata import simulate
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.solver import solve
from uwb_companion.solver.bounds import angle_error_rad, direction_nees, position_crlb_m2
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S, TICK_S


def test_nelder_mead_baseline_behaves_like_the_paper() -> None:
    """Mostly right directions, some non-convergence and absurd ranges; ok = converged."""
    rng = np.random.default_rng(5)
    rec = thomson_layout_m(5, 0.2)
    p = simulate(rng, rec, 80, range_m=(1.0, 10.0), noise="uniform", noise_ticks=5)
    sigma = np.sqrt(10.0) * TICK_S
    nm = solve(p.arrivals_s, rec, sigma_s=sigma, method="nelder-mead", max_range_m=np.inf)
    ours = solve(p.arrivals_s, rec, sigma_s=sigma)
    assert 0.5 < nm.ok.mean() < 1.0  # some runs do not converge
    assert np.all(np.isnan(nm.direction[~nm.ok]))
    e_nm = angle_error_rad(nm.direction[nm.ok], p.directions[nm.ok])
    e_ours = angle_error_rad(ours.direction, p.directions)
    assert np.median(e_nm) < np.radians(15)
    assert np.sqrt(np.mean(e_ours**2)) < np.sqrt(np.mean(e_nm**2))
    assert ours.ok.all()
    # the covariance fields are filled the same way as the default method's
    assert np.all(np.isfinite(nm.covariance_m2[nm.ok]))
    clamped = solve(p.arrivals_s[:10], rec, sigma_s=sigma, method="nelder-mead", max_range_m=20.0)
    assert np.all(clamped.range_m[clamped.ok] <= 20.0)


def test_nelder_mead_noise_free_and_bad_rows() -> None:
    rec = thomson_layout_m(6, 0.25)
    x = np.array([[1.0, 0.5, -0.3], [0.6, -0.2, 0.1]])
    t = np.linalg.norm(x[:, None, :] - rec[None], axis=2) / SPEED_OF_LIGHT_M_S
    t = np.vstack([t, np.full((1, 6), np.nan)])
    sol = solve(t, rec, sigma_s=0.1 * TICK_S, method="nelder-mead")
    assert list(sol.ok) == [True, True, False]
    u = x / np.linalg.norm(x, axis=1, keepdims=True)
    assert np.all(angle_error_rad(sol.direction[:2], u) < 1e-2)


def test_toa_baseline_is_efficient() -> None:
    rng = np.random.default_rng(6)
    rec = thomson_layout_m(5, 0.25)
    p = simulate(rng, rec, 2000, range_m=(1.0, 10.0), noise="none")
    sigma = 5.0 * TICK_S
    d = np.linalg.norm(p.emitters_m[:, None, :] - rec[None], axis=2)
    t = d / SPEED_OF_LIGHT_M_S + rng.normal(size=d.shape) * sigma
    t[0, :2] = np.nan  # 3 receivers: not ok
    sol = solve(t, rec, sigma_s=sigma, method="toa")
    assert not sol.ok[0]
    assert sol.ok[1:].all()
    err = (sol.position_m - p.emitters_m)[1:]
    # ToA ranges are as good at 10 m as at 1 m: |error|² averages the bound's trace
    crlb = position_crlb_m2(p.emitters_m, rec, sigma)  # TDoA bound: ToA is at least as good
    assert np.mean((err**2).sum(axis=1)) < np.mean(np.trace(crlb, axis1=1, axis2=2)[1:])
    assert np.mean(np.abs(sol.range_m[1:] - p.ranges_m[1:])) < 0.05
    assert sol.range_valid[1:].mean() > 0.9
    z = (sol.range_m - p.ranges_m)[1:] / sol.range_std_m[1:]
    assert 0.8 < float(np.mean(z**2)) < 1.25
    nees = direction_nees(sol, p.directions)[1:]
    assert 1.7 < float(np.mean(nees)) < 2.4


def test_the_methods_table_is_the_one_list_of_methods() -> None:
    """The config type, the replay and campaign choices name the table's methods."""
    import argparse
    import typing

    from uwb_companion.commands import replay as replay_cmd
    from uwb_companion.config import SolverConfig
    from uwb_companion.sim.campaign import solvers as campaign_solvers
    from uwb_companion.solver import FLIGHT_METHODS, METHODS, Method

    hints = typing.get_type_hints(SolverConfig)
    assert typing.get_args(hints["method"]) == FLIGHT_METHODS
    assert set(FLIGHT_METHODS) == {m for m, spec in METHODS.items() if spec.flight}
    assert "scan-lm" in METHODS
    assert set(campaign_solvers.SOLVERS) <= set(METHODS)
    assert campaign_solvers.SolverName is Method
    parser = argparse.ArgumentParser()
    replay_cmd.add_arguments(parser)
    action = next(a for a in parser._actions if a.dest == "solver")
    assert tuple(action.choices or ()) == FLIGHT_METHODS


def test_scan_lm_is_a_method() -> None:
    rec = thomson_layout_m(5, 0.4)
    x = np.array([[0.1, -0.05, 0.08], [2.0, 1.0, -0.5]])
    t = np.linalg.norm(x[:, None, :] - rec[None], axis=2) / SPEED_OF_LIGHT_M_S
    sol = solve(t, rec, sigma_s=0.1 * TICK_S, method="scan-lm")
    assert sol.ok.all()
    np.testing.assert_allclose(sol.position_m, x, atol=1e-3)
