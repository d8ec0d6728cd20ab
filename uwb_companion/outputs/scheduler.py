"""Output scheduler: which message goes out when, within the link budget (pure).

Input: the tracks at ``now_ns`` (the latest value per neighbour, from the tracker; nothing is
queued here), the autopilot-clock stamps for this poll, and the config. Output: the messages
due now, in sending order, each tagged with its route ("main" = the autopilot link,
"neighbour" = the separate UWB_NEIGHBOUR route when one is configured).

The outputs are a table, :data:`OUTPUTS` (priority order): each :class:`OutputSpec` names its
message type (the frame size derives from it), its ``[mavlink.<section>]`` (``enabled``,
``rate_hz``, and for ``per_neighbour`` outputs an optional ``url``), its shape (``scan``, ``map``,
``per_neighbour``) and its builders from :mod:`.messages`. A new output is an XML message, a
builder, a config section and one entry here.

Policy:

- each output runs at its own ``rate_hz``; a late cycle is not caught up (no bursts);
- a token bucket of ``link_budget_bytes_s`` (burst: 0.25 s of budget) covers everything on the
  main link; other traffic (HEARTBEAT, commands, TIMESYNC, STATUSTEXT) is charged with
  :meth:`OutputScheduler.charge`; safety first: OBSTACLE_DISTANCE_3D, then OBSTACLE_DISTANCE,
  then UWB_NEIGHBOUR, each nearest (most threatening: smallest ``range_lower_m``) neighbour
  first;
- in an OBSTACLE_DISTANCE_3D cycle the nearest neighbour always goes (the bucket may go
  negative), the others while the bucket allows; what does not fit is dropped and counted;
- every OBSTACLE_DISTANCE_3D cycle carries one time_boot_ms, different from the
  previous cycle's (ArduPilot groups a scan by it); a cycle without a neighbour in range sends
  the keepalive (see :func:`messages.obstacle_distance_3d_keepalive`);
- estimates older than ``max_age_s`` (``now - track.host_time_ns``) are not sent (counted).
"""

from __future__ import annotations

import enum
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Final, Literal, Protocol

from uwb_companion.config import MavlinkConfig
from uwb_companion.model import Track
from uwb_companion.outputs import _dialect as dialect
from uwb_companion.outputs import messages as m

__all__ = [
    "BURST_S",
    "OUTPUTS",
    "OutputKind",
    "OutputScheduler",
    "OutputSection",
    "OutputSpec",
    "ScheduledMessage",
    "Stamps",
    "enabled_rates_hz",
    "wire_size_max",
]

BURST_S: Final = 0.25
"""Token bucket depth, seconds of budget."""

_HEADER_V2: Final = 10
_CRC: Final = 2
_SIGNATURE: Final = 13


class OutputKind(enum.Enum):
    """The outputs the scheduler runs."""

    OBSTACLE_DISTANCE_3D = "obstacle_distance_3d"
    OBSTACLE_DISTANCE = "obstacle_distance"
    UWB_NEIGHBOUR = "uwb_neighbour"


@dataclass(slots=True, kw_only=True, eq=False)
class ScheduledMessage:
    """One message due now, as its class and :data:`~.messages.Fields`: ``message`` builds it,
    :func:`~.messages.pack_fields` frames it without building it (what the link and replay
    do); ``emitter_id`` is ``None`` for keepalives and the 72-bin map.

    Not frozen: a frozen dataclass's ``__init__`` (``object.__setattr__`` per field) cost 1 us
    more per message, ~600 messages per second; nothing keeps or changes one after the cycle.
    ``eq=False``: compared and hashed by identity (a mutable value with field equality would
    be unhashable; nothing compares them). ``message`` is not stored: each access builds a new
    message from ``fields``, so a change made to ``item.message`` is lost; what is sent is
    ``fields``.
    """

    kind: OutputKind
    message_type: type[dialect.MAVLink_message]
    fields: m.Fields
    route: Literal["main", "neighbour"]
    emitter_id: int | None
    size_max: int

    @property
    def message(self) -> dialect.MAVLink_message:
        """A new message built from ``fields`` at each access (changing it changes nothing)."""
        return self.message_type(*self.fields)


def wire_size_max(msg_type: type[dialect.MAVLink_message], *, signed: bool) -> int:
    """Upper bound of a MAVLink 2 frame's size (payload not trimmed), bytes."""
    payload = int(msg_type.unpacker.size)
    return _HEADER_V2 + payload + _CRC + (_SIGNATURE if signed else 0)


