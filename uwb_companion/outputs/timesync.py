"""Offset between our monotonic clock and the autopilot's boot clock (pure).

``offset_ns`` is defined by ``autopilot_ns = host_ns + offset_ns``.

Two sources, best first:

1. TIMESYNC round trips. We send ``tc1 = 0, ts1 = host_ns``; the autopilot (ArduPilot, PX4,
   MAVSDK) answers ``tc1 = its clock (ns), ts1 = ours echoed``. With the reply received at
   ``host_rx``: ``rtt = host_rx - ts1`` and ``offset = tc1 - (ts1 + host_rx) / 2``. Of the last
   ``window`` round trips the one with the smallest RTT wins (least queueing). Replies whose
   ``ts1`` we did not send, or with RTT above ``max_rtt_ns``, are ignored (counted).
2. Until a round trip succeeds: passive stamps (``time_boot_ms`` of messages we receive, at
   their host receive time). ``autopilot - host_rx = offset - latency``, so the largest value
   over recent stamps is the offset minus the smallest latency seen (a lower bound).

A jump of more than ``jump_ns`` against the current estimate from a good round trip means the
autopilot rebooted (or its clock was reset): the estimator starts over (counted).
"""

from __future__ import annotations

from collections import deque
from typing import Final

__all__ = ["TimesyncEstimator"]

_OUTSTANDING_MAX: Final = 16


class TimesyncEstimator:
    """Round-trip (TIMESYNC) and passive estimation of the autopilot clock offset."""

    def __init__(
        self,
        *,
        window: int = 16,
        max_rtt_ns: int = 500_000_000,
        jump_ns: int = 1_000_000_000,
        passive_window: int = 64,
    ) -> None:
        if window < 1 or passive_window < 1:
            raise ValueError(
                f"window and passive_window must be >= 1, got {window}, {passive_window}"
            )
        self._window = window
        self._max_rtt_ns = max_rtt_ns
        self._jump_ns = jump_ns
        self._samples: deque[tuple[int, int]] = deque(maxlen=window)  # (rtt, offset)
        self._passive: deque[int] = deque(maxlen=passive_window)
        self._outstanding: deque[int] = deque(maxlen=_OUTSTANDING_MAX)
        self._counters: dict[str, int] = {
            "timesync_requests": 0,
            "timesync_replies": 0,
            "timesync_unmatched": 0,
            "timesync_slow": 0,
            "timesync_resets": 0,
        }

    # -- round trips ----------------------------------------------------------------------

    def request(self, now_ns: int) -> tuple[int, int]:
        """Fields ``(tc1, ts1)`` of our TIMESYNC request sent at ``now_ns``."""
        self._outstanding.append(now_ns)
        self._counters["timesync_requests"] += 1
        return (0, now_ns)

    def on_reply(self, tc1_ns: int, ts1_ns: int, now_ns: int) -> bool:
        """A TIMESYNC with ``tc1 != 0``; True when it answered one of our requests."""
        if ts1_ns not in self._outstanding:
            self._counters["timesync_unmatched"] += 1
            return False
        self._outstanding.remove(ts1_ns)
        rtt = now_ns - ts1_ns
        if rtt < 0 or rtt > self._max_rtt_ns:
            self._counters["timesync_slow"] += 1
            return False
        offset = tc1_ns - (ts1_ns + now_ns) // 2
        current = self.offset_ns
        if current is not None and self._samples and abs(offset - current) > self._jump_ns:
            self.reset()
            self._counters["timesync_resets"] += 1
        self._samples.append((rtt, offset))
        self._counters["timesync_replies"] += 1
        return True

    # -- passive --------------------------------------------------------------------------

    def on_stamp(self, autopilot_ns: int, host_rx_ns: int) -> None:
        """A message stamped ``autopilot_ns`` (time_boot_ms · 1e6) received at ``host_rx_ns``."""
        value = autopilot_ns - host_rx_ns
        if self._passive and abs(value - max(self._passive)) > self._jump_ns:
            self._passive.clear()
        self._passive.append(value)

    # -- results --------------------------------------------------------------------------

    def reset(self) -> None:
        """Forget everything (link lost, autopilot rebooted)."""
        self._samples.clear()
        self._passive.clear()
        self._outstanding.clear()

    @property
    def synced(self) -> bool:
        """True once a TIMESYNC round trip succeeded."""
        return bool(self._samples)

    @property
    def rtt_ns(self) -> int | None:
        """The smallest recent round-trip time, or ``None``."""
        return min(self._samples)[0] if self._samples else None

    @property
    def offset_ns(self) -> int | None:
        """``autopilot_ns - host_ns``: round trip when available, else passive, else ``None``."""
        if self._samples:
            return min(self._samples)[1]
        if self._passive:
            return max(self._passive)
        return None

    def to_autopilot_ns(self, host_ns: int) -> int | None:
        """Our time in the autopilot's clock, or ``None`` before any estimate."""
        off = self.offset_ns
        return None if off is None else host_ns + off

    def to_host_ns(self, autopilot_ns: int) -> int | None:
        """An autopilot time in our clock, or ``None`` before any estimate."""
        off = self.offset_ns
        return None if off is None else autopilot_ns - off

    def counters(self) -> dict[str, int]:
        """Requests, replies and rejected replies."""
        return dict(self._counters)
