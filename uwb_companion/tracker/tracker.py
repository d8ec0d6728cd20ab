"""Stage 4: solver ``Solutions`` -> one fused ``Track`` per neighbour.

Pure and synchronous: time comes in as arguments (host monotonic ns), never from a clock.

Inputs
    - ``push_attitude`` / ``push_position`` / ``push_altitude``: our attitude (body FRD -> local
      NED), LOCAL_POSITION_NED and altitude from the autopilot link, kept as short histories and
      interpolated at each packet's time.
    - ``update(emitter_ids, host_time_ns, sol)``: solver rows, one per packet.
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
altitude difference to a neighbour of known altitude when enabled. Every measurement is gated by
its Mahalanobis distance. The track id is the emitter id. Without any attitude sample the
attitude is the identity (level, facing north); without position samples (or with
``use_own_motion`` off) our position is taken as fixed at the origin.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np
from scipy.stats import chi2

from uwb_companion.config import TrackerConfig
from uwb_companion.model import (
    AltitudeSample,
    AttitudeSample,
    Float64Array,
    OwnPositionSample,
    Solutions,
    Track,
)
from uwb_companion.tracker import mixture as mx
from uwb_companion.tracker.history import AltitudeHistory, AttitudeHistory, PositionHistory

__all__ = ["Tracker"]

_logger = logging.getLogger(__name__)

_OUT_OF_ORDER_NS: Final = 100_000_000
"""A packet older than its track's state by up to this is fused at the state's time."""
_ALTITUDE_MAX_GAP_NS: Final = 1_000_000_000
_MAX_ANGLE_STD_RAD: Final = 0.5 * math.pi
"""A larger angular std is clipped to this: such a direction says almost nothing."""
_MAX_VAR_M2: Final = 1e8
_MAX_RANGE_M: Final = 1e6
_EVIDENCE_FOR_WEIGHTS: Final = 1.0
_LOG_PRUNE_WEIGHT: Final = math.log(1e-4)  # mixture.prune's default
"""Below this relative range std from measured sources, the mixture's weights are used."""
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
)


@dataclass(slots=True, eq=False)
class _TrackState:
    emitter_id: int
    mix: mx.Mixture
    t_ns: int
    created_ns: int
    last_update_ns: int
    packets_fused: int
    receivers_used: int
    gated_in_row: int = 0
    last_position_ns: int | None = None
    last_altitude_ns: int | None = None
    own_n: int = 0
    own_sum: Float64Array = dataclasses.field(default_factory=lambda: np.zeros(3))
    own_sum2: Float64Array = dataclasses.field(default_factory=lambda: np.zeros((3, 3)))

    def restart(self, t_ns: int) -> None:
        """Forget the evidence (reinitialised track)."""
        self.created_ns = t_ns
        self.packets_fused = 0
        self.gated_in_row = 0
        self.last_position_ns = self.last_altitude_ns = None
        self.own_n = 0
        self.own_sum = np.zeros(3)
        self.own_sum2 = np.zeros((3, 3))

    def note_own(self, own: Float64Array) -> None:
        """Our position at a fused packet (the parallax baseline)."""
        self.own_n += 1
        self.own_sum = self.own_sum + own
        self.own_sum2 = self.own_sum2 + np.outer(own, own)

    def baseline_std_m(self, u: Float64Array) -> float:
        """Std of our positions at the fused packets, across the line of sight ``u`` (largest)."""
        if self.own_n < 2:
            return 0.0
        mean = self.own_sum / self.own_n
        c = self.own_sum2 / self.own_n - np.outer(mean, mean)
        e = mx.tangent_basis(u)
        return math.sqrt(max(float(np.linalg.eigvalsh(e.T @ c @ e)[-1]), 0.0))