class _Rate:
    __slots__ = ("enabled", "next_ns", "period_ns")

    def __init__(self, enabled: bool, rate_hz: float, start_ns: int) -> None:
        self.enabled = enabled
        self.period_ns = round(1e9 / rate_hz)
        self.next_ns = start_ns

    def due(self, now_ns: int) -> bool:
        if not self.enabled or now_ns < self.next_ns:
            return False
        self.next_ns += self.period_ns
        if self.next_ns <= now_ns:  # fell behind: restart the cadence, never burst
            self.next_ns = now_ns + self.period_ns
        return True


# -- the outputs table ----------------------------------------------------------------------


@dataclass(frozen=True, slots=True, kw_only=True)
class Stamps:
    """One poll's times: ``now_ns`` (host) and the same instant in the autopilot's clock."""

    now_ns: int
    time_boot_ms: int
    time_usec: int
    autopilot_time: bool


class OutputSection(Protocol):
    """What every ``[mavlink.<output>]`` section has."""

    @property
    def enabled(self) -> bool: ...

    @property
    def rate_hz(self) -> float: ...


Shape = Literal["scan", "map", "per_neighbour"]
"""How an output's cycle is built:

- ``scan``: one message per neighbour (nearest first; the nearest always goes, the rest while
  the budget allows), all with one ``time_boot_ms`` that differs from the previous cycle's;
  the keepalive when none is in range;
- ``map``: one message from all the neighbours, skipped when the budget does not allow it;
- ``per_neighbour``: one message per neighbour while the budget allows, on the section's own
  ``url`` when it has one.
"""


@dataclass(frozen=True, slots=True, kw_only=True)
class OutputSpec:
    """One output: its message, config section, shape and builders (rate and size derive).

    ``build_one(track, stamps, section)`` (``scan``, ``per_neighbour``) returns the message's
    :data:`~.messages.Fields` or ``None`` when the neighbour is out of range; ``in_range(track,
    section)`` tells that without building (a cycle out of budget counts the rest without
    building them); ``build_all(tracks, stamps, section)`` (``map``); ``keepalive(stamps,
    section)`` (``scan``). ``message_type(*fields)`` is the message.
    """

    kind: OutputKind
    message_type: type[dialect.MAVLink_message]
    shape: Shape
    build_one: Callable[[Track, Stamps, Any], m.Fields | None] | None = None
    in_range: Callable[[Track, Any], bool] | None = None
    build_all: Callable[[Sequence[Track], Stamps, Any], m.Fields] | None = None
    keepalive: Callable[[Stamps, Any], m.Fields] | None = None

    @property
    def section(self) -> str:
        """The ``[mavlink.<section>]`` table, also the :class:`MavlinkConfig` attribute."""
        return self.kind.value

    def config(self, cfg: MavlinkConfig) -> OutputSection:
        """This output's section of ``cfg``."""
        section: OutputSection = getattr(cfg, self.section)
        return section

    def route(self, cfg: MavlinkConfig) -> Literal["main", "neighbour"]:
        """Where its messages go: its section's own ``url`` when it has one (per_neighbour)."""
        url = getattr(self.config(cfg), "url", "")
        return "neighbour" if self.shape == "per_neighbour" and url else "main"


def _od3_in_range(t: Track, c: Any) -> bool:
    return bool(m.distance_sent_m(t, c.min_distance_m) <= c.max_distance_m)


def _od3_one(t: Track, s: Stamps, c: Any) -> m.Fields | None:
    return m.obstacle_distance_3d_fields(t, time_boot_ms=s.time_boot_ms, cfg=c)


def _od3_keepalive(s: Stamps, c: Any) -> m.Fields:
    return m.obstacle_distance_3d_keepalive_fields(time_boot_ms=s.time_boot_ms, cfg=c)


def _od_map(ts: Sequence[Track], s: Stamps, c: Any) -> m.Fields:
    return m.obstacle_distance_fields(ts, time_usec=s.time_usec, cfg=c)


def _neighbour_one(t: Track, s: Stamps, _c: Any) -> m.Fields | None:
    return m.uwb_neighbour_fields(
        t, time_usec=s.time_usec, now_ns=s.now_ns, autopilot_time=s.autopilot_time
    )


OUTPUTS: Final[tuple[OutputSpec, ...]] = (
    OutputSpec(
        kind=OutputKind.OBSTACLE_DISTANCE_3D,
        message_type=dialect.MAVLink_obstacle_distance_3d_message,
        shape="scan",
        build_one=_od3_one,
        in_range=_od3_in_range,
        keepalive=_od3_keepalive,
    ),
    OutputSpec(
        kind=OutputKind.OBSTACLE_DISTANCE,
        message_type=dialect.MAVLink_obstacle_distance_message,
        shape="map",
        build_all=_od_map,
    ),
    OutputSpec(
        kind=OutputKind.UWB_NEIGHBOUR,
        message_type=dialect.MAVLink_uwb_neighbour_message,
        shape="per_neighbour",
        build_one=_neighbour_one,
    ),
)
"""The outputs, in priority order on the main link (safety first)."""


