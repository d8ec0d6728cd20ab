"""A simulated calibration manoeuvre recorded to MCAP through the real board and recorder."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from uwb_companion.config import Config, RecordingConfig
from uwb_companion.geometry import receivers_from_config
from uwb_companion.io.recorder import Recorder, build_metadata
from uwb_companion.sim.board import SimBoard
from uwb_companion.sim.swarm import Swarm


def sweep_config(**sim: object) -> Config:
    """Defaults plus a calibration manoeuvre: hovering neighbours, our yaw sweep."""
    cfg = Config()
    base: dict[str, object] = {
        "neighbours": 3,
        "motion": "hover",
        "distance_min_m": 2.0,
        "distance_max_m": 5.0,
        "noise": "dw1000-measured",
        "own_motion": "yaw-sweep",
    }
    base.update(sim)
    s = dataclasses.replace(cfg.sim, **base)  # type: ignore[arg-type]
    return dataclasses.replace(cfg, sim=s)


def record_sweep(
    directory: Path,
    cfg: Config,
    offsets_ticks: np.ndarray,
    *,
    duration_s: float = 30.0,
    seed: int = 1,
    truth: bool = True,
    step_ns: int = 50_000_000,
) -> Path:
    """Record ``/uwb/can`` (and ``/sim/truth``) of a simulated run; returns the .mcap path."""
    rcfg = dataclasses.replace(RecordingConfig(), dir=str(directory), fsync=False)
    receivers = receivers_from_config(cfg.receivers)
    swarm = Swarm(cfg.sim, receivers, offsets_ticks=offsets_ticks, rng=np.random.default_rng(seed))
    board = SimBoard(cfg.can.base_id, cfg.sim.fd, len(receivers), clock=swarm.clock)
    rec = Recorder(rcfg, build_metadata(cfg))
    rec.start()
    t = 0
    end = int(duration_s * 1e9)
    while t < end:
        t += step_ns
        packets = swarm.advance(t)
        rec.record_frames(board.frames(packets, t), t)
        if truth:
            rec.record_truth(packets)
    rec.close()
    path = rec.path
    if path is None or not path.is_file():
        raise RuntimeError("the recorder did not produce a file")
    return path
