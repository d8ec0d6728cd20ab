"""Arrival-time error models and the vectorised arrival simulator.

Stage: pure (numpy only; randomness from an ``np.random.Generator`` argument; no clocks, no I/O).

Inputs: emitter positions (N, 3) and receiver positions (s, 3) in one frame (body FRD, metres),
a :class:`NoiseModel`, a generator. Outputs: per-reception ticks or seconds, NaN/False where a
reception is missed.

The reported time of receiver i for one packet is (DW1000 ticks, 1 tick = 15.65 ps)::

    t_i = round(t_emit + |e - r_i| / c + offset_i + ε_i)         (quantisation by round)
    ε_i = core + tail + bias_i(u_i) + nlos_i

- core: ``uniform`` integer in [-a, a] (the paper's aXsYSZ, σ = √(a(a+1)/3)); ``gaussian``
  N(0, σ²); ``dw1000-measured`` N(0, 7.19²) (fitted, :mod:`uwb_companion.sim.presets`);
  ``none``: quantisation only.
- tail (measured preset): with probability ``tail_fraction`` a late detection Exp(mean).
- bias_i(u): optional static bias depending on the direction of arrival ``u`` at receiver i
  (antenna phase-centre variation; a smooth random field of RMS ``orientation_bias_ticks``,
  fixed by ``bias_seed``, identical across calls).
- nlos: on a fraction ``nlos_fraction`` of receptions a positive excess delay
  Gamma(shape, scale), and with probability ``nlos_gross_fraction`` a gross delay U(0, max).
- misses: a whole packet is lost with ``packet_loss``; each reception independently with
  ``miss_probability``.

The emission time's sub-tick phase is uniform, so quantisation is a real random error.
ALOHA collisions depend on the emission schedule; :func:`aloha_collided` marks them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Final, Literal

import numpy as np
import numpy.typing as npt

from uwb_companion.sim import presets
from uwb_companion.timebase import TICK_M, TICK_S, WRAP_TICKS

__all__ = [
    "NOISE_KINDS",
    "NoiseKind",
    "NoiseModel",
    "Receptions",
    "aloha_collided",
    "noise_model",
    "rx_power_dbm",
    "simulate_arrivals_s",
    "simulate_receptions",
    "simulate_ticks",
]

Float64Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]
Int64Array = npt.NDArray[np.int64]

NoiseKind = Literal["none", "uniform", "gaussian", "dw1000-measured"]
NOISE_KINDS: Final = ("none", "uniform", "gaussian", "dw1000-measured")

_MAX_RECEIVERS: Final = 8
_ORIGIN_SPAN_TICKS: Final = 1 << 24  # TDoA rows start at a random integer origin below this


@dataclass(frozen=True, slots=True, kw_only=True)
class NoiseModel:
    """The arrival-time error model (ticks) and reception losses; see the module docstring."""

    kind: NoiseKind = "none"
    noise_ticks: float = 0.0
    """``uniform``: a (max error, integer a gives integer errors); ``gaussian``: σ;
    ``dw1000-measured``: the fitted σ; ``none``: unused."""
    quantise: bool = True
    """Round to whole ticks (the hardware does); False only for ideal-solver tests."""
    tail_fraction: float = 0.0
    tail_mean_ticks: float = 0.0
    orientation_bias_ticks: float = 0.0
    bias_seed: int = 0
    nlos_fraction: float = 0.0
    nlos_shape: float = presets.NLOS_SHAPE
    nlos_scale_ticks: float = presets.NLOS_SCALE_TICKS
    nlos_gross_fraction: float = presets.NLOS_GROSS_FRACTION
    nlos_gross_max_ticks: float = presets.NLOS_GROSS_MAX_TICKS
    miss_probability: float = 0.0
    packet_loss: float = 0.0
    rx_power_1m_dbm: float = presets.RX_POWER_1M_DBM
    path_loss_exponent: float = 2.0
    shadowing_db: float = 1.0
    nlos_attenuation_db: float = 6.0
    fp_diff_los_db: tuple[float, float] = presets.FP_DIFF_LOS_DB
    fp_diff_nlos_db: tuple[float, float] = presets.FP_DIFF_NLOS_DB

    def __post_init__(self) -> None:
        if self.kind not in NOISE_KINDS:
            raise ValueError(f"noise kind must be one of {NOISE_KINDS}, got {self.kind!r}")
        for name in ("noise_ticks", "tail_mean_ticks", "orientation_bias_ticks", "shadowing_db"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"NoiseModel.{name} must be finite and >= 0, got {v}")
        for name in (
            "tail_fraction",
            "nlos_fraction",
            "nlos_gross_fraction",
            "miss_probability",
            "packet_loss",
        ):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"NoiseModel.{name} must be in [0, 1], got {v}")
        if not (self.nlos_shape > 0 and self.nlos_scale_ticks > 0):
            raise ValueError(
                f"NoiseModel NLOS gamma needs shape > 0 and scale > 0, got "
                f"{self.nlos_shape}, {self.nlos_scale_ticks}"
            )

    @property
    def sigma_ticks(self) -> float:
        """Standard deviation of the core error plus the late tail (quantisation excluded)."""
        if self.kind == "none":
            core = 0.0
        elif self.kind == "uniform":
            a = self.noise_ticks
            core = math.sqrt(a * (a + 1) / 3) if float(a).is_integer() else a / math.sqrt(3)
        else:
            core = self.noise_ticks
        q, m = self.tail_fraction, self.tail_mean_ticks
        tail_var = q * 2 * m * m - (q * m) ** 2  # E[X²] = 2m² for Exp(mean m)
        return math.sqrt(core * core + tail_var)


def noise_model(
    kind: NoiseKind | str,
    noise_ticks: float = 5.0,
    nlos_fraction: float = 0.0,
    miss_probability: float = 0.0,
    *,
    packet_loss: float = 0.0,
    orientation_bias_ticks: float = 0.0,
    bias_seed: int = 0,
    quantise: bool = True,
) -> NoiseModel:
    """A model by name.

    ``dw1000-measured`` takes its scatter, tail and NLOS delay from the fitted preset and
    ignores ``noise_ticks``; ``uniform`` reads ``noise_ticks`` as the paper's a; ``gaussian`` as
    σ; ``none`` keeps quantisation only (``quantise=False`` gives exact times).
    """
    if kind not in NOISE_KINDS:
        raise ValueError(f"noise kind must be one of {NOISE_KINDS}, got {kind!r}")
    base = NoiseModel(
        kind=kind,
        noise_ticks=float(noise_ticks),
        quantise=quantise,
        nlos_fraction=nlos_fraction,
        miss_probability=miss_probability,
        packet_loss=packet_loss,
        orientation_bias_ticks=orientation_bias_ticks,
        bias_seed=bias_seed,
    )
    if kind == "dw1000-measured":
        return replace(
            base,
            noise_ticks=presets.SIGMA_TICKS,
            tail_fraction=presets.TAIL_FRACTION,
            tail_mean_ticks=presets.TAIL_MEAN_TICKS,
        )
    if kind == "none":
        return replace(base, noise_ticks=0.0)
    return base


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class Receptions:
    """Every reception of N packets at s receivers.

    ``ticks`` are the reported integer timestamps, **not** wrapped (int64, t0 + arrival);
    ``rel_ticks`` the same relative to the integer emission tick (float: exact when not
    quantised). ``error_ticks`` is ε (offsets and quantisation excluded).
    """

    ticks: Int64Array  # (N, s)
    rel_ticks: Float64Array  # (N, s)
    received: BoolArray  # (N, s)
    packet_lost: BoolArray  # (N,)
    nlos: BoolArray  # (N, s)
    error_ticks: Float64Array  # (N, s)
    rx_power_dbm: Float64Array | None  # (N, s), None unless asked
    fp_power_dbm: Float64Array | None  # (N, s)


def _bias_field(
    receivers: int, seed: int
) -> tuple[Float64Array, Float64Array]:  # (s, 3), (s, 3, 3)
    """Degree 1 + 2 random fields on the sphere, one per receiver, zero mean, RMS 1."""
    g = np.random.default_rng(np.random.SeedSequence([0x5EED_B1A5, seed]))
    a = g.normal(size=(receivers, 3))
    b = g.normal(size=(receivers, 3, 3))
    b = 0.5 * (b + np.swapaxes(b, 1, 2))
    b -= np.eye(3) * (np.trace(b, axis1=1, axis2=2) / 3.0)[:, None, None]  # zero mean on S²
    # RMS over the sphere: E[(a·u)²] = |a|²/3 ; E[(uᵀBu)²] = 2 tr(B²)/15 for traceless B.
    rms = np.sqrt(np.sum(a * a, axis=1) / 3.0 + 2.0 * np.einsum("sij,sji->s", b, b) / 15.0)
    a_n: Float64Array = a / rms[:, None]
    b_n: Float64Array = b / rms[:, None, None]
    return a_n, b_n


def rx_power_dbm(
    distance_m: Float64Array, nlos: BoolArray, m: NoiseModel, rng: np.random.Generator
) -> tuple[Float64Array, Float64Array]:
    """Plausible RX level and first-path power (dBm, whole dB as the board reports them).

    Log-distance path loss from ``rx_power_1m_dbm`` with log-normal shadowing; NLOS receptions
    lose ``nlos_attenuation_db`` more. First path = RX level − a difference drawn from the
    measured LOS / NLOS distributions (UTIL: 15.3 ± 3.5 dB LOS, 25.1 ± 1.5 dB NLOS).
    """
    d = np.maximum(np.asarray(distance_m, dtype=np.float64), 0.05)
    rx = m.rx_power_1m_dbm - 10.0 * m.path_loss_exponent * np.log10(d)
    rx = rx + rng.normal(0.0, m.shadowing_db, size=d.shape) - m.nlos_attenuation_db * nlos
    mu = np.where(nlos, m.fp_diff_nlos_db[0], m.fp_diff_los_db[0])
    sd = np.where(nlos, m.fp_diff_nlos_db[1], m.fp_diff_los_db[1])
    diff = np.maximum(mu + sd * rng.standard_normal(size=d.shape), 0.0)
    rx_q: Float64Array = np.clip(np.rint(rx), -127.0, 127.0)
    fp_q: Float64Array = np.clip(np.rint(rx - diff), -127.0, 127.0)
    return rx_q, fp_q


def simulate_receptions(
    emitters_m: Float64Array,
    receivers_m: Float64Array,
    m: NoiseModel,
    rng: np.random.Generator,
    *,
    offsets_ticks: Float64Array | None = None,
    t0_ticks: Int64Array | None = None,
    t0_frac: Float64Array | None = None,
    powers: bool = False,
) -> Receptions:
    """The general form: every reception of N packets, with its error components.

    Parameters
    ----------
    emitters_m : (N, 3) emitter positions, same frame as ``receivers_m`` (body FRD, m).
    receivers_m : (s, 3) receiver positions, s ≤ 8.
    offsets_ticks : (s,) per-receiver delays added to the reported time (default 0).
    t0_ticks : (N,) integer emission ticks (default 0).
    t0_frac : (N,) sub-tick emission phase in [0, 1) (default: uniform draws).
    powers : also draw RX and first-path powers.

    The generator is consumed in a fixed order, so a seed gives the same result.
    """
    e = np.asarray(emitters_m, dtype=np.float64).reshape(-1, 3)
    r = np.asarray(receivers_m, dtype=np.float64).reshape(-1, 3)
    n, s = e.shape[0], r.shape[0]
    if not 1 <= s <= _MAX_RECEIVERS:
        raise ValueError(f"receivers_m must have 1 to {_MAX_RECEIVERS} rows, got {s}")
    off = np.zeros(s) if offsets_ticks is None else np.asarray(offsets_ticks, dtype=np.float64)
    if off.shape != (s,):
        raise ValueError(f"offsets_ticks must have shape ({s},), got {off.shape}")
    t0 = np.zeros(n, np.int64) if t0_ticks is None else np.asarray(t0_ticks, dtype=np.int64)
    if t0.shape != (n,):
        raise ValueError(f"t0_ticks must have shape ({n},), got {t0.shape}")
    frac = rng.random(n) if t0_frac is None else np.asarray(t0_frac, dtype=np.float64)

    shape = (n, s)
    dist_m = np.empty(shape)
    for i in range(s):  # per receiver: memory O(N·s), not O(N·s·3)
        v = e - r[i]
        dist_m[:, i] = np.sqrt(np.einsum("nk,nk->n", v, v))

    # --- the core error (one draw per reception) ---
    if m.kind == "uniform":
        a = m.noise_ticks
        if float(a).is_integer():
            span = 2 * int(a) + 1  # integer uniform on [-a, a] (faster than rng.integers)
            err = np.floor(rng.random(shape) * span) - int(a)
        else:
            err = rng.uniform(-a, a, size=shape)
    elif m.kind in ("gaussian", "dw1000-measured"):
        err = rng.normal(0.0, m.noise_ticks, size=shape)
    else:
        err = np.zeros(shape)
    if m.tail_fraction > 0:
        late = rng.random(shape) < m.tail_fraction
        err[late] += rng.exponential(m.tail_mean_ticks, size=int(late.sum()))
    if m.orientation_bias_ticks > 0:
        a_f, b_f = _bias_field(s, m.bias_seed)
        for i in range(s):
            u = (e - r[i]) / np.maximum(dist_m[:, i], 1e-9)[:, None]  # arrival direction
            field = u @ a_f[i] + np.sum((u @ b_f[i]) * u, axis=1)
            err[:, i] += m.orientation_bias_ticks * field
    nlos = np.zeros(shape, dtype=np.bool_)
    if m.nlos_fraction > 0:
        nlos = rng.random(shape) < m.nlos_fraction
        k = int(nlos.sum())
        err[nlos] += rng.gamma(m.nlos_shape, m.nlos_scale_ticks, size=k)
        if m.nlos_gross_fraction > 0:
            gross = nlos & (rng.random(shape) < m.nlos_gross_fraction)
            err[gross] += rng.uniform(0.0, m.nlos_gross_max_ticks, size=int(gross.sum()))

    # --- losses ---
    lost = rng.random(n) < m.packet_loss if m.packet_loss > 0 else np.zeros(n, np.bool_)
    received = np.ones(shape, dtype=np.bool_)
    if m.miss_probability > 0:
        received = rng.random(shape) >= m.miss_probability
    received &= ~lost[:, None]

    rel = frac[:, None] + dist_m / TICK_M + off[None, :] + err
    if m.quantise:
        rel = np.rint(rel)
    ticks = t0[:, None] + np.floor(rel).astype(np.int64)
    rxp = fpp = None
    if powers:
        rxp, fpp = rx_power_dbm(dist_m, nlos, m, rng)
    return Receptions(
        ticks=ticks,
        rel_ticks=rel,
        received=received,
        packet_lost=lost,
        nlos=nlos,
        error_ticks=err,
        rx_power_dbm=rxp,
        fp_power_dbm=fpp,
    )


def simulate_ticks(
    emitters_body_m: Float64Array,
    receivers_m: Float64Array,
    m: NoiseModel,
    rng: np.random.Generator,
    offsets_ticks: Float64Array | None = None,
    t0_ticks: Int64Array | int | None = None,
) -> tuple[Int64Array, BoolArray]:
    """Reported 40-bit timestamps: ``(ticks (N, s) int64 wrapped, received (N, s) bool)``.

    ``t0_ticks`` (N,) (or a scalar) is the emission instant, exactly on that integer tick
    (board timebase, unwrapped or not): quantisation is then deterministic for a given geometry
    (the paper's layered structure). ``None``: emission at a uniform random sub-tick instant
    after tick 0, so quantisation is a random error. Ticks of missed receptions are 0.
    """
    e = np.asarray(emitters_body_m, dtype=np.float64).reshape(-1, 3)
    n = e.shape[0]
    t0: Int64Array | None = None
    frac: Float64Array | None = None
    if t0_ticks is not None:
        t0 = np.broadcast_to(np.asarray(t0_ticks, dtype=np.int64), (n,)).copy()
        frac = np.zeros(n)
    rec = simulate_receptions(
        e, receivers_m, m, rng, offsets_ticks=offsets_ticks, t0_ticks=t0, t0_frac=frac
    )
    wrapped: Int64Array = np.where(rec.received, rec.ticks % WRAP_TICKS, 0).astype(np.int64)
    return wrapped, rec.received


def simulate_arrivals_s(
    emitters_body_m: Float64Array,
    receivers_m: Float64Array,
    m: NoiseModel,
    rng: np.random.Generator,
    offsets_ticks: Float64Array | None = None,
    toa: bool = False,
) -> Float64Array:  # (N, s)
    """Arrival times in seconds, NaN where missed: the solver's input format.

    ``toa=False``: each row is measured from a random integer origin (TDoA: only differences
    carry information). ``toa=True``: times of flight from the exact emission instant (the
    paper's ToA baseline, simulation only).
    """
    e = np.asarray(emitters_body_m, dtype=np.float64).reshape(-1, 3)
    n = e.shape[0]
    frac = rng.random(n)
    rec = simulate_receptions(e, receivers_m, m, rng, offsets_ticks=offsets_ticks, t0_frac=frac)
    if toa:
        t = rec.rel_ticks - frac[:, None]
    else:
        origin = rng.integers(0, _ORIGIN_SPAN_TICKS, size=n).astype(np.float64)
        t = rec.rel_ticks + origin[:, None]
    out: Float64Array = np.where(rec.received, t * TICK_S, np.nan)
    return out


def aloha_collided(times_ns: npt.ArrayLike, frame_ns: float) -> BoolArray:
    """Pure ALOHA: a packet collides when another one starts less than a frame time away.

    ``times_ns`` (any order) are emission start times; both packets of an overlapping pair
    are lost (no capture effect). Returns a mask in the input order.
    """
    t = np.asarray(times_ns, dtype=np.int64)
    out = np.zeros(t.shape[0], dtype=np.bool_)
    if t.shape[0] < 2:
        return out
    order = np.argsort(t, kind="stable")
    ts = t[order]
    close = np.diff(ts) < frame_ns
    hit = np.zeros(ts.shape[0], dtype=np.bool_)
    hit[1:] |= close
    hit[:-1] |= close
    out[order] = hit
    return out
