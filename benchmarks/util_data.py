"""The UTIL TDoA2 flights as a fixed-anchor user would solve them (issue 15 item 4).

Run: ``.venv/bin/python benchmarks/util_data.py`` (``--stride 4`` to solve every 4th set,
``--root DIR`` for another copy of the data, ``--methods reference default``).

The data (UTIL, Zhao et al., IJRR 2024; see ``../shared/data/util/README.md``) are not ours to
redistribute: they are read from ``../shared/data/util`` beside the repository and never copied
into it. Where they are absent, :func:`absent_reason` says so and :func:`load_flight` raises
:class:`UtilDataAbsentError` with that reason; ``main`` prints it and exits 0.

The geometry is the dual of ours: eight Loco Positioning anchors fixed around a room transmit,
one tag on a Crazyflie receives; the TDoA equations are the same as for one emitter (the tag)
heard by eight receivers (the anchors) on one clock. So the anchors are the solver's
``receivers_m`` in the Vicon (world) frame, and the solver's ``position_m`` is the tag's world
position directly.

Arrival sets (:func:`chain_sets`). ``tdoa.csv`` rows are (t_ms, idA, idB, d) with
``d = |p - a_idB| - |p - a_idA|`` metres (sign checked by the dataset's README). A set chains a
run of consecutive TDoA2 pairs ``i -> i+1 mod 8``, each within 6 ms of the previous one and
starting where the previous one ended (``idA`` = the previous ``idB``), at most 7 pairs; the
arrival at anchor ``i+1`` is the arrival at ``i`` plus ``d / c`` (anchor ``i0`` at 0). Any
other row ends the run; runs reaching ≥ 5 anchors are kept. Ground truth: ``pose_gt`` linearly
interpolated at the set's mean pair time (attitude by normalised linear interpolation), plus the
tag antenna's offset ``(−0.01245, 0.00127, 0.0908)`` m in the body frame rotated by it.
``SIGMA_S`` = 5 cm / c.

:func:`evaluate` gives the median and p90 3-D error on the sets where all 8 anchors are present
and on all kept sets (≥ 5), and the fraction ``ok``; a row not ``ok`` counts as an infinite error
(a failure is never silently left out of the median).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from uwb_companion.geometry import quaternion_to_matrix
from uwb_companion.model import Float64Array, Solutions
from uwb_companion.timebase import SPEED_OF_LIGHT_M_S

__all__ = [
    "ANCHORS",
    "DEFAULT_ROOT",
    "FLIGHTS",
    "SIGMA_S",
    "TAG_ANTENNA_BODY_M",
    "Flight",
    "SolveFn",
    "UtilDataAbsentError",
    "UtilSets",
    "absent_reason",
    "chain_sets",
    "evaluate",
    "load_flight",
    "main",
    "solvers",
    "truth_at",
]

DEFAULT_ROOT: Final = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "util"
"""``../shared/data/util`` beside the repository."""
ANCHORS: Final = 8
SIGMA_S: Final = 0.05 / SPEED_OF_LIGHT_M_S
"""5 cm of range per timestamp, as issue 15 asks."""
TAG_ANTENNA_BODY_M: Final = (-0.01245, 0.00127, 0.0908)
"""The tag's UWB antenna in the Crazyflie body frame (the UTIL scripts' ``t_uv``)."""
MAX_GAP_MS: Final = 6.0
MAX_PAIRS: Final = 7
MIN_ANCHORS: Final = 5

SolveFn = Callable[[Float64Array, Float64Array, float], Solutions]
"""``(arrivals_s (N, 8), receivers_m (8, 3), sigma_s) -> Solutions``."""


@dataclass(frozen=True, slots=True, kw_only=True)
class Flight:
    """One UTIL flight: its name here, its folder under the data root, issue 15's target."""

    name: str
    folder: str
    description: str
    target_median_all8_m: float


FLIGHTS: Final = (
    Flight(
        name="const3-obs-log1",
        folder="util_flight_const3_tdoa2_obs_log1",
        description="const3 TDoA2, obstacle log 1 (~68 s)",
        target_median_all8_m=0.23,
    ),
    Flight(
        name="0425-traj1",
        folder="util_flight_0425_tdoa2_traj1",
        description="0425 TDoA2, trajectory 1 (circle r 1.5 m at 1.5 m)",
        target_median_all8_m=0.34,
    ),
)


