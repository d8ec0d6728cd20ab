"""Stage 4: solver ``Solutions`` -> one fused ``Track`` per neighbour.

Pure and synchronous: time comes in as arguments (host monotonic ns), never from a clock.

Cost: every track's mixture lives in persistent arrays (one slot per neighbour), and one call
of a compiled kernel (``kernels``) does the whole of an ``update``: the rows checked, sorted by
time and put in local NED, fused one after the other, and the outputs of the changed tracks;
``tracks(now_ns)`` is one kernel call too, with its output cached per ``(now_ns, state
version)``. Python is left with the Track objects. See docs/tracker.md, "Cost".

Inputs
    - ``push_attitude`` / ``push_position`` / ``push_altitude``: our attitude (body FRD -> local
      NED), LOCAL_POSITION_NED and altitude from the autopilot link, kept as short histories and
      interpolated at each packet's time.
    - ``update(emitter_ids, host_time_ns, sol, states=None)``: solver rows, one per packet,
      with the neighbour state each packet carried (protocol 2) or ``None``.
Outputs
    - ``update`` returns the tracks it changed (at their packet's time);
    - ``tracks(now_ns)`` predicts every live track to ``now_ns`` and drops those silent for
      ``timeout_s``. Positions are relative to us, in local NED and in body FRD (rotated with our
      attitude at ``now_ns``), with their covariances.

The filter (``mixture``): a range-parametrised EKF in local NED, its state the neighbour's
position and velocity (our own position is a known input, so our motion is bearing parallax).
Per packet it fuses either the direction (range not valid: a 2-D bearing measurement whose noise
is the solver's ``angle_std_rad``, or with ``direction_noise = "full"`` the angular part of its
covariance; the solver's very elongated position covariance is never used as a 3-D
measurement) or the position (range valid and not closer than ``range_prior_min_m``: with the
solver's full covariance), then our
altitude difference to a neighbour of known altitude (static table or payload), its payload
velocity, and the packet's inverse range (curvature; also into a 1-D inverse-range filter whose
upper quantile bounds the range from below: ``Track.range_lower_m``). Every measurement is
gated by its Mahalanobis distance. The track id is the emitter id. Without any attitude sample
the attitude is the identity (level, facing north); our position is relative to our first
position sample (unknown before it: taken as that sample), and a jump of the local frame is
re-based (``own_position_resets``); with ``use_own_motion`` off it is the origin.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any, Final

import numpy as np
import numpy.typing as npt

from uwb_companion.config import TrackerConfig
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    Float64Array,
    IntArray,
    NeighbourState,
    NeighbourStateFlag,
    NeighbourStates,
    OwnPositionSample,
    Solutions,
    Track,
    take_rows,
)
from uwb_companion.tracker import kernels as kn
from uwb_companion.tracker import mixture as mx
from uwb_companion.tracker.history import AltitudeHistory, AttitudeHistory, PositionHistory

__all__ = ["Tracker", "warm_up"]

_logger = logging.getLogger(__name__)

_LANDED: Final = int(NeighbourStateFlag.LANDED)
_ALTITUDE_MAX_GAP_NS: Final = 1_000_000_000
_MAX_ANGLE_STD_RAD: Final = 0.5 * math.pi
"""A larger angular std is clipped to this: such a direction says almost nothing."""
_MAX_VAR_M2: Final = 1e8
_MAX_RANGE_M: Final = 1e6
_INITIAL_SLOTS: Final = 16
_COUNTERS: Final = (
    "packets",
    "fused",
    "fused_bearing",
    "fused_position",
    "fused_altitude",
    "gated",
    "gated_altitude",
    "skipped_not_ok",
    "skipped_invalid",
    "range_too_short",
    "range_too_long",
    "out_of_order",
    "created",
    "reinitialised",
    "dropped",
    "bad_attitude",
    "bad_position",
    "bad_altitude",
    "fused_curvature",
    "gated_curvature",
    "fused_payload_altitude",
    "gated_payload_altitude",
    "fused_payload_velocity",
    "gated_payload_velocity",
    "stale_payload",
    "own_position_resets",
    "landed_packets",
    "reinitialised_velocity",
)
_C_PACKETS: Final = 0
_C_DROPPED: Final = _COUNTERS.index("dropped")
_C_BAD_ATTITUDE: Final = _COUNTERS.index("bad_attitude")
_C_BAD_POSITION: Final = _COUNTERS.index("bad_position")
_C_BAD_ALTITUDE: Final = _COUNTERS.index("bad_altitude")
_C_STALE_PAYLOAD: Final = _COUNTERS.index("stale_payload")
_C_OWN_RESETS: Final = _COUNTERS.index("own_position_resets")
_C_LANDED: Final = _COUNTERS.index("landed_packets")
_LANDED_MAX_AGE_NS: Final = 1_000_000_000
"""Our landed state (``AttitudeSample.landed``) applies to packets within this of its sample."""
_OWN_JUMP_ACCEL_M_S2: Final = 10.0
"""An own-position step beyond ``own_position_jump_m`` plus what this acceleration explains
over the gap (from the previous sample's velocity) is a jump or reset of the local frame."""

_AnyArray = npt.NDArray[Any]

# Track's fields in order, for the trusted constructor in Tracker._tracks_of: a field added to
# Track fails here, at import, instead of being left unset (tests/tracker compare the tracks).
_TRACK_FIELDS: Final = (
    "emitter_id",
    "host_time_ns",
    "position_body_m",
    "covariance_body_m2",
    "position_ned_m",
    "covariance_ned_m2",
    "range_m",
    "range_std_m",
    "angle_std_rad",
    "range_valid",
    "coasting",
    "packets_fused",
    "receivers_used",
    "last_update_ns",
    "range_lower_m",
    "range_sources",
)
if tuple(f.name for f in dataclasses.fields(Track)) != _TRACK_FIELDS:  # pragma: no cover
    raise ImportError("Track's fields changed: update tracker._TRACK_FIELDS and _tracks_of")
_TRACK_SETTERS: Final = tuple(getattr(Track, name).__set__ for name in _TRACK_FIELDS)
_NEW: Final = object.__new__


def _arr(a: object, dtype: type) -> _AnyArray:
    """``a`` as a C-contiguous, writeable array of ``dtype`` (one numba signature for all)."""
    out: _AnyArray = np.ascontiguousarray(a, dtype=dtype)
    return out if out.flags.writeable else out.copy()


def _shape(a: object) -> tuple[int, ...]:
    """``np.shape(a)``, without its dispatch for an array (~1 µs a call)."""
    out: tuple[int, ...] = a.shape if isinstance(a, np.ndarray) else np.shape(a)  # type: ignore[call-overload]
    return out


def chi2_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of χ² with 1, 2 or 3 degrees of freedom (the gates), in closed form or
    by bisection on the closed-form CDF: scipy.stats would cost ~68 MB of resident memory for
    three numbers (tested against it)."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"chi2_quantile: p must be in (0, 1), got {p}")
    q = 1.0 - p  # the tail, where the precision is needed (p = 0.999 and beyond)
    if dof == 1:
        z = NormalDist().inv_cdf(0.5 * q)
        return z * z
    if dof == 2:
        return -2.0 * math.log(q)
    if dof != 3:
        raise ValueError(f"chi2_quantile: dof must be 1, 2 or 3, got {dof}")

    def sf3(x: float) -> float:  # survival function of chi2 with 3 dof
        return math.erfc(math.sqrt(0.5 * x)) + math.sqrt(2.0 * x / math.pi) * math.exp(-0.5 * x)

    lo, hi = 0.0, 1.0
    while sf3(hi) > q:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if sf3(mid) > q:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-14 * hi:
            break
    return 0.5 * (lo + hi)


class Tracker:
    """Per-neighbour fusion of solver outputs; see the module docstring.

    Parameters
    ----------
    cfg : TrackerConfig
        The ``[tracker]`` section.
    neighbour_altitude_m : mapping of emitter id -> altitude, optional
        Known neighbour altitudes (same reference as our ``AltitudeSample``); merged over
        ``cfg.neighbour_altitude_m``. Used when ``cfg.use_altitude``.
    """

    def __init__(
        self, cfg: TrackerConfig, *, neighbour_altitude_m: Mapping[int, float] | None = None
    ) -> None:
        self._cfg = cfg
        alts = {int(k): float(v) for k, v in cfg.neighbour_altitude_m.items()}
        if neighbour_altitude_m is not None:
            for k, v in neighbour_altitude_m.items():
                if not math.isfinite(v):
                    raise ValueError(f"neighbour_altitude_m[{k}] must be finite, got {v}")
                alts[int(k)] = float(v)
        self._neighbour_alt = alts
        history_ns = int(cfg.history_s * 1e9)
        self._attitude = AttitudeHistory(history_ns)
        self._position = PositionHistory(history_ns)
        self._altitude = AltitudeHistory(history_ns, _ALTITUDE_MAX_GAP_NS)
        self._counts = np.zeros(len(_COUNTERS), dtype=np.int64)
        p = cfg.gate_probability
        self._gate_d2 = {d: chi2_quantile(p, d) for d in (1, 2, 3)}
        self._timeout_ns = int(cfg.timeout_s * 1e9)
        self._floor2 = cfg.angle_noise_floor_rad**2
        self._own_version = 0
        cf = np.zeros(kn.CF_SIZE)
        cf[kn.F_ACCEL] = cfg.accel_noise_m_s2
        cf[kn.F_BIAS_STD] = cfg.altitude_std_m
        cf[kn.F_BIAS_TAU] = cfg.altitude_correlation_s
        cf[kn.F_RMIN] = cfg.range_prior_min_m
        cf[kn.F_RMAX] = cfg.range_prior_max_m
        cf[kn.F_SPEED_STD] = cfg.initial_speed_std_m_s
        cf[kn.F_ALT_NOISE] = cfg.altitude_noise_m
        cf[kn.F_GATE1], cf[kn.F_GATE2], cf[kn.F_GATE3] = (self._gate_d2[d] for d in (1, 2, 3))
        cf[kn.F_FLOOR2] = self._floor2
        cf[kn.F_VALID_FRACTION] = cfg.range_valid_fraction
        cf[kn.F_DIST_ALPHA] = 1.0 - cfg.distance_probability
        cf[kn.F_DIST_Z] = NormalDist().inv_cdf(cfg.distance_probability)
        cf[kn.F_RANGE_RATE] = cfg.range_rate_std_m_s
        cf[kn.F_ALT_Z] = NormalDist().inv_cdf(
            1.0 - (1.0 - cfg.distance_probability) * kn.MIXTURE_ALPHA
        )
        cf[kn.F_VALID_SCALE] = cf[kn.F_DIST_Z] / cf[kn.F_ALT_Z]
        cf[kn.F_PAY_BIAS_STD] = cfg.payload_altitude_std_m
        cf[kn.F_PAY_ALT_NOISE] = cfg.payload_altitude_noise_m
        cf[kn.F_PAY_VEL_NOISE] = cfg.payload_velocity_noise_m_s
        cf[kn.F_PAY_MISALIGN] = math.radians(cfg.payload_heading_misalignment_deg)
        ci = np.zeros(kn.CI_SIZE, dtype=np.int64)
        ci[kn.P_TIMEOUT] = self._timeout_ns
        ci[kn.P_COAST] = int(cfg.coast_after_s * 1e9)
        ci[kn.P_REINIT] = cfg.reinit_after_gated
        ci[kn.P_USE_ALT] = int(cfg.use_altitude)
        ci[kn.P_USE_OWN] = int(cfg.use_own_motion)
        ci[kn.P_COMPONENTS] = cfg.range_components
        ci[kn.P_ALT_GAP] = _ALTITUDE_MAX_GAP_NS
        ci[kn.P_USE_CURV] = int(cfg.use_curvature)
        ci[kn.P_USE_PAYLOAD] = int(cfg.use_payloads)
        self._cf, self._ci = cf, ci
        self._own_offset: tuple[float, float, float] | None = None
        """The local frame's position of our first sample (plus every detected jump): our
        positions are relative to it (None: no sample yet)."""
        self._own_last: tuple[int, tuple[float, ...]] | None = None
        """The newest raw position sample: time, position and velocity."""
        self._landed: tuple[int, bool] | None = None
        """Our newest landed state from the autopilot (``AttitudeSample.landed``): time, state."""
        self._neighbour_landed: dict[int, int] = {}
        """Per emitter: the time of its newest payload saying LANDED (dropped with its track, or
        by a payload with flags but not LANDED)."""
        # the store: one slot per track (kernels' module docstring)
        k = cfg.range_components
        n = _INITIAL_SLOTS
        self._X = np.zeros((n, k, mx.STATE_DIM))
        self._P = np.zeros((n, k, mx.STATE_DIM, mx.STATE_DIM))
        self._LW = np.zeros((n, k))
        self._LR = np.zeros((n, k))
        self._IS = np.zeros((n, kn.I_SIZE), dtype=np.int64)
        self._OS = np.zeros((n, kn.O_SIZE))
        self._ALTN = np.full(n, math.nan)
        self._slot: dict[int, int] = {}
        self._free = list(range(n - 1, -1, -1))
        self._last: tuple[int, int, IntArray, list[int], list[Track]] | None = None
        """The previous ``tracks`` call: now_ns, own-state version, live slots, their state
        versions, the Tracks it returned."""
        self._sorted: IntArray | None = None
        """Slots of the live tracks in emitter-id order (None: to recompute)."""

    # -- own state ------------------------------------------------------------------------

    def push_attitude(self, s: AttitudeSample) -> None:
        """Our attitude (body FRD -> local NED) at ``s.host_time_ns``, and the autopilot's landed
        state it carries (``None``: unknown)."""
        self._own_version += 1
        if self._landed is None or s.host_time_ns >= self._landed[0]:
            self._landed = (s.host_time_ns, s.landed is True)
        if not self._attitude.push(s):
            self._counts[_C_BAD_ATTITUDE] += 1

    def push_position(self, s: OwnPositionSample) -> None:
        """Our LOCAL_POSITION_NED at ``s.host_time_ns``.

        Positions are taken relative to the first sample (our position before it is unknown,
        not the frame's origin), and a step of the local frame that our velocity does not
        explain (an EKF reset, a restarted autopilot) is absorbed into that offset and counted
        (``own_position_resets``): neither shows as parallax."""
        self._own_version += 1
        try:  # in scalars (10 Hz; numpy's calls on 3-vectors cost ~1 µs each): the same values
            raw = [float(v) for v in (*s.position_ned_m, *s.velocity_ned_m_s)]
        except (TypeError, ValueError):
            raw = []
        if len(raw) != 6 or not all(math.isfinite(v) and abs(v) <= 1e7 for v in raw[:3]):
            self._counts[_C_BAD_POSITION] += 1
            return
        p0, p1, p2 = raw[0], raw[1], raw[2]
        v0, v1, v2 = (v if math.isfinite(v) and abs(v) < 1e4 else 0.0 for v in raw[3:])
        t = s.host_time_ns
        if self._own_offset is None:
            self._own_offset = (p0, p1, p2)
        else:
            last = self._own_last
            if last is not None and t > last[0]:
                dt = (t - last[0]) * 1e-9
                lv = last[1]
                step = np.array(
                    [
                        p0 - (lv[0] + 0.5 * dt * (lv[3] + v0)),
                        p1 - (lv[1] + 0.5 * dt * (lv[4] + v1)),
                        p2 - (lv[2] + 0.5 * dt * (lv[5] + v2)),
                    ]
                )
                limit = self._cfg.own_position_jump_m + 0.5 * _OWN_JUMP_ACCEL_M_S2 * dt * dt
                if float(np.linalg.norm(step)) > limit:
                    o = self._own_offset
                    self._own_offset = (
                        o[0] + float(step[0]),
                        o[1] + float(step[1]),
                        o[2] + float(step[2]),
                    )
                    self._counts[_C_OWN_RESETS] += 1
        if self._own_last is None or t > self._own_last[0]:
            self._own_last = (t, (p0, p1, p2, v0, v1, v2))
        o = self._own_offset
        rs = OwnPositionSample(
            host_time_ns=t,
            position_ned_m=(p0 - o[0], p1 - o[1], p2 - o[2]),
            velocity_ned_m_s=(v0, v1, v2),
        )
        if not self._position.push(rs):
            self._counts[_C_BAD_POSITION] += 1

    def push_altitude(self, s: AltitudeSample) -> None:
        """Our altitude (positive up) at ``s.host_time_ns``."""
        self._own_version += 1
        if not self._altitude.push(s):
            self._counts[_C_BAD_ALTITUDE] += 1

    def counters(self) -> dict[str, int]:
        """Every counter, plus ``tracks`` (live tracks now)."""
        out = dict(zip(_COUNTERS, self._counts.tolist(), strict=True))
        out["tracks"] = len(self._slot)
        return out

    def mixture(self, emitter_id: int) -> mx.Mixture | None:
        """A copy of the mixture of ``emitter_id``'s track (``None``: no such track), for
        tests and diagnostics."""
        s = self._slot.get(emitter_id)
        if s is None:
            return None
        nc = int(self._IS[s, kn.I_NC])
        return mx.Mixture(
            x=self._X[s, :nc].copy(), P=self._P[s, :nc].copy(), log_w=self._LW[s, :nc].copy()
        )

    # -- packets --------------------------------------------------------------------------

    def update(
        self,
        emitter_ids: Sequence[int],
        host_time_ns: Sequence[int],
        sol: Solutions,
        states: NeighbourStates | Sequence[NeighbourState | None] | None = None,
    ) -> list[Track]:
        """Fuse solver rows (row i: packet of ``emitter_ids[i]`` at ``host_time_ns[i]``).

        ``states``: the neighbour state each packet carried (protocol 2 payload; ``None`` for a
        packet without one), or the same as columns (``NeighbourStates``, the pipeline's). Its
        altitude (flag valid, ``age_ms`` ≤ ``payload_max_age_ms``) is an altitude measurement,
        its velocity one of the neighbour's velocity; both gated.

        Rows are processed in time order. Rows with ``ok`` False or non-finite values are
        skipped (counted). Returns one ``Track`` per neighbour changed by this call, at the time
        of its last packet here, in emitter-id order.
        """
        n = len(sol)
        if len(emitter_ids) != n or len(host_time_ns) != n:
            raise ValueError(
                f"update: {len(emitter_ids)} emitter ids and {len(host_time_ns)} times for "
                f"{n} solutions; expected one each"
            )
        if states is not None and len(states) != n:
            raise ValueError(f"update: {len(states)} states for {n} solutions")
        self._counts[_C_PACKETS] += n
        if n == 0:
            return []
        if states is not None and not isinstance(states, NeighbourStates):
            states = NeighbourStates.from_rows(states)
        slot = self._slot
        fresh: list[int] = []
        try:  # every neighbour known (the steady state)
            slots = np.array([slot[e] for e in emitter_ids], dtype=np.int64)
        except KeyError:
            ids = [int(e) for e in emitter_ids]
            fresh = [e for e in dict.fromkeys(ids) if e not in slot]
            for e in fresh:
                self._new_slot(e)
            slots = np.array([slot[e] for e in ids], dtype=np.int64)
        t_all = _arr(host_time_ns, np.int64)
        alt_pay, vel_pay = self._payload_arrays(states)
        rate = self._rate_array(emitter_ids, states, t_all)
        att_t, att_q = self._attitude.arrays()
        pos_t, pos_v = self._position.arrays()
        if self._cfg.direction_noise == "isotropic" and (
            _shape(sol.ok) == (n,)
            and _shape(sol.direction) == (n, 3)
            and _shape(sol.angle_std_rad) == (n,)
            and _shape(sol.range_valid) == (n,)
            and _shape(sol.position_m) == (n, 3)
            and _shape(sol.covariance_m2) == (n, 3, 3)
            and len(_shape(sol.receivers_used)) == 1
        ):
            alt_t, alt_v = self._altitude.arrays()
            res = kn.update_iso(
                slots,
                t_all,
                _arr(sol.ok, np.bool_),
                _arr(sol.direction, np.float64),
                _arr(sol.angle_std_rad, np.float64),
                _arr(sol.range_valid, np.bool_),
                _arr(sol.position_m, np.float64),
                _arr(sol.covariance_m2, np.float64),
                _arr(sol.receivers_used, np.int64),
                _rows_or_empty(sol.inverse_range_per_m, n),
                _rows_or_empty(sol.inverse_range_std_per_m, n),
                alt_pay,
                vel_pay,
                rate,
                self._X,
                self._P,
                self._LW,
                self._LR,
                self._IS,
                self._OS,
                self._ALTN,
                att_t,
                att_q,
                pos_t,
                pos_v,
                alt_t,
                alt_v,
                self._cf,
                self._ci,
                self._counts,
            )
        else:
            res = self._update_rowwise(slots, t_all, sol, alt_pay, vel_pay, rate)
        for e in fresh:  # every row of a new neighbour skipped: no track
            s = slot[e]
            if self._IS[s, kn.I_ALIVE] == 0:
                self._release(e)
        return self._tracks_of(res)

    def tracks(self, now_ns: int) -> list[Track]:
        """Every live track predicted to ``now_ns`` (timed-out ones are dropped first).

        A track unchanged since the previous call at the same ``now_ns`` (and no new own-state
        sample since) is returned from a cache.
        """
        if not self._slot:
            return []
        IS = self._IS
        slots = self._live()
        silent = (now_ns - IS[slots, kn.I_LU]) > self._timeout_ns
        if bool(np.any(silent)):
            for s in slots[silent].tolist():
                self._release(int(IS[s, kn.I_EID]))
                self._counts[_C_DROPPED] += 1
            slots = self._live()
        versions = IS[slots, kn.I_VERSION].tolist()
        last = self._last
        if (
            last is not None
            and last[0] == now_ns
            and last[1] == self._own_version
            and last[2] is slots
        ):
            out = list(last[4])
            todo = [i for i, (v, w) in enumerate(zip(versions, last[3], strict=True)) if v != w]
        else:
            out = []
            todo = list(range(slots.shape[0]))
        if todo:
            ts = slots[todo] if len(todo) < slots.shape[0] else slots
            t_out = np.maximum(IS[ts, kn.I_T], now_ns)
            att_t, att_q = self._attitude.arrays()
            pos_t, pos_v = self._position.arrays()
            res = kn.outputs(
                ts,
                t_out,
                self._X,
                self._P,
                self._LW,
                self._LR,
                IS,
                self._OS,
                att_t,
                att_q,
                pos_t,
                pos_v,
                self._cf,
                self._ci,
            )
            fresh = self._tracks_of(res)
            if out:
                for i, trk in zip(todo, fresh, strict=True):
                    out[i] = trk
            else:
                out = fresh
        self._last = (now_ns, self._own_version, slots, versions, out)
        return list(out)

    # -- internals ------------------------------------------------------------------------

    @staticmethod
    def _tracks_of(res: kn.Outputs) -> list[Track]:
        """``Track`` objects from the kernels' output arrays (``kernels.outputs``).

        Built by the trusted constructor (the slots set directly): Track's generated
        ``__init__`` (frozen: one ``object.__setattr__`` per field, 16 keywords) cost ~4.6 µs a
        track, this ~2.2 µs; a track per neighbour a step updates and per output cycle."""
        ints, pb, cb, rel, cov, sc, flags = res
        (s_e, s_t, s_pb, s_cb, s_pn, s_cn, s_r, s_rs, s_an, s_rv, s_co, s_pf, s_ru, s_lu, s_lo,
         s_src) = _TRACK_SETTERS  # fmt: skip
        new = _NEW
        out: list[Track] = []
        append = out.append
        for (e, t, pf, ru, lu, src), a, b, c, d, (r, rs, an, lo), (rv, co) in zip(
            ints.tolist(), pb, cb, rel, cov, sc.tolist(), flags.tolist(), strict=True
        ):
            k: Track = new(Track)
            s_e(k, e)
            s_t(k, t)
            s_pb(k, a)
            s_cb(k, b)
            s_pn(k, c)
            s_cn(k, d)
            s_r(k, r)
            s_rs(k, rs)
            s_an(k, an)
            s_rv(k, rv)
            s_co(k, co)
            s_pf(k, pf)
            s_ru(k, ru)
            s_lu(k, lu)
            s_lo(k, lo)
            s_src(k, src)
            append(k)
        return out

    def _live(self) -> IntArray:
        if self._sorted is None:
            slot = self._slot
            self._sorted = np.array([slot[e] for e in sorted(slot)], dtype=np.int64)
        return self._sorted

    def _new_slot(self, eid: int) -> None:
        if not self._free:
            self._grow()
        s = self._free.pop()
        self._IS[s] = 0
        self._IS[s, kn.I_EID] = eid
        self._ALTN[s] = self._neighbour_alt.get(eid, math.nan)
        self._slot[eid] = s
        self._sorted = None

    def _release(self, eid: int) -> None:
        self._neighbour_landed.pop(eid, None)
        s = self._slot.pop(eid)
        self._IS[s, kn.I_ALIVE] = 0
        self._free.append(s)
        self._sorted = None

    def _grow(self) -> None:
        n = self._IS.shape[0]

        def more(a: _AnyArray, fill: float = 0.0) -> _AnyArray:
            b = np.full((2 * n, *a.shape[1:]), fill, dtype=a.dtype)
            b[:n] = a
            return b

        self._X, self._P, self._LW = more(self._X), more(self._P), more(self._LW)
        self._LR = more(self._LR)
        self._IS, self._OS = more(self._IS), more(self._OS)
        self._ALTN = more(self._ALTN, math.nan)
        self._free += list(range(2 * n - 1, n - 1, -1))

    def _own(self, t_ns: int) -> Float64Array:
        if self._cfg.use_own_motion:
            p = self._position.position(t_ns)
            if p is not None:
                return p
        return np.zeros(3)

    def _payload_arrays(self, states: NeighbourStates | None) -> tuple[Float64Array, Float64Array]:
        """Per row: the payload's altitude (n,) and velocity (n, 3), NaN where absent, not
        valid or older than ``payload_max_age_ms`` (counted ``stale_payload``); empty arrays
        without states."""
        if states is None or not self._cfg.use_payloads:
            return np.empty(0), np.empty((0, 3))
        alt, vel, stale = kn.payload_columns(
            _arr(states.present, np.bool_),
            _arr(states.flags, np.int64),
            _arr(states.altitude_m, np.float64),
            _arr(states.velocity_ned_m_s, np.float64),
            _arr(states.age_ms, np.int64),
            self._cfg.payload_max_age_ms,
        )
        self._counts[_C_STALE_PAYLOAD] += stale
        return alt, vel

    def _rate_array(
        self,
        emitter_ids: Sequence[int],
        states: NeighbourStates | None,
        t_all: IntArray,
    ) -> Float64Array:
        """Per row: the inverse-range random walk's rate, ``landed_range_rate_std_m_s`` where we
        (our autopilot's landed state within ``_LANDED_MAX_AGE_NS`` of the packet) and the
        neighbour are both on the ground, else ``range_rate_std_m_s``; empty when no row is
        landed (the kernel's default). The neighbour is on the ground when its payload says
        LANDED, or says nothing (none, stale, or no flag set at all) within
        ``_LANDED_MAX_AGE_NS`` of one that did; a payload with flags but not LANDED ends it.
        Our landed state alone does not slow the walk: a neighbour of unknown state may be
        flying at us, and a constant bearing is exactly what a collision course looks like."""
        own = self._landed
        if states is None or own is None or not own[1]:
            return np.empty(0)  # in flight: nothing to do per row (a landing neighbour's next
            # LANDED payload, within 0.1 s, fills its memory again)
        n = len(states)
        rate = np.full(n, self._cfg.range_rate_std_m_s)
        max_age = self._cfg.payload_max_age_ms
        memory = self._neighbour_landed
        landed = 0
        for i, (has, flags, age_ms) in enumerate(
            zip(
                states.present.tolist(),
                states.flags.tolist(),
                states.age_ms.tolist(),
                strict=True,
            )
        ):
            eid = int(emitter_ids[i])
            t = int(t_all[i])
            if has and flags != 0 and age_ms <= max_age:
                if flags & _LANDED:
                    memory[eid] = t
                else:
                    memory.pop(eid, None)
            last = memory.get(eid)
            if (
                abs(t - own[0]) <= _LANDED_MAX_AGE_NS
                and last is not None
                and 0 <= t - last <= _LANDED_MAX_AGE_NS
            ):
                rate[i] = self._cfg.landed_range_rate_std_m_s
                landed += 1
        if landed == 0:
            return np.empty(0)
        self._counts[_C_LANDED] += landed
        return rate

    def _update_rowwise(
        self,
        slots: IntArray,
        t_all: IntArray,
        sol: Solutions,
        alt_pay: Float64Array,
        vel_pay: Float64Array,
        rate_all: Float64Array,
    ) -> kn.Outputs:
        """``update`` with the rows checked and put in local NED here, one at a time
        (``direction_noise = "full"``, odd shapes); then the same fusion kernel."""
        order = np.argsort(t_all, kind="stable").tolist()
        n = len(sol)
        w_all = _rows_or_empty(sol.inverse_range_per_m, n)
        ws_all = _rows_or_empty(sol.inverse_range_std_per_m, n)
        w_good = np.zeros(n, dtype=np.bool_)
        if w_all.shape[0] and ws_all.shape[0]:
            w_good = (
                np.isfinite(w_all)
                & np.isfinite(ws_all)
                & (ws_all > 0)
                & (ws_all < 1e6)
                & (abs(w_all) < 1e6)
            )
        keep: list[int] = []
        ms: list[_Measurement] = []
        for i in order:
            if not bool(sol.ok[i]):
                self._counts[kn.C_SKIPPED_NOT_OK] += 1
                continue
            meas = self._measurement(sol, i, int(t_all[i]), bool(w_good[i]))
            if meas is None:
                self._counts[kn.C_SKIPPED_INVALID] += 1
                continue
            ms.append(meas)
            keep.append(i)
        m = len(keep)
        ts = t_all[np.array(keep, dtype=np.int64)]
        zp = np.zeros((m, 3))
        zc = np.zeros((m, 3, 3))
        has_pos = np.zeros(m, dtype=np.bool_)
        for k, meas in enumerate(ms):
            if meas.position_ned_m is not None and meas.cov_ned_m2 is not None:
                has_pos[k] = True
                zp[k], zc[k] = meas.position_ned_m, meas.cov_ned_m2
        tl = ts.tolist()
        kk = np.array(keep, dtype=np.int64)
        zw = np.full(m, math.nan)
        vw = np.full(m, math.nan)
        good = w_good[kk]
        if bool(np.any(good)):
            zw[good], vw[good] = w_all[kk][good], ws_all[kk][good] ** 2
        ap = alt_pay[kk] if alt_pay.shape[0] else np.full(m, math.nan)
        rk = rate_all[kk] if rate_all.shape[0] else np.full(m, self._cfg.range_rate_std_m_s)
        vp = vel_pay[kk] if vel_pay.shape[0] else np.full((m, 3), math.nan)
        alt = np.full(m, math.nan)
        if self._cfg.use_altitude or self._cfg.use_payloads:
            for k, t in enumerate(tl):
                a = self._altitude.altitude(t)
                alt[k] = math.nan if a is None else a
        att_t, att_q = self._attitude.arrays()
        pos_t, pos_v = self._position.arrays()
        return kn.fuse_rows(
            _arr(slots[np.array(keep, dtype=np.int64)], np.int64),
            _arr(ts, np.int64),
            np.array([q.u_ned for q in ms]).reshape(m, 3),
            np.array([q.basis_ned for q in ms]).reshape(m, 3, 2),
            np.array([q.angle_cov_rad2 for q in ms]).reshape(m, 2, 2),
            np.array([self._own(t) for t in tl]).reshape(m, 3),
            has_pos,
            zp,
            zc,
            np.array([q.receivers_used for q in ms], dtype=np.int64).reshape(m),
            alt,
            zw,
            vw,
            _arr(ap, np.float64),
            _arr(vp.reshape(m, 3), np.float64),
            _arr(rk, np.float64),
            self._X,
            self._P,
            self._LW,
            self._LR,
            self._IS,
            self._OS,
            self._ALTN,
            att_t,
            att_q,
            pos_t,
            pos_v,
            self._cf,
            self._ci,
            self._counts,
        )

    def _measurement(
        self, sol: Solutions, i: int, t_ns: int, has_inverse_range: bool
    ) -> _Measurement | None:
        """The packet's measurement in local NED, or ``None`` when its values are unusable
        (``has_inverse_range``: the row's inverse range is fused, see ``_position_part``)."""
        d = np.asarray(sol.direction[i], dtype=np.float64)
        if d.shape != (3,) or not _bounded(d, 2.0):
            return None
        nd = float(np.linalg.norm(d))
        if not 0.5 < nd < 1.5:
            return None
        u_body = d / nd
        basis_body = mx.tangent_basis(u_body)
        cov = np.asarray(sol.covariance_m2[i], dtype=np.float64)
        rng = float(sol.range_m[i])
        if not 0.0 < rng < _MAX_RANGE_M:
            rng = math.nan
        cov_ok = cov.shape == (3, 3) and _bounded(cov, _MAX_VAR_M2)
        ang: Float64Array | None = None
        if self._cfg.direction_noise == "full" and cov_ok and math.isfinite(rng) and rng > 0.0:
            a = basis_body.T @ cov @ basis_body / rng**2
            a = 0.5 * (a + a.T)
            if bool(np.all(np.isfinite(a))) and _is_pd(a):
                ang = a if np.trace(a) < 2 * _MAX_ANGLE_STD_RAD**2 else None
        if ang is None:
            s = float(sol.angle_std_rad[i])
            if not math.isfinite(s) or s <= 0.0:
                return None
            ang = np.eye(2) * min(s, _MAX_ANGLE_STD_RAD) ** 2
        ang = ang + np.eye(2) * self._floor2
        Rb = self._attitude.matrix(t_ns)
        pos_ned: Float64Array | None = None
        cov_ned: Float64Array | None = None
        if bool(sol.range_valid[i]) and cov_ok:
            pos_ned, cov_ned = self._position_part(sol, i, Rb, has_inverse_range)
        used = int(sol.receivers_used[i]) if len(sol.receivers_used) > i else 0
        return _Measurement(
            u_ned=Rb @ u_body,
            basis_ned=Rb @ basis_body,
            angle_cov_rad2=ang,
            position_ned_m=pos_ned,
            cov_ned_m2=cov_ned,
            receivers_used=used,
        )

    def _position_part(
        self, sol: Solutions, i: int, Rb: Float64Array, has_inverse_range: bool
    ) -> tuple[Float64Array | None, Float64Array | None]:
        """A valid row's position and covariance in local NED, or ``(None, None)`` (counted)."""
        cov = np.asarray(sol.covariance_m2[i], dtype=np.float64)
        if not (cov.shape == (3, 3) and _bounded(cov, _MAX_VAR_M2)):
            return None, None
        pos = np.asarray(sol.position_m[i], dtype=np.float64)
        c = 0.5 * (cov + cov.T)
        if not (pos.shape == (3,) and _bounded(pos, _MAX_RANGE_M) and _is_pd(c)):
            return None, None
        r_pos = float(np.linalg.norm(pos))
        if r_pos < self._cfg.range_prior_min_m:
            # Closer than any neighbour can be: the spurious root inside the array
            # (4 receivers or noise), with a covariance far too small. Direction only.
            self._counts[kn.C_RANGE_TOO_SHORT] += 1
            return None, None
        if r_pos > 2.0 * self._cfg.range_prior_max_m or np.trace(c) > _MAX_VAR_M2:
            self._counts[kn.C_RANGE_TOO_LONG] += 1
            return None, None
        var_r = float(pos @ c @ pos) / (r_pos * r_pos)
        if has_inverse_range and not var_r <= (kn.POSITION_MAX_REL_STD * r_pos) ** 2:
            return None, None  # its direction and inverse range carry it (equation 9)
        pos_ned: Float64Array = Rb @ pos
        cov_ned: Float64Array = Rb @ c @ Rb.T
        return pos_ned, cov_ned


@dataclass(frozen=True, slots=True, eq=False)
class _Measurement:
    u_ned: Float64Array  # (3,)
    basis_ned: Float64Array  # (3, 2)
    angle_cov_rad2: Float64Array  # (2, 2)
    position_ned_m: Float64Array | None  # (3,) when the range is valid
    cov_ned_m2: Float64Array | None  # (3, 3)
    receivers_used: int


def _rows_or_empty(a: Float64Array, n: int) -> Float64Array:
    """``a`` as (n,) float64 (C-contiguous, writeable), or empty when not of that shape."""
    if np.shape(a) != (n,):
        out: Float64Array = np.empty(0)
        return out
    return _arr(a, np.float64)


def _bounded(a: Float64Array, limit: float) -> bool:
    """Every element finite and within ``±limit`` (checked before any arithmetic)."""
    return bool(np.all(np.isfinite(a))) and float(np.max(np.abs(a))) <= limit


def _is_pd(a: Float64Array) -> bool:
    if not bool(np.all(np.isfinite(a))):
        return False
    try:
        np.linalg.cholesky(a)
    except np.linalg.LinAlgError:
        return False
    return True


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel of the tracker on tiny inputs: the
    isotropic, row-wise and output paths, with and without positions and altitudes."""
    cfg = TrackerConfig(use_altitude=True, neighbour_altitude_m={"1": 0.0})
    for c in (cfg, TrackerConfig(direction_noise="full")):
        trk = Tracker(c)
        for t in (0, 100_000_000):
            trk.push_attitude(AttitudeSample(host_time_ns=t, q_body_to_ned=(1.0, 0.0, 0.0, 0.0)))
            trk.push_position(
                OwnPositionSample(
                    host_time_ns=t, position_ned_m=(0.0, 0.0, 0.0), velocity_ned_m_s=(0.0, 0.0, 0.0)
                )
            )
            trk.push_altitude(AltitudeSample(host_time_ns=t, altitude_m=1.0))
        for k, valid in enumerate((False, True, False)):
            sol = Solutions(
                position_m=np.array([[3.0, 1.0, 0.5], [2.0, -1.0, 0.0]]),
                covariance_m2=np.array([np.eye(3) * 0.1, np.eye(3) * 0.2]),
                direction=np.array([[0.94, 0.31, 0.16], [0.89, -0.45, 0.0]]),
                range_m=np.array([3.2, 2.2]),
                range_std_m=np.array([0.3, 0.4]),
                angle_std_rad=np.array([0.05, 0.05]),
                range_valid=np.array([valid, valid]),
                ok=np.array([True, True]),
                residual_s=np.zeros(2),
                receivers_used=np.array([5, 5], dtype=np.int64),
                inverse_range_per_m=np.array([0.3, 0.45]),
                inverse_range_std_per_m=np.array([1.0, 1.0]),
            )
            t = 10_000_000 * (k + 1)
            st = NeighbourState(
                flags=3, altitude_m=1.0, velocity_ned_m_s=(0.0, 0.0, 0.0), heading_rad=0.0, age_ms=0
            )
            trk.update([1, 2], [t, t + 1], sol, [st, None])
            one = take_rows(sol, 0, 1)
            trk.update([1], [t + 2], one)
        trk.tracks(200_000_000)
