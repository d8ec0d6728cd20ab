"""STATUSTEXT: rate limiting per fault kind, and chunking of long texts (pure).

A fault kind (``"board_lost"``, ``"clock_unlocked"``, ...) may raise at most one STATUSTEXT per
``min_interval_s``; the rest are suppressed and counted (the log has them all). A text longer
than 50 bytes is split into chunks sharing one non-zero ``id`` with ``chunk_seq`` 0, 1, ... (the
MAVLink 2 extension fields); at most ``MAX_CHUNKS`` chunks, the rest cut with "...".
"""

from __future__ import annotations

from typing import Final

from uwb_companion.outputs import _dialect as dialect

__all__ = ["MAX_CHUNKS", "TEXT_LEN", "StatustextLimiter", "statustext_messages"]

TEXT_LEN: Final = 50
MAX_CHUNKS: Final = 4


class StatustextLimiter:
    """At most one message per kind per ``min_interval_s``."""

    def __init__(self, min_interval_s: float) -> None:
        if min_interval_s < 0:
            raise ValueError(f"min_interval_s must be >= 0, got {min_interval_s}")
        self._interval_ns = round(min_interval_s * 1e9)
        self._last_ns: dict[str, int] = {}
        self._counters = {"statustext_allowed": 0, "statustext_suppressed": 0}

    def allow(self, kind: str, now_ns: int) -> bool:
        """True if a STATUSTEXT of ``kind`` may go out at ``now_ns`` (and records it)."""
        last = self._last_ns.get(kind)
        if last is not None and now_ns - last < self._interval_ns:
            self._counters["statustext_suppressed"] += 1
            return False
        self._last_ns[kind] = now_ns
        self._counters["statustext_allowed"] += 1
        return True

    def counters(self) -> dict[str, int]:
        """Allowed and suppressed counts."""
        return dict(self._counters)


def statustext_messages(
    text: str, *, severity: int, chunk_id: int
) -> list[dialect.MAVLink_statustext_message]:
    """STATUSTEXT message(s) for ``text`` (ASCII, non-ASCII replaced by '?').

    ``chunk_id`` (1..65535) is used only when the text needs more than one message.
    """
    raw = text.encode("ascii", errors="replace")
    limit = TEXT_LEN * MAX_CHUNKS
    if len(raw) > limit:
        raw = raw[: limit - 3] + b"..."
    if len(raw) <= TEXT_LEN:
        return [dialect.MAVLink_statustext_message(severity=severity, text=raw, id=0, chunk_seq=0)]
    cid = (chunk_id - 1) % 0xFFFF + 1
    chunks = [raw[i : i + TEXT_LEN] for i in range(0, len(raw), TEXT_LEN)]
    return [
        dialect.MAVLink_statustext_message(severity=severity, text=c, id=cid, chunk_seq=i)
        for i, c in enumerate(chunks)
    ]
