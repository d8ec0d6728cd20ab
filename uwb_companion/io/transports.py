"""Byte transports for the MAVLink link: UDP, TCP and serial on asyncio (shell).

One connection URL per link:

- ``udpin:HOST:PORT``: bind and listen; replies go to the peer pinned with ``pin_peer`` (the
  link pins the address that proved to be the autopilot, so a GCS or a spoofer sending to the
  same port cannot divert our outputs). Before a pin, writes go to the last peer heard from,
  or, with ``require_pin`` (the autopilot link), are dropped and counted as ``tx_no_peer``;
- ``udpout:HOST:PORT``: send to HOST:PORT; replies arrive on the same socket;
- ``tcp:HOST:PORT``: connect as a client; a closed connection ends the transport;
- ``tcpin:HOST:PORT``: listen; one client at a time (a new client replaces the old one); the
  transport stays open while no client is connected;
- ``DEVICE:BAUD`` or ``serial:DEVICE:BAUD`` (``/dev/ttyAMA0:921600``): a serial port through
  pyserial, read with the event loop's reader on its file descriptor (POSIX).

Every transport is a :class:`Transport`: ``await open()`` (raises ``SourceError``), ``write``
never blocks (a bounded output buffer: beyond ``max_buffer_bytes`` a write is dropped and
counted), received bytes go to the ``on_data`` callback, ``await wait_lost()`` returns when the
transport failed (the link then reopens it with backoff), ``close()`` is idempotent.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Final, Literal

from uwb_companion.errors import ConfigError, SourceError

__all__ = [
    "Endpoint",
    "SerialTransport",
    "TcpClientTransport",
    "TcpServerTransport",
    "Transport",
    "UdpTransport",
    "make_transport",
    "parse_url",
]

_logger = logging.getLogger(__name__)

DEFAULT_MAX_BUFFER_BYTES: Final = 64 * 1024

Scheme = Literal["udpin", "udpout", "tcp", "tcpin", "serial"]


@dataclass(frozen=True, slots=True, kw_only=True)
class Endpoint:
    """A parsed connection URL."""

    scheme: Scheme
    host: str = ""
    port: int = 0
    device: str = ""
    baudrate: int = 0

    def __str__(self) -> str:
        if self.scheme == "serial":
            return f"{self.device}:{self.baudrate}"
        return f"{self.scheme}:{self.host}:{self.port}"


def parse_url(url: str) -> Endpoint:
    """Parse a connection URL (see the module docstring); ``ConfigError`` if malformed."""
    text = url.strip()
    expect = "udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT or DEVICE:BAUD"

    def bad(why: str) -> ConfigError:
        return ConfigError(f"[mavlink] url {url!r}: {why}; expected {expect}")

    scheme, sep, rest = text.partition(":")
    if sep and scheme in ("udpin", "udpout", "tcp", "tcpin"):
        host, sep2, port_text = rest.rpartition(":")
        if not sep2 or not port_text.isdigit():
            raise bad("missing or non-numeric port")
        port = int(port_text)
        if not 0 <= port <= 65535 or (port == 0 and scheme in ("udpout", "tcp")):
            raise bad(f"port {port} out of range")
        host = host.strip("[]") or ("0.0.0.0" if scheme in ("udpin", "tcpin") else "")
        if not host:
            raise bad("missing host")
        return Endpoint(scheme=scheme, host=host, port=port)  # type: ignore[arg-type]
    if scheme == "serial":
        text = rest
    device, sep3, baud_text = text.rpartition(":")
    if not sep3 or not device or ":" in device or not baud_text.isdigit() or int(baud_text) <= 0:
        raise bad("not a known scheme, nor DEVICE:BAUD")
    return Endpoint(scheme="serial", device=device, baudrate=int(baud_text))


class Transport:
    """Base of the transports: callbacks, counters, the bounded write path."""

    def __init__(
        self,
        endpoint: Endpoint,
        on_data: Callable[[bytes], None],
        *,
        max_buffer_bytes: int = DEFAULT_MAX_BUFFER_BYTES,
    ) -> None:
        self.endpoint = endpoint
        self._on_data = on_data
        self._max_buffer = max_buffer_bytes
        self._lost: asyncio.Event | None = None
        self._closed = False
        self.counters: dict[str, int] = {
            "rx_bytes": 0,
            "tx_bytes": 0,
            "tx_dropped": 0,
            "tx_dropped_bytes": 0,
            "tx_no_peer": 0,
            "io_errors": 0,
        }

    async def open(self) -> None:
        """Open (bind, connect); raises ``SourceError`` naming the endpoint on failure."""
        self._lost = asyncio.Event()
        self._closed = False
        try:
            await self._open()
        except OSError as exc:
            raise SourceError(f"MAVLink {self.endpoint}: cannot open: {exc}") from exc

    async def _open(self) -> None:
        raise NotImplementedError

    @property
    def connected(self) -> bool:
        """True when a write has somewhere to go."""
        return False

    def write(self, data: bytes) -> bool:
        """Queue ``data``; False (counted) if it was dropped."""
        if self._closed:
            self._drop(data)
            return False
        return self._write(data)

    def _write(self, data: bytes) -> bool:
        raise NotImplementedError

    def _write_stream(self, tr: asyncio.WriteTransport | None, data: bytes) -> bool:
        """The bounded write of the stream transports (TCP client and server): no peer or a
        full buffer drops and counts."""
        if tr is None or tr.is_closing():
            self.counters["tx_no_peer"] += 1
            self._drop(data)
            return False
        if tr.get_write_buffer_size() + len(data) > self._max_buffer:
            self._drop(data)
            return False
        tr.write(data)
        self.counters["tx_bytes"] += len(data)
        return True

    def _drop(self, data: bytes) -> None:
        self.counters["tx_dropped"] += 1
        self.counters["tx_dropped_bytes"] += len(data)

    def _received(self, data: bytes) -> None:
        self.counters["rx_bytes"] += len(data)
        self._on_data(data)

    def mark_lost(self, why: str) -> None:
        """The transport failed: wake ``wait_lost`` (called by protocols)."""
        if self._lost is not None and not self._lost.is_set():
            _logger.warning("MAVLink %s: connection lost: %s", self.endpoint, why)
            self._lost.set()

    async def wait_lost(self) -> None:
        """Return when the transport has failed (or was closed)."""
        if self._lost is None:
            return
        await self._lost.wait()

    def close(self) -> None:
        """Release the socket/port (idempotent)."""
        self._closed = True
        self._close()
        if self._lost is not None:
            self._lost.set()

    def _close(self) -> None:
        raise NotImplementedError


# ---------------------------------------------------------------------------------------------
# UDP


class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, owner: UdpTransport) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self._owner.handle_datagram(data, addr)

    def error_received(self, exc: Exception) -> None:
        # ICMP port unreachable on udpout while nobody listens: normal, counted.
        self._owner.counters["io_errors"] += 1
        _logger.debug("MAVLink %s: %s", self._owner.endpoint, exc)

    def connection_lost(self, exc: Exception | None) -> None:
        if exc is not None:
            self._owner.mark_lost(str(exc))


def _nothing_buffered() -> int:
    return 0


class UdpTransport(Transport):
    """``udpin`` (listen, answer the pinned or last peer) and ``udpout`` (a fixed address)."""

    def __init__(
        self,
        endpoint: Endpoint,
        on_data: Callable[[bytes], None],
        *,
        require_pin: bool = False,
        **kw: Any,
    ) -> None:
        super().__init__(endpoint, on_data, **kw)
        self._transport: asyncio.DatagramTransport | None = None
        self._peer: tuple[str | Any, int] | None = None
        self._pinned: tuple[str | Any, int] | None = None
        self._require_pin = require_pin
        self._last_addr: tuple[str | Any, int] | None = None
        self._buffered: Callable[[], int] = _nothing_buffered

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        ep = self.endpoint
        if ep.scheme == "udpin":
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProtocol(self), local_addr=(ep.host, ep.port)
            )
            self._peer = None
        else:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _UdpProtocol(self), remote_addr=(ep.host, ep.port)
            )
            self._peer = (ep.host, ep.port)
        self._transport = transport
        # asyncio.DatagramTransport does not declare it; the selector loop's has it
        self._buffered = getattr(transport, "get_write_buffer_size", _nothing_buffered)

    @property
    def local_port(self) -> int:
        """The bound port (useful with port 0)."""
        if self._transport is None:
            return 0
        return int(self._transport.get_extra_info("sockname")[1])

    @property
    def connected(self) -> bool:
        return self._transport is not None and self._peer is not None

    def handle_datagram(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        """A datagram arrived (called by the protocol)."""
        self._last_addr = addr
        if self.endpoint.scheme == "udpin" and self._pinned is None and not self._require_pin:
            self._peer = addr
        self._received(data)

    @property
    def last_addr(self) -> tuple[str | Any, int] | None:
        """The sender of the datagram being handled (the last one received)."""
        return self._last_addr

    @property
    def pinned(self) -> tuple[str | Any, int] | None:
        """The pinned peer (``udpin``), ``None`` before ``pin_peer``."""
        return self._pinned

    def pin_peer(self, addr: tuple[str | Any, int] | None = None) -> None:
        """Answer only ``addr`` (default: the sender of the datagram being handled), until
        ``unpin_peer`` or another ``pin_peer``."""
        addr = addr if addr is not None else self._last_addr
        if self.endpoint.scheme == "udpin" and addr is not None:
            self._peer = addr
            self._pinned = addr

    def unpin_peer(self) -> None:
        """Forget the pin: follow the last sender again (without ``require_pin``) or answer
        nobody until the next ``pin_peer``."""
        self._pinned = None
        if self._require_pin:
            self._peer = None

    def _write(self, data: bytes) -> bool:
        tr = self._transport
        if tr is None or self._peer is None:
            self.counters["tx_no_peer"] += 1
            self._drop(data)
            return False
        if self._buffered() + len(data) > self._max_buffer:
            self._drop(data)
            return False
        if self.endpoint.scheme == "udpin":
            tr.sendto(data, self._peer)
        else:
            tr.sendto(data)
        self.counters["tx_bytes"] += len(data)
        return True

    def _close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


# ---------------------------------------------------------------------------------------------
# TCP


class _StreamProtocol(asyncio.Protocol):
    def __init__(self, on_data: Callable[[bytes], None], on_lost: Callable[[str], None]) -> None:
        self._on_data = on_data
        self._on_lost = on_lost

    def data_received(self, data: bytes) -> None:
        self._on_data(data)

    def connection_lost(self, exc: Exception | None) -> None:
        self._on_lost(str(exc) if exc is not None else "closed by the peer")


class TcpClientTransport(Transport):
    """``tcp:HOST:PORT``: one client connection; its loss ends the transport."""

    def __init__(self, endpoint: Endpoint, on_data: Callable[[bytes], None], **kw: Any) -> None:
        super().__init__(endpoint, on_data, **kw)
        self._transport: asyncio.Transport | None = None

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_connection(
            lambda: _StreamProtocol(self._received, self._lost_cb),
            self.endpoint.host,
            self.endpoint.port,
        )
        self._transport = transport

    def _lost_cb(self, why: str) -> None:
        self._transport = None
        self.mark_lost(why)

    @property
    def connected(self) -> bool:
        return self._transport is not None and not self._transport.is_closing()

    def _write(self, data: bytes) -> bool:
        return self._write_stream(self._transport, data)

    def _close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class TcpServerTransport(Transport):
    """``tcpin:HOST:PORT``: listens; the latest client is the peer."""

    def __init__(self, endpoint: Endpoint, on_data: Callable[[bytes], None], **kw: Any) -> None:
        super().__init__(endpoint, on_data, **kw)
        self._server: asyncio.Server | None = None
        self._client: asyncio.Transport | None = None
        self.counters["clients_accepted"] = 0

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        self._server = await loop.create_server(
            self._protocol, self.endpoint.host, self.endpoint.port
        )

    def _protocol(self) -> asyncio.Protocol:
        owner = self

        class _Client(asyncio.Protocol):
            def connection_made(self, transport: asyncio.BaseTransport) -> None:
                if not isinstance(transport, asyncio.Transport):
                    raise TypeError(f"expected a stream transport, got {transport!r}")
                if owner._client is not None:
                    owner._client.close()
                owner._client = transport
                self._transport = transport
                owner.counters["clients_accepted"] += 1
                _logger.info("MAVLink %s: client connected", owner.endpoint)

            def data_received(self, data: bytes) -> None:
                if owner._client is self._transport:
                    owner._received(data)

            def connection_lost(self, exc: Exception | None) -> None:
                del exc  # a client going away is normal
                if owner._client is self._transport:
                    owner._client = None
                    _logger.info("MAVLink %s: client disconnected", owner.endpoint)

        return _Client()

    @property
    def local_port(self) -> int:
        """The bound port (useful with port 0)."""
        if self._server is None or not self._server.sockets:
            return 0
        return int(self._server.sockets[0].getsockname()[1])

    @property
    def connected(self) -> bool:
        return self._client is not None and not self._client.is_closing()

    def _write(self, data: bytes) -> bool:
        return self._write_stream(self._client, data)

    def _close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None
        if self._server is not None:
            self._server.close()
            self._server = None


# ---------------------------------------------------------------------------------------------
# Serial


class SerialTransport(Transport):
    """A serial port opened with pyserial, driven by the loop's reader/writer on its fd.

    The writes of one event-loop pass go out in one ``write(2)``; a write that would take the
    output buffer past ``max_buffer_bytes`` first hands the kernel what is queued (if its
    buffer is not known full), then is dropped only if there is still no room. Every byte
    offered is counted once: ``tx_bytes`` (accepted: written, or queued to be),
    ``tx_dropped_bytes`` (refused, ``write`` returned False) or ``tx_discarded_bytes``
    (accepted, then thrown away unwritten because the port failed or closed; taken back out
    of ``tx_bytes``).
    """

    def __init__(self, endpoint: Endpoint, on_data: Callable[[bytes], None], **kw: Any) -> None:
        super().__init__(endpoint, on_data, **kw)
        # accepted by write (in tx_bytes then), thrown away unwritten when the port failed or
        # closed: taken back out of tx_bytes, which is then the bytes written to the device
        self.counters["tx_discarded_bytes"] = 0
        self._serial: Any = None
        self._fd = -1
        self._out = bytearray()
        self._writer_on = False
        self._flush_queued = False
        self._loop: asyncio.AbstractEventLoop | None = None

    async def _open(self) -> None:
        import serial  # pyserial

        self._loop = asyncio.get_running_loop()
        try:
            ser = serial.Serial(
                self.endpoint.device,
                self.endpoint.baudrate,
                timeout=0,
                write_timeout=0,
                exclusive=True,
            )
        except (serial.SerialException, ValueError) as exc:
            raise OSError(str(exc)) from exc
        self._serial = ser
        self._fd = int(ser.fileno())
        os.set_blocking(self._fd, False)
        self._out.clear()
        self._loop.add_reader(self._fd, self._readable)

    @property
    def connected(self) -> bool:
        return self._serial is not None

    def _readable(self) -> None:
        try:
            data = os.read(self._fd, 4096)
        except BlockingIOError:
            return
        except OSError as exc:
            self.counters["io_errors"] += 1
            self._fail(f"read: {exc}")
            return
        if not data:  # a pty whose other end closed, a USB adapter unplugged
            self._fail("end of file")
            return
        self._received(data)

    def _write(self, data: bytes) -> bool:
        if self._serial is None:
            self.counters["tx_no_peer"] += 1
            self._drop(data)
            return False
        if len(self._out) + len(data) > self._max_buffer:
            if self._writer_on or self._fd < 0:  # the kernel's buffer is full already
                self._drop(data)
                return False
            # Full before this pass's write(2): give the kernel what is queued first, as
            # writing each message at once did, and drop only if that does not make room.
            self._flush()
            if self._serial is None or len(self._out) + len(data) > self._max_buffer:
                self._drop(data)
                return False
        self._out += data
        self.counters["tx_bytes"] += len(data)
        # One write(2) per event-loop pass, not per message: an output cycle's messages (~40
        # with 20 neighbours) leave together, the same bytes in the same order, for one
        # system call instead of 40 (3-7 us each on a pty).
        if not self._flush_queued and not self._writer_on and self._loop is not None:
            self._flush_queued = True
            self._loop.call_soon(self._flush_queued_bytes)
        return True

    def _flush_queued_bytes(self) -> None:
        self._flush_queued = False
        if self._fd >= 0 and not self._writer_on:
            self._flush()

    def _flush(self) -> None:
        while self._out:
            try:
                n = os.write(self._fd, self._out)
            except BlockingIOError:
                n = 0
            except OSError as exc:
                self.counters["io_errors"] += 1
                if exc.errno != errno.EAGAIN:
                    self._fail(f"write: {exc}")
                    return
                n = 0
            if n == 0:
                break
            del self._out[:n]
        want = bool(self._out)
        if want != self._writer_on and self._loop is not None and self._fd >= 0:
            if want:
                self._loop.add_writer(self._fd, self._flush)
            else:
                self._loop.remove_writer(self._fd)
            self._writer_on = want

    def _fail(self, why: str) -> None:
        self._release()
        self.mark_lost(why)

    def _release(self) -> None:
        if self._out:  # accepted, never written: the device failed or the port closes
            self.counters["tx_discarded_bytes"] += len(self._out)
            self.counters["tx_bytes"] -= len(self._out)
            self._out.clear()
        if self._loop is not None and self._fd >= 0:
            self._loop.remove_reader(self._fd)
            if self._writer_on:
                self._loop.remove_writer(self._fd)
        self._writer_on = False
        self._fd = -1
        if self._serial is not None:
            with contextlib.suppress(Exception):  # closing a vanished device may fail
                self._serial.close()
            self._serial = None

    def _close(self) -> None:
        if self._fd >= 0 and self._out and not self._writer_on:
            self._flush()  # what this pass queued still goes, as it did written at once
        self._release()


def make_transport(
    url: str,
    on_data: Callable[[bytes], None],
    *,
    max_buffer_bytes: int = DEFAULT_MAX_BUFFER_BYTES,
    require_pin: bool = False,
) -> Transport:
    """The transport for ``url`` (not yet opened); ``require_pin``: see ``udpin`` above."""
    ep = parse_url(url)
    cls: type[Transport]
    if ep.scheme in ("udpin", "udpout"):
        return UdpTransport(ep, on_data, max_buffer_bytes=max_buffer_bytes, require_pin=require_pin)
    if ep.scheme == "tcp":
        cls = TcpClientTransport
    elif ep.scheme == "tcpin":
        cls = TcpServerTransport
    else:
        cls = SerialTransport
    return cls(ep, on_data, max_buffer_bytes=max_buffer_bytes)
