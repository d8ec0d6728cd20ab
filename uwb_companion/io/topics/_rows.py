"""Shared by the per-topic record builders: publish times and the payloads of records.

Stage: pure helper (no I/O).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from itertools import repeat
from typing import Any

import numpy as np

from uwb_companion.io.mcap_wire import MESSAGE_HEAD

__all__ = ["payloads", "publish_times"]


def payloads(rows: Sequence[Any], records: Sequence[bytes]) -> list[tuple[int, bytes]]:
    """``(row.host_time_ns, payload)`` of each record (its Message head cut off); rows beyond
    the records (sets without a solution row) are left out."""
    head = MESSAGE_HEAD.size
    return [(x.host_time_ns, r[head:]) for x, r in zip(rows, records, strict=False)]


def publish_times(publish_time_ns: int | Sequence[int]) -> Iterable[int]:
    """One publish time for every row (an endless repeat), or one per row."""
    if isinstance(publish_time_ns, int | np.integer):
        return repeat(int(publish_time_ns))
    return publish_time_ns
