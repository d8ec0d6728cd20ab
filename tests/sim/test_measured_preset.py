"""The ``dw1000-measured`` preset reproduces the UTIL static tests it was fitted on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from uwb_companion.sim.noise import noise_model, simulate_receptions
from uwb_companion.timebase import TICK_M

LOS = ("angleT1", "distT1", "distT6", "distT12")
NLOS = "metal-anTag-data1"
PAIR = np.array([[0.0, 0.0, 0.0], [0.3, 0.0, 0.0]])


def _errors_ticks(static: Path, name: str) -> np.ndarray:
    data = np.genfromtxt(static / f"{name}_data.csv", delimiter=",", names=True)
    pose: dict[str, np.ndarray] = {}
    for line in (static / f"{name}_pose.txt").read_text().splitlines():
        if line.strip():
            k, *v = line.split(",")
            pose[k] = np.array([float(x) for x in v])
    true_m = np.linalg.norm(pose["tag_p"] - pose["an2_p"]) - np.linalg.norm(
        pose["tag_p"] - pose["an1_p"]
    )
    x = data["tdoa12"]
    out: np.ndarray = (x[np.isfinite(x)] - true_m) / TICK_M
    return out


def _robust_sigma(x: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(x - np.median(x))))


def _sim_tdoa(n: int, nlos_first: bool, seed: int) -> np.ndarray:
    """TDoA (ticks) of two receptions with the preset; the first one NLOS if asked."""
    g = np.random.default_rng(seed)
    e = np.tile([[5.0, 0.0, 0.0]], (n, 1))
    los = noise_model("dw1000-measured")
    a = simulate_receptions(
        e, PAIR[:1], noise_model("dw1000-measured", nlos_fraction=1.0) if nlos_first else los, g
    )
    b = simulate_receptions(e, PAIR[1:], los, g)
    out: np.ndarray = a.error_ticks[:, 0] - b.error_ticks[:, 0]
    return out


def test_los_scatter_and_tail_match_the_data(util_data: Path) -> None:
    static = util_data / "util_static"
    r = np.concatenate([(e := _errors_ticks(static, n)) - np.median(e) for n in LOS])
    sim = _sim_tdoa(200_000, nlos_first=False, seed=1)
    s_data, s_sim = _robust_sigma(r), _robust_sigma(sim)
    assert s_sim == pytest.approx(s_data, rel=0.05)
    assert np.std(sim) == pytest.approx(np.std(r), rel=0.10)
    tail_data = np.mean(np.abs(r) > 3 * s_data)
    tail_sim = np.mean(np.abs(sim) > 3 * s_sim)
    assert tail_sim == pytest.approx(tail_data, abs=0.006)


def test_nlos_excess_and_gross_errors_match_the_data(util_data: Path) -> None:
    x = -_errors_ticks(util_data / "util_static", NLOS)  # the blocked an1 reception is late
    sim = _sim_tdoa(200_000, nlos_first=True, seed=2)
    assert np.median(sim) == pytest.approx(np.median(x), rel=0.05)
    s_data, s_sim = _robust_sigma(x), _robust_sigma(sim)
    assert s_sim == pytest.approx(s_data, rel=0.15)
    gross_data = np.mean(np.abs(x - np.median(x)) > 8 * s_data)
    gross_sim = np.mean(np.abs(sim - np.median(sim)) > 8 * s_sim)
    assert gross_sim == pytest.approx(gross_data, abs=0.003)
    for q in (5, 25, 75, 95):  # the shape of the NLOS delay, not only its median
        assert np.percentile(sim, q) == pytest.approx(np.percentile(x, q), abs=4.0)
    assert np.mean(sim < 0) < 0.005  # NLOS only delays (the data: never below 0)
