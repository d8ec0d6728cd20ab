"""The kernels' array layout (the ``IS`` / ``OS`` columns, the ``cf`` / ``ci`` parameters, the
counters) and their tuning constants: module globals, which numba bakes into the kernels.

Part of :mod:`uwb_companion.tracker.kernels`."""

from __future__ import annotations

import math
from typing import Final

from uwb_companion.model import BoolArray, Float64Array, IntArray

STATE_DIM: Final = 7
NEVER: Final = -(2**63)
"""``last_position_ns`` / ``last_altitude_ns`` of a track that never had one."""

# IS columns
I_EID: Final = 0
I_ALIVE: Final = 1
I_NC: Final = 2
I_T: Final = 3
I_CREATED: Final = 4
I_LU: Final = 5
I_PF: Final = 6
I_RECV: Final = 7
I_GIR: Final = 8
I_LP: Final = 9
I_LA: Final = 10
I_OWN_N: Final = 11
I_VERSION: Final = 12
I_LC: Final = 13
"""time of the last fused inverse range (curvature)"""
I_LV: Final = 14
"""time of the last fused payload velocity"""
I_LPA: Final = 15
"""time of the last fused payload altitude"""
I_LRHO: Final = 16
"""time of the inverse-range filter's state"""
I_GVR: Final = 17
"""payload velocities gated in a row (``reinit_after_gated`` of them re-initialise the velocity)"""
I_SIZE: Final = 18

# OS columns beyond the own-position sums (0-11)
O_CURV_INFO: Final = 12
"""Σ 1/σ_ρ² of the fused inverse ranges, forgotten with ``_CURVATURE_MEMORY_S``"""
O_DISP: Final = 13
"""(3) the neighbour's displacement integrated from its reported velocity"""
O_VEL: Final = 16
"""(3) its last reported velocity"""
O_BIAS_STD: Final = 19
"""the track's altitude-bias std (static table or payload)"""
O_RHO: Final = 20
"""the inverse-range filter (curvature alone): mean, 1/m, ..."""
O_RHO_VAR: Final = 21
"""... and variance"""
O_RHO_RATE: Final = 22
"""... and its random walk's rate (m/s) since its last packet: ``range_rate_std_m_s``, or
``landed_range_rate_std_m_s`` while we and the neighbour were both landed"""
O_DISP_VAR: Final = 23
"""the variance (per axis, m²) the reported velocities' noise put into ``O_DISP``"""
O_RHO_VZ: Final = 24
"""the running mean of the log of the fused packets' inverse-range variances (log 1/m²): each
packet is weighted with the larger of its own σ_w² and this mean's exponential (see
``_rho_update``) ..."""
O_RHO_N: Final = 25
"""... and how many packets it averages (capped at ``RHO_VZ_MEMORY``)"""
O_RHO_DRIFT: Final = 26
"""the range rate (m/s) the inverse-range filter drifts with since its last packet: ``u · (v −
v_own)``, the neighbour's last accepted payload velocity less ours along the bearing, or 0
(no payload velocity within ``_PAYLOAD_RECENT_NS``, or no own velocity); see ``_rho_update``"""
O_SIZE: Final = 27

# float parameters (cf)
F_ACCEL: Final = 0
F_BIAS_STD: Final = 1
F_BIAS_TAU: Final = 2
F_RMIN: Final = 3
F_RMAX: Final = 4
F_SPEED_STD: Final = 5
F_ALT_NOISE: Final = 6
F_GATE1: Final = 7
F_GATE2: Final = 8
F_GATE3: Final = 9
F_FLOOR2: Final = 10
F_VALID_FRACTION: Final = 11
F_DIST_ALPHA: Final = 12
"""1 − distance_probability: the lower bound's tail"""
F_PAY_BIAS_STD: Final = 13
F_PAY_ALT_NOISE: Final = 14
F_PAY_VEL_NOISE: Final = 15
F_PAY_MISALIGN: Final = 16
F_DIST_Z: Final = 17
"""the normal quantile of distance_probability"""
F_RANGE_RATE: Final = 18
"""range_rate_std_m_s: how fast a neighbour may close or leave, unseen"""
F_ALT_Z: Final = 19
"""the normal quantile of 1 − (1 − distance_probability)·MIXTURE_ALPHA: the altitude bound's
two factors (altitude difference, elevation) are each taken at it"""
F_VALID_SCALE: Final = 20
"""F_DIST_Z / F_ALT_Z: the lower bound's margin (range − bound) scaled from the bounds'
quantile to ``distance_probability``'s, for the ``range_valid`` band test"""
CF_SIZE: Final = 21

# integer parameters (ci)
P_TIMEOUT: Final = 0
P_COAST: Final = 1
P_REINIT: Final = 2
P_USE_ALT: Final = 3
P_USE_OWN: Final = 4
P_COMPONENTS: Final = 5
P_ALT_GAP: Final = 6
P_USE_CURV: Final = 7
P_USE_PAYLOAD: Final = 8
CI_SIZE: Final = 9

# counters, in tracker._COUNTERS order
C_FUSED: Final = 1
C_FUSED_BEARING: Final = 2
C_FUSED_POSITION: Final = 3
C_FUSED_ALTITUDE: Final = 4
C_GATED: Final = 5
C_GATED_ALTITUDE: Final = 6
C_SKIPPED_NOT_OK: Final = 7
C_SKIPPED_INVALID: Final = 8
C_RANGE_TOO_SHORT: Final = 9
C_RANGE_TOO_LONG: Final = 10
C_OUT_OF_ORDER: Final = 11
C_CREATED: Final = 12
C_REINITIALISED: Final = 13
C_DROPPED: Final = 14
C_FUSED_CURVATURE: Final = 18
C_GATED_CURVATURE: Final = 19
C_FUSED_PAYLOAD_ALTITUDE: Final = 20
C_GATED_PAYLOAD_ALTITUDE: Final = 21
C_FUSED_PAYLOAD_VELOCITY: Final = 22
C_GATED_PAYLOAD_VELOCITY: Final = 23
C_REINITIALISED_VELOCITY: Final = 27

