"""The track outputs the autopilot link would have sent, regenerated at the recording's time."""

from __future__ import annotations

from typing import Any

from uwb_companion.config import Config
from uwb_companion.outputs import dialect
from uwb_companion.outputs.messages import pack_fields
from uwb_companion.outputs.scheduler import OutputScheduler
from uwb_companion.pipeline import Pipeline

__all__ = ["OutputsReplay"]


class OutputsReplay:
    """What the autopilot link would have sent: the pure ``OutputScheduler`` driven at the
    recording's time, its messages framed as the link frames them (``messages.pack_fields``
    under the dialect codec: ``/mavlink/tx`` of OUT).

    Only the track outputs (OBSTACLE_DISTANCE_3D, OBSTACLE_DISTANCE, UWB_NEIGHBOUR) are
    regenerated, stamped with host time (no TIMESYNC), from the system id in the config (else
    the autopilot's seen on ``/mavlink/rx``, else 1); HEARTBEAT, commands and STATUSTEXT are not.
    """

    def __init__(self, cfg: Config) -> None:
        self._cfg = cfg.mavlink
        self._scheduler: OutputScheduler | None = None
        self._codec: Any = None  # the dialect's MAVLink, made with the first poll's sysid
        self.messages = 0

    def poll(self, pipe: Pipeline, now_ns: int, sysid: int | None) -> list[tuple[str, bytes]]:
        """``(name, packet)`` of the outputs due at ``now_ns``."""
        if self._scheduler is None:
            self._scheduler = OutputScheduler(self._cfg, start_ns=now_ns)
            sid = self._cfg.system_id or sysid or 1
            self._codec = dialect.MAVLink(None, sid, self._cfg.component_id)
        if self._scheduler.next_due_ns() > now_ns:
            return []
        planned = self._scheduler.poll(
            now_ns,
            pipe.tracks(now_ns),
            time_boot_ms=now_ns // 1_000_000,
            time_usec=now_ns // 1_000,
            autopilot_time=False,
        )
        out = []
        codec = self._codec
        for item in planned:
            # the live link's encoder (io/mavlink_link.py): the generated pack's bytes
            buf = pack_fields(item.message_type, item.fields, codec)
            codec.seq = (codec.seq + 1) % 256
            out.append((item.message_type.msgname, buf))
        self.messages += len(out)
        return out

    def counters(self) -> dict[str, int]:
        """The scheduler's counters."""
        return {} if self._scheduler is None else dict(self._scheduler.counters())