class UtilDataAbsentError(FileNotFoundError):
    """The UTIL data are not on this machine; ``str(exc)`` is the reason to print or skip with."""


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class UtilSets:
    """The arrival sets of one flight, ready for ``solve``."""

    name: str
    arrivals_s: Float64Array  # (N, 8), NaN = anchor not in the set
    receivers_m: Float64Array  # (8, 3), anchor antennas, world (Vicon) frame
    truth_m: Float64Array  # (N, 3), tag antenna, world frame
    n_anchors: npt.NDArray[np.int64]  # (N,)
    time_ms: Float64Array  # (N,), the set's mean pair time, the flight's onboard clock

    def __len__(self) -> int:
        return int(self.n_anchors.shape[0])

    def take(self, rows: npt.NDArray[np.int64]) -> UtilSets:
        """The sets ``rows`` (e.g. a subsample ``np.arange(0, len(sets), 4)``)."""
        return UtilSets(
            name=self.name,
            arrivals_s=self.arrivals_s[rows],
            receivers_m=self.receivers_m,
            truth_m=self.truth_m[rows],
            n_anchors=self.n_anchors[rows],
            time_ms=self.time_ms[rows],
        )


def absent_reason(root: Path = DEFAULT_ROOT) -> str | None:
    """None where every flight of :data:`FLIGHTS` is under ``root``; else why not."""
    missing = [f.folder for f in FLIGHTS if not (root / f.folder / "tdoa.csv").is_file()]
    if not root.is_dir():
        return f"skipped: {_shown(root)} absent (the UTIL dataset is not on this machine)"
    if missing:
        return f"skipped: {_shown(root)} has no {', '.join(missing)}"
    return None


def _shown(root: Path) -> str:
    return "../shared/data/util" if root == DEFAULT_ROOT else str(root)


def chain_sets(
    t_ms: Float64Array,
    id_a: npt.NDArray[np.int64],
    id_b: npt.NDArray[np.int64],
    distance_diff_m: Float64Array,
    *,
    anchors: int = ANCHORS,
    max_gap_ms: float = MAX_GAP_MS,
    max_pairs: int = MAX_PAIRS,
    min_anchors: int = MIN_ANCHORS,
) -> tuple[Float64Array, Float64Array, npt.NDArray[np.int64]]:
    """Chain consecutive TDoA2 pairs into arrival sets (see the module docstring).

    Parameters
    ----------
    t_ms, id_a, id_b, distance_diff_m : arrays (M,)
        The rows of ``tdoa.csv`` in log order: ``distance_diff_m = |p - a_idB| - |p - a_idA|``.

    Returns
    -------
    arrivals_s : (N, anchors)
        Arrival times, seconds, anchor ``i0`` of the run at 0; NaN where not in the set.
    time_ms : (N,)
        The mean time of the set's pairs.
    n_anchors : (N,)
        Anchors in each set (≥ ``min_anchors``).
    """
    c = SPEED_OF_LIGHT_M_S
    sets: list[Float64Array] = []
    times: list[float] = []
    counts: list[int] = []
    run: list[int] = []  # row indices of the current run

    def close() -> None:
        if len(run) + 1 >= min_anchors:
            arr = np.full(anchors, np.nan)
            arr[id_a[run[0]]] = 0.0
            for k in run:
                arr[id_b[k]] = arr[id_a[k]] + distance_diff_m[k] / c
            sets.append(arr)
            times.append(float(np.mean(t_ms[run])))
            counts.append(len(run) + 1)
        run.clear()

    for k in range(t_ms.shape[0]):
        a, b, d, t = int(id_a[k]), int(id_b[k]), float(distance_diff_m[k]), float(t_ms[k])
        consecutive = 0 <= a < anchors and b == (a + 1) % anchors and math.isfinite(d)
        if not (consecutive and math.isfinite(t)):
            close()
            continue
        prev = run[-1] if run else -1
        if run and (
            len(run) >= max_pairs or int(id_b[prev]) != a or not (t - t_ms[prev] <= max_gap_ms)
        ):
            close()
        run.append(k)
    close()
    arrivals: Float64Array = (
        np.array(sets, dtype=np.float64) if sets else np.empty((0, anchors), dtype=np.float64)
    )
    return arrivals, np.array(times, dtype=np.float64), np.array(counts, dtype=np.int64)


