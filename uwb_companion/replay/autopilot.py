"""Recorded ``/mavlink/rx`` and ``/mavlink/tx`` -> the autopilot samples the link pushed live.

The rules are the link's own, from the one pure module both use
(:mod:`uwb_companion.autopilot_inbound`): the same parser and its resets, the autopilot learned
from its HEARTBEAT (:class:`AutopilotIdentity`), only its messages used, our own echoes
dropped, the samples made and stamped by :class:`InboundDecoder` (TIMESYNC armed by our
recorded requests, answered by the recorded replies). The recorded receive time of each packet
is the link's ``now``, so the stamps, and with them the tracks, reproduce.

What replay cannot see: the link's signature checks and its pinned peer address. Packets the
link rejected were recorded as ``BAD_DATA`` and are skipped here (``rx_bad_data``); a HEARTBEAT
must carry a signature when the recorded config signs (a signed packet the link kept had a
valid one: replay has no key to check it again).
"""

from __future__ import annotations

from collections import Counter

from uwb_companion.autopilot_inbound import (
    AutopilotIdentity,
    Heartbeat,
    InboundDecoder,
    Sample,
    bad_data_kind,
    parse,
)
from uwb_companion.outputs import _dialect as dialect

__all__ = ["RecordedAutopilot"]

_BAD_DATA = "BAD_DATA"


class RecordedAutopilot:
    """The autopilot side of a recording, decoded as the link decoded it live.

    Counters (``counters()``) have the link's names (``rx_*``): in a replay's summary and OUT's
    ``/diagnostics`` they are ``mavlink.rx_*``, as in the daemon's.
    """

    def __init__(
        self, system_id: int = 0, component_id: int = 191, *, signed: bool = False
    ) -> None:
        self._rx = dialect.MAVLink(None, 0, 0)
        self._rx.robust_parsing = True
        self._tx = dialect.MAVLink(None, 0, 0)
        self._tx.robust_parsing = True
        self._own_component_id = component_id
        self._signed = signed
        self.identity = AutopilotIdentity(system_id)
        self.decoder = InboundDecoder(landed_state=True)
        self._counts: Counter[str] = Counter()

    @property
    def target(self) -> tuple[int, int] | None:
        """The autopilot's (system id, component id), once its HEARTBEAT was seen."""
        sys_id, comp_id = self.identity.system, self.identity.component
        if sys_id is None or comp_id is None:
            return None
        return sys_id, comp_id

    def counters(self) -> dict[str, int]:
        """Parser, identity and decoder counters (nonzero)."""
        out = dict(self._counts)
        out.update(self.decoder.counters())
        return out

    def received(self, name: str, data: bytes, t_ns: int) -> list[Sample]:
        """One recorded ``/mavlink/rx`` packet (``name`` as recorded), received at ``t_ns``:
        the samples in it (usually zero or one)."""
        if name == _BAD_DATA:  # rejected live (CRC, signature, ...): not parsed again
            self._counts["rx_bad_data"] += 1
            return []
        msgs = parse(self._rx, data)
        if msgs is None:
            self._counts["rx_parser_errors"] += 1
            return []
        out: list[Sample] = []
        for msg in msgs:
            out.extend(self._message(msg, t_ns))
        return out

    def sent(self, data: bytes) -> None:
        """One recorded ``/mavlink/tx`` TIMESYNC packet: our requests arm the estimator."""
        for msg in parse(self._tx, data) or ():
            if isinstance(msg, dialect.MAVLink_timesync_message) and int(msg.tc1) == 0:
                self.decoder.timesync.request(int(msg.ts1))

    def _message(self, msg: dialect.MAVLink_message, now: int) -> list[Sample]:
        if isinstance(msg, dialect.MAVLink_bad_data):
            self._counts[bad_data_kind(msg)] += 1
            return []
        if isinstance(msg, dialect.MAVLink_unknown):
            self._counts["rx_unknown_id"] += 1
            return []
        self._counts["rx_messages"] += 1
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        ident = self.identity
        if src_sys == ident.our_system_id and src_comp == self._own_component_id:
            self._counts["rx_own_echo"] += 1
            return []
        if (
            isinstance(msg, dialect.MAVLink_heartbeat_message)
            and msg.autopilot != dialect.MAV_AUTOPILOT_INVALID
            and (not self._signed or _carries_signature(msg))
            and ident.heartbeat(src_sys, src_comp) is Heartbeat.GCS
        ):
            self._counts["rx_autopilot_sysid_255"] += 1
        if not ident.is_target(src_sys, src_comp):
            self._counts["rx_foreign"] += 1
            return []
        return self.decoder.feed(msg, now)


def _carries_signature(msg: dialect.MAVLink_message) -> bool:
    """A MAVLink 2 packet with the signed flag (the replay codec has no key to verify it)."""
    buf = msg.get_msgbuf()
    return len(buf) > 2 and buf[0] == 0xFD and bool(buf[2] & 0x01)
