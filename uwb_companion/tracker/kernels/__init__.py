"""Compiled kernels of the tracker: every track's mixture in persistent arrays, one call per
``update`` / ``tracks``.

Stage: pure maths of the tracker (its hot path), compiled with numba (``uwb_companion._jit``).
The equations are those of :mod:`mixture` (numbered there), written as loops over the
components of one track with the structure of ``F`` and ``H`` used (as the numpy version before
them did): predict as row/column operations on the position/velocity blocks; the bearing's
``H`` non-zero in its position block only, its 2×2 innovation covariance inverted by formula;
the Joseph form as ``A = P − K (H P)``, ``P⁺ = A − (A Hᵀ − K R) Kᵀ`` (identical to
``(I − KH) P (I − KH)ᵀ + K R Kᵀ``; upper triangle computed, mirrored); the 3×3 position
innovation inverted by cofactors.
Differences from ``mixture`` are rounding only.

State (the arrays ``Tracker`` allocates and grows): track slot ``s`` owns ``X[s, :nc]``
(K, 7), ``P[s, :nc]`` (K, 7, 7), ``LW[s, :nc]`` (log weights, normalised), ``LR[s, :nc]``
(range-evidence log weights: the prior times the range measurements' likelihoods), its
integers ``IS[s]`` (columns ``I_*``), ``OS[s]`` (columns ``O_*``: Σ relative baseline and Σ its
outer product at the fused packets, the curvature information, the neighbour's reported
displacement and velocity, the bias std, the inverse-range filter) and ``ALTN[s]`` (the
neighbour's known altitude from the static table, NaN if none). Components stay
packed at the front, in order. A kernel call allocates its outputs and a few scratch arrays
(and one small array per new track), never raises on bad numbers (divisions are guarded: a
degenerate component is dropped, a degenerate measurement rejected, as ``mixture.update``
does), and releases the GIL.

Rows are fused one after the other in time order; tracks are independent, so a call's results
and counters are those of one packet per call. Counters (``C_*``) are added into an int64
array in place.

Modules, one concept each: ``_layout`` (columns, parameters, counters, constants), ``_own``
(own state at a time), ``_ekf`` (the mixture EKF predict/update), ``_inverse_range`` (the
curvature's 1-D inverse-range filter), ``_bounds`` (the mixture's range bound), ``_altitude``
(the altitude model and its bound), ``_payload`` (the reported velocity; the payload columns'
checks), ``_track`` (a track slot), ``_fuse`` (the batch driver), ``_outputs`` (``Track``
values), ``_iso`` (``update_iso``).
Every public name is re-exported here, and the private kernels the tests call directly.
"""

from __future__ import annotations