def truth_at(
    pose_t_ms: Float64Array,
    pose_xyz_m: Float64Array,
    pose_q_xyzw: Float64Array,
    t_ms: Float64Array,
    antenna_body_m: tuple[float, float, float] = TAG_ANTENNA_BODY_M,
) -> Float64Array:  # (N, 3)
    """The tag antenna's world position at ``t_ms``: the pose interpolated linearly (attitude by
    normalised linear interpolation of the quaternions, signs aligned), plus the antenna offset
    rotated into the world frame. NaN outside the pose log."""
    j = np.clip(np.searchsorted(pose_t_ms, t_ms), 1, pose_t_ms.shape[0] - 1)
    t0, t1 = pose_t_ms[j - 1], pose_t_ms[j]
    f = np.where(t1 > t0, (t_ms - t0) / np.where(t1 > t0, t1 - t0, 1.0), 0.0)[:, None]
    xyz = pose_xyz_m[j - 1] * (1.0 - f) + pose_xyz_m[j] * f
    q0, q1 = pose_q_xyzw[j - 1], pose_q_xyzw[j]
    q1 = np.where(np.sum(q0 * q1, axis=1, keepdims=True) < 0.0, -q1, q1)
    q = q0 * (1.0 - f) + q1 * f
    q_wxyz = np.concatenate([q[:, 3:4], q[:, 0:3]], axis=1)
    rot = quaternion_to_matrix(q_wxyz)
    out: Float64Array = xyz + rot @ np.asarray(antenna_body_m, dtype=np.float64)
    outside = (t_ms < pose_t_ms[0]) | (t_ms > pose_t_ms[-1])
    out[outside] = np.nan
    return out


def _read_csv(path: Path, columns: int) -> Float64Array:
    # the header line carries a comment after the names
    data: Float64Array = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    if data.shape[1] != columns:
        raise ValueError(f"{path}: {data.shape[1]} columns, expected {columns}")
    return data


def _flight(name: str) -> Flight:
    for f in FLIGHTS:
        if name in (f.name, f.folder):
            return f
    raise ValueError(f"unknown UTIL flight {name!r}, expected one of {[f.name for f in FLIGHTS]}")


def load_flight(name: str, root: Path = DEFAULT_ROOT) -> UtilSets:
    """The arrival sets of flight ``name`` (a :data:`FLIGHTS` name or folder).

    Raises
    ------
    UtilDataAbsentError
        Where the flight's files are not under ``root`` (the message is the skip reason).
    ValueError
        On an unknown name or malformed files.
    """
    flight = _flight(name)
    folder = root / flight.folder
    files = [folder / n for n in ("tdoa.csv", "pose_gt.csv", "anchors.csv")]
    if not all(p.is_file() for p in files):
        raise UtilDataAbsentError(
            absent_reason(root) or f"skipped: {_shown(root)}/{flight.folder} incomplete"
        )
    tdoa = _read_csv(files[0], 4)
    pose = _read_csv(files[1], 8)
    anchors = _read_csv(files[2], 4)
    receivers = np.full((ANCHORS, 3), np.nan)
    receivers[anchors[:, 0].astype(np.int64)] = anchors[:, 1:4]
    if not np.isfinite(receivers).all():
        raise ValueError(f"{files[2]}: expected the {ANCHORS} anchors 0..{ANCHORS - 1}")
    arrivals, time_ms, counts = chain_sets(
        tdoa[:, 0], tdoa[:, 1].astype(np.int64), tdoa[:, 2].astype(np.int64), tdoa[:, 3]
    )
    truth = truth_at(pose[:, 0], pose[:, 1:4], pose[:, 4:8], time_ms)
    keep = np.flatnonzero(np.isfinite(truth).all(axis=1))
    return UtilSets(
        name=flight.name,
        arrivals_s=arrivals[keep],
        receivers_m=receivers,
        truth_m=truth[keep],
        n_anchors=counts[keep],
        time_ms=time_ms[keep],
    )


