"""The autopilot link: an asyncio MAVLink 2 endpoint over our own transports (shell).

Codec: the generated dialect (``uwb_companion.outputs.dialect``), used as a pure codec
(``MAVLink(None, ...)``, ``parse_buffer``, ``msg.pack``); never ``pymavlink.mavutil``, never
``MAVLINK20`` in the environment. Transports: :mod:`uwb_companion.io.transports`.

What it does, once ``await run(stop)`` is called (and until ``stop`` is set):

- opens the link and reopens it after any failure with exponential backoff
  (``reconnect_backoff_s`` doubling up to ``reconnect_backoff_max_s``); a lost link is logged
  and counted, never raised: ``run`` returns only when ``stop`` is set;
- identity: HEARTBEAT 1 Hz, MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID, component
  ``component_id`` (191), the vehicle's sysid. With ``system_id = 0`` the sysid is learned
  from the first autopilot HEARTBEAT (autopilot field not INVALID); until then nothing is sent,
  except on ``udpout`` where a peer cannot learn our address otherwise: there we send the
  HEARTBEAT with sysid 1 (the ArduPilot/PX4 default) until the real one is known. sysid 255
  (a GCS's) is never used or learned;
- liveness: any message from the autopilot within ``heartbeat_timeout_s`` (1.5 s): ``alive``;
  transitions go to ``events.on_link_state`` and the log;
- attitude: ATTITUDE_QUATERNION asked with MAV_CMD_SET_MESSAGE_INTERVAL at
  ``attitude_rate_hz``, asked again every second while it does not stream; after three
  unanswered requests ATTITUDE is asked as well and used while no quaternion arrives.
  LOCAL_POSITION_NED and ALTITUDE are asked at ``position_rate_hz`` (re-asked with backoff to
  10 s; 30 s after a DENIED/UNSUPPORTED ack). Samples go to ``events`` stamped in host time:
  the message's time_boot_ms mapped through the TIMESYNC offset (removing transport latency),
  or the receive time before the offset is known (or when the mapped time is implausible);
- the inbound decoding (samples, stamps, TIMESYNC replies, the autopilot's identity, parser
  resets, BAD_DATA kinds) is the pure :mod:`uwb_companion.autopilot_inbound`, which replay uses
  too; this module adds what only a live link has (signing, the pinned peer, liveness, streams);
- TIMESYNC: requests every ``timesync_interval_s`` (4x faster until synced), replies to the
  autopilot's requests (rate-limited); outputs are stamped in the autopilot's clock;
- outputs: :class:`uwb_companion.outputs.OutputScheduler` (rates, budget, nearest first);
  UWB_NEIGHBOUR on its own route when ``uwb_neighbour.url`` is set;
- STATUSTEXT: ``report_fault(kind, text)``, at most one per kind per ``min_interval_s``;
- signing: with ``signing_key_file`` every message we send is signed and unsigned input is
  rejected except the ids named in ``allow_unsigned``; a signed message whose signature or
  timestamp fails is rejected, whatever its id (never "allowed unsigned"). The signature is
  verified before its timestamp is trusted (:class:`SigningCodec`: pymavlink's generated
  ``check_signature`` stores the timestamp first, so one forged packet with a high timestamp
  would make every genuine one "old"); the per-(link, sysid, compid) timestamp table keeps at
  most ``signing_streams_max`` streams (least recently used forgotten first). Rejected input
  is counted and logged at most once per 10 s (a summary), never raised;
- peer pinning (``udpin``): outputs go only to the address that proved to be the autopilot (a
  HEARTBEAT from its sysid/compid, not MAV_AUTOPILOT_INVALID; with signing, validly signed).
  Messages with the autopilot's ids from any other address are dropped and counted
  (``rx_other_address``), reported by STATUSTEXT (kind ``peer``) and a rate-limited WARNING.
  The pin moves only after the pinned address has been silent for ``heartbeat_timeout_s`` and
  a new address proves itself (``peer_moved``);
- ArduPilot and OBSTACLE_DISTANCE: an ArduPilot autopilot (learned from its HEARTBEAT) resets
  its whole proximity boundary on every OBSTACLE_DISTANCE, so with both outputs enabled
  OBSTACLE_DISTANCE is not sent to it (logged as an ERROR, STATUSTEXT kind
  ``obstacle_distance``, counted ``obstacle_distance_refused``) unless
  ``allow_obstacle_distance_with_ardupilot`` is true.
"""

from __future__ import annotations

import asyncio
import binascii
import contextlib
import functools
import hashlib
import hmac
import logging
import time
from collections import OrderedDict, deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Final, Literal, Protocol

from uwb_companion.autopilot_inbound import (
    DEFAULT_SYSID_BEFORE_LEARNING,
    AutopilotIdentity,
    Heartbeat,
    InboundDecoder,
    bad_data_kind,
    parse,
)
from uwb_companion.config import MavlinkConfig
from uwb_companion.errors import ConfigError, SourceError
from uwb_companion.io.transports import Transport, UdpTransport, make_transport, parse_url
from uwb_companion.model import AltitudeSample, AttitudeSample, OwnPositionSample, Track
from uwb_companion.outputs import _dialect as dialect
from uwb_companion.outputs.messages import pack, pack_fields
from uwb_companion.outputs.scheduler import OutputScheduler, enabled_rates_hz
from uwb_companion.outputs.statustext import StatustextLimiter, statustext_messages
from uwb_companion.outputs.timesync import TimesyncEstimator

__all__ = [
    "DEFAULT_SYSID_BEFORE_LEARNING",
    "AutopilotLink",
    "LinkEvents",
    "NullEvents",
    "SigningCodec",
    "TrackSource",
    "load_signing_key",
]

_logger = logging.getLogger(__name__)

