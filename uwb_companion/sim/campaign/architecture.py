"""Campaign architectures: the paper's ``aXsYSZ`` receiver layouts and their timestamp errors.

Stage: simulation (pure values). An :class:`Architecture` is a body-FRD receiver layout
(metres) with the noise model of its timestamps; it is built from a paper name
(:func:`parse_architecture`) or a uwb-companion TOML config (:func:`architecture_from_file`).
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np
import numpy.typing as npt

from uwb_companion.config import load_config
from uwb_companion.geometry import receivers_from_config, thomson_layout_m
from uwb_companion.sim.noise import NoiseKind, NoiseModel, noise_model
from uwb_companion.timebase import TICK_S

__all__ = [
    "ABSURD_RANGE_M",
    "PAPER_CONFIGS",
    "SPACE_RADIUS_M",
    "Architecture",
    "BoolArray",
    "Float64Array",
    "NoiseName",
    "architecture_from_file",
    "iter_architectures",
    "parse_architecture",
    "sigma_ticks",
]

Float64Array = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]

NoiseName = NoiseKind
"""The timestamp error models (:data:`uwb_companion.sim.noise.NOISE_KINDS`)."""

PAPER_CONFIGS: Final = ("a0s5S25", "a4s4S25", "a2s6S25", "a5s5S40")
"""The configurations the paper reports (section 4, 'Architecture parameters')."""
SPACE_RADIUS_M: Final = 10.0
"""The paper's indoor space: the 10 m ball around UAV A."""
ABSURD_RANGE_M: Final = 2.0 * SPACE_RADIUS_M
"""An estimated range beyond twice the studied space counts as 'converged to an absurd
distance' (the paper's distance-only non-convergence)."""

_ARCH_RE: Final = re.compile(r"^a(\d+(?:\.\d+)?)s(\d+)S(\d+(?:\.\d+)?)$", re.IGNORECASE)


@dataclass(frozen=True, slots=True, kw_only=True)
class Architecture:
    """One receiver architecture and its timestamping error model.

    ``receivers_m`` is the body-FRD layout (one row per receiver). ``noise`` and
    ``noise_ticks`` select :func:`uwb_companion.sim.noise.noise_model`; for the paper's
    ``uniform`` model the error is an integer uniform in ``[-noise_ticks, noise_ticks]``.
    """

    name: str
    receivers_m: tuple[tuple[float, float, float], ...]
    noise: NoiseName = "uniform"
    noise_ticks: float = 0.0
    nlos_fraction: float = 0.0
    miss_probability: float = 0.0

    def __post_init__(self) -> None:
        if not 4 <= len(self.receivers_m) <= 8:
            raise ValueError(
                f"{self.name}: receivers_m must list 4 to 8 receivers, got {len(self.receivers_m)}"
            )
        if self.noise_ticks < 0:
            raise ValueError(f"{self.name}: noise_ticks must be >= 0, got {self.noise_ticks}")

    @property
    def receivers(self) -> Float64Array:  # (s, 3)
        """The layout as an array, metres."""
        out: Float64Array = np.asarray(self.receivers_m, dtype=np.float64)
        return out

    @property
    def radius_m(self) -> float:
        """Largest receiver distance from the body origin."""
        return float(np.max(np.linalg.norm(self.receivers, axis=1)))

    def model(self) -> NoiseModel:
        """The noise model of this architecture."""
        return noise_model(
            self.noise,
            noise_ticks=self.noise_ticks,
            nlos_fraction=self.nlos_fraction,
            miss_probability=self.miss_probability,
        )

    def sigma_s(self) -> float:
        """Standard deviation of one timestamp's error, seconds (the solver's ``sigma_s``)."""
        return sigma_ticks(self.model(), self.noise, self.noise_ticks) * TICK_S


def sigma_ticks(model: NoiseModel, noise: str, noise_ticks: float) -> float:
    """Timestamp error std, ticks: the model's own figure when it has one, else computed.

    Integer uniform in [-a, a] has σ = √(a(a+1)/3); pure quantisation σ = 1/√12 tick (the
    solver needs σ > 0, and quantisation is always there).
    """
    own = getattr(model, "sigma_ticks", None)
    if isinstance(own, int | float) and own > 0:
        return float(own)
    a = float(noise_ticks)
    if noise == "uniform":
        return max(math.sqrt(a * (a + 1.0) / 3.0), 1.0 / math.sqrt(12.0))
    if noise == "gaussian":
        return max(a, 1.0 / math.sqrt(12.0))
    return max(a, 1.0 / math.sqrt(12.0)) if noise != "dw1000-measured" else 10.0


def parse_architecture(name: str, *, noise: NoiseName = "uniform") -> Architecture:
    """``aXsYSZ`` -> an architecture, as in the paper's section 4.

    - X: timestamping error, ticks (uniform ±X; the noise flag may replace the model);
    - Y: number of receivers (4, 5, 6 or 8; Thomson layout, the paper's Figure 2);
    - Z: distance of the receivers to the centre of the UAV, centimetres (the paper's S;
      wingspan = 2 Z, so ``a0s5S25`` is the paper's 50 cm wingspan).
    """
    m = _ARCH_RE.match(name.strip())
    if m is None:
        raise ValueError(
            f"configuration {name!r} is not of the form aXsYSZ "
            "(X ticks of error, Y receivers, Z cm from the centre, e.g. a0s5S25)"
        )
    a, s, z = float(m.group(1)), int(m.group(2)), float(m.group(3))
    if z <= 0:
        raise ValueError(f"configuration {name!r}: S must be > 0 cm, got {z:g}")
    try:
        layout = thomson_layout_m(s, z / 100.0)
    except ValueError as exc:
        raise ValueError(f"configuration {name!r}: {exc}") from exc
    return Architecture(
        name=name.strip(),
        receivers_m=tuple(tuple(float(v) for v in row) for row in layout),  # type: ignore[misc]
        noise=noise,
        noise_ticks=a,
    )


def architecture_from_file(path: str | Path, *, noise: NoiseName | None = None) -> Architecture:
    """An architecture from a uwb-companion TOML config: ``[receivers]`` and ``[sim]``.

    The layout (or explicit ``positions_m``) comes from ``[receivers]``; the error model from
    ``[sim].noise``, ``noise_ticks``, ``nlos_fraction`` and ``miss_probability`` (``noise``
    overrides the model when given). Raises ``ConfigError`` for a bad file.
    """
    cfg = load_config(path)
    rx = receivers_from_config(cfg.receivers)
    model_name: NoiseName = noise if noise is not None else cfg.sim.noise
    return Architecture(
        name=Path(path).stem,
        receivers_m=tuple(tuple(float(v) for v in row) for row in rx),  # type: ignore[misc]
        noise=model_name,
        noise_ticks=cfg.sim.noise_ticks,
        nlos_fraction=cfg.sim.nlos_fraction,
        miss_probability=cfg.sim.miss_probability,
    )


def iter_architectures(
    names: Iterable[str], files: Iterable[str | Path], noise: NoiseName | None
) -> list[Architecture]:
    """Architectures from ``aXsYSZ`` names and config files, in the order given."""
    out = [parse_architecture(n, noise=noise or "uniform") for n in names]
    out.extend(architecture_from_file(f, noise=noise) for f in files)
    return out