def enabled_rates_hz(cfg: MavlinkConfig) -> dict[OutputKind, float]:
    """The rate of each enabled output (e.g. for the link's timer grace)."""
    return {o.kind: o.config(cfg).rate_hz for o in OUTPUTS if o.config(cfg).enabled}


class OutputScheduler:
    """Rates, budget and ordering of the track outputs. ``poll`` is called by the link."""

    def __init__(self, cfg: MavlinkConfig, *, signed: bool = False, start_ns: int = 0) -> None:
        self._cfg = cfg
        self._budget_b_s = float(cfg.link_budget_bytes_s)
        self._depth_b = self._budget_b_s * BURST_S
        self._tokens_b = self._depth_b
        self._last_refill_ns = start_ns
        self._rates = {
            o.kind: _Rate(o.config(cfg).enabled, o.config(cfg).rate_hz, start_ns) for o in OUTPUTS
        }
        self._size = {o.kind: wire_size_max(o.message_type, signed=signed) for o in OUTPUTS}
        # per output, looked up once (the config is frozen): its section and route
        self._section = {o.kind: o.config(cfg) for o in OUTPUTS}
        self._route = {o.kind: o.route(cfg) for o in OUTPUTS}
        self._max_age_ns = round(cfg.max_age_s * 1e9)
        self._last_boot_ms: dict[OutputKind, int] = {}
        self._counters: dict[str, int] = {}

    # -- budget ---------------------------------------------------------------------------

    def _refill(self, now_ns: int) -> None:
        dt_ns = now_ns - self._last_refill_ns
        if dt_ns > 0:
            self._tokens_b = min(self._depth_b, self._tokens_b + self._budget_b_s * dt_ns * 1e-9)
            self._last_refill_ns = now_ns

    def charge(self, nbytes: int, now_ns: int) -> None:
        """Account bytes sent on the main link outside ``poll`` (heartbeat, commands, ...)."""
        self._refill(now_ns)
        self._tokens_b -= nbytes

    def refund(self, nbytes: int) -> None:
        """Give back the difference between a message's reserved and actual size."""
        self._tokens_b = min(self._depth_b, self._tokens_b + nbytes)

    @property
    def tokens_b(self) -> float:
        """Bytes the main link may still send now (negative after a forced send)."""
        return self._tokens_b

    def _take(self, kind: OutputKind, *, force: bool) -> bool:
        size = self._size[kind]
        if force or self._tokens_b >= size:
            self._tokens_b -= size
            return True
        return False

    def _count(self, name: str, n: int = 1) -> None:
        self._counters[name] = self._counters.get(name, 0) + n

    # -- schedule -------------------------------------------------------------------------

    def next_due_ns(self) -> int:
        """The earliest time an output is due (for the link's sleep)."""
        due = [r.next_ns for r in self._rates.values() if r.enabled]
        return min(due) if due else self._last_refill_ns + 1_000_000_000

    def poll(
        self,
        now_ns: int,
        tracks: Sequence[Track],
        *,
        time_boot_ms: int,
        time_usec: int,
        autopilot_time: bool,
        main_link_up: bool = True,
    ) -> list[ScheduledMessage]:
        """The messages due at ``now_ns``, in sending order.

        ``time_boot_ms``/``time_usec``: ``now_ns`` in the autopilot's clock (or the best
        stand-in, ``autopilot_time`` False). ``main_link_up`` False: nothing is planned for the
        main link (counted as ``skipped_link_down``), the separate route still runs.
        """
        self._refill(now_ns)
        rates = self._rates
        due = [o for o in OUTPUTS if rates[o.kind].due(now_ns)]
        if not due:
            return []
        oldest_ns = now_ns - self._max_age_ns
        fresh: list[Track] = []
        is_finite = m.track_is_finite
        for t in tracks:
            # age of the newest packet fused (a track predicted to now is not fresh data)
            if t.last_update_ns < oldest_ns:
                self._count("dropped_stale")
            elif not is_finite(t):
                self._count("dropped_invalid")
            else:
                fresh.append(t)
        ordered = m.threat_order(fresh)
        stamps = Stamps(
            now_ns=now_ns,
            time_boot_ms=time_boot_ms,
            time_usec=time_usec,
            autopilot_time=autopilot_time,
        )
        out: list[ScheduledMessage] = []
        for spec in due:
            route = self._route[spec.kind]
            if route == "main" and not main_link_up:
                self._count("skipped_link_down")
                continue
            self._count(f"cycles_{spec.kind.value}")
            if spec.shape == "scan":
                out += self._cycle_scan(spec, ordered, stamps)
            elif spec.shape == "map":
                out += self._cycle_map(spec, ordered, stamps)
            else:
                out += self._cycle_per_neighbour(spec, ordered, route, stamps)
        return out

    def _cycle_scan(
        self, spec: OutputSpec, ordered: Sequence[Track], stamps: Stamps
    ) -> list[ScheduledMessage]:
        kind = spec.kind
        section = self._section[kind]
        message_type = spec.message_type
        build_one = spec.build_one
        assert build_one is not None
        assert spec.keepalive is not None
        boot_ms = int(stamps.time_boot_ms) & 0xFFFFFFFF
        if boot_ms == self._last_boot_ms.get(kind):
            # ArduPilot starts a new scan only on a different time_boot_ms (it compares with
            # !=, so a clock that went back after a reboot is fine).
            boot_ms = (boot_ms + 1) & 0xFFFFFFFF
        self._last_boot_ms[kind] = boot_ms
        stamps = Stamps(
            now_ns=stamps.now_ns,
            time_boot_ms=boot_ms,
            time_usec=stamps.time_usec,
            autopilot_time=stamps.autopilot_time,
        )
        out: list[ScheduledMessage] = []
        dropped = 0
        size = self._size[kind]
        for t in ordered:
            if out and self._tokens_b < size:
                # Out of budget: the rest are not built (the order is by distance, so those
                # beyond max_distance are still told apart for the counters).
                if spec.in_range is not None and not spec.in_range(t, section):
                    self._count("dropped_out_of_range")
                else:
                    dropped += 1
                continue
            fields = build_one(t, stamps, section)
            if fields is None:
                self._count("dropped_out_of_range")
                continue
            self._tokens_b -= size  # _take(kind, force=True) for the first, the budget allowed
            out.append(
                ScheduledMessage(
                    kind=kind,
                    message_type=message_type,
                    fields=fields,
                    route="main",
                    emitter_id=t.emitter_id,
                    size_max=size,
                )
            )
        if dropped:
            self._count(f"dropped_budget_{kind.value}", dropped)
        if not out:
            self._take(kind, force=True)
            out.append(self._scheduled(spec, spec.keepalive(stamps, section), "main", None))
            self._count(f"keepalive_{kind.value}")
        self._count(f"sent_{kind.value}", len(out))
        return out

    def _cycle_map(
        self, spec: OutputSpec, ordered: Sequence[Track], stamps: Stamps
    ) -> list[ScheduledMessage]:
        kind = spec.kind
        assert spec.build_all is not None
        if not self._take(kind, force=False):
            self._count(f"dropped_budget_{kind.value}")
            return []
        fields = spec.build_all(ordered, stamps, self._section[kind])
        self._count(f"sent_{kind.value}")
        return [self._scheduled(spec, fields, "main", None)]

    def _cycle_per_neighbour(
        self,
        spec: OutputSpec,
        ordered: Sequence[Track],
        route: Literal["main", "neighbour"],
        stamps: Stamps,
    ) -> list[ScheduledMessage]:
        kind = spec.kind
        section = self._section[kind]
        message_type = spec.message_type
        build_one = spec.build_one
        assert build_one is not None
        size = self._size[kind]
        main = route == "main"
        out: list[ScheduledMessage] = []
        dropped = 0
        for i, t in enumerate(ordered):
            if main:  # _take(kind, force=False)
                if self._tokens_b < size:
                    dropped += len(ordered) - i  # the rest cannot fit either
                    break
                self._tokens_b -= size
            fields = build_one(t, stamps, section)
            if fields is None:
                self._count("dropped_out_of_range")
                continue
            out.append(
                ScheduledMessage(
                    kind=kind,
                    message_type=message_type,
                    fields=fields,
                    route=route,
                    emitter_id=t.emitter_id,
                    size_max=size,
                )
            )
        if dropped:
            self._count(f"dropped_budget_{kind.value}", dropped)
        self._count(f"sent_{kind.value}", len(out))
        return out

    def _scheduled(
        self,
        spec: OutputSpec,
        fields: m.Fields,
        route: Literal["main", "neighbour"],
        emitter_id: int | None,
    ) -> ScheduledMessage:
        return ScheduledMessage(
            kind=spec.kind,
            message_type=spec.message_type,
            fields=fields,
            route=route,
            emitter_id=emitter_id,
            size_max=self._size[spec.kind],
        )

    def counters(self) -> dict[str, int]:
        """Cycles, messages sent and dropped (by reason), per output."""
        return dict(self._counters)
