"""Serial transport at its limits (on a pty): a full output buffer, a device lost mid-pass.

The counters' promise held here: every byte offered to ``write`` is in exactly one of
``tx_bytes`` (written to the device), ``tx_dropped_bytes`` (refused: ``write`` returned False)
and ``tx_discarded_bytes`` (accepted, then thrown away unwritten when the port failed or
closed).
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import tty
from collections.abc import AsyncIterator
from dataclasses import dataclass

import pytest

from uwb_companion.io.transports import SerialTransport, make_transport


@dataclass
class Pty:
    master: int
    tr: SerialTransport

    def read_all(self) -> bytes:
        data = b""
        with contextlib.suppress(BlockingIOError, OSError):
            while chunk := os.read(self.master, 65536):
                data += chunk
        return data

    async def read(self, n_bytes: int, *, within_s: float = 2.0) -> bytes:
        data = b""
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(within_s):
                while len(data) < n_bytes:
                    await asyncio.sleep(0.005)
                    data += self.read_all()
        return data


def _pty_transport(max_buffer_bytes: int) -> tuple[int, int, SerialTransport]:
    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)
    tr = make_transport(
        f"{os.ttyname(slave)}:921600", lambda _b: None, max_buffer_bytes=max_buffer_bytes
    )
    assert isinstance(tr, SerialTransport)
    return master, slave, tr


@pytest.fixture
async def pty_4k() -> AsyncIterator[Pty]:
    master, slave, tr = _pty_transport(4000)
    await tr.open()
    try:
        yield Pty(master=master, tr=tr)
    finally:
        tr.close()
        with contextlib.suppress(OSError):
            os.close(master)
        os.close(slave)


def _accounted(tr: SerialTransport) -> int:
    c = tr.counters
    return c["tx_bytes"] + c["tx_dropped_bytes"] + c["tx_discarded_bytes"]


async def test_a_pass_larger_than_the_buffer_fills_the_kernel_first(pty_4k: Pty) -> None:
    # 10 kB in one event-loop pass through a 4,000-byte output buffer: as when every write
    # went to the kernel at once, the kernel's buffer takes what it can before anything is
    # dropped (the buffer alone holds 4 of these frames).
    tr = pty_4k.tr
    frames = [bytes([i]) * 1000 for i in range(10)]
    ok = [tr.write(f) for f in frames]
    accepted = b"".join(f for f, k in zip(frames, ok, strict=True) if k)
    assert sum(ok) > 4
    assert tr.counters["tx_dropped"] == ok.count(False)
    assert await pty_4k.read(len(accepted)) == accepted  # whole and in order
    assert tr.counters["tx_bytes"] == len(accepted)
    assert _accounted(tr) == 10_000


async def test_a_device_lost_mid_pass_counts_the_queued_bytes_discarded(pty_4k: Pty) -> None:
    tr = pty_4k.tr
    os.close(pty_4k.master)  # the other end goes away: the next write(2) fails
    ok = [tr.write(b"x" * 100) for _ in range(10)]  # one pass: queued, accepted
    assert all(ok)
    async with asyncio.timeout(2):
        await tr.wait_lost()
    assert tr.counters["tx_bytes"] == 0  # none reached the device
    assert tr.counters["tx_discarded_bytes"] == 1000
    assert _accounted(tr) == 1000
    assert not tr.write(b"y")  # after the loss: refused, counted
    assert _accounted(tr) == 1001


async def test_closing_with_the_kernel_full_counts_what_never_left() -> None:
    # More than the kernel's buffer in one pass, then close: what the kernel took arrives,
    # the rest is discarded and counted, and tx_bytes is what the device got.
    master, slave, tr = _pty_transport(64 * 1024)
    await tr.open()
    try:
        frames = [bytes([i]) * 1000 for i in range(60)]
        ok = [tr.write(f) for f in frames]
        tr.close()
        data = Pty(master=master, tr=tr).read_all()
    finally:
        tr.close()
        os.close(master)
        os.close(slave)
    accepted = b"".join(f for f, k in zip(frames, ok, strict=True) if k)
    assert 0 < len(data) < len(accepted)  # the kernel's buffer is smaller than 60 kB
    assert data == accepted[: len(data)]
    assert tr.counters["tx_bytes"] == len(data)
    assert tr.counters["tx_discarded_bytes"] == len(accepted) - len(data)
    assert _accounted(tr) == 60_000