_HEARTBEAT_PERIOD_NS: Final = 1_000_000_000
_TICK_MAX_S: Final = 0.1
_STREAM_RETRY_NS: Final = 1_000_000_000
_STREAM_RETRY_MAX_NS: Final = 10_000_000_000
_STREAM_DENIED_NS: Final = 30_000_000_000
_ATTITUDE_FALLBACK_AFTER: Final = 3
_TIMESYNC_REPLY_MIN_NS: Final = 100_000_000
_STATUS_QUEUE: Final = 8
_LOOP_STALL_NS: Final = 500_000_000  # a tick this late means the loop was blocked
_SIGNING_EPOCH_S: Final = 1_420_070_400  # 2015-01-01, MAVLink signing timestamps (10 µs units)
_NEW_STREAM_MAX_BEHIND: Final = 6_000_000  # 60 s in 10 µs units (the MAVLink signing spec)
_REJECT_LOG_INTERVAL_NS: Final = 10_000_000_000  # one summary line per kind per 10 s at most
_KEY_FILE_MAX_BYTES: Final = 4096  # a key file is 32 bytes or 64 hex characters (+ whitespace)


class TrackSource(Protocol):
    """Where the link gets the tracks it sends (the daemon's pipeline)."""

    def tracks(self, now_ns: int) -> Sequence[Track]:
        """The latest tracks, predicted to ``now_ns``."""
        ...


class LinkEvents(Protocol):
    """What the link reports (inputs for the tracker, raw bytes for the recorder, state)."""

    def on_attitude(self, s: AttitudeSample) -> None:
        """Our attitude from ATTITUDE_QUATERNION (or ATTITUDE)."""
        ...

    def on_local_position(self, s: OwnPositionSample) -> None:
        """LOCAL_POSITION_NED."""
        ...

    def on_altitude(self, s: AltitudeSample) -> None:
        """ALTITUDE."""
        ...

    def on_raw(
        self, direction: Literal["rx", "tx"], data: bytes, name: str, host_time_ns: int
    ) -> None:
        """Every message in or out, as its wire bytes."""
        ...

    def on_link_state(self, alive: bool) -> None:
        """The autopilot was heard from again (True) or not for ``heartbeat_timeout_s``."""
        ...


