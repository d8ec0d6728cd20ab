"""Stage 4: solver ``Solutions`` -> one fused ``Track`` per neighbour.

Pure and synchronous: time comes in as arguments (host monotonic ns), never from a clock.

Cost: ``update`` fuses the rows of a call in rounds, one packet per neighbour per round, and the
bearing updates of a round are one set of numpy operations over every track's components
(``bank``); the result is the same as one packet per call in time order. ``tracks(now_ns)``
computes every track's output at once and caches it per ``(now_ns, state version)``. See
docs/tracker.md, "Cost".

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
    IntArray,
    OwnPositionSample,
    Solutions,
    Track,
)
from uwb_companion.tracker import bank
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
    own_stats: Float64Array = dataclasses.field(default_factory=lambda: np.zeros(12))
    """Σ own position (3) and Σ its outer product (9) at the fused packets."""
    version: int = 0
    """Bumped by every change of the state (``tracks`` caches its output per version)."""
    cached: tuple[int, int, int, Track] | None = None
    """(now_ns, version, own-state version, the Track ``tracks(now_ns)`` returned)."""

    def restart(self, t_ns: int) -> None:
        """Forget the evidence (reinitialised track)."""
        self.created_ns = t_ns
        self.packets_fused = 0
        self.gated_in_row = 0
        self.last_position_ns = self.last_altitude_ns = None
        self.own_n = 0
        self.own_stats = np.zeros(12)

    @property
    def own_sum(self) -> Float64Array:  # (3,)
        return self.own_stats[:3]

    @property
    def own_sum2(self) -> Float64Array:  # (3, 3)
        return self.own_stats[3:].reshape(3, 3)

    def note_own(self, own: Float64Array, stats: Float64Array | None = None) -> None:
        """Our position at a fused packet (the parallax baseline); ``stats``: its
        ``own_stats`` row (own, own ⊗ own) when the caller has it."""
        self.own_n += 1
        if stats is None:
            self.own_stats[:3] += own
            self.own_stats[3:] += (own[:, None] * own[None, :]).ravel()
        else:
            self.own_stats += stats


_Flat = tuple[Float64Array, Float64Array, Float64Array]
"""Components of several mixtures stacked: x (M, 7), P (M, 7, 7), log_w (M,)."""


@dataclass(slots=True, eq=False)
class _Rows:
    """The usable rows of one ``update`` call, in time order, prepared at once (vectorised)."""

    eid: list[int]
    t_ns: list[int]
    u_ned: Float64Array  # (n, 3)
    basis_ned: Float64Array  # (n, 3, 2)
    angle_cov_rad2: Float64Array  # (n, 2, 2)
    own: Float64Array  # (n, 3)
    position_ned_m: list[Float64Array | None]
    cov_ned_m2: list[Float64Array | None]
    receivers_used: list[int]

    def measurement(self, k: int) -> _Measurement:
        return _Measurement(
            u_ned=self.u_ned[k],
            basis_ned=self.basis_ned[k],
            angle_cov_rad2=self.angle_cov_rad2[k],
            position_ned_m=self.position_ned_m[k],
            cov_ned_m2=self.cov_ned_m2[k],
            receivers_used=self.receivers_used[k],
        )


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
        self._own_version = 0

    # -- own state ------------------------------------------------------------------------

    def push_attitude(self, s: AttitudeSample) -> None:
        """Our attitude (body FRD -> local NED) at ``s.host_time_ns``."""
        self._own_version += 1
        if not self._attitude.push(s):
            self._counters["bad_attitude"] += 1

    def push_position(self, s: OwnPositionSample) -> None:
        """Our LOCAL_POSITION_NED at ``s.host_time_ns``."""
        self._own_version += 1
        if not self._position.push(s):
            self._counters["bad_position"] += 1

    def push_altitude(self, s: AltitudeSample) -> None:
        """Our altitude (positive up) at ``s.host_time_ns``."""
        self._own_version += 1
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
        self._counters["packets"] += n
        if n == 0:
            return []
        if n == 1 and self._cfg.direction_noise == "isotropic" and sol.direction.shape == (1, 3):
            rows = self._prepare_one(int(emitter_ids[0]), int(host_time_ns[0]), sol)
        else:
            t_all = np.fromiter((int(t) for t in host_time_ns), dtype=np.int64, count=n)
            order = np.argsort(t_all, kind="stable")
            rows = self._prepare(emitter_ids, t_all, order, sol)
        # Tracks are independent: round r fuses the r-th packet of every neighbour at once.
        queues: dict[int, list[int]] = {}
        for k, eid in enumerate(rows.eid):
            queues.setdefault(eid, []).append(k)
        changed: dict[int, _TrackState] = {}
        depth = max((len(q) for q in queues.values()), default=0)
        for r in range(depth):
            self._round(rows, [q[r] for q in queues.values() if len(q) > r], changed)
        return self._to_tracks(
            [(changed[k], changed[k].t_ns, changed[k].mix) for k in sorted(changed)]
        )

    def tracks(self, now_ns: int) -> list[Track]:
        """Every live track predicted to ``now_ns`` (timed-out ones are dropped first).

        A track unchanged since the previous call at the same ``now_ns`` (and no new own-state
        sample since) is returned from a cache.
        """
        for eid in [
            e for e, st in self._tracks.items() if now_ns - st.last_update_ns > self._timeout_ns
        ]:
            del self._tracks[eid]
            self._counters["dropped"] += 1
        states = [self._tracks[eid] for eid in sorted(self._tracks)]
        out: list[Track | None] = [None] * len(states)
        todo: list[int] = []
        for i, st in enumerate(states):
            c = st.cached
            if (
                c is not None
                and c[0] == now_ns
                and c[1] == st.version
                and c[2] == self._own_version
            ):
                out[i] = c[3]
            else:
                todo.append(i)
        if len(todo) == 1:
            st = states[todo[0]]
            mix = st.mix
            if now_ns > st.t_ns:
                mix = mix.copy()
                self._predict(mix, (now_ns - st.t_ns) * 1e-9)
            trk = self._to_track(st, max(now_ns, st.t_ns), mix)
            st.cached = (now_ns, st.version, self._own_version, trk)
            out[todo[0]] = trk
        elif todo:
            sts = [states[i] for i in todo]
            mixes, flat = self._predicted([st.mix for st in sts], [st.t_ns for st in sts], now_ns)
            fresh = self._to_tracks(
                [(st, max(now_ns, st.t_ns), m) for st, m in zip(sts, mixes, strict=True)], flat
            )
            for i, st, trk in zip(todo, sts, fresh, strict=True):
                st.cached = (now_ns, st.version, self._own_version, trk)
                out[i] = trk
        return [t for t in out if t is not None]

    def _predicted(
        self, mixes: list[mx.Mixture], t_ns: list[int], now_ns: int
    ) -> tuple[list[mx.Mixture], _Flat]:
        """Copies of ``mixes`` predicted to ``now_ns`` (those at or after it as they are),
        and the same components stacked (for ``bank.moments``)."""
        counts = np.fromiter((m.x.shape[0] for m in mixes), dtype=np.int64, count=len(mixes))
        X = np.concatenate([m.x for m in mixes])
        P = np.concatenate([m.P for m in mixes])
        LW = np.concatenate([m.log_w for m in mixes])
        ahead = [now_ns > t for t in t_ns]
        if not any(ahead):
            return mixes, (X, P, LW)
        dt = np.repeat([max(now_ns - t, 0) * 1e-9 for t in t_ns], counts)
        c = self._cfg
        X, P = bank.predict(
            X, P, dt, c.accel_noise_m_s2, c.altitude_std_m, c.altitude_correlation_s
        )
        out: list[mx.Mixture] = []
        a = 0
        for m, k, go in zip(mixes, counts.tolist(), ahead, strict=True):
            out.append(mx.Mixture(x=X[a : a + k], P=P[a : a + k], log_w=m.log_w) if go else m)
            a += k
        return out, (X, P, LW)

    # -- internals ------------------------------------------------------------------------

    def _own(self, t_ns: int) -> Float64Array:
        if self._cfg.use_own_motion:
            p = self._position.position(t_ns)
            if p is not None:
                return p
        return np.zeros(3)

    def _owns(self, t_ns: IntArray) -> Float64Array:  # (n,) -> (n, 3)
        if self._cfg.use_own_motion:
            p = self._position.positions(t_ns)
            if p is not None:
                return p
        return np.zeros((t_ns.shape[0], 3))

    def _prepare(
        self, emitter_ids: Sequence[int], t_all: IntArray, order: IntArray, sol: Solutions
    ) -> _Rows:
        """The usable rows in time order, in local NED (``_measurement``, vectorised)."""
        n = t_all.shape[0]
        ok = np.asarray(sol.ok, dtype=bool)
        d = np.asarray(sol.direction, dtype=np.float64)
        s_ang = np.asarray(sol.angle_std_rad, dtype=np.float64)
        if (
            self._cfg.direction_noise != "isotropic"
            or ok.shape != (n,)
            or d.shape != (n, 3)
            or s_ang.shape != (n,)
        ):
            return self._prepare_rowwise(emitter_ids, t_all, order, sol)
        ok, d, s_ang = ok[order], d[order], s_ang[order]
        with np.errstate(invalid="ignore"):
            fin = np.all(np.isfinite(d), axis=1)
            d = np.where(fin[:, None], d, 0.0)
            fin &= np.max(np.abs(d), axis=1) <= 2.0
            nd = np.sqrt(np.einsum("ni,ni->n", d, d))
            good = fin & (nd > 0.5) & (nd < 1.5) & np.isfinite(s_ang) & (s_ang > 0.0)
        self._counters["skipped_not_ok"] += int(np.count_nonzero(~ok))
        self._counters["skipped_invalid"] += int(np.count_nonzero(ok & ~good))
        use = ok & good
        idx = order[use]
        u_body = d[use] / nd[use][:, None]
        basis_body = bank.tangent_bases(u_body)
        m = idx.shape[0]
        ang = np.zeros((m, 2, 2))
        var = np.minimum(s_ang[use], _MAX_ANGLE_STD_RAD) ** 2 + self._floor2
        ang[:, 0, 0] = ang[:, 1, 1] = var
        ts = t_all[idx]
        Rb = self._attitude.matrices(ts)
        pos: list[Float64Array | None] = [None] * m
        covs: list[Float64Array | None] = [None] * m
        rv = np.asarray(sol.range_valid, dtype=bool)
        if rv.shape == (n,) and bool(np.any(rv[idx])):
            for k in np.flatnonzero(rv[idx]).tolist():
                pos[k], covs[k] = self._position_part(sol, int(idx[k]), Rb[k])
        ru = np.asarray(sol.receivers_used)
        used = [int(ru[i]) if ru.shape[0] > i else 0 for i in idx.tolist()]
        return _Rows(
            eid=[int(emitter_ids[i]) for i in idx.tolist()],
            t_ns=ts.tolist(),
            u_ned=np.einsum("nij,nj->ni", Rb, u_body),
            basis_ned=Rb @ basis_body,
            angle_cov_rad2=ang,
            own=self._owns(ts),
            position_ned_m=pos,
            cov_ned_m2=covs,
            receivers_used=used,
        )

    def _prepare_one(self, eid: int, t_ns: int, sol: Solutions) -> _Rows:
        """``_prepare`` of a single row, in scalar arithmetic (same checks, same counters)."""
        rows = _Rows(
            eid=[],
            t_ns=[],
            u_ned=np.zeros((0, 3)),
            basis_ned=np.zeros((0, 3, 2)),
            angle_cov_rad2=np.zeros((0, 2, 2)),
            own=np.zeros((0, 3)),
            position_ned_m=[],
            cov_ned_m2=[],
            receivers_used=[],
        )
        if not bool(sol.ok[0]):
            self._counters["skipped_not_ok"] += 1
            return rows
        dx, dy, dz = (float(v) for v in sol.direction[0])
        s = float(sol.angle_std_rad[0])
        nd = math.sqrt(dx * dx + dy * dy + dz * dz) if math.isfinite(dx + dy + dz) else 0.0
        if (
            not max(abs(dx), abs(dy), abs(dz)) <= 2.0
            or not 0.5 < nd < 1.5
            or not math.isfinite(s)
            or s <= 0.0
        ):
            self._counters["skipped_invalid"] += 1
            return rows
        u_body = np.array([dx / nd, dy / nd, dz / nd])
        var = min(s, _MAX_ANGLE_STD_RAD) ** 2 + self._floor2
        Rb = self._attitude.matrix(t_ns)
        pos: Float64Array | None = None
        cov: Float64Array | None = None
        if bool(sol.range_valid[0]):
            pos, cov = self._position_part(sol, 0, Rb)
        ru = sol.receivers_used
        rows.eid, rows.t_ns = [eid], [t_ns]
        rows.u_ned = (Rb @ u_body)[None, :]
        rows.basis_ned = (Rb @ mx.tangent_basis(u_body))[None, :, :]
        rows.angle_cov_rad2 = np.array([[[var, 0.0], [0.0, var]]])
        rows.own = self._owns(np.array([t_ns], dtype=np.int64))
        rows.position_ned_m, rows.cov_ned_m2 = [pos], [cov]
        rows.receivers_used = [int(ru[0]) if len(ru) > 0 else 0]
        return rows

    def _prepare_rowwise(
        self, emitter_ids: Sequence[int], t_all: IntArray, order: IntArray, sol: Solutions
    ) -> _Rows:
        """``_prepare`` one row at a time (``direction_noise = "full"``, odd shapes)."""
        ms: list[_Measurement] = []
        idx: list[int] = []
        for i in order.tolist():
            if not bool(sol.ok[i]):
                self._counters["skipped_not_ok"] += 1
                continue
            meas = self._measurement(sol, i, int(t_all[i]))
            if meas is None:
                self._counters["skipped_invalid"] += 1
                continue
            ms.append(meas)
            idx.append(i)
        ts = t_all[np.array(idx, dtype=np.int64)]
        return _Rows(
            eid=[int(emitter_ids[i]) for i in idx],
            t_ns=ts.tolist(),
            u_ned=np.array([m.u_ned for m in ms]).reshape(-1, 3),
            basis_ned=np.array([m.basis_ned for m in ms]).reshape(-1, 3, 2),
            angle_cov_rad2=np.array([m.angle_cov_rad2 for m in ms]).reshape(-1, 2, 2),
            own=self._owns(ts),
            position_ned_m=[m.position_ned_m for m in ms],
            cov_ned_m2=[m.cov_ned_m2 for m in ms],
            receivers_used=[m.receivers_used for m in ms],
        )

    def _position_part(
        self, sol: Solutions, i: int, Rb: Float64Array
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
            self._counters["range_too_short"] += 1
            return None, None
        if r_pos > 2.0 * self._cfg.range_prior_max_m or np.trace(c) > _MAX_VAR_M2:
            self._counters["range_too_long"] += 1
            return None, None
        pos_ned: Float64Array = Rb @ pos
        cov_ned: Float64Array = Rb @ c @ Rb.T
        return pos_ned, cov_ned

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
            pos_ned, cov_ned = self._position_part(sol, i, Rb)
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

    def _round(self, rows: _Rows, ks: list[int], changed: dict[int, _TrackState]) -> None:
        """Fuse rows ``ks`` (at most one per neighbour): bearings of all tracks at once."""
        cfg = self._cfg
        bearing: list[tuple[_TrackState, int, float]] = []
        prune: list[tuple[_TrackState, int, Float64Array]] = []
        alt: list[tuple[_TrackState, int]] = []
        for k in ks:
            eid, t_ns, own = rows.eid[k], rows.t_ns[k], rows.own[k]
            st = self._tracks.get(eid)
            if st is not None and t_ns - st.last_update_ns > self._timeout_ns:
                del self._tracks[eid]
                self._counters["dropped"] += 1
                st = None
            if st is None:
                m = rows.measurement(k)
                st = _TrackState(
                    emitter_id=eid,
                    mix=self._new_mixture(own, m),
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
                changed[eid] = st
                alt.append((st, k))
                continue
            dt_s = 0.0
            if t_ns < st.t_ns:
                if st.t_ns - t_ns > _OUT_OF_ORDER_NS:
                    self._counters["out_of_order"] += 1
                    continue
            else:
                dt_s = (t_ns - st.t_ns) * 1e-9
                st.t_ns = t_ns
            st.version += 1
            pos, cov = rows.position_ned_m[k], rows.cov_ned_m2[k]
            if pos is not None and cov is not None:
                self._predict(st.mix, dt_s)
                y = pos - (st.mix.x[:, :3] - own)
                H = np.zeros((st.mix.x.shape[0], 3, mx.STATE_DIM))
                H[:, :, :3] = np.eye(3)
                ok, _ = mx.update(st.mix, y, H, cov, self._gate_d2[3])
                self._after(rows, k, st, ok, "fused_position", changed, prune, alt)
            else:
                bearing.append((st, k, dt_s))
        if len(bearing) == 1:  # one track: the reference maths (fewer numpy calls)
            st, k, dt_s = bearing[0]
            self._predict(st.mix, dt_s)
            y, H, valid = mx.bearing_model(st.mix, rows.own[k], rows.u_ned[k], rows.basis_ned[k])
            ok, _ = mx.update(st.mix, y, H, rows.angle_cov_rad2[k], self._gate_d2[2], valid)
            self._after(rows, k, st, ok, "fused_bearing", changed, prune, alt)
        elif bearing:
            mixes = [st.mix for st, _, _ in bearing]
            counts = np.fromiter((m.x.shape[0] for m in mixes), dtype=np.int64, count=len(mixes))
            starts = np.zeros(len(mixes), dtype=np.int64)
            np.cumsum(counts[:-1], out=starts[1:])
            seg = np.repeat(np.arange(len(mixes)), counts)
            rep = np.repeat(np.array([k for _, k, _ in bearing], dtype=np.int64), counts)
            x0 = np.concatenate([m.x for m in mixes])
            P0 = np.concatenate([m.P for m in mixes])
            lw0 = np.concatenate([m.log_w for m in mixes])
            dt = np.repeat([dt for _, _, dt in bearing], counts)
            own_c, u_c = rows.own[rep], rows.u_ned[rep]
            e_c, r_c = rows.basis_ned[rep], rows.angle_cov_rad2[rep]
            X, P = bank.predict(
                x0, P0, dt, cfg.accel_noise_m_s2, cfg.altitude_std_m, cfg.altitude_correlation_s
            )
            accepted, Xn, Pn, LWn, keep = bank.bearing_update(
                X, P, lw0, starts, seg, own_c, u_c, e_c, r_c, self._gate_d2[2]
            )
            all_kept = np.logical_and.reduceat(keep, starts).tolist()
            o = rows.own[[k for _, k, _ in bearing]]
            stats = np.empty((o.shape[0], 12))
            stats[:, :3] = o
            stats[:, 3:] = (o[:, :, None] * o[:, None, :]).reshape(-1, 9)
            for i, ((st, k, _), a, c, acc, whole) in enumerate(
                zip(
                    bearing,
                    starts.tolist(),
                    counts.tolist(),
                    accepted.tolist(),
                    all_kept,
                    strict=True,
                )
            ):
                b = a + c
                mix = st.mix
                if acc:
                    if whole:
                        mix.x, mix.P, mix.log_w = Xn[a:b], Pn[a:b], LWn[a:b]
                    else:
                        kp = keep[a:b]
                        mix.x, mix.P = Xn[a:b][kp], Pn[a:b][kp]
                        mix.log_w = bank.renormalise(LWn[a:b][kp])
                else:
                    mix.x, mix.P = X[a:b], P[a:b]
                self._after(rows, k, st, acc, "fused_bearing", changed, prune, alt, stats[i])
        self._prune_many(prune)
        if cfg.use_altitude:
            again = [
                (st, rows.t_ns[k], rows.own[k])
                for st, k in alt
                if self._fuse_altitude(st, rows.t_ns[k], rows.own[k])
            ]
            self._prune_many(again)

    def _after(
        self,
        rows: _Rows,
        k: int,
        st: _TrackState,
        ok: bool,
        kind: str,
        changed: dict[int, _TrackState],
        prune: list[tuple[_TrackState, int, Float64Array]],
        alt: list[tuple[_TrackState, int]],
        own_stats: Float64Array | None = None,
    ) -> None:
        """Bookkeeping after a packet's update of ``st`` (gated, restarted or fused)."""
        t_ns, own = rows.t_ns[k], rows.own[k]
        if not ok:
            self._counters["gated"] += 1
            st.gated_in_row += 1
            if st.gated_in_row < self._cfg.reinit_after_gated:
                return
            _logger.debug(
                "track %d: %d packets gated in a row, restarting", st.emitter_id, st.gated_in_row
            )
            st.mix = self._new_mixture(own, rows.measurement(k))
            st.restart(t_ns)
            self._counters["reinitialised"] += 1
        else:
            st.gated_in_row = 0
            self._counters[kind] += 1
        if rows.position_ned_m[k] is not None:
            st.last_position_ns = t_ns
        st.note_own(own, own_stats)
        prune.append((st, t_ns, own))
        st.packets_fused += 1
        st.last_update_ns = max(st.last_update_ns, t_ns)
        st.receivers_used = rows.receivers_used[k]
        self._counters["fused"] += 1
        changed[st.emitter_id] = st
        alt.append((st, k))

    def _fuse_altitude(self, st: _TrackState, t_ns: int, own: Float64Array) -> bool:
        """Equation 5: our altitude minus the neighbour's known one is its relative down.

        Returns whether an altitude was fused (the caller then checks pruning).
        """
        alt_n = self._neighbour_alt.get(st.emitter_id)
        if alt_n is None:
            return False
        alt_own = self._altitude.altitude(t_ns)
        if alt_own is None:
            return False
        z = alt_own - alt_n
        k = st.mix.x.shape[0]
        y = (z - (st.mix.x[:, 2] - own[2] + st.mix.x[:, 6]))[:, None]
        H = np.zeros((k, 1, mx.STATE_DIM))
        H[:, 0, 2] = 1.0
        H[:, 0, 6] = 1.0
        R = np.array([[self._cfg.altitude_noise_m**2]])
        ok, _ = mx.update(st.mix, y, H, R, self._gate_d2[1])
        st.version += 1
        if ok:
            st.last_altitude_ns = t_ns
            self._counters["fused_altitude"] += 1
            return True
        self._counters["gated_altitude"] += 1
        return False

    def _evidences(
        self, states: Sequence[_TrackState], ts: IntArray, mo: bank.Moments
    ) -> Float64Array:  # (T,)
        """The relative range std (σ_r / r) the measured sources alone can give; inf if none.

        The mixture's weights also move on the motion model's evidence (see ``mixture``), so its
        own range std is not trusted alone. Sources: a valid solver range within the timeout
        (0); an altitude fix within the timeout (``σ_alt / (r |sin el|)``); the parallax of our
        own positions at the fused packets across the line of sight (``r σ_θ / σ_baseline``,
        the bearings-only bound for a still neighbour; ``σ_baseline`` the largest std of those
        positions across ``u``). One row per state, all at once.
        """
        if len(states) == 1:
            return np.array([self._evidence_one(states[0], int(ts[0]), mo)])
        never = np.iinfo(np.int64).min
        recent = ts - self._timeout_ns
        lp = np.array([never if s.last_position_ns is None else s.last_position_ns for s in states])
        la = np.array([never if s.last_altitude_ns is None else s.last_altitude_ns for s in states])
        rng, u = mo.rng, mo.u
        sin_el = np.abs(u[:, 2])
        ev = np.full(len(states), math.inf)
        alt = (la >= recent) & (sin_el > 0.0) & (rng > 0.0)
        if bool(np.any(alt)):
            ev[alt] = self._cfg.altitude_std_m / (rng[alt] * sin_el[alt])
        n_own = np.array([s.own_n for s in states], dtype=np.float64)
        moved = n_own >= 2
        if bool(np.any(moved)):
            idx = np.flatnonzero(moved)
            s1 = np.array([states[i].own_sum for i in idx.tolist()]) / n_own[idx, None]
            s2 = np.array([states[i].own_sum2 for i in idx.tolist()]) / n_own[idx, None, None]
            c = s2 - s1[:, :, None] * s1[:, None, :]
            e = mo.basis[idx]
            m = np.swapaxes(e, 1, 2) @ c @ e
            half = 0.5 * (m[:, 0, 0] - m[:, 1, 1])
            lam = 0.5 * (m[:, 0, 0] + m[:, 1, 1]) + np.sqrt(half * half + m[:, 1, 0] ** 2)
            b = np.sqrt(np.maximum(lam, 0.0))
            pos = b > 0.0
            if bool(np.any(pos)):
                j = idx[pos]
                ev[j] = np.minimum(ev[j], rng[j] * mo.ang_std[j] / b[pos])
        ev[lp >= recent] = 0.0
        return ev

    def _evidence_one(self, st: _TrackState, t_ns: int, mo: bank.Moments) -> float:
        """``_evidences`` of a single track (row 0 of ``mo``), in scalar arithmetic."""
        return self._evidence(
            st, t_ns, mo.u[0], float(mo.rng[0]), float(mo.ang_std[0]), mo.basis[0]
        )

    def _evidence(
        self,
        st: _TrackState,
        t_ns: int,
        u: Float64Array,
        rng: float,
        ang_std: float,
        e: Float64Array,
    ) -> float:
        """``_evidences`` of one track from its direction ``u`` (basis ``e``), range and
        angular std."""
        recent = t_ns - self._timeout_ns
        if st.last_position_ns is not None and st.last_position_ns >= recent:
            return 0.0
        best = math.inf
        if st.last_altitude_ns is not None and st.last_altitude_ns >= recent:
            sin_el = abs(float(u[2]))
            if sin_el > 0.0 and rng > 0.0:
                best = self._cfg.altitude_std_m / (rng * sin_el)
        if st.own_n >= 2:
            mean = st.own_sum / st.own_n
            c = st.own_sum2 / st.own_n - mean[:, None] * mean[None, :]
            m = e.T @ c @ e
            a, b, d = float(m[0, 0]), float(m[1, 0]), float(m[1, 1])
            half = 0.5 * (a - d)
            base = math.sqrt(max(0.5 * (a + d) + math.sqrt(half * half + b * b), 0.0))
            if base > 0.0:
                best = min(best, rng * ang_std / base)
        return best

    def _estimate(
        self, st: _TrackState, t_ns: int, mix: mx.Mixture, own: Float64Array
    ) -> tuple[Float64Array, Float64Array, float, float, float, float]:
        """(relative position, its covariance, range, range std, angle std, range evidence)
        of one track with the reference maths of ``mixture`` (``_to_tracks`` for one track:
        fewer numpy calls than the stacked path)."""
        mean, cov = mx.moments(mix)
        rel: Float64Array = mean[:3] - own
        rng = float(np.linalg.norm(rel))
        u: Float64Array = rel / rng if rng > 1e-9 else np.array([1.0, 0.0, 0.0])
        e = mx.tangent_basis(u)
        ang = mx.angle_moments(mix, own, u)
        a00, a10, a11 = float(ang[0, 0]), float(ang[1, 0]), float(ang[1, 1])
        half = 0.5 * (a00 - a11)
        lam = 0.5 * (a00 + a11) + math.sqrt(half * half + a10 * a10)
        ang_std = min(math.sqrt(max(lam, 0.0)), math.pi)
        rng_std = mx.range_moments(mix, own, rng)
        evidence = self._evidence(st, t_ns, u, rng, ang_std, e)
        if evidence >= _EVIDENCE_FOR_WEIGHTS and mix.x.shape[0] > 1:
            k = mix.x.shape[0]
            prior = mx.Mixture(x=mix.x, P=mix.P, log_w=np.full(k, -math.log(k)))
            rng = float(np.mean(np.linalg.norm(mix.x[:, :3] - own, axis=1)))
            rng_std = mx.range_moments(prior, own, rng)
            rel = u * rng
            cov = rng * rng * (e @ ang @ e.T) + rng_std * rng_std * np.outer(u, u)
        cov_ned: Float64Array = 0.5 * (cov[:3, :3] + cov[:3, :3].T)
        return rel, cov_ned, rng, rng_std, ang_std, evidence

    def _to_track(self, st: _TrackState, t_ns: int, mix: mx.Mixture) -> Track:
        """``_to_tracks`` of one track (see ``_estimate``)."""
        own = self._own(t_ns)
        rel, cov_ned, rng, rng_std, ang_std, evidence = self._estimate(st, t_ns, mix, own)
        Rb = self._attitude.matrix(t_ns)
        pos_body: Float64Array = Rb.T @ rel
        cov_body: Float64Array = Rb.T @ cov_ned @ Rb
        cov_body = 0.5 * (cov_body + cov_body.T)
        f = self._cfg.range_valid_fraction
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
            range_valid=evidence < f and rng_std < f * rng,
            coasting=t_ns - st.last_update_ns > self._coast_ns,
            packets_fused=st.packets_fused,
            receivers_used=st.receivers_used,
            last_update_ns=st.last_update_ns,
        )

    def _to_tracks(
        self, items: list[tuple[_TrackState, int, mx.Mixture]], flat: _Flat | None = None
    ) -> list[Track]:
        """``Track`` of each ``(state, time, mixture)``, all moments computed at once.

        ``flat``: the mixtures' ``x``, ``P``, ``log_w`` already stacked, when the caller has them.

        While the measured sources cannot tell the range to better than 100 %
        (``_evidences``), the mixture's weights have moved mostly on motion-model
        evidence (see ``mixture``): the direction comes from the mixture as it is (its best
        estimate), the range from the components with their prior (equal) weights, so an
        unobserved range keeps its prior spread (``r - 2σ`` below ``range_prior_min_m``)
        instead of drifting to the far end.
        """
        if not items:
            return []
        if len(items) == 1:
            return [self._to_track(*items[0])]
        ts = np.array([t for _, t, _ in items], dtype=np.int64)
        if len(items) == 1:
            uniq, inv = ts, np.zeros(1, dtype=np.int64)
        else:
            uniq, inv = np.unique(ts, return_inverse=True)
        own = self._owns(uniq)[inv]
        mo = bank.moments(
            [m.x for _, _, m in items],
            [m.P for _, _, m in items],
            [m.log_w for _, _, m in items],
            own,
            flat,
        )
        n = len(items)
        rel, cov = mo.rel.copy(), mo.cov.copy()
        rng, rng_std = mo.rng.copy(), mo.rng_std.copy()
        evidence = self._evidences([st for st, _, _ in items], ts, mo)
        multi = np.array([m.x.shape[0] > 1 for _, _, m in items])
        prior = (evidence >= _EVIDENCE_FOR_WEIGHTS) & multi
        if bool(np.any(prior)):
            u, e, ang = mo.u[prior], mo.basis[prior], mo.ang[prior]
            pr, prs = mo.prior()
            r, rs = pr[prior], prs[prior]
            rng[prior], rng_std[prior] = r, rs
            rel[prior] = u * r[:, None]
            cp = (r * r)[:, None, None] * (e @ ang @ np.swapaxes(e, 1, 2)) + (rs * rs)[
                :, None, None
            ] * (u[:, :, None] * u[:, None, :])
            cov[prior] = 0.5 * (cp + np.swapaxes(cp, 1, 2))
        Rb = self._attitude.matrices(uniq)[inv]
        RbT = np.swapaxes(Rb, 1, 2)
        pos_body = np.einsum("nij,nj->ni", RbT, rel)
        cov_body = RbT @ cov @ Rb
        cov_body = 0.5 * (cov_body + np.swapaxes(cov_body, 1, 2))
        f = self._cfg.range_valid_fraction
        out: list[Track] = []
        rngs, rstds, astds = rng.tolist(), rng_std.tolist(), mo.ang_std.tolist()
        evs = evidence.tolist()
        for i in range(n):
            st, t_ns, _ = items[i]
            r_i, rs_i = rngs[i], rstds[i]
            out.append(
                Track(
                    emitter_id=st.emitter_id,
                    host_time_ns=t_ns,
                    position_body_m=pos_body[i],
                    covariance_body_m2=cov_body[i],
                    position_ned_m=rel[i],
                    covariance_ned_m2=cov[i],
                    range_m=r_i,
                    range_std_m=rs_i,
                    angle_std_rad=astds[i],
                    range_valid=evs[i] < f and rs_i < f * r_i,
                    coasting=t_ns - st.last_update_ns > self._coast_ns,
                    packets_fused=st.packets_fused,
                    receivers_used=st.receivers_used,
                    last_update_ns=st.last_update_ns,
                )
            )
        return out

    def _prune_many(self, items: list[tuple[_TrackState, int, Float64Array]]) -> None:
        """Drop negligible components, but only once a measured source tells the range."""
        multi = [it for it in items if it[0].mix.x.shape[0] >= 2]
        if not multi:
            return
        lws = [st.mix.log_w for st, _, _ in multi]
        starts = np.zeros(len(lws), dtype=np.int64)
        np.cumsum([w.shape[0] for w in lws[:-1]], out=starts[1:])
        low = np.minimum.reduceat(np.concatenate(lws), starts) < _LOG_PRUNE_WEIGHT
        cand = [it for it, lo in zip(multi, low.tolist(), strict=True) if lo]
        if not cand:
            return
        recent_pos = [
            st.last_position_ns is not None and st.last_position_ns >= t - self._timeout_ns
            for st, t, _ in cand
        ]
        rest = [it for it, rp in zip(cand, recent_pos, strict=True) if not rp]
        for (st, _, _), rp in zip(cand, recent_pos, strict=True):
            if rp:  # evidence 0: a valid solver range within the timeout
                mx.prune(st.mix)
                st.version += 1
        if not rest:
            return
        if len(rest) == 1:
            st, t, own = rest[0]
            if self._estimate(st, t, st.mix, own)[5] < _EVIDENCE_FOR_WEIGHTS:
                mx.prune(st.mix)
                st.version += 1
            return
        mo = bank.moments(
            [st.mix.x for st, _, _ in rest],
            [st.mix.P for st, _, _ in rest],
            [st.mix.log_w for st, _, _ in rest],
            np.array([own for _, _, own in rest]),
        )
        ev = self._evidences(
            [st for st, _, _ in rest], np.array([t for _, t, _ in rest], dtype=np.int64), mo
        )
        for (st, _, _), e in zip(rest, ev.tolist(), strict=True):
            if e < _EVIDENCE_FOR_WEIGHTS:
                mx.prune(st.mix)
                st.version += 1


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