@dataclass(frozen=True, slots=True, eq=False)
class _Measurement:
    u_ned: Float64Array  # (3,)
    basis_ned: Float64Array  # (3, 2)
    angle_cov_rad2: Float64Array  # (2, 2)
    position_ned_m: Float64Array | None  # (3,) when the range is valid
    cov_ned_m2: Float64Array | None  # (3, 3)
    receivers_used: int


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
        self._tracks: dict[int, _TrackState] = {}
        self._counters = dict.fromkeys(_COUNTERS, 0)
        p = cfg.gate_probability
        self._gate_d2 = {d: float(chi2.ppf(p, d)) for d in (1, 2, 3)}
        self._coast_ns = int(cfg.coast_after_s * 1e9)
        self._timeout_ns = int(cfg.timeout_s * 1e9)
        self._floor2 = cfg.angle_noise_floor_rad**2

    # -- own state ------------------------------------------------------------------------

    def push_attitude(self, s: AttitudeSample) -> None:
        """Our attitude (body FRD -> local NED) at ``s.host_time_ns``."""
        if not self._attitude.push(s):
            self._counters["bad_attitude"] += 1

    def push_position(self, s: OwnPositionSample) -> None:
        """Our LOCAL_POSITION_NED at ``s.host_time_ns``."""
        if not self._position.push(s):
            self._counters["bad_position"] += 1

    def push_altitude(self, s: AltitudeSample) -> None:
        """Our altitude (positive up) at ``s.host_time_ns``."""
        if not self._altitude.push(s):
            self._counters["bad_altitude"] += 1

    def counters(self) -> dict[str, int]:
        """Every counter, plus ``tracks`` (live tracks now)."""
        out = dict(self._counters)
        out["tracks"] = len(self._tracks)
        return out

    # -- packets --------------------------------------------------------------------------

    def update(
        self, emitter_ids: Sequence[int], host_time_ns: Sequence[int], sol: Solutions
    ) -> list[Track]:
        """Fuse solver rows (row i: packet of ``emitter_ids[i]`` at ``host_time_ns[i]``).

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
        order = sorted(range(n), key=lambda i: int(host_time_ns[i]))
        changed: dict[int, _TrackState] = {}
        for i in order:
            self._counters["packets"] += 1
            eid, t_ns = int(emitter_ids[i]), int(host_time_ns[i])
            if not bool(sol.ok[i]):
                self._counters["skipped_not_ok"] += 1
                continue
            meas = self._measurement(sol, i, t_ns)
            if meas is None:
                self._counters["skipped_invalid"] += 1
                continue
            st = self._fuse(eid, t_ns, meas)
            if st is not None:
                changed[eid] = st
        return [
            self._to_track(changed[k], changed[k].t_ns, changed[k].mix) for k in sorted(changed)
        ]

    def tracks(self, now_ns: int) -> list[Track]:
        """Every live track predicted to ``now_ns`` (timed-out ones are dropped first)."""
        for eid in [
            e for e, st in self._tracks.items() if now_ns - st.last_update_ns > self._timeout_ns
        ]:
            del self._tracks[eid]
            self._counters["dropped"] += 1
        out: list[Track] = []
        for eid in sorted(self._tracks):
            st = self._tracks[eid]
            mix = st.mix
            if now_ns > st.t_ns:
                mix = mix.copy()
                self._predict(mix, (now_ns - st.t_ns) * 1e-9)
            out.append(self._to_track(st, max(now_ns, st.t_ns), mix))
        return out

    # -- internals ------------------------------------------------------------------------

    def _own(self, t_ns: int) -> Float64Array:
        if self._cfg.use_own_motion:
            p = self._position.position(t_ns)
            if p is not None:
                return p
        return np.zeros(3)

    def _predict(self, mix: mx.Mixture, dt_s: float) -> None:
        c = self._cfg
        mx.predict(mix, dt_s, c.accel_noise_m_s2, c.altitude_std_m, c.altitude_correlation_s)

    def _measurement(self, sol: Solutions, i: int, t_ns: int) -> _Measurement | None:
        """The packet's measurement in local NED, or ``None`` when its values are unusable."""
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
            pos = np.asarray(sol.position_m[i], dtype=np.float64)
            c = 0.5 * (cov + cov.T)
            if pos.shape == (3,) and _bounded(pos, _MAX_RANGE_M) and _is_pd(c):
                r_pos = float(np.linalg.norm(pos))
                if r_pos < self._cfg.range_prior_min_m:
                    # Closer than any neighbour can be: the spurious root inside the array
                    # (4 receivers or noise), with a covariance far too small. Direction only.
                    self._counters["range_too_short"] += 1
                elif r_pos > 2.0 * self._cfg.range_prior_max_m or np.trace(c) > _MAX_VAR_M2:
                    self._counters["range_too_long"] += 1
                else:
                    pos_ned = Rb @ pos
                    cov_ned = Rb @ c @ Rb.T
        used = int(sol.receivers_used[i]) if len(sol.receivers_used) > i else 0
        return _Measurement(
            u_ned=Rb @ u_body,
            basis_ned=Rb @ basis_body,
            angle_cov_rad2=ang,
            position_ned_m=pos_ned,
            cov_ned_m2=cov_ned,
            receivers_used=used,
        )

    def _new_mixture(self, own: Float64Array, m: _Measurement) -> mx.Mixture:
        c = self._cfg
        if m.position_ned_m is not None and m.cov_ned_m2 is not None:
            return mx.init_from_position(
                own,
                m.position_ned_m,
                m.cov_ned_m2,
                speed_std_m_s=c.initial_speed_std_m_s,
                bias_std_m=c.altitude_std_m,
            )
        return mx.init_from_bearing(
            own,
            m.u_ned,
            m.basis_ned,
            m.angle_cov_rad2,
            range_min_m=c.range_prior_min_m,
            range_max_m=c.range_prior_max_m,
            components=c.range_components,
            speed_std_m_s=c.initial_speed_std_m_s,
            bias_std_m=c.altitude_std_m,
        )

    def _fuse(self, eid: int, t_ns: int, m: _Measurement) -> _TrackState | None:
        own = self._own(t_ns)
        st = self._tracks.get(eid)
        if st is not None and t_ns - st.last_update_ns > self._timeout_ns:
            del self._tracks[eid]
            self._counters["dropped"] += 1
            st = None
        if st is None:
            mix = self._new_mixture(own, m)
            st = _TrackState(
                emitter_id=eid,
                mix=mix,
                t_ns=t_ns,
                created_ns=t_ns,
                last_update_ns=t_ns,
                packets_fused=1,
                receivers_used=m.receivers_used,
            )
            if m.position_ned_m is not None:
                st.last_position_ns = t_ns
            st.note_own(own)
            self._tracks[eid] = st
            self._counters["created"] += 1
            self._counters["fused"] += 1
            self._fuse_altitude(st, t_ns, own)
            return st
        if t_ns < st.t_ns:
            if st.t_ns - t_ns > _OUT_OF_ORDER_NS:
                self._counters["out_of_order"] += 1
                return None
        else:
            self._predict(st.mix, (t_ns - st.t_ns) * 1e-9)
            st.t_ns = t_ns
        if m.position_ned_m is not None and m.cov_ned_m2 is not None:
            y = m.position_ned_m - (st.mix.x[:, :3] - own)
            H = np.zeros((st.mix.x.shape[0], 3, mx.STATE_DIM))
            H[:, :, :3] = np.eye(3)
            ok, _ = mx.update(st.mix, y, H, m.cov_ned_m2, self._gate_d2[3])
            kind = "fused_position"
        else:
            y, H, valid = mx.bearing_model(st.mix, own, m.u_ned, m.basis_ned)
            ok, _ = mx.update(st.mix, y, H, m.angle_cov_rad2, self._gate_d2[2], valid)
            kind = "fused_bearing"
        if not ok:
            self._counters["gated"] += 1
            st.gated_in_row += 1
            if st.gated_in_row < self._cfg.reinit_after_gated:
                return None
            _logger.debug("track %d: %d packets gated in a row, restarting", eid, st.gated_in_row)
            st.mix = self._new_mixture(own, m)
            st.restart(t_ns)
            self._counters["reinitialised"] += 1
        else:
            st.gated_in_row = 0
            self._counters[kind] += 1
        if m.position_ned_m is not None:
            st.last_position_ns = t_ns
        st.note_own(own)
        self._prune(st, t_ns, own)
        st.packets_fused += 1
        st.last_update_ns = max(st.last_update_ns, t_ns)
        st.receivers_used = m.receivers_used
        self._counters["fused"] += 1
        self._fuse_altitude(st, t_ns, own)
        return st

    def _fuse_altitude(self, st: _TrackState, t_ns: int, own: Float64Array) -> None:
        """Equation 5: our altitude minus the neighbour's known one is its relative down."""
        if not self._cfg.use_altitude:
            return
        alt_n = self._neighbour_alt.get(st.emitter_id)
        if alt_n is None:
            return
        alt_own = self._altitude.altitude(t_ns)
        if alt_own is None:
            return
        z = alt_own - alt_n
        k = st.mix.x.shape[0]
        y = (z - (st.mix.x[:, 2] - own[2] + st.mix.x[:, 6]))[:, None]
        H = np.zeros((k, 1, mx.STATE_DIM))
        H[:, 0, 2] = 1.0
        H[:, 0, 6] = 1.0
        R = np.array([[self._cfg.altitude_noise_m**2]])
        ok, _ = mx.update(st.mix, y, H, R, self._gate_d2[1])
        if ok:
            st.last_altitude_ns = t_ns
            self._counters["fused_altitude"] += 1
            self._prune(st, t_ns, own)
        else:
            self._counters["gated_altitude"] += 1

    def _range_evidence(
        self, st: _TrackState, t_ns: int, u: Float64Array, rng: float, ang_std: float
    ) -> float:
        """The relative range std (σ_r / r) the measured sources alone can give; inf if none.

        The mixture's weights also move on the motion model's evidence (see ``mixture``), so its
        own range std is not trusted alone. Sources: a valid solver range within the timeout
        (0); an altitude fix within the timeout (``σ_alt / (r |sin el|)``); the parallax of our
        own positions at the fused packets across the line of sight (``r σ_θ / σ_baseline``,
        the bearings-only bound for a still neighbour).
        """
        recent = t_ns - self._timeout_ns
        if st.last_position_ns is not None and st.last_position_ns >= recent:
            return 0.0
        best = math.inf
        if st.last_altitude_ns is not None and st.last_altitude_ns >= recent:
            sin_el = abs(float(u[2]))
            if sin_el > 0.0 and rng > 0.0:
                best = self._cfg.altitude_std_m / (rng * sin_el)
        b = st.baseline_std_m(u)
        if b > 0.0:
            best = min(best, rng * ang_std / b)
        return best

    def _estimate(
        self, st: _TrackState, t_ns: int, mix: mx.Mixture, own: Float64Array
    ) -> tuple[Float64Array, Float64Array, float, float, float, float]:
        """(relative position, its covariance, range, range std, angle std, range evidence).

        While the measured sources cannot tell the range to better than 100 %
        (``_range_evidence``), the mixture's weights have moved mostly on motion-model evidence
        (see ``mixture``): the direction comes from the mixture as it is (its best estimate),
        the range from the components with their prior (equal) weights, so an unobserved range
        keeps its prior spread (``r - 2σ`` below ``range_prior_min_m``) instead of drifting to
        the far end.
        """
        mean, cov = mx.moments(mix)
        rel: Float64Array = mean[:3] - own
        rng = float(np.linalg.norm(rel))
        if rng > 1e-9:
            u: Float64Array = rel / rng
        else:
            u = np.array([1.0, 0.0, 0.0])
        ang = mx.angle_moments(mix, own, u)
        ang_std = min(math.sqrt(max(float(np.linalg.eigvalsh(ang)[-1]), 0.0)), math.pi)
        rng_std = mx.range_moments(mix, own, rng)
        evidence = self._range_evidence(st, t_ns, u, rng, ang_std)
        if evidence >= _EVIDENCE_FOR_WEIGHTS and mix.x.shape[0] > 1:
            prior = mx.Mixture(
                x=mix.x, P=mix.P, log_w=np.full(mix.x.shape[0], -math.log(mix.x.shape[0]))
            )
            ranges = np.linalg.norm(mix.x[:, :3] - own, axis=1)
            rng = float(np.mean(ranges))
            rng_std = mx.range_moments(prior, own, rng)
            rel = u * rng
            e = mx.tangent_basis(u)
            cov = rng * rng * (e @ ang @ e.T) + rng_std * rng_std * np.outer(u, u)
        cov_ned: Float64Array = 0.5 * (cov[:3, :3] + cov[:3, :3].T)
        return rel, cov_ned, rng, rng_std, ang_std, evidence

    def _to_track(self, st: _TrackState, t_ns: int, mix: mx.Mixture) -> Track:
        own = self._own(t_ns)
        rel, cov_ned, rng, rng_std, ang_std, evidence = self._estimate(st, t_ns, mix, own)
        Rb = self._attitude.matrix(t_ns)
        pos_body: Float64Array = Rb.T @ rel
        cov_body: Float64Array = Rb.T @ cov_ned @ Rb
        cov_body = 0.5 * (cov_body + cov_body.T)
        f = self._cfg.range_valid_fraction
        range_valid = evidence < f and rng_std < f * rng
        return Track(
            emitter_id=st.emitter_id,
            host_time_ns=t_ns,
            position_body_m=pos_body,
            covariance_body_m2=cov_body,
            position_ned_m=rel,
            covariance_ned_m2=cov_ned,
            range_m=rng,
            range_std_m=rng_std,
            angle_std_rad=ang_std,
            range_valid=range_valid,
            coasting=t_ns - st.last_update_ns > self._coast_ns,
            packets_fused=st.packets_fused,
            receivers_used=st.receivers_used,
            last_update_ns=st.last_update_ns,
        )

    def _prune(self, st: _TrackState, t_ns: int, own: Float64Array) -> None:
        """Drop negligible components, but only once a measured source tells the range."""
        if st.mix.x.shape[0] < 2 or float(np.min(st.mix.log_w)) >= _LOG_PRUNE_WEIGHT:
            return
        if self._estimate(st, t_ns, st.mix, own)[5] < _EVIDENCE_FOR_WEIGHTS:
            mx.prune(st.mix)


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
