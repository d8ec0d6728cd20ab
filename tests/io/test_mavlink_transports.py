"""Transports: URL parsing, TCP client/server and serial (pty) loopback."""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty

import pytest

from uwb_companion.errors import ConfigError, SourceError
from uwb_companion.io.transports import (
    SerialTransport,
    TcpClientTransport,
    TcpServerTransport,
    make_transport,
    parse_url,
)


def test_parse_url() -> None:
    assert parse_url("udpin:0.0.0.0:14550").port == 14550
    assert parse_url("udpin::14550").host == "0.0.0.0"
    assert parse_url("tcp:127.0.0.1:5760").scheme == "tcp"
    s = parse_url("/dev/ttyAMA0:921600")
    assert s.scheme == "serial"
    assert s.device == "/dev/ttyAMA0"
    assert s.baudrate == 921600
    assert parse_url("serial:/dev/ttyUSB0:57600").device == "/dev/ttyUSB0"
    for bad in ("udp:1.2.3.4:5", "udpout:host", "tcp:h:99999", "/dev/ttyS0", "/dev/x:abc"):
        with pytest.raises(ConfigError):
            parse_url(bad)


async def test_tcp_client_and_server_loopback() -> None:
    got_server: list[bytes] = []
    got_client: list[bytes] = []
    server = make_transport("tcpin:127.0.0.1:0", got_server.append)
    assert isinstance(server, TcpServerTransport)
    await server.open()
    client = make_transport(f"tcp:127.0.0.1:{server.local_port}", got_client.append)
    assert isinstance(client, TcpClientTransport)
    await client.open()
    async with asyncio.timeout(2):
        while not server.connected:  # noqa: ASYNC110 - polling a flag in a test
            await asyncio.sleep(0.01)
    assert client.write(b"ping")
    assert server.write(b"pong")
    async with asyncio.timeout(2):
        while not (got_server and got_client):  # noqa: ASYNC110
            await asyncio.sleep(0.01)
    assert b"".join(got_server) == b"ping"
    assert b"".join(got_client) == b"pong"
    server.close()
    async with asyncio.timeout(2):
        await client.wait_lost()  # the server went away: the client transport ends
    assert not client.write(b"x")
    assert client.counters["tx_dropped"] == 1
    client.close()


async def test_tcp_connect_refused_is_source_error() -> None:
    probe = make_transport("tcpin:127.0.0.1:0", lambda _b: None)
    await probe.open()
    port = probe.local_port  # type: ignore[attr-defined]
    probe.close()
    client = make_transport(f"tcp:127.0.0.1:{port}", lambda _b: None)
    with pytest.raises(SourceError, match="cannot open"):
        await client.open()


async def test_serial_on_a_pty() -> None:
    master, slave = os.openpty()
    tty.setraw(master)
    got: list[bytes] = []
    tr = make_transport(f"{os.ttyname(slave)}:921600", got.append)
    assert isinstance(tr, SerialTransport)
    await tr.open()
    try:
        os.write(master, b"\xfd\x01hello")
        async with asyncio.timeout(2):
            while not got:  # noqa: ASYNC110
                await asyncio.sleep(0.01)
        assert b"".join(got).endswith(b"hello")
        assert tr.write(b"world")
        async with asyncio.timeout(2):
            data = b""
            while len(data) < 5:
                await asyncio.sleep(0.01)
                data += os.read(master, 100)
        assert data == b"world"
    finally:
        tr.close()
        os.close(master)
        os.close(slave)


async def test_serial_writes_of_one_pass_arrive_whole_and_in_order() -> None:
    # The writes of one event-loop pass leave in one system call: the same bytes, in order,
    # also when the transport closes in that pass.
    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)
    frames = [bytes([0xFD, i]) + bytes(range(i % 40)) for i in range(60)]
    tr = make_transport(f"{os.ttyname(slave)}:921600", lambda _b: None)
    await tr.open()
    data = b""
    try:
        assert all(tr.write(f) for f in frames[:30])
        async with asyncio.timeout(2):
            while len(data) < len(b"".join(frames[:30])):
                await asyncio.sleep(0.01)
                with contextlib.suppress(BlockingIOError):
                    data += os.read(master, 4096)
        assert all(tr.write(f) for f in frames[30:])
        tr.close()  # in the same pass as the writes
        async with asyncio.timeout(2):
            while len(data) < len(b"".join(frames)):
                await asyncio.sleep(0.01)
                with contextlib.suppress(BlockingIOError):
                    data += os.read(master, 4096)
    finally:
        tr.close()
        os.close(master)
        os.close(slave)
    assert data == b"".join(frames)
    assert tr.counters["tx_bytes"] == len(data)
    assert tr.counters["tx_dropped"] == 0


async def test_serial_missing_device_is_source_error() -> None:
    tr = make_transport("/dev/does-not-exist-uwb:115200", lambda _b: None)
    with pytest.raises(SourceError, match="cannot open"):
        await tr.open()