from uwb_companion.tracker.kernels._bounds import _lower_bound as _lower_bound
from uwb_companion.tracker.kernels._ekf import _bearing_update as _bearing_update
from uwb_companion.tracker.kernels._ekf import _linear_update as _linear_update
from uwb_companion.tracker.kernels._ekf import _predict as _predict
from uwb_companion.tracker.kernels._fuse import fuse_rows as fuse_rows
from uwb_companion.tracker.kernels._inverse_range import (
    _inverse_range_update as _inverse_range_update,
)
from uwb_companion.tracker.kernels._inverse_range import _rho_bound as _rho_bound
from uwb_companion.tracker.kernels._inverse_range import _rho_update as _rho_update
from uwb_companion.tracker.kernels._iso import update_iso as update_iso
from uwb_companion.tracker.kernels._layout import C_CREATED as C_CREATED
from uwb_companion.tracker.kernels._layout import C_DROPPED as C_DROPPED
from uwb_companion.tracker.kernels._layout import C_FUSED as C_FUSED
from uwb_companion.tracker.kernels._layout import C_FUSED_ALTITUDE as C_FUSED_ALTITUDE
from uwb_companion.tracker.kernels._layout import C_FUSED_BEARING as C_FUSED_BEARING
from uwb_companion.tracker.kernels._layout import C_FUSED_CURVATURE as C_FUSED_CURVATURE
from uwb_companion.tracker.kernels._layout import (
    C_FUSED_PAYLOAD_ALTITUDE as C_FUSED_PAYLOAD_ALTITUDE,
)
from uwb_companion.tracker.kernels._layout import (
    C_FUSED_PAYLOAD_VELOCITY as C_FUSED_PAYLOAD_VELOCITY,
)
from uwb_companion.tracker.kernels._layout import C_FUSED_POSITION as C_FUSED_POSITION
from uwb_companion.tracker.kernels._layout import C_GATED as C_GATED
from uwb_companion.tracker.kernels._layout import C_GATED_ALTITUDE as C_GATED_ALTITUDE
from uwb_companion.tracker.kernels._layout import C_GATED_CURVATURE as C_GATED_CURVATURE
from uwb_companion.tracker.kernels._layout import (
    C_GATED_PAYLOAD_ALTITUDE as C_GATED_PAYLOAD_ALTITUDE,
)
from uwb_companion.tracker.kernels._layout import (
    C_GATED_PAYLOAD_VELOCITY as C_GATED_PAYLOAD_VELOCITY,
)
from uwb_companion.tracker.kernels._layout import C_OUT_OF_ORDER as C_OUT_OF_ORDER
from uwb_companion.tracker.kernels._layout import C_RANGE_TOO_LONG as C_RANGE_TOO_LONG
from uwb_companion.tracker.kernels._layout import C_RANGE_TOO_SHORT as C_RANGE_TOO_SHORT
from uwb_companion.tracker.kernels._layout import C_REINITIALISED as C_REINITIALISED
from uwb_companion.tracker.kernels._layout import C_SKIPPED_INVALID as C_SKIPPED_INVALID
from uwb_companion.tracker.kernels._layout import C_SKIPPED_NOT_OK as C_SKIPPED_NOT_OK
from uwb_companion.tracker.kernels._layout import CF_SIZE as CF_SIZE
from uwb_companion.tracker.kernels._layout import CI_SIZE as CI_SIZE
from uwb_companion.tracker.kernels._layout import F_ACCEL as F_ACCEL
from uwb_companion.tracker.kernels._layout import F_ALT_NOISE as F_ALT_NOISE
from uwb_companion.tracker.kernels._layout import F_ALT_Z as F_ALT_Z
from uwb_companion.tracker.kernels._layout import F_BIAS_STD as F_BIAS_STD
from uwb_companion.tracker.kernels._layout import F_BIAS_TAU as F_BIAS_TAU
from uwb_companion.tracker.kernels._layout import F_DIST_ALPHA as F_DIST_ALPHA
from uwb_companion.tracker.kernels._layout import F_DIST_Z as F_DIST_Z
from uwb_companion.tracker.kernels._layout import F_FLOOR2 as F_FLOOR2
from uwb_companion.tracker.kernels._layout import F_GATE1 as F_GATE1
from uwb_companion.tracker.kernels._layout import F_GATE2 as F_GATE2
from uwb_companion.tracker.kernels._layout import F_GATE3 as F_GATE3
from uwb_companion.tracker.kernels._layout import F_PAY_ALT_NOISE as F_PAY_ALT_NOISE
from uwb_companion.tracker.kernels._layout import F_PAY_BIAS_STD as F_PAY_BIAS_STD
from uwb_companion.tracker.kernels._layout import F_PAY_MISALIGN as F_PAY_MISALIGN
from uwb_companion.tracker.kernels._layout import F_PAY_VEL_NOISE as F_PAY_VEL_NOISE
from uwb_companion.tracker.kernels._layout import F_RANGE_RATE as F_RANGE_RATE
from uwb_companion.tracker.kernels._layout import F_RMAX as F_RMAX
from uwb_companion.tracker.kernels._layout import F_RMIN as F_RMIN
from uwb_companion.tracker.kernels._layout import F_SPEED_STD as F_SPEED_STD
from uwb_companion.tracker.kernels._layout import F_VALID_FRACTION as F_VALID_FRACTION
from uwb_companion.tracker.kernels._layout import F_VALID_SCALE as F_VALID_SCALE
from uwb_companion.tracker.kernels._layout import I_ALIVE as I_ALIVE
from uwb_companion.tracker.kernels._layout import I_CREATED as I_CREATED
from uwb_companion.tracker.kernels._layout import I_EID as I_EID
from uwb_companion.tracker.kernels._layout import I_GIR as I_GIR
from uwb_companion.tracker.kernels._layout import I_LA as I_LA
from uwb_companion.tracker.kernels._layout import I_LC as I_LC
from uwb_companion.tracker.kernels._layout import I_LP as I_LP
from uwb_companion.tracker.kernels._layout import I_LPA as I_LPA
from uwb_companion.tracker.kernels._layout import I_LRHO as I_LRHO
from uwb_companion.tracker.kernels._layout import I_LU as I_LU
from uwb_companion.tracker.kernels._layout import I_LV as I_LV
from uwb_companion.tracker.kernels._layout import I_NC as I_NC
from uwb_companion.tracker.kernels._layout import I_OWN_N as I_OWN_N
from uwb_companion.tracker.kernels._layout import I_PF as I_PF
from uwb_companion.tracker.kernels._layout import I_RECV as I_RECV
from uwb_companion.tracker.kernels._layout import I_SIZE as I_SIZE
from uwb_companion.tracker.kernels._layout import I_T as I_T
from uwb_companion.tracker.kernels._layout import I_VERSION as I_VERSION
from uwb_companion.tracker.kernels._layout import MIXTURE_ALPHA as MIXTURE_ALPHA
from uwb_companion.tracker.kernels._layout import NEVER as NEVER
from uwb_companion.tracker.kernels._layout import O_BIAS_STD as O_BIAS_STD
from uwb_companion.tracker.kernels._layout import O_CURV_INFO as O_CURV_INFO
from uwb_companion.tracker.kernels._layout import O_DISP as O_DISP
from uwb_companion.tracker.kernels._layout import O_DISP_VAR as O_DISP_VAR
from uwb_companion.tracker.kernels._layout import O_RHO as O_RHO
from uwb_companion.tracker.kernels._layout import O_RHO_DRIFT as O_RHO_DRIFT
from uwb_companion.tracker.kernels._layout import O_RHO_N as O_RHO_N
from uwb_companion.tracker.kernels._layout import O_RHO_RATE as O_RHO_RATE
from uwb_companion.tracker.kernels._layout import O_RHO_VAR as O_RHO_VAR
from uwb_companion.tracker.kernels._layout import O_RHO_VZ as O_RHO_VZ
from uwb_companion.tracker.kernels._layout import O_SIZE as O_SIZE
from uwb_companion.tracker.kernels._layout import O_VEL as O_VEL
from uwb_companion.tracker.kernels._layout import P_ALT_GAP as P_ALT_GAP
from uwb_companion.tracker.kernels._layout import P_COAST as P_COAST
from uwb_companion.tracker.kernels._layout import P_COMPONENTS as P_COMPONENTS
from uwb_companion.tracker.kernels._layout import P_REINIT as P_REINIT
from uwb_companion.tracker.kernels._layout import P_TIMEOUT as P_TIMEOUT
from uwb_companion.tracker.kernels._layout import P_USE_ALT as P_USE_ALT
from uwb_companion.tracker.kernels._layout import P_USE_CURV as P_USE_CURV
from uwb_companion.tracker.kernels._layout import P_USE_OWN as P_USE_OWN
from uwb_companion.tracker.kernels._layout import P_USE_PAYLOAD as P_USE_PAYLOAD
from uwb_companion.tracker.kernels._layout import POSITION_MAX_REL_STD as POSITION_MAX_REL_STD
from uwb_companion.tracker.kernels._layout import RHO_VZ_MEMORY as RHO_VZ_MEMORY
from uwb_companion.tracker.kernels._layout import STATE_DIM as STATE_DIM
from uwb_companion.tracker.kernels._layout import Outputs as Outputs
from uwb_companion.tracker.kernels._outputs import outputs as outputs
from uwb_companion.tracker.kernels._payload import (
    _fuse_velocity as _fuse_velocity,
)
from uwb_companion.tracker.kernels._payload import payload_columns as payload_columns
from uwb_companion.tracker.kernels._track import _moments as _moments
from uwb_companion.tracker.kernels._track import _workspace as _workspace

__all__ = [
    "CF_SIZE",
    "CI_SIZE",
    "I_SIZE",
    "NEVER",
    "fuse_rows",
    "outputs",
    "payload_columns",
    "update_iso",
]
