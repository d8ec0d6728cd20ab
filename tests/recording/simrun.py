"""A short simulated run recorded through the real Pipeline and Recorder (for replay tests)."""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np

from uwb_companion.config import Config, RecordingConfig
from uwb_companion.io.recorder import Recorder, build_metadata
from uwb_companion.model import AttitudeSample
from uwb_companion.outputs import dialect
from uwb_companion.pipeline import Pipeline
from uwb_companion.replay import RecordedAutopilot
from uwb_companion.sim.board import SimBoard
from uwb_companion.sim.swarm import Swarm


def sim_config(**sim: object) -> Config:
    cfg = Config()
    s = dataclasses.replace(cfg.sim, **sim)  # type: ignore[arg-type]
    return dataclasses.replace(cfg, sim=s)


def record_sim_run(
    directory: Path,
    cfg: Config,
    *,
    duration_s: float = 3.0,
    step_ns: int = 10_000_000,
    seed: int = 3,
    attitude: bool = True,
    max_file_mb: float = 256.0,
) -> tuple[Path, Pipeline]:
    """Simulate ``duration_s`` of swarm + board, step the pipeline, record everything.

    Returns the closed recording and the pipeline (its counters are the live reference).
    """
    rcfg = dataclasses.replace(
        RecordingConfig(),
        dir=str(directory),
        fsync=False,
        flush_interval_s=0.1,
        max_file_mb=max_file_mb,
        chunk_kib=16,
    )
    cfg = dataclasses.replace(cfg, recording=rcfg)
    pipe = Pipeline(cfg)
    swarm = Swarm(cfg.sim, pipe.receivers_m, rng=np.random.default_rng(seed))
    board = SimBoard(cfg.can.base_id, cfg.sim.fd, len(pipe.receivers_m), clock=swarm.clock)
    codec = dialect.MAVLink(None, 1, 1)
    decoder = RecordedAutopilot()
    rec = Recorder(rcfg, build_metadata(cfg))
    rec.start()
    hb = codec.heartbeat_encode(
        dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
    )
    hb_raw = bytes(hb.pack(codec))
    rec.record_mavlink("rx", hb_raw, "HEARTBEAT", 1)
    assert decoder.received("HEARTBEAT", hb_raw, 1) == []
    t = 0
    end = int(duration_s * 1e9)
    boot_ms = 0
    while t < end:
        t += step_ns
        if attitude and (t // step_ns) % 2 == 0:
            a = swarm.own_attitude(t)
            w, x, y, z = a.q_body_to_ned
            boot_ms = t // 1_000_000
            msg = codec.attitude_quaternion_encode(boot_ms, w, x, y, z, 0.0, 0.0, 0.0, [0.0] * 4)
            raw = bytes(msg.pack(codec))
            rec.record_mavlink("rx", raw, "ATTITUDE_QUATERNION", t)
            # What the link pushes: the float32 wire values, normalised, stamped on receipt.
            for sample in decoder.received("ATTITUDE_QUATERNION", raw, t):
                assert isinstance(sample, AttitudeSample)
                pipe.push_attitude(sample)
        packets = swarm.advance(t)
        frames = board.frames(packets, t)
        now = t + 500_000
        out = pipe.step(frames, now)
        rec.record_step(out, now)
        rec.record_truth(packets)
        if max_file_mb < 1 and (t // step_ns) % 20 == 0:
            time.sleep(0.11)  # let the writer reach its flush (rotation is checked there)
    rec.close()
    assert rec.state == "closed"
    path = rec.path
    assert path is not None
    return path, pipe
