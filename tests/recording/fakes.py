"""Records shaped like the pipeline's, built from the model alone (no pipeline needed)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from uwb_companion.model import ArrivalSet, RawCanFrame, Solutions, Track


@dataclass(frozen=True, slots=True, kw_only=True, eq=False)
class FakeStep:
    """Same attributes as ``pipeline.StepOutputs``."""

    frames: Sequence[RawCanFrame] = ()
    board_events: Sequence[Any] = ()
    arrival_sets: Sequence[ArrivalSet] = ()
    solved_sets: Sequence[ArrivalSet] = ()
    solutions: Solutions | None = None
    tracks: Sequence[Track] = field(default_factory=tuple)


def frame(i: int, t_ns: int) -> RawCanFrame:
    return RawCanFrame(
        arbitration_id=0x300 + (i % 3),
        data=bytes((i + k) & 0xFF for k in range(64 if i % 2 else 8)),
        host_time_ns=t_ns,
        is_fd=bool(i % 2),
        bitrate_switch=bool(i % 2),
    )


def arrival(i: int, t_ns: int) -> ArrivalSet:
    return ArrivalSet(
        emitter_id=0x100 + i % 5,
        seq=i & 0xFF,
        host_time_ns=t_ns,
        rx_mask=0x1F,
        ticks=(1000 + i, 1001 + i, 1002 + i, 1003 + i, 1004 + i, 0, 0, 0),
        rx_power_dbm=(-80.0, -81.0, float("nan"), -82.0, -83.0, 0.0, 0.0, 0.0),
        fp_power_dbm=None,
        board_seq=i,
    )


def solutions(n: int, rng: np.random.Generator) -> Solutions:
    pos = rng.normal(size=(n, 3)) * 3
    d = pos / np.linalg.norm(pos, axis=1, keepdims=True)
    cov = np.repeat(np.eye(3)[None] * 0.1, n, axis=0)
    return Solutions(
        position_m=pos,
        covariance_m2=cov,
        direction=d,
        range_m=np.linalg.norm(pos, axis=1),
        range_std_m=np.full(n, 0.5),
        angle_std_rad=np.full(n, 0.01),
        range_valid=np.ones(n, dtype=bool),
        ok=np.ones(n, dtype=bool),
        residual_s=np.full(n, np.nan),
        receivers_used=np.full(n, 5, dtype=np.int64),
    )


def track(emitter_id: int, t_ns: int) -> Track:
    pos = np.array([2.0, 1.0, -0.5])
    cov = np.diag([0.2, 0.05, 0.05])
    return Track(
        emitter_id=emitter_id,
        host_time_ns=t_ns,
        position_body_m=pos,
        covariance_body_m2=cov,
        position_ned_m=pos,
        covariance_ned_m2=cov,
        range_m=float(np.linalg.norm(pos)),
        range_std_m=0.4,
        angle_std_rad=0.02,
        range_valid=True,
        coasting=False,
        packets_fused=3,
        receivers_used=5,
        last_update_ns=t_ns,
    )


def step(k: int, t_ns: int, rng: np.random.Generator, packets: int = 4) -> FakeStep:
    """A step with ``packets`` frames, sets, solutions and one track."""
    frames = [frame(k * packets + j, t_ns + j) for j in range(packets)]
    sets = [arrival(k * packets + j, t_ns + j) for j in range(packets)]
    return FakeStep(
        frames=frames,
        arrival_sets=sets,
        solved_sets=sets,
        solutions=solutions(packets, rng),
        tracks=[track(0x100, t_ns)],
    )


def multi_chunk_recording(
    directory: Path,
    *,
    steps: int,
    seed: int,
    chunk_kib: int,
    pause_every: int,
    pause_s: float,
    metadata: dict[str, str],
) -> Path:
    """A closed recording of ``steps`` fake steps in many small chunks: the recorder writes
    small chunks (``chunk_kib``) and flushes often, and a pause every ``pause_every`` steps lets
    its writer cut a chunk there (the recovery tests damage one chunk of many)."""
    import time

    from uwb_companion.config import RecordingConfig
    from uwb_companion.io.recorder import Recorder

    cfg = RecordingConfig(
        dir=str(directory), fsync=False, flush_interval_s=0.02, chunk_kib=chunk_kib
    )
    rec = Recorder(cfg, metadata)
    rec.start()
    rng = np.random.default_rng(seed)
    for k in range(steps):
        rec.record_step(step(k, k * 1_000_000, rng), k * 1_000_000)
        if k % pause_every == pause_every - 1:
            time.sleep(pause_s)
    rec.close()
    if rec.path is None:
        raise RuntimeError("the recorder wrote no file")
    return rec.path
