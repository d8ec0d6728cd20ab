"""The calibration estimator on synthetic data with known offsets."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tests.calibration import synth
from uwb_companion.calibration import (
    CalibrationError,
    CalibrationOptions,
    calibrate_self,
    calibrate_surveyed,
)
from uwb_companion.timebase import TICK_M

REC = synth.RECEIVERS_M


def _offsets(rng: np.random.Generator) -> np.ndarray:
    out: np.ndarray = np.asarray(rng.uniform(-60.0, 60.0, REC.shape[0]), dtype=np.float64)
    return out


def test_surveyed_noise_free_is_exact_in_the_gauge() -> None:
    rng = np.random.default_rng(1)
    off = _offsets(rng)
    pos = synth.random_positions(rng, 300, 1.0, 8.0)
    arr = synth.arrivals(pos, off, rng, sigma_ticks=0.0)
    r = calibrate_surveyed(arr, REC, pos)
    assert r.offsets_ticks[0] == 0.0  # the gauge
    assert r.offsets_std_ticks[0] == 0.0
    np.testing.assert_allclose(r.offsets_ticks, off - off[0], atol=0.1)  # rounding only
    assert r.mode == "surveyed"
    assert r.residual_after_rms_ticks < 0.5 < r.residual_before_rms_ticks


def test_surveyed_2000_packets_within_2_ticks_and_honest_std() -> None:
    rng = np.random.default_rng(2)
    off = _offsets(rng)
    pos = synth.random_positions(rng, 2000, 1.0, 10.0)
    arr = synth.arrivals(pos, off, rng, sigma_ticks=10.0)
    r = calibrate_surveyed(arr, REC, pos)
    err = r.offsets_ticks - (off - off[0])
    assert np.max(np.abs(err)) < 2.0
    assert np.all(np.abs(err[1:]) < 5 * r.offsets_std_ticks[1:])
    assert 8.5 < r.sigma_ticks < 11.5
    assert r.condition_number < 100
    assert r.residual_after_rms_ticks < r.residual_before_rms_ticks


def test_a_common_delay_changes_nothing() -> None:
    rng = np.random.default_rng(3)
    off = _offsets(rng)
    pos = synth.random_positions(rng, 400, 1.0, 6.0)
    arr = synth.arrivals(pos, off, rng)
    a = calibrate_surveyed(arr, REC, pos)
    b = calibrate_surveyed(arr + 1234.0, REC, pos, initial_offsets_ticks=np.full(5, 17.0))
    np.testing.assert_allclose(a.offsets_ticks, b.offsets_ticks, atol=1e-6)


def test_nlos_receptions_are_down_weighted() -> None:
    rng = np.random.default_rng(4)
    off = _offsets(rng)
    pos = synth.random_positions(rng, 1500, 1.0, 8.0)
    arr = synth.arrivals(pos, off, rng, nlos_fraction=0.1, nlos_mean_ticks=150.0)
    robust = calibrate_surveyed(arr, REC, pos)
    plain = calibrate_surveyed(arr, REC, pos, options=CalibrationOptions(robust="none"))
    e_robust = np.max(np.abs(robust.offsets_ticks - (off - off[0])))
    e_plain = np.max(np.abs(plain.offsets_ticks - (off - off[0])))
    assert robust.receptions_rejected > 0.03 * robust.receptions_used
    assert e_robust < 2.0
    assert e_robust < e_plain


def test_surveyed_refines_receiver_positions() -> None:
    rng = np.random.default_rng(5)
    off = _offsets(rng)
    true_rec = REC + rng.normal(0.0, 0.01, REC.shape)
    pos = synth.random_positions(rng, 3000, 0.8, 3.0)
    arr = synth.arrivals(pos, off, rng, sigma_ticks=3.0, receivers_m=true_rec)
    r = calibrate_surveyed(
        arr, REC, pos, options=CalibrationOptions(refine_positions=True, position_prior_m=0.05)
    )
    assert r.receivers_std_m is not None

    def shape_error(est: np.ndarray) -> float:
        # a common translation is not observable (every packet's origin absorbs it)
        d = est - true_rec
        return float(np.max(np.linalg.norm(d - d.mean(axis=0), axis=1)))

    assert shape_error(r.receivers_m) < 0.3 * shape_error(REC)
    assert np.max(np.abs(r.offsets_ticks - (off - off[0]))) < 2.0


@pytest.mark.parametrize("range_model", ["per-emitter", "far"])
def test_self_calibration_yaw_sweep_within_3_ticks(range_model: str) -> None:
    rng = np.random.default_rng(6)
    off = _offsets(rng)
    t, pos = synth.yaw_sweep(60.0, 10.0)
    arr = synth.arrivals(pos, off, rng, sigma_ticks=8.0)
    r = calibrate_self(
        arr,
        REC,
        times_s=t,
        window_s=1.0,
        range_model=range_model,  # type: ignore[arg-type]
    )
    err = r.offsets_ticks - (off - off[0])
    assert np.max(np.abs(err)) < 3.0, err
    assert r.mode == "self"
    assert r.offsets_ticks[0] == 0.0
    assert r.residual_after_rms_ticks < 0.5 * r.residual_before_rms_ticks
    if range_model == "per-emitter":
        assert 1.5 < r.emitter_ranges_m[0] < 6.0  # the neighbour is at 3.04 m


def test_self_calibration_per_packet_directions_runs_with_a_note() -> None:
    rng = np.random.default_rng(7)
    off = _offsets(rng)
    _, pos = synth.yaw_sweep(30.0, 20.0)
    arr = synth.arrivals(pos, off, rng, sigma_ticks=3.0)
    r = calibrate_self(arr, REC, range_model="known", ranges_m=np.linalg.norm(pos, axis=1))
    assert np.max(np.abs(r.offsets_ticks - (off - off[0]))) < 3.0
    assert any("per packet" in n for n in r.notes)


def test_refuses_too_few_packets() -> None:
    rng = np.random.default_rng(8)
    pos = synth.random_positions(rng, 20, 1.0, 5.0)
    arr = synth.arrivals(pos, _offsets(rng), rng)
    with pytest.raises(CalibrationError, match="too few packets"):
        calibrate_surveyed(arr, REC, pos)


def test_refuses_a_receiver_never_heard() -> None:
    rng = np.random.default_rng(9)
    pos = synth.random_positions(rng, 300, 1.0, 5.0)
    arr = synth.arrivals(pos, _offsets(rng), rng)
    arr[:, 3] = np.nan
    with pytest.raises(CalibrationError, match="receiver 3: 0"):
        calibrate_surveyed(arr, REC, pos)


def test_refuses_narrow_directions_with_the_condition_number() -> None:
    rng = np.random.default_rng(10)
    off = _offsets(rng)
    t, pos = synth.yaw_sweep(60.0, 10.0, turns=0.02, pitch_deg=1.0)  # 7° of yaw
    arr = synth.arrivals(pos, off, rng)
    with pytest.raises(CalibrationError, match="condition number") as info:
        calibrate_self(arr, REC, times_s=t)
    assert "too narrow" in str(info.value)
    assert info.value.condition_number > 1.0


def test_refuses_a_flat_sweep_that_leaves_vertical_offsets_unknown() -> None:
    rng = np.random.default_rng(11)
    off = _offsets(rng)
    t, pos = synth.yaw_sweep(30.0, 10.0, neighbour_ned_m=(3.0, 0.0, 0.0), pitch_deg=0.0)
    arr = synth.arrivals(pos, off, rng)
    with pytest.raises(CalibrationError, match="condition number"):
        calibrate_self(arr, REC, times_s=t)


def test_input_validation() -> None:
    with pytest.raises(ValueError, match="receivers_m"):
        calibrate_surveyed(np.zeros((10, 5)), np.zeros((4, 3)), np.zeros((10, 3)))
    with pytest.raises(ValueError, match="emitters_body_m"):
        calibrate_surveyed(np.zeros((10, 5)), REC, np.zeros((9, 3)))
    with pytest.raises(ValueError, match="at least 4 receivers"):
        calibrate_self(np.zeros((10, 3)), REC[:3])
    with pytest.raises(ValueError, match="ranges_m"):
        calibrate_self(np.zeros((10, 5)), REC, range_model="known")
    with pytest.raises(ValueError, match="max_offset_std_ticks"):
        CalibrationOptions(max_offset_std_ticks=0.0)


@settings(max_examples=15, deadline=None)
@given(
    offsets=st.lists(st.floats(-60, 60), min_size=5, max_size=5),
    seed=st.integers(0, 2**31),
)
def test_surveyed_noise_free_recovery_property(offsets: list[float], seed: int) -> None:
    rng = np.random.default_rng(seed)
    off = np.asarray(offsets)
    pos = synth.random_positions(rng, 120, 0.7, 20.0)
    d = np.linalg.norm(pos[:, None, :] - REC[None], axis=2) / TICK_M
    arr = d + off[None, :] + rng.uniform(0, 1e5, (120, 1))
    r = calibrate_surveyed(arr, REC, pos, options=CalibrationOptions(robust="none"))
    np.testing.assert_allclose(r.offsets_ticks, off - off[0], atol=1e-4)


def test_self_calibration_rejects_nlos() -> None:
    rng = np.random.default_rng(12)
    off = _offsets(rng)
    t, pos = synth.yaw_sweep(60.0, 10.0)
    arr = synth.arrivals(pos, off, rng, sigma_ticks=7.0, nlos_fraction=0.08, nlos_mean_ticks=120.0)
    r = calibrate_self(arr, REC, times_s=t)
    assert r.receptions_rejected > 0.03 * r.receptions_used
    assert np.max(np.abs(r.offsets_ticks - (off - off[0]))) < 3.0
