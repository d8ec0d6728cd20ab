"""A scalar model of the tracker's 1-D inverse-range filter (docs/tracker.md, "A collision
course"): which rate its random walk should be taken at.

Per packet (10 Hz) a Gaussian inverse range of std ``--sigma`` (1/m) around the truth; the
filter as ``kernels._rho_update``: a static ρ plus a random walk of rate ``v ρ_rate²`` (ρ_rate
clamped to [0.5, 5] /m, v = 1 m/s), the 1-dof gate, the innovation clipped at 2σ, the bound
``1/(ρ + z σ)`` at p = 0.99 at each packet and half-way to the next. Variants of ``ρ_rate``
(today's ``rho``, an oracle ``true``, ``rho+sd``, ``no-clip``, ``ema1``: a 1 s moving average)
``singer``: a range-rate state (stationary std 1.5 m/s × ρ², correlation 1 s); ``drift``:
the range rate known (the payloads', with 0.15 m/s of noise), the filter moved by it; and
``min``: the nearer of today's bound and singer's, per output (two filters side by side, the
union of a static and a closing hypothesis: a neighbour is sent as near as either says); and
``exact``: the model's own posterior on a grid (160 cells log-spaced over 0.2-50 m, flat in ρ
at the start, range a Brownian motion of variance V² t: implicit diffusion in r, the packets'
Gaussian likelihood in ρ, its upper 1 % quantile of ρ), what the Kalman filter approximates.
Rows:
static neighbours (share of outputs after 2 s below 0.6 m, the truth beyond 1.5 m) and
collision courses, stopping at 1 m as bench_distance's approach rows (share of outputs
above the truth).

    python benchmarks/model_rho_filter.py [--runs 1500] [--sigma 0.36]
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

import numpy as np

Z = 2.3263478740408408
GATE = 10.827566170662733
HUBER = 2.0
FLOOR, RHO_MAX, R_MAX = 0.5, 5.0, 50.0
V = 1.0


def _closing(r0: float, start_s: float, speed: float) -> Callable[[float], float]:
    return lambda t: r0 if t < start_s else max(r0 - speed * (t - start_s), 1.0)


ROWS: dict[str, Callable[[float], float]] = {
    "static 1.54 m": lambda _t: 1.54,
    "static 1.8 m": lambda _t: 1.8,
    "closing 2 m/s from 8 m at 2 s": _closing(8.0, 2.0, 2.0),
    "closing 3 m/s from 9 m at 3 s": _closing(9.0, 3.0, 3.0),
    "closing 1 m/s from 5 m": _closing(5.0, 0.0, 1.0),
}
VARIANTS = ("rho", "true", "rho+sd", "no-clip", "ema1", "singer", "drift", "exact", "min")


class _Tally:
    """Blocking (after 2 s, below 0.6 m, the truth beyond 1.5 m) and above-the-truth counts."""

    def __init__(self) -> None:
        self.blk = self.tot = self.above = self.tot_all = 0

    def add(self, bound: np.ndarray, r_now: float, t_s: float) -> None:
        """The bounds of every run at one output time ``t_s``, the truth ``r_now``."""
        self.tot_all += bound.shape[0]
        self.above += int(np.sum(bound > r_now))
        if t_s >= 2.0:
            self.tot += bound.shape[0]
            self.blk += int(np.sum((bound < 0.6) & (r_now > 1.5)))

    def result(self) -> tuple[float, float]:
        """(blocking %, above %)."""
        return 100.0 * self.blk / max(self.tot, 1), 100.0 * self.above / self.tot_all


_EDGES = np.geomspace(0.2, R_MAX, 161)
_RC = np.sqrt(_EDGES[:-1] * _EDGES[1:])
_W = np.diff(_EDGES)


def _diffuse(p: np.ndarray, d_m2: float, substeps: int = 20) -> np.ndarray:
    """Range diffusion (``d_m2`` = D dt: the variance grows by 2 D dt) of the grid's cell
    masses ``p`` (runs, cells), zero flux at both ends: ``substeps`` implicit Euler steps
    (one step's kernel is a Laplace distribution: tails that put the 1 % quantile too near)."""
    for _ in range(substeps):
        p = _implicit_step(p, d_m2 / substeps)
    return p


def _implicit_step(p: np.ndarray, d_m2: float) -> np.ndarray:
    """One implicit Euler step of ``_diffuse`` (Thomas algorithm, vectorised over runs)."""
    n = _RC.shape[0]
    c = d_m2 / np.diff(_RC)
    lo = np.zeros(n)
    di = np.ones(n)
    up = np.zeros(n)
    di[:-1] += c / _W[:-1]
    up[:-1] = -c / _W[1:]
    di[1:] += c / _W[1:]
    lo[1:] = -c / _W[:-1]
    cp = np.zeros(n)
    dp = np.empty_like(p)
    cp[0] = up[0] / di[0]
    dp[:, 0] = p[:, 0] / di[0]
    for i in range(1, n):
        m = di[i] - lo[i] * cp[i - 1]
        cp[i] = up[i] / m
        dp[:, i] = (p[:, i] - lo[i] * dp[:, i - 1]) / m
    x = np.empty_like(p)
    x[:, -1] = dp[:, -1]
    for i in range(n - 2, -1, -1):
        x[:, i] = dp[:, i] - cp[i] * x[:, i + 1]
    return x


def _grid_bound(p: np.ndarray, alpha: float = 0.01) -> np.ndarray:
    """The range below which the grid holds ``alpha`` of the mass (the upper ρ quantile)."""
    c = np.cumsum(p, axis=1)
    k = np.argmax(c >= alpha, axis=1)
    rows = np.arange(k.shape[0])
    prev = np.where(k > 0, c[rows, np.maximum(k - 1, 0)], 0.0)
    frac = np.clip((alpha - prev) / np.maximum(p[rows, k], 1e-300), 0.0, 1.0)
    out: np.ndarray = _EDGES[k] * (_EDGES[k + 1] / _EDGES[k]) ** frac
    return out


def run_exact(
    truth: Callable[[float], float], sigma: float, runs: int, seed: int
) -> tuple[float, float]:
    """(blocking %, above %) of the grid posterior (``exact``)."""
    g = np.random.default_rng(seed)
    dt, T = 0.1, 8.0
    ts = np.arange(0.0, T, dt)
    rt = np.array([truth(t) for t in ts])
    z = 1.0 / rt[None, :] + g.normal(0.0, sigma, (runs, ts.shape[0]))
    rho_c = 1.0 / _RC
    p = np.tile(_W * rho_c**2, (runs, 1))

    def weigh(p: np.ndarray, zk: np.ndarray) -> np.ndarray:
        d = (zk[:, None] - rho_c[None, :]) / sigma
        q = p * np.exp(-0.5 * d * d)
        out: np.ndarray = q / q.sum(axis=1, keepdims=True)
        return out

    p = weigh(p, z[:, 0])
    tally = _Tally()
    for k in range(1, ts.shape[0]):
        p = weigh(_diffuse(p, 0.5 * V * V * dt), z[:, k])  # variance V² dt
        for h in (0.0, 0.05):
            bound = _grid_bound(_diffuse(p, 0.5 * V * V * h) if h > 0 else p)
            tally.add(bound, truth(float(ts[k]) + h), float(ts[k]))
    return tally.result()


def run(
    variant: str,
    truth: Callable[[float], float],
    sigma: float,
    runs: int,
    seed: int,
    bounds: list[np.ndarray] | None = None,
) -> tuple[float, float]:
    """(blocking %, above %) of one row and variant; ``bounds``: gets every output's bounds
    (runs,), in order."""
    if variant == "exact":
        return run_exact(truth, sigma, runs, seed)
    if variant == "min":  # the same packets (the seed) through both filters
        b_rho: list[np.ndarray] = []
        b_singer: list[np.ndarray] = []
        run("rho", truth, sigma, runs, seed, b_rho)
        run("singer", truth, sigma, runs, seed, b_singer)
        tally = _Tally()
        ts_m = np.arange(0.0, 8.0, 0.1)  # as below
        j = 0
        for step in range(1, ts_m.shape[0]):
            for h in (0.0, 0.05):
                both = np.minimum(b_rho[j], b_singer[j])
                tally.add(both, truth(float(ts_m[step]) + h), float(ts_m[step]))
                j += 1
        return tally.result()
    g = np.random.default_rng(seed)
    dt, T = 0.1, 8.0
    ts = np.arange(0.0, T, dt)
    rt = np.array([truth(t) for t in ts])
    z = 1.0 / rt[None, :] + g.normal(0.0, sigma, (runs, ts.shape[0]))
    rho = z[:, 0].copy()
    var = np.full(runs, sigma * sigma)
    ema = rho.copy()
    vel = np.zeros(runs)  # singer: the range-rate state (1/m/s) and its covariance
    pvv = (1.5 * np.clip(rho, FLOOR, RHO_MAX) ** 2) ** 2
    prv = np.zeros(runs)
    tally = _Tally()
    for k in range(1, ts.shape[0]):
        if variant == "singer":
            s2 = (1.5 * np.clip(rho, FLOOR, RHO_MAX) ** 2) ** 2
            tau = 1.0
            phi = math.exp(-dt / tau)
            a = tau * (1 - phi)
            q_rr = s2 * tau * tau * (2 * dt / tau - 3 + 4 * phi - phi * phi)
            q_rv = s2 * tau * (1 - phi) ** 2
            q_vv = s2 * (1 - phi * phi)
            rho = rho + a * vel
            vel = phi * vel
            var, prv, pvv = (
                var + 2 * a * prv + a * a * pvv + q_rr,
                phi * (prv + a * pvv) + q_rv,
                phi * phi * pvv + q_vv,
            )
            rate2 = np.zeros(runs)
        else:
            if variant == "drift":  # the range rate known (payloads), 0.15 m/s of noise
                rdot = (truth(float(ts[k])) - truth(float(ts[k - 1]))) / dt
                rdot += float(g.normal(0.0, 0.15))
                ok_r = rho > 1.0 / R_MAX
                den = np.maximum(1.0 + np.where(ok_r, rho, 0.0) * rdot * dt, rho * 0.2)
                den = np.where(ok_r, den, 1.0)
                rho = rho / den
                var = var / den**4
            base = {
                "drift": rho,
                "rho": rho,
                "no-clip": rho,
                "true": np.full(runs, 1.0 / rt[k]),
                "rho+sd": rho + np.sqrt(var),
                "ema1": ema,
            }[variant]
            rate2 = (V * np.clip(base, FLOOR, RHO_MAX) ** 2) ** 2
            var = var + rate2 * dt
        sv = var + sigma * sigma
        y = z[:, k] - rho
        ok = y * y <= GATE * sv
        c = HUBER * np.sqrt(sv) * (1e9 if variant == "no-clip" else 1.0)
        y = np.clip(y, -c, c)
        kr = np.where(ok, var / sv, 0.0)
        if variant == "singer":
            kv = np.where(ok, prv / sv, 0.0)
            vel = vel + kv * y
            pvv = pvv - kv * prv
            prv = prv - kv * var
        rho = rho + kr * y
        var = var - kr * var
        ema = ema + (1 - math.exp(-dt)) * (rho - ema)
        for h in (0.0, 0.05):
            vb = var + rate2 * h
            rh = rho + (vel * h if variant == "singer" else 0.0)
            bound = 1.0 / np.maximum(rh + Z * np.sqrt(vb), 1.0 / R_MAX)
            tally.add(bound, truth(float(ts[k]) + h), float(ts[k]))
            if bounds is not None:
                bounds.append(bound)
    return tally.result()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=1500)
    ap.add_argument("--sigma", type=float, default=0.36, help="per-packet std of ρ̂, 1/m")
    args = ap.parse_args(argv)
    print(f"σ_w {args.sigma} /m, {args.runs} runs per cell: blocking % / above %")
    print("| row | " + " | ".join(VARIANTS) + " |")
    print("|---|" + "---|" * len(VARIANTS))
    for name, truth in ROWS.items():
        cells = [run(v, truth, args.sigma, args.runs, seed=7) for v in VARIANTS]
        print(
            f"| {name} | " + " | ".join(f"{b:.2f} / {a:.2f}" for b, a in cells) + " |", flush=True
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
