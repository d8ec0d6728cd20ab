"""Receiver delay calibration against the simulator: the issue's targets, measured.

    .venv/bin/python benchmarks/bench_calibration.py [--quick] [--seeds N]

For each seed: true offsets U(-60, 60) ticks on the 5-receiver Thomson layout (radius 0.25 m),
``dw1000-measured`` noise, packets from :class:`uwb_companion.sim.swarm.Swarm`.

- surveyed: 2,000 packets of 4 hovering neighbours (1-10 m) with the truth positions;
  target: every offset within 2 ticks.
- self-calibration: a 60 s yaw sweep (``own_motion = "yaw-sweep"``: 360° per 20 s, ±10° pitch)
  with 1 and with 3 hovering neighbours (2-5 m); target: every offset within 3 ticks.
- direction RMS: fresh packets (hover, 4 neighbours, 1-10 m) solved with
  ``uwb_companion.solver.solve`` using the estimated offsets vs the true offsets; target:
  within 10 % (ratio <= 1.10).
- guard: a static drone, a hovering drone (no sweep) and a 5 s sweep must be refused.
- one run through CAN frames and an MCAP file (the command's path) for the timing.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from uwb_companion.calibration import CalibrationError, calibrate_self, calibrate_surveyed
from uwb_companion.calibration.inputs import ArrivalArrays, arrival_arrays
from uwb_companion.config import SimConfig
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.sim.swarm import SimPacket, Swarm
from uwb_companion.solver import solve
from uwb_companion.timebase import TICK_S

REC = thomson_layout_m(5, 0.25)


def _packets(cfg: SimConfig, off: np.ndarray, seed: int, duration_s: float) -> list[SimPacket]:
    sw = Swarm(cfg, REC, offsets_ticks=off, rng=np.random.default_rng(seed))
    return [p for p in sw.advance(int(duration_s * 1e9)) if not p.lost]


def _arrays(pk: list[SimPacket]) -> tuple[ArrivalArrays, np.ndarray, np.ndarray]:
    arr = arrival_arrays([p.arrival for p in pk], REC.shape[0])
    truth = np.array([p.position_body_m for p in pk])
    t = (arr.host_time_ns - arr.host_time_ns[0]).astype(np.float64) * 1e-9
    return arr, truth, t


def _direction_rms_deg(arr: ArrivalArrays, truth: np.ndarray, offsets: np.ndarray) -> float:
    sol = solve((arr.ticks - offsets[None, :]) * TICK_S, REC, sigma_s=10 * TICK_S)
    u = truth / np.linalg.norm(truth, axis=1, keepdims=True)
    c = np.clip(np.sum(sol.direction * u, axis=1), -1.0, 1.0)[sol.ok]
    return float(np.sqrt(np.mean(np.degrees(np.arccos(c)) ** 2)))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="3 seeds, no MCAP run")
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    seeds = list(range(1, (3 if args.quick else args.seeds) + 1))
    base = SimConfig(noise="dw1000-measured", motion="hover", rate_hz=10.0)
    surveyed_cfg = dataclasses.replace(
        base, neighbours=4, distance_min_m=1.0, distance_max_m=10.0, own_motion="hover"
    )
    rows: dict[str, list[float]] = {}
    times: dict[str, list[float]] = {}
    ratios: list[float] = []
    print(f"seeds {seeds[0]}..{seeds[-1]}; offsets U(-60, 60) ticks; dw1000-measured noise")
    for seed in seeds:
        rng = np.random.default_rng(1000 + seed)
        off: np.ndarray = np.asarray(rng.uniform(-60.0, 60.0, REC.shape[0]), dtype=np.float64)
        rel = off - off[0]
        # surveyed, 2000 packets
        arr, truth, _ = _arrays(_packets(surveyed_cfg, off, seed, 60.0))
        n = min(2000, len(arr))
        t0 = time.perf_counter()
        r = calibrate_surveyed(arr.ticks[:n], REC, truth[:n])
        times.setdefault("surveyed", []).append(time.perf_counter() - t0)
        rows.setdefault("surveyed", []).append(float(np.max(np.abs(r.offsets_ticks - rel))))
        # direction RMS on fresh packets
        arr_t, truth_t, _ = _arrays(_packets(surveyed_cfg, off, seed + 500, 50.0))
        d_true = _direction_rms_deg(arr_t, truth_t, off)
        for nb in (1, 3):
            cfg = dataclasses.replace(
                base, neighbours=nb, distance_min_m=2.0, distance_max_m=5.0, own_motion="yaw-sweep"
            )
            arr_s, _, t = _arrays(_packets(cfg, off, seed, 60.0))
            key = f"self, {nb} neighbour{'s' if nb > 1 else ''}"
            t0 = time.perf_counter()
            try:
                rs = calibrate_self(
                    arr_s.ticks,
                    REC,
                    emitter_ids=arr_s.emitter_ids,
                    times_s=t,
                    window_s=1.0,
                    range_model="per-emitter",
                )
            except CalibrationError as exc:
                print(f"  seed {seed} {key}: refused: {exc}")
                rows.setdefault(key, []).append(float("inf"))
                continue
            times.setdefault(key, []).append(time.perf_counter() - t0)
            rows.setdefault(key, []).append(float(np.max(np.abs(rs.offsets_ticks - rel))))
            print(
                f"  seed {seed} {key}: worst error {rows[key][-1]:.2f} ticks, max std "
                f"{float(np.max(rs.offsets_std_ticks)):.2f}, condition {rs.condition_number:.3g}"
            )
            if nb == 1:
                d_est = _direction_rms_deg(arr_t, truth_t, rs.offsets_ticks)
                ratios.append(d_est / d_true)
    print()
    print(f"{'case':<22} {'target':>7} {'median':>8} {'worst':>8} {'within':>8} {'time s':>7}")
    for key, errs in rows.items():
        target = 2.0 if key == "surveyed" else 3.0
        ok = sum(e <= target for e in errs)
        med_t = statistics.median(times.get(key, [float("nan")]))
        print(
            f"{key:<22} {target:>7.1f} {statistics.median(errs):>8.2f} {max(errs):>8.2f} "
            f"{ok:>4d}/{len(errs):<3d} {med_t:>7.2f}"
        )
    print(
        f"direction RMS, self-calibrated (1 neighbour) / true offsets: median "
        f"{statistics.median(ratios):.3f}, worst {max(ratios):.3f} (target <= 1.10)"
    )
    # the guard
    print()
    rng = np.random.default_rng(7)
    off_g: np.ndarray = np.asarray(rng.uniform(-60.0, 60.0, REC.shape[0]), dtype=np.float64)
    for name, kw, dur in (
        ("static drone", {"own_motion": "static"}, 60.0),
        ("hovering drone", {"own_motion": "hover"}, 60.0),
        ("5 s of sweep", {"own_motion": "yaw-sweep"}, 5.0),
    ):
        cfg = dataclasses.replace(
            base,
            neighbours=1,
            distance_min_m=2.0,
            distance_max_m=5.0,
            **kw,  # type: ignore[arg-type]
        )
        arr_g, _, t = _arrays(_packets(cfg, off_g, 7, dur))
        try:
            calibrate_self(arr_g.ticks, REC, emitter_ids=arr_g.emitter_ids, times_s=t)
            print(f"guard, {name}: NOT refused")
        except CalibrationError as exc:
            print(f"guard, {name}: refused (condition number {exc.condition_number:.3g})")
    if not args.quick:
        _mcap_run()
    return 0


def _mcap_run() -> None:
    from tests.calibration.recording import record_sweep, sweep_config
    from uwb_companion.calibration.inputs import arrival_arrays as arrays_of
    from uwb_companion.commands.calibrate import _read_sets

    off_m = np.array([-31.0, 55.0, 12.0, -58.0, 40.0])
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        path = record_sweep(Path(d), sweep_config(neighbours=3), off_m, duration_s=60.0)
        t1 = time.perf_counter()
        sets, _, _, _ = _read_sets([path], 0x300, 20_000_000)
        arr = arrays_of(sets, 5)
        t2 = time.perf_counter()
        t = (arr.host_time_ns - arr.host_time_ns[0]) * 1e-9
        r = calibrate_self(arr.ticks, REC, emitter_ids=arr.emitter_ids, times_s=t)
        t3 = time.perf_counter()
    err = float(np.max(np.abs(r.offsets_ticks - (off_m - off_m[0]))))
    print(
        f"\nMCAP path, 60 s sweep, 3 neighbours, {len(arr)} sets: record {t1 - t0:.1f} s, "
        f"read+assemble {t2 - t1:.2f} s, self-calibration {t3 - t2:.2f} s, worst error "
        f"{err:.2f} ticks"
    )


if __name__ == "__main__":
    raise SystemExit(main())