class NullEvents:
    """A :class:`LinkEvents` that ignores everything (tools, benchmarks)."""

    def on_attitude(self, s: AttitudeSample) -> None:
        """Ignored."""

    def on_local_position(self, s: OwnPositionSample) -> None:
        """Ignored."""

    def on_altitude(self, s: AltitudeSample) -> None:
        """Ignored."""

    def on_raw(
        self, direction: Literal["rx", "tx"], data: bytes, name: str, host_time_ns: int
    ) -> None:
        """Ignored."""

    def on_link_state(self, alive: bool) -> None:
        """Ignored."""


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte key in ``path``: raw bytes, or 64 hex characters (whitespace ignored)."""
    p = Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(_KEY_FILE_MAX_BYTES + 1)
    except OSError as exc:
        raise ConfigError(
            f"[mavlink].signing_key_file {str(p)!r}: cannot read: {exc.strerror}"
        ) from exc
    if len(raw) > _KEY_FILE_MAX_BYTES:
        raise ConfigError(
            f"[mavlink].signing_key_file {str(p)!r}: larger than {_KEY_FILE_MAX_BYTES} bytes; "
            "expected a 32-byte key (raw) or 64 hexadecimal characters"
        )
    text = raw.strip()
    if len(text) == 64:
        try:
            return binascii.unhexlify(text)
        except binascii.Error:
            pass
    if len(raw) == 32:
        return raw
    raise ConfigError(
        f"[mavlink].signing_key_file {str(p)!r}: {len(raw)} bytes; expected a 32-byte key "
        "(raw) or 64 hexadecimal characters"
    )


def _message_ids(names: Sequence[str]) -> frozenset[int]:
    ids = []
    for name in names:
        mid = getattr(dialect, f"MAVLINK_MSG_ID_{name.upper()}", None)
        if not isinstance(mid, int):
            raise ConfigError(f"[mavlink].allow_unsigned: {name!r} is not a message of the dialect")
        ids.append(mid)
    return frozenset(ids)


class SigningCodec(dialect.MAVLink):  # type: ignore[misc]  # the dialect is untyped to mypy
    """The dialect's codec with a signature check that cannot be poisoned.

    pymavlink's generated ``MAVLink.check_signature`` (mavgen_python.py) stores
    ``signing.stream_timestamps[(link_id, sysid, compid)] = timestamp`` *before* it compares
    the signature: one packet signed with a wrong key and a high timestamp makes every later
    genuine packet of that stream "old". Here the signature is verified first (constant-time
    compare), and only a verified packet moves its stream's timestamp. The table is an LRU of at
    most ``streams_max`` streams. A signed packet that fails sets ``signature_failed`` for the
    decode in progress, so the ``allow_unsigned`` callback can refuse it (the generated
    ``decode`` otherwise lets a bad signature through as "unsigned" for allowed ids). Nothing
    is logged per packet: the failures are counted in ``signature_failures`` by reason.
    """

    def __init__(self, *args: object, streams_max: int = 64, **kw: object) -> None:
        super().__init__(*args, **kw)
        if streams_max < 1:
            raise ValueError(f"streams_max must be >= 1, got {streams_max}")
        self._streams_max = streams_max
        self._stream_ts: OrderedDict[tuple[int, int, int], int] = OrderedDict()
        self.signing.stream_timestamps = self._stream_ts
        self.signature_failed = False
        self.signature_failures: dict[str, int] = {
            "bad_signature": 0,
            "old_timestamp": 0,
            "stale_new_stream": 0,
            "streams_evicted": 0,
        }

    @property
    def streams(self) -> int:
        """Streams in the timestamp table."""
        return len(self._stream_ts)

    def decode(self, msgbuf: bytearray) -> dialect.MAVLink_message:
        """The generated decode, with the per-message signature flag reset first."""
        self.signature_failed = False
        return super().decode(msgbuf)

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:
        """True if the signature verifies and the timestamp moves its stream forward."""
        key = self.signing.secret_key
        self.signature_failed = True
        if key is None or len(msgbuf) < dialect.MAVLINK_SIGNATURE_BLOCK_LEN + 12:
            self.signature_failures["bad_signature"] += 1
            return False
        digest = hashlib.sha256(key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self.signature_failures["bad_signature"] += 1
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(bytes(msgbuf[-12:-6]))
        timestamp = int(tlow) + (int(thigh) << 32)
        stream = (int(msgbuf[-13]), srcSystem, srcComponent)
        last = self._stream_ts.get(stream)
        if last is not None:
            if timestamp <= last:
                self.signature_failures["old_timestamp"] += 1  # a replay
                return False
        elif timestamp + _NEW_STREAM_MAX_BEHIND < self.signing.timestamp:
            self.signature_failures["stale_new_stream"] += 1
            return False
        self._stream_ts[stream] = timestamp
        self._stream_ts.move_to_end(stream)
        while len(self._stream_ts) > self._streams_max:
            self._stream_ts.popitem(last=False)
            self.signature_failures["streams_evicted"] += 1
        self.signing.timestamp = max(self.signing.timestamp, timestamp)
        self.signature_failed = False
        return True


class _RateLimitedLog:
    """At most one log line per kind per interval; the rest are counted into the next line."""

    def __init__(self, interval_ns: int) -> None:
        self._interval_ns = interval_ns
        self._last_ns: dict[str, int] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, kind: str, now_ns: int, msg: str, *args: object) -> None:
        last = self._last_ns.get(kind)
        if last is not None and now_ns - last < self._interval_ns:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
            return
        self._last_ns[kind] = now_ns
        n = self._suppressed.pop(kind, 0)
        if n:
            _logger.warning("%s (and %d more like it since the last report)", msg % args, n)
        else:
            _logger.warning(msg, *args)


def _allow_unsigned(allowed: frozenset[int], mav: dialect.MAVLink, msg_id: int) -> bool:
    """The ``allow_unsigned`` callback: only unsigned messages of the allowed ids; a signed
    message whose check failed is never let through as "unsigned"."""
    if isinstance(mav, SigningCodec) and mav.signature_failed:
        return False
    return msg_id in allowed


@dataclass(slots=True)
class _Stream:
    """A message we ask the autopilot to stream."""

    msg_id: int
    rate_hz: float
    last_rx_ns: int | None = None
    last_request_ns: int | None = None
    requests: int = 0
    hold_until_ns: int = 0
    retry_cap_ns: int = _STREAM_RETRY_NS

    def streaming(self, now_ns: int) -> bool:
        if self.last_rx_ns is None:
            return False
        window_ns = max(round(3e9 / self.rate_hz), 1_000_000_000)
        return now_ns - self.last_rx_ns <= window_ns


@dataclass(slots=True)
class _Route:
    """One connection: its URL, codec (own sequence numbers) and current transport."""

    name: str
    url: str
    codec: SigningCodec
    transport: Transport | None = None
    counters: dict[str, int] = field(default_factory=dict)


class AutopilotLink:
    """The MAVLink 2 endpoint to the autopilot (see the module docstring)."""

    def __init__(
        self,
        cfg: MavlinkConfig,
        tracks: TrackSource,
        events: LinkEvents,
        *,
        clock: Callable[[], int] = time.monotonic_ns,
        output_grace_s: float = 0.0,
    ) -> None:
        self._cfg = cfg
        self._tracks = tracks
        # With a data source that calls send_due_outputs after each update (the daemon), the
        # timer sends a due output only this late: the scan normally goes right after the
        # pipeline step that brought fresh tracks, so it carries them at once.
        # At most half the shortest enabled period, or a fast output would fall behind its
        # cadence each timer-driven cycle (the scheduler restarts a late cadence).
        periods = [1.0 / rate_hz for rate_hz in enabled_rates_hz(cfg).values()]
        self._output_grace_ns = round(min([output_grace_s, *(0.5 * p for p in periods)]) * 1e9)
        self._events = events
        self._clock = clock
        parse_url(cfg.url)  # a malformed URL is a configuration error, raised now
        if cfg.uwb_neighbour.url:
            parse_url(cfg.uwb_neighbour.url)
        self._key = load_signing_key(cfg.signing_key_file) if cfg.signing_key_file else None
        self._allowed_unsigned = _message_ids(cfg.allow_unsigned)
        self._counters: dict[str, int] = {}
        self._main = _Route("main", cfg.url, self._new_codec(link_id=0))
        self._neighbour = (
            _Route("neighbour", cfg.uwb_neighbour.url, self._new_codec(link_id=1))
            if cfg.uwb_neighbour.url
            else None
        )
        self._udpout = parse_url(cfg.url).scheme == "udpout"
        now = clock()
        self._scheduler = OutputScheduler(cfg, signed=self._key is not None, start_ns=now)
        self._inbound = InboundDecoder(landed_state=True)  # the pure decoder replay uses too
        self._timesync = self._inbound.timesync
        self._statustext = StatustextLimiter(cfg.statustext.min_interval_s)
        self._status_queue: deque[tuple[str, str]] = deque()
        self._status_chunk_id = 0
        self._identity = AutopilotIdentity(cfg.system_id)
        self._last_ap_rx_ns: int | None = None
        self._alive = False
        self._next_heartbeat_ns = now
        self._next_timesync_ns = now
        self._last_timesync_reply_ns: int | None = None
        self._streams: list[_Stream] = [
            _Stream(dialect.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, cfg.attitude_rate_hz)
        ]
        if cfg.position_rate_hz > 0:
            self._streams.append(
                _Stream(dialect.MAVLINK_MSG_ID_LOCAL_POSITION_NED, cfg.position_rate_hz)
            )
            self._streams.append(_Stream(dialect.MAVLINK_MSG_ID_ALTITUDE, cfg.position_rate_hz))
        # the landed state (tracker: landed_range_rate_std_m_s; beacon: LANDED); PX4 streams it
        # at 1 Hz by default, ArduPilot when asked
        self._streams.append(_Stream(dialect.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1.0))
        self._attitude_fallback: _Stream | None = None
        self._last_stream_requested: _Stream | None = None
        self._confirmation = 0
        self._warned_sysid_255 = False
        self._autopilot_type: int | None = None
        self._od_refused_logged = False
        self._rate_log = _RateLimitedLog(_REJECT_LOG_INTERVAL_NS)
        self._running = False
        self._last_tick_ns: int | None = None
        self._tick_sleep: asyncio.Timeout | None = None  # the tick loop's, while it sleeps

    # ------------------------------------------------------------------ public API

    @property
    def alive(self) -> bool:
        """True while the autopilot is heard from (any message within the timeout)."""
        return self._alive

    @property
    def target_system(self) -> int | None:
        """The vehicle's sysid (configured or learned), ``None`` before it is known."""
        return self._identity.system

    @property
    def target_component(self) -> int | None:
        """The autopilot's component id, once heard."""
        return self._identity.component

    @property
    def autopilot_type(self) -> int | None:
        """The autopilot's MAV_AUTOPILOT (from its HEARTBEAT), once heard."""
        return self._autopilot_type

    @property
    def peer_address(self) -> tuple[str, int] | None:
        """The pinned address of the autopilot on ``udpin`` (``None`` elsewhere or before)."""
        tr = self._main.transport
        if isinstance(tr, UdpTransport) and tr.pinned is not None:
            return (str(tr.pinned[0]), int(tr.pinned[1]))
        return None

    @property
    def timesync(self) -> TimesyncEstimator:
        """The clock-offset estimator (read-only use)."""
        return self._timesync

    def counters(self) -> dict[str, int]:
        """Every counter: link, transports (``main.*``, ``neighbour.*``), outputs, TIMESYNC."""
        out = dict(self._counters)
        for route in (self._main, self._neighbour):
            if route is None:
                continue
            merged = dict(route.counters)
            if route.transport is not None:
                for k, v in route.transport.counters.items():
                    merged[k] = merged.get(k, 0) + v
            out.update({f"{route.name}.{k}": v for k, v in merged.items()})
        out.update(self._scheduler.counters())
        out.update(self._inbound.counters())
        out.update(self._timesync.counters())
        out.update(self._statustext.counters())
        sig = self._main.codec.signing
        if self._key is not None:
            out["rx_good_signatures"] = int(sig.goodsig_count)
            out["rx_bad_signatures"] = int(sig.badsig_count)
            out["rx_unsigned_accepted"] = int(sig.unsigned_count)
            out["rx_unsigned_rejected"] = int(sig.reject_count)
            codec = self._main.codec
            out.update({f"signing.{k}": v for k, v in codec.signature_failures.items()})
            out["signing.streams"] = codec.streams
        return out

    def report_fault(self, kind: str, text: str) -> None:
        """Send ``text`` as a STATUSTEXT (WARNING), at most once per ``kind`` per interval."""
        if not self._cfg.statustext.enabled:
            self._count("statustext_disabled")
            return
        now = self._clock()
        if not self._statustext.allow(kind, now):
            return
        _logger.debug("STATUSTEXT %s: %s", kind, text)
        if self._can_send_main():
            self._send_statustext(text, now)
            return
        if len(self._status_queue) >= _STATUS_QUEUE:
            self._status_queue.popleft()
            self._count("statustext_dropped")
        self._status_queue.append((kind, text))

    async def run(self, stop: asyncio.Event) -> None:
        """Run the link until ``stop`` is set (see the module docstring). Never raises on
        link failures; returns after closing the transports."""
        if self._running:
            raise RuntimeError("AutopilotLink.run is already running")
        self._running = True
        try:
            async with asyncio.TaskGroup() as tg:
                tg.create_task(self._connection_loop(stop, self._main), name="mavlink-main")
                if self._neighbour is not None:
                    tg.create_task(
                        self._connection_loop(stop, self._neighbour), name="mavlink-neighbour"
                    )
                tg.create_task(self._tick_loop(stop), name="mavlink-tick")
        finally:
            self._running = False
            if self._alive:  # closing is not a loss: report it, do not count it
                self._alive = False
                self._events.on_link_state(False)

    # ------------------------------------------------------------------ connection

    def _new_codec(self, *, link_id: int) -> SigningCodec:
        codec = SigningCodec(
            None,
            srcSystem=self._cfg.system_id or DEFAULT_SYSID_BEFORE_LEARNING,
            srcComponent=self._cfg.component_id,
            streams_max=self._cfg.signing_streams_max,
        )
        codec.robust_parsing = True
        if self._key is not None:
            allowed = self._allowed_unsigned
            sig = codec.signing
            sig.secret_key = self._key
            sig.sign_outgoing = True
            sig.link_id = link_id
            sig.timestamp = max(0, (time.time_ns() // 1000 - _SIGNING_EPOCH_S * 1_000_000) // 10)
            sig.allow_unsigned_callback = functools.partial(_allow_unsigned, allowed)
        return codec

    def _count(self, name: str, n: int = 1) -> None:
        self._counters[name] = self._counters.get(name, 0) + n

    async def _connection_loop(self, stop: asyncio.Event, route: _Route) -> None:
        base = self._cfg.reconnect_backoff_s
        backoff = base
        failures = 0
        while not stop.is_set():
            transport = make_transport(
                route.url,
                functools.partial(self._on_data, route),
                require_pin=route is self._main,  # the autopilot's address, once proven
            )
            try:
                await transport.open()
            except SourceError as exc:
                failures += 1
                route.counters["open_failures"] = route.counters.get("open_failures", 0) + 1
                log = _logger.warning if failures == 1 else _logger.debug
                log("%s; retrying in %.1f s", exc, backoff)
                if await _stopped_within(stop, backoff):
                    return
                backoff = min(backoff * 2, self._cfg.reconnect_backoff_max_s)
                continue
            failures = 0
            backoff = base
            route.transport = transport
            route.counters["opens"] = route.counters.get("opens", 0) + 1
            _logger.info("MAVLink %s link open: %s", route.name, transport.endpoint)
            lost = asyncio.ensure_future(transport.wait_lost())
            stopping = asyncio.ensure_future(stop.wait())
            try:
                await asyncio.wait({lost, stopping}, return_when=asyncio.FIRST_COMPLETED)
            finally:
                for t in (lost, stopping):
                    t.cancel()
                await asyncio.gather(lost, stopping, return_exceptions=True)
                route.transport = None
                # closed first: what a serial port throws away at its close is counted
                # (tx_discarded_bytes) before its counters are taken into the route's
                transport.close()
                self._fold_transport_counters(route, transport)
            if stop.is_set():
                return
            route.counters["losses"] = route.counters.get("losses", 0) + 1
            if await _stopped_within(stop, backoff):
                return

    @staticmethod
    def _fold_transport_counters(route: _Route, transport: Transport) -> None:
        for k, v in transport.counters.items():
            route.counters[k] = route.counters.get(k, 0) + v
        transport.counters = dict.fromkeys(transport.counters, 0)

    # ------------------------------------------------------------------ periodic work

    async def _tick_loop(self, stop: asyncio.Event) -> None:
        while not stop.is_set():
            now = self._clock()
            self._tick(now)
            if stop.is_set():
                return
            # The sleep is kept so that send_due_outputs can move it past the cycle it sent:
            # with data-aligned outputs the timer then does not wake up (~50 us of the loop's
            # CPU) each period only to find that cycle gone.
            try:
                with contextlib.suppress(TimeoutError):
                    async with asyncio.timeout(self._tick_delay_s(now)) as sleep:
                        self._tick_sleep = sleep
                        await stop.wait()
            finally:
                self._tick_sleep = None

    def _tick_delay_s(self, tick_ns: int) -> float:
        """From now to the next tick: the next HEARTBEAT, TIMESYNC or output (with its grace),
        at most ``_TICK_MAX_S`` after the tick at ``tick_ns`` (liveness, stream requests), at
        least 1 ms."""
        wake = min(self._next_heartbeat_ns, self._scheduler_next())
        if self._identity.system is not None:  # TIMESYNC waits for the sysid
            wake = min(wake, self._next_timesync_ns)
        now = self._clock()
        return max(min((wake - now) * 1e-9, (tick_ns - now) * 1e-9 + _TICK_MAX_S), 0.001)

    def _scheduler_next(self) -> int:
        return self._scheduler.next_due_ns() + self._output_grace_ns

    def next_output_due_ns(self) -> int | None:
        """When the next track output is due (host ns; in the past while one is due), for a
        data source that steps what it gathered before the cycle; ``None`` while the link is
        not running (no cycle will come)."""
        if not self._running:
            return None
        return self._scheduler.next_due_ns()

    def send_due_outputs(self, now_ns: int) -> bool:
        """Send the track outputs now if one is due; returns whether it ran.

        The daemon calls this right after each pipeline step that updated tracks, so an
        OBSTACLE_DISTANCE_3D scan leaves with the freshest estimates instead of waiting for the
        link's timer (which still sends, ``output_grace_s`` late, when no data comes).
        """
        if not self._running or now_ns < self._scheduler.next_due_ns():
            return False
        self._run_outputs(now_ns)
        self._count("outputs_data_aligned")
        sleep = self._tick_sleep
        if sleep is not None and not sleep.expired() and self._last_tick_ns is not None:
            # the timer's wake-up for this cycle is not needed: on to the next one
            loop_now_s = asyncio.get_running_loop().time()
            sleep.reschedule(loop_now_s + self._tick_delay_s(self._last_tick_ns))
        return True

    def _tick(self, now: int) -> None:
        last = self._last_tick_ns
        self._last_tick_ns = now
        if last is not None and now - last > _LOOP_STALL_NS:
            # The event loop was blocked: datagrams from the autopilot may still be queued
            # behind this tick, so do not call the link lost on this tick.
            self._count("loop_stalls")
        else:
            self._check_alive(now)
        if now >= self._next_heartbeat_ns:
            self._next_heartbeat_ns = now + _HEARTBEAT_PERIOD_NS
            self._send_heartbeat(now)
        known = self._identity.system is not None
        if known and now >= self._next_timesync_ns:
            interval_ns = round(self._cfg.timesync_interval_s * 1e9)
            if not self._timesync.synced:
                interval_ns //= 4
            self._next_timesync_ns = now + interval_ns
            if self._can_send_main():
                tc1, ts1 = self._timesync.request(now)
                self._send(self._main, dialect.MAVLink_timesync_message(tc1=tc1, ts1=ts1), now)
        if known and self._alive:
            self._request_streams(now)
        while self._status_queue and self._can_send_main():
            _, text = self._status_queue.popleft()
            self._send_statustext(text, now)
        if now >= self._scheduler.next_due_ns() + self._output_grace_ns:
            self._run_outputs(now)

    def _can_send_main(self) -> bool:
        tr = self._main.transport
        return self._identity.system is not None and tr is not None and tr.connected

    def _send_heartbeat(self, now: int) -> None:
        if self._identity.system is None and not self._udpout:
            return  # we wait for the vehicle's sysid (documented in the module docstring)
        msg = dialect.MAVLink_heartbeat_message(
            type=dialect.MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot=dialect.MAV_AUTOPILOT_INVALID,
            base_mode=0,
            custom_mode=0,
            system_status=dialect.MAV_STATE_ACTIVE,
            mavlink_version=3,
        )
        routes = (
            (self._main, self._neighbour) if self._identity.system is not None else (self._main,)
        )
        for route in routes:
            if route is not None and route.transport is not None:
                self._send(route, msg, now)

    def _request_streams(self, now: int) -> None:
        for stream in self._streams:
            self._maybe_request(stream, now)
        aq = self._streams[0]
        if (
            self._attitude_fallback is None
            and aq.requests >= _ATTITUDE_FALLBACK_AFTER
            and not aq.streaming(now)
        ):
            self._attitude_fallback = _Stream(dialect.MAVLINK_MSG_ID_ATTITUDE, aq.rate_hz)
            _logger.info("no ATTITUDE_QUATERNION after %d requests: asking ATTITUDE", aq.requests)
        if self._attitude_fallback is not None and not aq.streaming(now):
            self._maybe_request(self._attitude_fallback, now)

    def _maybe_request(self, stream: _Stream, now: int) -> None:
        if stream.streaming(now) or now < stream.hold_until_ns:
            return
        if (
            stream.last_request_ns is not None
            and now - stream.last_request_ns < stream.retry_cap_ns
        ):
            return
        if not self._can_send_main() or self._identity.component is None:
            return
        interval_us = round(1e6 / stream.rate_hz)
        self._confirmation = (self._confirmation + 1) % 256
        msg = dialect.MAVLink_command_long_message(
            target_system=self._identity.system,
            target_component=self._identity.component,
            command=dialect.MAV_CMD_SET_MESSAGE_INTERVAL,
            confirmation=min(stream.requests, 255),
            param1=float(stream.msg_id),
            param2=float(interval_us),
            param3=0.0,
            param4=0.0,
            param5=0.0,
            param6=0.0,
            param7=0.0,
        )
        stream.requests += 1
        stream.last_request_ns = now
        if stream is not self._streams[0]:  # optional streams back off to 10 s
            stream.retry_cap_ns = min(stream.retry_cap_ns * 2, _STREAM_RETRY_MAX_NS)
        self._last_stream_requested = stream
        self._count("stream_requests")
        self._send(self._main, msg, now)

    def _run_outputs(self, now: int) -> None:
        ap_ns = self._timesync.to_autopilot_ns(now)
        stamp_ns = ap_ns if ap_ns is not None and ap_ns >= 0 else now
        main_up = self._can_send_main()
        neighbour_up = (
            self._neighbour is not None
            and self._neighbour.transport is not None
            and self._identity.system is not None  # never send under a sysid not the vehicle's
        )
        if not main_up and not neighbour_up:
            self._scheduler.poll(
                now, (), time_boot_ms=0, time_usec=0, autopilot_time=False, main_link_up=False
            )
            self._count("output_cycles_skipped")
            return
        tracks = self._tracks.tracks(now)
        planned = self._scheduler.poll(
            now,
            tracks,
            time_boot_ms=stamp_ns // 1_000_000,
            time_usec=stamp_ns // 1_000,
            autopilot_time=self._timesync.synced,
            main_link_up=main_up,
        )
        refuse_od = self._refuse_obstacle_distance()
        main = self._main
        neighbour = self._neighbour
        scheduler = self._scheduler
        for item in planned:
            route = main if item.route == "main" else neighbour
            tr = route.transport if route is not None else None
            if route is None or tr is None:
                self._count("dropped_route_down")
                continue
            message_type = item.message_type
            if refuse_od and message_type is dialect.MAVLink_obstacle_distance_message:
                self._count("obstacle_distance_refused")
                scheduler.refund(item.size_max)
                continue
            codec = route.codec
            # item.message.pack(codec)'s bytes, without building the message
            buf = pack_fields(message_type, item.fields, codec)
            codec.seq = (codec.seq + 1) % 256
            n = self._sent(route, tr, buf, message_type.msgname, now, charge=False)
            if route is main and n:
                scheduler.refund(max(item.size_max - n, 0))

    def _refuse_obstacle_distance(self) -> bool:
        """True while OBSTACLE_DISTANCE must not go out (ArduPilot with both scans enabled)."""
        cfg = self._cfg
        if (
            self._autopilot_type != dialect.MAV_AUTOPILOT_ARDUPILOTMEGA
            or not cfg.obstacle_distance.enabled
            or not cfg.obstacle_distance_3d.enabled
            or cfg.allow_obstacle_distance_with_ardupilot
        ):
            return False
        if not self._od_refused_logged:
            self._od_refused_logged = True
            _logger.error(
                "the autopilot is ArduPilot and both [mavlink.obstacle_distance] and "
                "[mavlink.obstacle_distance_3d] are enabled: OBSTACLE_DISTANCE is NOT sent "
                "(ArduPilot resets its whole proximity boundary, every layer and every PRX "
                "instance, on each one, erasing the 3-D scan). Disable "
                "[mavlink.obstacle_distance], or set [mavlink] "
                "allow_obstacle_distance_with_ardupilot = true to send it anyway "
                "(docs/mavlink.md)"
            )
            self.report_fault(
                "obstacle_distance", "UWB: OBSTACLE_DISTANCE off (ArduPilot, 3D scan on)"
            )
        return True

    # ------------------------------------------------------------------ sending

    def _send(
        self, route: _Route, msg: dialect.MAVLink_message, now: int, *, charge: bool = True
    ) -> int:
        """Pack, write and report ``msg``; returns the bytes written (0 if dropped)."""
        tr = route.transport
        if tr is None:
            self._count("tx_dropped_no_transport")
            return 0
        codec = route.codec
        buf = pack(msg, codec)  # msg.pack(codec)'s bytes, without its per-message objects
        codec.seq = (codec.seq + 1) % 256
        return self._sent(route, tr, buf, msg.get_type(), now, charge=charge)

    def _sent(
        self, route: _Route, tr: Transport, buf: bytes, name: str, now: int, *, charge: bool
    ) -> int:
        """Write and report one packed message; returns the bytes written (0 if dropped)."""
        if not tr.write(buf):
            self._count("tx_dropped")
            return 0
        counters = self._counters  # _count twice, inline (every message sent)
        counters["tx_messages"] = counters.get("tx_messages", 0) + 1
        key = "tx." + name
        counters[key] = counters.get(key, 0) + 1
        if charge and route is self._main:
            self._scheduler.charge(len(buf), now)
        self._events.on_raw("tx", buf, name, now)
        return len(buf)

    def _send_statustext(self, text: str, now: int) -> None:
        self._status_chunk_id = self._status_chunk_id % 0xFFFF + 1
        for msg in statustext_messages(
            text, severity=dialect.MAV_SEVERITY_WARNING, chunk_id=self._status_chunk_id
        ):
            self._send(self._main, msg, now)

    # ------------------------------------------------------------------ receiving

    def _on_data(self, route: _Route, data: bytes) -> None:
        now = self._clock()
        msgs = parse(route.codec, data)
        if msgs is None:
            # robust_parsing returns BAD_DATA for most faults; this is the remainder.
            self._count("rx_parser_errors")
            _logger.debug("MAVLink %s: parser error: parser reset", route.name)
            return
        for msg in msgs:
            self._on_message(route, msg, now)

    def _on_message(self, route: _Route, msg: dialect.MAVLink_message, now: int) -> None:
        if isinstance(msg, dialect.MAVLink_bad_data):
            self._count_bad(msg)
            self._events.on_raw("rx", bytes(msg.data), "BAD_DATA", now)
            return
        raw = bytes(msg.get_msgbuf())
        name = msg.get_type()
        self._events.on_raw("rx", raw, name, now)
        if isinstance(msg, dialect.MAVLink_unknown):
            self._count("rx_unknown_id")
            return
        self._count("rx_messages")
        if route is not self._main:
            self._count("rx_on_neighbour_route")
            return
        src_sys = msg.get_srcSystem()
        src_comp = msg.get_srcComponent()
        if src_sys == self._main.codec.srcSystem and src_comp == self._cfg.component_id:
            self._count("rx_own_echo")
            return
        heartbeat = isinstance(msg, dialect.MAVLink_heartbeat_message)
        proves = heartbeat and self._proves_autopilot(msg)
        if proves:
            self._on_heartbeat(src_sys, src_comp, now)
        elif heartbeat and self._key is not None and msg.autopilot != dialect.MAV_AUTOPILOT_INVALID:
            self._count("rx_unsigned_autopilot_heartbeat")  # allowed unsigned, proves nothing
        if not self._identity.is_target(src_sys, src_comp):
            self._count("rx_foreign")
            return
        if not self._from_pinned_peer(proves, now):
            return
        if proves:
            self._autopilot_type = int(msg.autopilot)
        self._last_ap_rx_ns = now
        if not self._alive:
            self._check_alive(now)
        handler = self._handlers.get(name)
        if handler is not None:
            handler(self, msg, now)

    def _proves_autopilot(self, msg: dialect.MAVLink_message) -> bool:
        """A HEARTBEAT of an autopilot (not INVALID) that, with signing, was validly signed."""
        if msg.autopilot == dialect.MAV_AUTOPILOT_INVALID:
            return False
        return self._key is None or bool(msg.get_signed())

    def _from_pinned_peer(self, proves: bool, now: int) -> bool:
        """On ``udpin``: True if the message being handled came from the pinned autopilot
        address, pinning (first proof) or moving (old address silent, new proof) the pin."""
        tr = self._main.transport
        if not isinstance(tr, UdpTransport) or tr.endpoint.scheme != "udpin":
            return True
        addr = tr.last_addr
        pinned = tr.pinned
        if addr is None or addr == pinned:
            return True
        timeout_ns = round(self._cfg.heartbeat_timeout_s * 1e9)
        silent = self._last_ap_rx_ns is None or now - self._last_ap_rx_ns > timeout_ns
        if proves and (pinned is None or silent):
            tr.pin_peer(addr)
            if pinned is None:
                _logger.info("MAVLink: autopilot pinned at %s:%s", addr[0], addr[1])
            else:
                self._count("peer_moved")
                _logger.warning(
                    "MAVLink: autopilot moved from %s:%s (silent) to %s:%s",
                    pinned[0],
                    pinned[1],
                    addr[0],
                    addr[1],
                )
            return True
        self._count("rx_other_address")
        if pinned is None:
            return False  # not proven yet: nothing counts before its HEARTBEAT
        self._rate_log.warning(
            "other_address",
            now,
            "MAVLink: a message with the autopilot's ids (sysid %d) from %s:%s, not from the "
            "pinned %s:%s: dropped (a spoofer, or a second route to the autopilot)",
            self._identity.system,
            addr[0],
            addr[1],
            pinned[0],
            pinned[1],
        )
        self.report_fault("peer", "UWB: autopilot ids from another address, ignored")
        return False

    def _count_bad(self, msg: dialect.MAVLink_bad_data) -> None:
        kind = bad_data_kind(msg)
        self._count(kind)
        if kind in ("rx_bad_signature", "rx_rejected_unsigned"):
            data = bytes(msg.data)
            signed = kind == "rx_bad_signature"
            sysid = data[5] if len(data) > 6 else -1
            compid = data[6] if len(data) > 6 else -1
            self._rate_log.warning(
                kind,
                self._clock(),
                "MAVLink: rejected a%s message from sysid %d component %d (%s)",
                "" if signed else "n unsigned",
                sysid,
                compid,
                "bad signature or replayed timestamp" if signed else "signing is required",
            )
        _logger.debug("MAVLink: dropped bad data: %s", msg.reason)

    def _on_heartbeat(self, src_sys: int, src_comp: int, now: int) -> None:
        """An autopilot's HEARTBEAT (see ``_proves_autopilot``): learn the target from it."""
        known = self._identity.system is not None
        seen = self._identity.heartbeat(src_sys, src_comp)
        if seen is Heartbeat.GCS:
            if not self._warned_sysid_255:
                _logger.error("an autopilot HEARTBEAT from sysid 255 (a GCS id): ignored")
                self._warned_sysid_255 = True
            self._count("rx_autopilot_sysid_255")
            return
        if not known:
            _logger.info("autopilot learned: sysid %d component %d", src_sys, src_comp)
        if seen is Heartbeat.LEARNED:
            for route in (self._main, self._neighbour):
                if route is not None:
                    route.codec.srcSystem = src_sys
            self._next_heartbeat_ns = now  # announce ourselves right away

    def _check_alive(self, now: int) -> None:
        timeout_ns = round(self._cfg.heartbeat_timeout_s * 1e9)
        alive = self._last_ap_rx_ns is not None and now - self._last_ap_rx_ns <= timeout_ns
        if alive != self._alive:
            self._set_alive(alive)

    def _set_alive(self, alive: bool) -> None:
        self._alive = alive
        if alive:
            self._count("link_up")
            _logger.info("autopilot link alive (sysid %s)", self._identity.system)
        else:
            self._count("link_lost")
            _logger.warning(
                "autopilot link lost: nothing for %.1f s; waiting for it to return",
                self._cfg.heartbeat_timeout_s,
            )
            # The pin stays: a new address may take it once it proves itself (a reboot).
            for s in (*self._streams, self._attitude_fallback):
                if s is not None:
                    s.last_rx_ns = None
                    s.last_request_ns = None
                    s.retry_cap_ns = _STREAM_RETRY_NS
                    s.hold_until_ns = 0
        self._events.on_link_state(alive)

    # -- handlers (the target autopilot only) ---------------------------------------------

    def _stream_seen(self, msg_id: int, now: int) -> None:
        for s in (*self._streams, self._attitude_fallback):
            if s is not None and s.msg_id == msg_id:
                s.last_rx_ns = now

    def _on_sample_message(self, msg: dialect.MAVLink_message, now: int) -> None:
        """ATTITUDE_QUATERNION, ATTITUDE, LOCAL_POSITION_NED, ALTITUDE: the pure decoder's
        samples (``autopilot_inbound.InboundDecoder``, which replay uses too) to ``events``."""
        self._stream_seen(msg.get_msgId(), now)
        ev = self._events
        for s in self._inbound.feed(msg, now):
            if isinstance(s, AttitudeSample):
                ev.on_attitude(s)
            elif isinstance(s, OwnPositionSample):
                ev.on_local_position(s)
            else:
                ev.on_altitude(s)

    def _on_timesync(self, msg: dialect.MAVLink_timesync_message, now: int) -> None:
        tc1, ts1 = int(msg.tc1), int(msg.ts1)
        if tc1 != 0:  # a reply to our request: the decoder's estimator
            self._inbound.feed(msg, now)
            return
        last = self._last_timesync_reply_ns
        if last is not None and now - last < _TIMESYNC_REPLY_MIN_NS:
            self._count("timesync_replies_suppressed")
            return
        self._last_timesync_reply_ns = now
        self._send(self._main, dialect.MAVLink_timesync_message(tc1=now, ts1=ts1), now)

    def _on_command_ack(self, msg: dialect.MAVLink_command_ack_message, now: int) -> None:
        if int(msg.command) != dialect.MAV_CMD_SET_MESSAGE_INTERVAL:
            return
        if int(msg.result) == dialect.MAV_RESULT_ACCEPTED:
            self._count("stream_requests_accepted")
            return
        self._count("stream_requests_refused")
        stream = self._last_stream_requested
        if stream is not None and stream is not self._streams[0]:
            stream.hold_until_ns = now + _STREAM_DENIED_NS

    _handlers: Final[dict[str, Callable[[AutopilotLink, dialect.MAVLink_message, int], None]]] = {
        "ATTITUDE_QUATERNION": _on_sample_message,
        "ATTITUDE": _on_sample_message,
        "LOCAL_POSITION_NED": _on_sample_message,
        "ALTITUDE": _on_sample_message,
        "HEARTBEAT": _on_sample_message,  # the landed state's fallback (after _on_heartbeat)
        "EXTENDED_SYS_STATE": _on_sample_message,
        "TIMESYNC": _on_timesync,
        "COMMAND_ACK": _on_command_ack,
    }


async def _stopped_within(stop: asyncio.Event, delay_s: float) -> bool:
    """Wait up to ``delay_s`` for ``stop``; True if it was set."""
    if stop.is_set():
        return True
    with contextlib.suppress(TimeoutError):
        async with asyncio.timeout(delay_s):
            await stop.wait()
    return stop.is_set()
