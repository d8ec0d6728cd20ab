"""TDoA solver: arrival times of one packet at our receivers -> where the emitter is.

Stage 3 of the pipeline (pure). ``solve(arrivals_s, receivers_m, sigma_s=..., method=...)``
returns :class:`uwb_companion.model.Solutions`, one row per input row.

- ``arrivals_s`` (N, s): seconds from any origin per row (each row may have its own); NaN (or
  any non-finite value) = that receiver did not hear the packet. Per-receiver delay offsets
  are the caller's business: subtract them *before* calling, converted to seconds
  (``offsets_ticks * TICK_S``; reported = true + offset, see ``[receivers].offsets_ticks``).
- ``receivers_m`` (s, 3): receiver positions, body FRD (or any fixed frame: a room), metres.
- ``sigma_s``: std of one timestamp's error, seconds (> 0); it scales every covariance.
- Methods: the table :data:`METHODS` (name -> implementation), from which the config type
  (``[solver].method``: the flight methods), the command-line choices and the campaign derive.
  Adding a method is one module and one row here (and its name in :data:`Method`, checked at
  import).

Bad rows never raise: fewer than 4 usable receivers gives ``ok = False`` and NaN fields.
Bad *arguments* (shapes, sigma, method) raise ``ValueError``.

The default method is a numba kernel: :func:`warm_up` compiles it (or loads it from the
on-disk cache) on a tiny input, so the first packet does not wait for the compiler; the
daemon should call it before READY. Without it the first ``solve`` does the same.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Final, Literal, get_args

from uwb_companion.model import Float64Array, Solutions
from uwb_companion.solver import bounds, capacity
from uwb_companion.solver._arguments import checked_arguments
from uwb_companion.solver._compiled import warm_up
from uwb_companion.solver.default import solve_default
from uwb_companion.solver.nelder_mead import solve_nelder_mead
from uwb_companion.solver.reference import solve_scan_lm
from uwb_companion.solver.toa import solve_toa

__all__ = [
    "FLIGHT_METHODS",
    "METHODS",
    "FlightMethod",
    "Method",
    "SolverMethod",
    "bounds",
    "capacity",
    "solve",
    "warm_up",
]

FlightMethod = Literal["default", "nelder-mead", "scan-lm"]
"""The methods a flight can use (``[solver].method``): arrivals are TDoA receive times."""
Method = Literal[FlightMethod, "toa"]
"""Every method of :data:`METHODS` (``toa``: arrivals are times of flight, simulation only)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SolverMethod:
    """One row of the methods table.

    ``solve(arrivals_s, receivers_m, *, sigma_s, max_range_m, range_valid_max_rel_std,
    **options) -> Solutions``; ``options`` names the extra keyword arguments of :func:`solve`
    it takes (the others are not passed); ``flight``: it takes TDoA receive times (else times
    of flight: simulation only); ``summary``: one line for help texts; ``slow``: milliseconds
    per packet (a campaign gives it the slow methods' packet counts).
    """

    solve: Callable[..., Solutions]
    summary: str
    flight: bool = True
    options: tuple[Literal["reject_outliers"], ...] = ()
    infinite_range: bool = True
    slow: bool = False


METHODS: Final[Mapping[Method, SolverMethod]] = MappingProxyType(
    {
        "default": SolverMethod(
            solve=solve_default,
            summary="compiled, any geometry, robust (NLOS rejection), usable covariance",
            options=("reject_outliers",),
            infinite_range=False,
        ),
        "nelder-mead": SolverMethod(
            solve=solve_nelder_mead,
            summary="the paper's baseline: scipy Nelder-Mead from the array centre, slow",
            slow=True,
        ),
        "scan-lm": SolverMethod(
            solve=solve_scan_lm,
            summary="textbook range scan + Levenberg-Marquardt (numpy, the tests' oracle), slow",
            slow=True,
        ),
        "toa": SolverMethod(
            solve=solve_toa,
            summary="arrivals are times of flight (simulation only): closed form + Gauss-Newton",
            flight=False,
        ),
    }
)
"""The methods table: name -> implementation."""

FLIGHT_METHODS: Final[tuple[FlightMethod, ...]] = get_args(FlightMethod)


def _check_table() -> None:
    """The Literal types name exactly the table's methods (a static type cannot be computed
    from a table, so the two are checked against each other at import)."""
    names = {a for arg in get_args(Method) for a in (get_args(arg) or (arg,))}
    flight = {name for name, spec in METHODS.items() if spec.flight}
    if names != set(METHODS) or flight != set(FLIGHT_METHODS):
        raise RuntimeError(
            f"solver.Method {sorted(names)} / FlightMethod {sorted(FLIGHT_METHODS)} do not"
            f" match the METHODS table {sorted(METHODS)} (flight: {sorted(flight)})"
        )


_check_table()


def solve(
    arrivals_s: Float64Array,
    receivers_m: Float64Array,
    *,
    sigma_s: float,
    method: Method = "default",
    max_range_m: float = 50.0,
    range_valid_max_rel_std: float = 0.3,
    reject_outliers: bool = True,
) -> Solutions:
    """Estimate the emitter position of each packet (row) relative to our receiver array.

    Parameters
    ----------
    arrivals_s : array (N, s) or (s,)
        Receive times, seconds, any origin per row; NaN = missed. A 1-D array is one packet.
    receivers_m : array (s, 3)
        Receiver positions in body FRD (or any fixed frame), metres.
    sigma_s : float
        Standard deviation of one timestamp's error, seconds (> 0).
    method : str
        A name of :data:`METHODS`; see the module docstring.
    max_range_m : float
        Ranges are clamped to this (> 0). ``inf`` is allowed for the baselines only, to show
        their raw ranges.
    range_valid_max_rel_std : float
        ``range_valid`` needs ``range_std_m < this × range_m`` (default 0.3).
    reject_outliers : bool
        Default method only: NLOS receiver rejection with ≥ 5 receivers.

    Returns
    -------
    Solutions
        One row per packet.
    """
    spec = METHODS.get(method)
    if spec is None:
        raise ValueError(f"unknown solver method {method!r}, expected one of {tuple(METHODS)}")
    arr, rec, sigma, r_max = checked_arguments(
        arrivals_s,
        receivers_m,
        sigma_s=sigma_s,
        max_range_m=max_range_m,
        range_valid_max_rel_std=range_valid_max_rel_std,
        finite_range_for=None if spec.infinite_range else method,
    )
    if spec.options:  # the default method's (a call per packet: no dict built here)
        return spec.solve(
            arr,
            rec,
            sigma_s=sigma,
            max_range_m=r_max,
            range_valid_max_rel_std=range_valid_max_rel_std,
            reject_outliers=reject_outliers,
        )
    return spec.solve(
        arr,
        rec,
        sigma_s=sigma,
        max_range_m=r_max,
        range_valid_max_rel_std=range_valid_max_rel_std,
    )
