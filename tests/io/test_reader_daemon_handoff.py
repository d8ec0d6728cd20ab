"""The CAN reader -> daemon handoff under load: packets gather, an output cycle steps them.

The daemon steps the pipeline once per MAVLink output cycle (plus once ``pre_step_s`` before
it, and when the oldest waiting frame has waited ``busy_step_s``) instead of once per read, and
the output cycle (``Daemon.tracks``, which the link calls) first steps every frame read so far,
so the cycle carries them.
"""

from __future__ import annotations

import asyncio
import dataclasses
import time
from pathlib import Path

import can
from can.interfaces.virtual import VirtualBus

from tests.sitl.harness import free_udp_port
from uwb_companion.config import Config
from uwb_companion.daemon import Daemon, _Gathering
from uwb_companion.pipeline import StepOutputs


def _cfg(tmp_path: Path) -> Config:
    base = Config()
    return dataclasses.replace(
        base,
        can=dataclasses.replace(base.can, interface="virtual", channel=f"handoff-{tmp_path.name}"),
        mavlink=dataclasses.replace(base.mavlink, url=f"udpout:127.0.0.1:{free_udp_port()}"),
        recording=dataclasses.replace(base.recording, enabled=False),
        daemon=dataclasses.replace(base.daemon, stats_interval_s=0.1, shutdown_grace_s=1.0),
    )


async def test_frames_gather_under_load_and_the_output_cycle_steps_them(tmp_path: Path) -> None:
    cfg = _cfg(tmp_path)
    board = VirtualBus(channel=cfg.can.channel)
    steps: list[int] = []
    seen: dict[str, int] = {}

    def observer(out: StepOutputs, _now_ns: int) -> None:
        steps.append(len(out.frames))

    async def board_side(stop: asyncio.Event) -> None:
        # 50 frames the assembler counts and ignores (an id it does not handle): "load"
        for i in range(50):
            board.send(can.Message(arbitration_id=0x7F0, data=bytes([i]), is_extended_id=False))
        for _ in range(500):  # up to 5 s for the reader thread to read them all
            if daemon.counters().get("can.frames", 0) >= 50:
                break
            await asyncio.sleep(0.01)
        await asyncio.sleep(0.05)  # the pipeline task had every chance to step them
        seen["steps_before"] = len(steps)
        seen["frames_before"] = daemon.pipeline.counters().get("pipeline.frames", 0)
        daemon.tracks(time.monotonic_ns())  # what the link calls at each output cycle
        seen["frames_after"] = daemon.pipeline.counters().get("pipeline.frames", 0)
        daemon.request_stop("test")

    # a long busy_step_s and flush period, no pre-step: nothing but an output cycle steps
    # waiting frames
    daemon = Daemon(
        cfg,
        install_signals=False,
        extra_tasks=(board_side,),
        observer=observer,
        busy_step_s=60.0,
        pre_step_s=0.0,
        busy_sets=8,
        flush_period_s=60.0,
    )
    try:
        assert await asyncio.wait_for(daemon.run(), 15.0) == 0
    finally:
        board.shutdown()
    assert seen["steps_before"] == 0  # gathered: no step per read
    assert seen["frames_before"] == 0
    assert seen["frames_after"] == 50  # the output cycle stepped every frame read
    assert steps[0] == 50


def test_gathering_steps_once_just_before_each_output_and_bounds_the_wait() -> None:
    ms = 1_000_000
    g = _Gathering(busy_ns=50 * ms, pre_step_ns=10 * ms)
    due = 100 * ms
    # far from the output: gather (the oldest read at 60 ms)
    assert g.gathers(due, 60 * ms, 85 * ms)
    # within pre_step of it: step once (the cycle's own step is then small) ...
    assert not g.gathers(due, 60 * ms, 91 * ms)
    # ... and what comes next waits for the cycle, which steps it
    assert g.gathers(due, 92 * ms, 95 * ms)
    assert g.gathers(due, 92 * ms, 99 * ms)
    # the next output has its own pre-step
    assert g.gathers(150 * ms, 101 * ms, 139 * ms)
    assert not g.gathers(150 * ms, 101 * ms, 141 * ms)
    # no packet waits more than busy_step_s, whatever the output
    assert not g.gathers(400 * ms, 101 * ms, 151 * ms)
    # no output coming (the link is not running): gather up to busy_step_s
    assert g.gathers(None, 0, 49 * ms)
    assert not g.gathers(None, 0, 50 * ms)
    # pre_step 0: only the output cycle steps them (and busy_step_s)
    g0 = _Gathering(busy_ns=60_000 * ms, pre_step_ns=0)
    assert all(g0.gathers(due, 0, t * ms) for t in range(100))


def test_gathering_sleeps_until_its_next_deadline() -> None:
    ms = 1_000_000
    g = _Gathering(busy_ns=50 * ms, pre_step_ns=10 * ms)
    # the pre-step, unless the oldest reaches busy_step_s first
    assert g.next_ns(100 * ms, 60 * ms) == 90 * ms
    assert g.next_ns(100 * ms, 30 * ms) == 80 * ms
    assert not g.gathers(100 * ms, 60 * ms, 90 * ms)  # the pre-step
    # then the output itself (its cycle steps what came since)
    assert g.next_ns(100 * ms, 91 * ms) == 100 * ms
    # no output coming: busy_step_s
    assert g.next_ns(None, 7 * ms) == 57 * ms


async def test_an_output_cycle_while_packets_gather_loses_and_repeats_nothing(
    tmp_path: Path,
) -> None:
    # The pipeline task sleeps while packets gather; an output cycle (Daemon.tracks, which the
    # link calls) may step them meanwhile. What the reader reads after that cycle must be
    # stepped once, not lost with the list the cycle took (nor stepped twice).
    cfg = _cfg(tmp_path)
    board = VirtualBus(channel=cfg.can.channel)
    seen: dict[str, int] = {}

    async def read_all(n: int) -> None:
        for _ in range(500):  # up to 5 s for the reader thread to read them all
            if daemon.counters().get("can.frames", 0) >= n:
                return
            await asyncio.sleep(0.01)

    async def board_side(stop: asyncio.Event) -> None:
        for i in range(50):
            board.send(can.Message(arbitration_id=0x7F0, data=bytes([i]), is_extended_id=False))
        await read_all(50)
        await asyncio.sleep(0.02)  # the pipeline task is gathering (asleep) now
        daemon.tracks(time.monotonic_ns())  # an output cycle: it steps the 50
        for i in range(50):
            board.send(can.Message(arbitration_id=0x7F1, data=bytes([i]), is_extended_id=False))
        await read_all(100)
        await asyncio.sleep(0.3)  # several wake-ups of the pipeline task
        daemon.tracks(time.monotonic_ns())  # and one more cycle takes what still waits
        seen["frames"] = daemon.pipeline.counters().get("pipeline.frames", 0)
        daemon.request_stop("test")

    daemon = Daemon(
        cfg,
        install_signals=False,
        extra_tasks=(board_side,),
        busy_step_s=60.0,
        pre_step_s=0.0,
        busy_sets=8,
        flush_period_s=0.005,
    )
    try:
        assert await asyncio.wait_for(daemon.run(), 15.0) == 0
    finally:
        board.shutdown()
    assert seen["frames"] == 100