_OUT_OF_ORDER_NS: Final = 100_000_000
_MAX_EXTRAPOLATION_NS: Final = 250_000_000
_MIN_RANGE_M: Final = 0.05
_LOG_CONSIDER: Final = math.log(1e3)
_LOG_PRUNE: Final = math.log(1e-4)
_EVIDENCE_FOR_WEIGHTS: Final = 1.0
_CURVATURE_MEMORY_S: Final = 10.0
"""the inverse-range information fades with this time constant (the neighbour may move)"""
_HUBER: Final = 2.0
RHO_VZ_MEMORY: Final = 50
"""the packets' variance is averaged over at most this many packets (5 s at 10 Hz)"""
_RHO_RATE_FLOOR_PER_M: Final = 0.5
"""The inverse-range filter's random walk has at least the rate of a neighbour this near
(1/ρ = 2 m) closing at ``range_rate_std_m_s``. Taken at the estimate alone, the rate is the
smallest exactly where the estimate lags a closing neighbour (far) and shrinks further as the
packets' noise pulls ρ down: the filter locked on a far range (measured with
``benchmarks/bench_range.py``: 10 % of outputs above the truth for neighbours closing at
1-3 m/s, 2-tick noise; 0 % with the floor). Keep equal to
``mixture.RHO_RATE_FLOOR_PER_M``."""
_RHO_RATE_FAR_PER_M: Final = 0.8
"""The walk's rate is taken at ``max(ρ, _RHO_RATE_FAR_PER_M) − σ`` (σ the filter's own std),
not below ``_RHO_RATE_FLOOR_PER_M``: at the filter's lower 1σ point, so a noise excursion
towards near ranges does not widen its own bound (the ``ρ²`` feedback, most of the static
swarm's blocking outputs at 2 ticks), and a neighbour the filter puts beyond 1.25 m walked as
one at 1.25 m less that σ, so a precise filter (2 ticks: σ ≈ 0.18 /m, the rate of one at
1.6 m) does not lag a neighbour that closes unseen, while a wide one (dw1000: σ ≈ 0.48 /m,
whose bound is near already) keeps the floor's (docs/tracker.md, "issue 13, ninth session").
Keep equal to ``mixture.RHO_RATE_FAR_PER_M``."""
MIXTURE_ALPHA: Final = 0.1
"""The mixture's bound is taken at this share of ``1 − distance_probability``: its linearised
range std is optimistic where altitude or velocity make the range observable (measured with
``benchmarks/bench_range.py``: 3 % of outputs above the truth at α itself; at α/4 0.65-0.97 %
in the Gaussian 2-tick payload rows, at α/10 0.11-0.22 %, the medians 1-2 % lower)."""
_VALID_BAND: Final = 1.5
"""``range_valid`` needs the range within this factor of the truth at ``distance_probability``:
``range − (range − range_lower_m)·F_VALID_SCALE ≥ range / _VALID_BAND`` (the mixture's and
the altitude's bound margin scaled from their quantile, α/10, to the distance probability's;
the curvature's, at α, as it is; issue 13: no valid range beyond 1.5×
the truth). The std test alone (``range_valid_fraction`` 0.25, a 1σ test) passed ranges
1.5× too long at 1.3σ: measured, altitude ranges with a 2-3σ barometric offset between the
drones (docs/tracker.md, "Altitude ranges and the barometric offset")."""
POSITION_MAX_REL_STD: Final = 0.1
"""A valid row is fused as a position only where its range std is within this share of its
range; beyond, as its direction and inverse range (equation 9), which are Gaussian where the
range is not. Measured (``benchmarks/bench_distance.py``, static neighbours at 1.5 m, Gaussian
2 ticks): the solver calls a row's range valid at σ_r/r < ``range_valid_fraction`` (0.25), so
at 1.5 m only the rows whose inverse range came out 2-2.5σ high are valid (0.67 m, std
0.16 m: 5σ from the truth in range); fused as positions they pulled the track to 0.7 m and
its bound below 0.6 m. At σ_r/r ≤ 0.1 the range's Gaussian and the inverse range's agree.
A valid row without an inverse range (a method or a source that gives none) is fused as a
position whatever its std: nothing else carries its range."""
_PAYLOAD_RECENT_NS: Final = 1_000_000_000
"""a reported velocity older than this is not integrated into the displacement"""
_SRC_SOLVER: Final = 0x01
_SRC_CURVATURE: Final = 0x02
_SRC_PARALLAX: Final = 0x04
_SRC_ALTITUDE: Final = 0x08
_SRC_VELOCITY: Final = 0x10
_MIXTURE_SOURCES: Final = _SRC_SOLVER | _SRC_PARALLAX | _SRC_ALTITUDE | _SRC_VELOCITY
_MAX_ANGLE_STD_RAD: Final = 0.5 * math.pi
_MAX_VAR_M2: Final = 1e8
_MAX_RANGE_M: Final = 1e6


Outputs = tuple[
    IntArray, Float64Array, Float64Array, Float64Array, Float64Array, Float64Array, BoolArray
]
"""What ``outputs`` returns (see there)."""