def evaluate(solve_fn: SolveFn, sets: UtilSets) -> dict[str, float]:
    """Solve ``sets`` and score them against the ground truth.

    Returns
    -------
    dict
        ``median_all8_m``, ``p90_all8_m``, ``n_all8`` (sets with all 8 anchors),
        ``median_ge5_m``, ``p90_ge5_m``, ``n_ge5`` (every set), ``ok_fraction``, ``solve_s``
        (wall time of the call) and ``us_per_set``. A row not ``ok`` counts as an infinite error;
        statistics of no rows are NaN.
    """
    t0 = time.perf_counter()
    sol = solve_fn(sets.arrivals_s, sets.receivers_m, SIGMA_S)
    elapsed = time.perf_counter() - t0
    err = np.linalg.norm(sol.position_m - sets.truth_m, axis=1)
    err = np.where(sol.ok & np.isfinite(err), err, np.inf)
    all8 = sets.n_anchors == ANCHORS
    n = max(len(sets), 1)
    return {
        "median_all8_m": _quantile(err[all8], 0.5),
        "p90_all8_m": _quantile(err[all8], 0.9),
        "n_all8": float(all8.sum()),
        "median_ge5_m": _quantile(err, 0.5),
        "p90_ge5_m": _quantile(err, 0.9),
        "n_ge5": float(len(sets)),
        "ok_fraction": float(sol.ok.mean()) if len(sets) else math.nan,
        "solve_s": elapsed,
        "us_per_set": elapsed / n * 1e6,
    }


def _quantile(err: Float64Array, q: float) -> float:
    """The ``q`` quantile with infinities (failures) ranked last; NaN for no rows."""
    if err.size == 0:
        return math.nan
    return float(np.quantile(err, q, method="inverted_cdf"))


def solvers(methods: Sequence[str]) -> dict[str, SolveFn]:
    """``"reference"`` (the scan + LM oracle) and any ``uwb_companion.solver`` method."""
    from uwb_companion import solver
    from uwb_companion.solver.reference import solve_scan_lm

    def reference(arrivals_s: Float64Array, receivers_m: Float64Array, sigma_s: float) -> Solutions:
        return solve_scan_lm(arrivals_s, receivers_m, sigma_s=sigma_s)

    def package(method: solver.Method) -> SolveFn:
        def fn(arrivals_s: Float64Array, receivers_m: Float64Array, sigma_s: float) -> Solutions:
            return solver.solve(arrivals_s, receivers_m, sigma_s=sigma_s, method=method)

        return fn

    table = {m: m for m in solver.METHODS}
    out: dict[str, SolveFn] = {}
    for m in methods:
        if m == "reference":
            out[m] = reference
        elif m in table:
            out[m] = package(table[m])
        else:
            raise ValueError(f"unknown method {m!r}, expected 'reference' or one of {table}")
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0] if __doc__ else None)
    parser.add_argument("--root", type=Path, default=DEFAULT_ROOT, help="the UTIL data folder")
    parser.add_argument("--stride", type=int, default=1, help="solve every STRIDE-th set")
    parser.add_argument(
        "--methods",
        nargs="+",
        default=None,
        help="'reference' and/or uwb_companion.solver methods (default: all)",
    )
    args = parser.parse_args(argv)
    reason = absent_reason(args.root)
    if reason is not None:
        print(reason)
        return 0
    from uwb_companion import solver

    methods = args.methods or ["reference", *solver.METHODS]
    fns = solvers(methods)
    if any(m in solver.METHODS for m in methods):
        solver.warm_up()  # the compiler is not part of any figure
    print(
        f"UTIL TDoA2 flights, sets chained as issue 15 item 4; sigma = 5 cm; every "
        f"{args.stride}-th set; not ok = infinite error"
    )
    header = (
        f"{'flight':16s} {'method':12s} {'n8':>5s} {'med8 m':>8s} {'p90_8 m':>8s} "
        f"{'n>=5':>5s} {'med5 m':>8s} {'p90_5 m':>8s} {'ok %':>6s} {'us/set':>8s}"
    )
    print(header)
    for flight in FLIGHTS:
        sets = load_flight(flight.name, args.root)
        sets = sets.take(np.arange(0, len(sets), max(args.stride, 1), dtype=np.int64))
        for name, fn in fns.items():
            r = evaluate(fn, sets)
            print(
                f"{flight.name:16s} {name:12s} {r['n_all8']:5.0f} {r['median_all8_m']:8.3f} "
                f"{r['p90_all8_m']:8.3f} {r['n_ge5']:5.0f} {r['median_ge5_m']:8.3f} "
                f"{r['p90_ge5_m']:8.3f} {100 * r['ok_fraction']:6.1f} {r['us_per_set']:8.0f}"
            )
        target = flight.target_median_all8_m
        print(f"{'':16s} target (issue 15): median on all-8 sets <= {target} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
