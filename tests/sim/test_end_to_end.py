"""Ground truth through the whole input chain: swarm -> board frames -> assembler -> solver
input (offsets removed) -> solver; the solved directions match the simulator's truth."""

from __future__ import annotations

import numpy as np
import pytest

from uwb_companion.board import Assembler, to_solver_input
from uwb_companion.config import SimConfig
from uwb_companion.geometry import thomson_layout_m
from uwb_companion.model import ArrivalSet
from uwb_companion.sim.board import SimBoard, iter_sim_frames
from uwb_companion.sim.swarm import SimPacket, Swarm
from uwb_companion.solver import solve
from uwb_companion.timebase import TICK_S

RX = thomson_layout_m(6, 0.25)
OFFSETS = np.array([0.0, 30.0, -20.0, 50.0, 10.0, -40.0])


def _angles_deg(own_motion: str, fd: bool, offsets_for_solver: np.ndarray) -> np.ndarray:
    cfg = SimConfig(
        neighbours=6,
        rate_hz=20,
        own_motion=own_motion,  # type: ignore[arg-type]
        noise="uniform",
        noise_ticks=2,
        fd=fd,
    )
    sw = Swarm(cfg, RX, rng=np.random.default_rng(1), offsets_ticks=OFFSETS)
    board = SimBoard(0x300, fd, 6, 0, np.random.default_rng(1), clock=sw.clock)
    asm = Assembler(base_id=0x300, head_timeout_ns=20_000_000)
    sets: list[ArrivalSet] = []
    packets: list[SimPacket] = []
    for step in iter_sim_frames(sw, board, 3.0):
        packets += [p for p in step.packets if not p.lost]
        for f in step.frames:
            sets += [e for e in asm.push(f) if isinstance(e, ArrivalSet)]
    assert len(sets) == len(packets) > 300
    sol = solve(to_solver_input(sets, offsets_for_solver), RX, sigma_s=2 * TICK_S)
    assert sol.ok.all()
    truth = np.array([p.position_body_m for p in packets])
    u = truth / np.linalg.norm(truth, axis=1, keepdims=True)
    ang: np.ndarray = np.degrees(np.arccos(np.clip(np.sum(sol.direction * u, axis=1), -1, 1)))
    return ang


@pytest.mark.parametrize(
    ("own_motion", "fd"), [("static", True), ("yaw-sweep", False), ("circle", True)]
)
def test_solved_directions_match_the_truth_in_body_frame(own_motion: str, fd: bool) -> None:
    ang = _angles_deg(own_motion, fd, OFFSETS)
    assert np.median(ang) < 3.0
    assert np.percentile(ang, 95) < 6.0


def test_unremoved_offsets_bias_the_directions() -> None:
    ang = _angles_deg("static", True, np.zeros(6))
    assert np.median(ang) > 5.0
