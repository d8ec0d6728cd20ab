"""Recorder and replay benchmarks (issue 5 targets).

    .venv/bin/python benchmarks/bench_recorder.py [--quick] [--only per-packet]
    .venv/bin/python benchmarks/bench_recorder.py --only per-packet --repos OLD,NEW [--repeat 3]

``--repos`` runs the per-packet benchmark of this script on the code of each checkout (a
clone of another commit: its ``uwb_companion`` and ``tests``), alternating, ``--repeat``
times each, and prints the medians side by side (old against new in one run).

Prints:
0. (``--only per-packet``) CPU microseconds per recorded packet on real pipeline outputs,
   writer and caller, with and without one /mavlink/tx per packet, and per frame read back;
1. record throughput: messages/s the writer thread sustains (per UWB packet one CAN frame, one
   arrival set, one solution, a track per step; binary records + zstd), unthrottled, and a
   paced run at the 30,000 msg/s target checking nothing is dropped;
2. control-path stall: p50/p99/max of each ``record_step`` call, and the extra time a fixed
   control-loop workload takes (p99) while the recorder writes at the target rate vs idle;
3. replay: packets/s through the full pipeline (``replay``), and of the replay machinery alone
   (read + decode + regroup + write, no solver/tracker);
4. SIGKILL: a child records at the target rate and is killed with SIGKILL; the leftover
   ``.part`` is recovered and compared with what the child had handed to the recorder one
   second before the kill (target >= 95 %).

Figures vary with the machine and its load (2 shared cores here): quote medians of a few runs.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import dataclasses
import json
import math
import os
import select
import signal
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parent.parent


def _code_root() -> Path:
    """``--code-root DIR`` (a ``--repos`` child): import the package and the test fakes from
    DIR instead of this checkout (read before the imports below)."""
    if "--code-root" in sys.argv:
        return Path(sys.argv[sys.argv.index("--code-root") + 1]).resolve()
    return ROOT


sys.path.insert(0, str(_code_root()))

from tests.recording import fakes  # noqa: E402
from uwb_companion.config import RecordingConfig  # noqa: E402
from uwb_companion.io import schemas as sc  # noqa: E402
from uwb_companion.io.mcap_source import McapFile, read_can_frames, recover_part  # noqa: E402
from uwb_companion.io.recorder import Recorder, open_recording  # noqa: E402

TARGET_MSGS_S = 30_000
PACKETS_PER_STEP = 10  # 10 packets per pipeline step: 40 messages


def _cfg(d: Path, **kw: object) -> RecordingConfig:
    base: dict[str, object] = {"dir": str(d), "fsync": True, "queue_messages": 2_000_000}
    base.update(kw)
    return RecordingConfig(**base)  # type: ignore[arg-type]


def _steps(n: int) -> list[fakes.FakeStep]:
    rng = np.random.default_rng(0)
    return [fakes.step(k, k * 1_000_000, rng, packets=PACKETS_PER_STEP) for k in range(n)]


def _msgs(s: fakes.FakeStep) -> int:
    return len(s.frames) + len(s.arrival_sets) + len(s.solved_sets) + len(s.tracks)


def bench_throughput(duration_s: float) -> None:
    steps = _steps(500)
    per = _msgs(steps[0])
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(_cfg(Path(d)), {})
        rec.start()
        n = 0
        t0 = time.perf_counter()
        # The producer tops the queue up in bursts and sleeps: the writer thread gets the CPU
        # and the GIL, so this measures the writer, not the producer.
        while time.perf_counter() - t0 < duration_s:
            if rec.queue_depth() < 50_000:
                for _ in range(200):
                    rec.record_step(steps[n % len(steps)], n)
                    n += 1
            else:
                time.sleep(0.005)
        enq_s = time.perf_counter() - t0
        while rec.queue_depth() > 0:
            time.sleep(0.005)
        wall = time.perf_counter() - t0
        c = rec.counters()
        rec.close()
        print(
            f"record, unthrottled: {c['written'] / wall:,.0f} msgs/s written "
            f"({c['written']} msgs, {per} per step, {wall:.1f} s; producer {n * per / enq_s:,.0f}"
            f" msgs/s; dropped {c['dropped_queue_full']})"
        )


def _paced(
    rec: Recorder, steps: list[fakes.FakeStep], rate_msgs_s: float, duration_s: float, work_s: float
) -> tuple[list[float], list[float]]:
    """A control loop: every period, ``work_s`` of CPU work, then one record_step.

    Returns the record_step call durations and the workload durations (seconds)."""
    per = _msgs(steps[0])
    period = per / rate_msgs_s
    calls: list[float] = []
    works: list[float] = []
    t_next = time.perf_counter()
    t_end = t_next + duration_s
    k = 0
    while True:
        now = time.perf_counter()
        if now >= t_end:
            break
        if now < t_next:
            time.sleep(max(0.0, t_next - now - 0.0002))
            while time.perf_counter() < t_next:
                pass
        t_next += period
        w0 = time.perf_counter()
        x = 0
        while time.perf_counter() - w0 < work_s:
            x += 1
        works.append(time.perf_counter() - w0)
        c0 = time.perf_counter()
        rec.record_step(steps[k % len(steps)], k)
        calls.append(time.perf_counter() - c0)
        k += 1
    return calls, works


def _pct(v: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(v), q))


def bench_paced_and_stall(duration_s: float, rounds: int = 5) -> None:
    """Alternating windows (the machine's load varies): idle recorder, then recording at the
    target rate; per round the p99 of the workload overrun in each; the added stall is the
    median over rounds of (recording p99 + record_step p99 - idle p99)."""
    steps = _steps(500)
    work_s = 0.0002
    win = duration_s / rounds
    us = 1e6
    added_p99: list[float] = []
    written = dropped = qmax = 0
    all_calls: list[float] = []
    with tempfile.TemporaryDirectory() as d:
        off = Recorder(_cfg(Path(d), enabled=False), {})
        off.start()
        rec = Recorder(_cfg(Path(d)), {})
        rec.start()
        time.sleep(0.2)
        for r in range(rounds):
            _, base = _paced(off, steps, TARGET_MSGS_S, win, work_s)
            calls, works = _paced(rec, steps, TARGET_MSGS_S, win, work_s)
            while rec.queue_depth() > 0:
                time.sleep(0.01)
            b99 = _pct([w - work_s for w in base], 99)
            r99 = _pct([w - work_s for w in works], 99)
            c99 = _pct(calls, 99)
            added_p99.append(r99 + c99 - b99)
            all_calls.extend(calls)
            print(
                f"  round {r}: load {os.getloadavg()[0]:.1f}, idle p99 {b99 * us:.0f} us, "
                f"recording p99 {r99 * us:.0f} us, record_step p99 {c99 * us:.0f} us, "
                f"{len(calls) * _msgs(steps[0]) / win:,.0f} msgs/s offered"
            )
        c = rec.counters()
        written, dropped, qmax = c["written"], c["dropped_queue_full"], c["queue_max"]
        rec.close()
    print(
        f"record, paced at {TARGET_MSGS_S:,} msgs/s ({rounds} x {win:.1f} s): written "
        f"{written:,}, dropped {dropped}, max queue {qmax:,} msgs"
    )
    print(
        f"record_step call: p50 {_pct(all_calls, 50) * us:.1f} us, p99 "
        f"{_pct(all_calls, 99) * us:.1f} us, max {max(all_calls) * us:.0f} us"
    )
    print(
        f"added control-path stall p99 (median of rounds): "
        f"{statistics.median(added_p99) * 1e3:.3f} ms (best round "
        f"{min(added_p99) * 1e3:.3f} ms, worst {max(added_p99) * 1e3:.3f} ms)"
    )


def bench_replay(quick: bool) -> None:
    from tests.recording.simrun import record_sim_run, sim_config
    from uwb_companion.replay import replay, resolve_config

    with tempfile.TemporaryDirectory() as d:
        dur = 2.0 if quick else 5.0
        path, _ = record_sim_run(Path(d), sim_config(neighbours=20, rate_hz=50.0), duration_s=dur)
        cfg = resolve_config([path], None)
        s = replay([path], cfg, out=Path(d) / "out.mcap")
        print(
            f"replay, full pipeline: {s.arrival_sets / s.wall_s:,.0f} packets/s "
            f"({s.arrival_sets} packets, {s.steps} steps, {s.wall_s:.2f} s; solver+tracker bound)"
        )
        no_trk = dataclasses.replace(cfg, tracker=dataclasses.replace(cfg.tracker, enabled=False))
        s = replay([path], no_trk, out=Path(d) / "out2.mcap")
        print(
            f"replay, tracker disabled: {s.arrival_sets / s.wall_s:,.0f} packets/s "
            f"({s.arrival_sets} packets, {s.wall_s:.2f} s; solver bound)"
        )
        # The replay machinery alone: read /uwb/can, decode, regroup by step, write every
        # derived channel (the recorded StepOutputs stand in for the pipeline's).
        steps = _steps(400)
        src = Path(d) / "src.mcap"
        f = open_recording(src, {})
        for s2 in steps:
            f.write_step(s2, s2.frames[0].host_time_ns)
        f.finish(fsync=False)
        t0 = time.perf_counter()
        out = open_recording(Path(d) / "o2.mcap", {})
        group: list[object] = []
        now: int | None = None
        k = 0
        packets = 0
        for m in McapFile(src).messages([sc.TOPIC_CAN]):
            fr = sc.decode_can(m.data, m.log_time_ns)
            if now is not None and m.publish_time_ns != now:
                out.write_step(steps[k], now)
                packets += len(group)
                k += 1
                group = []
            group.append(fr)
            now = m.publish_time_ns
        if now is not None:
            out.write_step(steps[k], now)
            packets += len(group)
        out.finish(fsync=False)
        wall = time.perf_counter() - t0
        print(
            f"replay machinery (read+decode+regroup+write, no solver/tracker): "
            f"{packets / wall:,.0f} packets/s ({packets} packets, {wall:.2f} s)"
        )


# ---- SIGKILL ---------------------------------------------------------------------------------


def sigkill_child(directory: str, rate_msgs_s: float) -> None:
    """Record at ``rate_msgs_s`` until killed; print ``monotonic_ns enqueued`` every 50 ms."""
    steps = _steps(200)
    rec = Recorder(_cfg(Path(directory), fsync=False, flush_interval_s=0.5), {"child": "1"})
    rec.start()
    per = _msgs(steps[0])
    period = per / rate_msgs_s
    t_next = time.perf_counter()
    next_report = 0.0
    k = 0
    while True:
        now = time.perf_counter()
        if now < t_next:
            time.sleep(t_next - now)
        t_next += period
        rec.record_step(steps[k % len(steps)], k)
        k += 1
        if now >= next_report:
            c = rec.counters()
            sys.stdout.write(f"{time.monotonic_ns()} {c['enqueued']} {c['dropped_queue_full']}\n")
            sys.stdout.flush()
            next_report = now + 0.05


START_TIMEOUT_S = 120.0
"""``bench_sigkill``: how long the child may take to report for the first time"""


def bench_sigkill(run_s: float, rate_msgs_s: float = TARGET_MSGS_S) -> tuple[int, int, float]:
    """Returns (recovered, enqueued up to 1 s before the kill, ratio)."""
    with tempfile.TemporaryDirectory() as d:
        proc = subprocess.Popen(
            [sys.executable, __file__, "--sigkill-child", d, str(rate_msgs_s)],
            stdout=subprocess.PIPE,
            text=True,
        )
        assert proc.stdout is not None
        reports: list[tuple[int, int]] = []
        try:
            # run_s from the child's first report: its start (imports, the recorder's file)
            # took more than run_s on a loaded machine, and the kill then found no .part file
            t0 = math.inf
            deadline = time.monotonic() + START_TIMEOUT_S
            while time.monotonic() - t0 < run_s and time.monotonic() < deadline + run_s:
                ready, _, _ = select.select([proc.stdout], [], [], 1.0)
                if not ready:
                    continue  # the child is slow to start: keep waiting
                line = proc.stdout.readline()
                if not line:
                    break
                t, n, _ = line.split()
                reports.append((int(t), int(n)))
                t0 = min(t0, time.monotonic())
            kill_ns = time.monotonic_ns()
            os.kill(proc.pid, signal.SIGKILL)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
            rest = proc.stdout.read()  # lines written before the kill, not read yet
            proc.stdout.close()
        for line in rest.splitlines():
            parts = line.split()
            if len(parts) == 3:
                reports.append((int(parts[0]), int(parts[1])))
        before = [n for t, n in reports if t <= kill_ns - 1_000_000_000]
        due = before[-1] if before else 0
        [part] = list(Path(d).glob("*.mcap.part"))
        res = recover_part(part)
        got = res.messages
        # File order is hand-over order, so what was recovered is a prefix: every message up
        # to the last second is there when got >= due.
        ratio = min(got, due) / due if due else float("nan")
        return got, due, ratio


def _pipeline_steps(
    seconds: float, rate_hz: float = 100.0, neighbours: int = 20, step_ns: int = 2_000_000
) -> list[Any]:
    """Real ``StepOutputs`` (Pipeline fed by the simulator, ``step_ns`` steps), with their
    ``now_ns``."""
    from tests.recording.simrun import sim_config
    from uwb_companion.pipeline import Pipeline
    from uwb_companion.sim.board import SimBoard
    from uwb_companion.sim.swarm import Swarm

    cfg = sim_config(neighbours=neighbours, rate_hz=rate_hz)
    pipe = Pipeline(cfg)
    swarm = Swarm(cfg.sim, pipe.receivers_m, rng=np.random.default_rng(1))
    board = SimBoard(cfg.can.base_id, cfg.sim.fd, len(pipe.receivers_m), clock=swarm.clock)
    out: list[Any] = []
    t = 0
    while t < seconds * 1e9:
        t += step_ns
        frames = board.frames(swarm.advance(t), t)
        out.append((pipe.step(frames, t + 100_000), t + 100_000))
    return out


def _write_reference(f: Any, s: Any, now_ns: int) -> None:
    """The per-message path (the per-row reference encoders, one ``add`` per message): what
    the batched record encoders must match byte for byte, for comparison."""
    for fr in s.frames:
        f.add(sc.TOPIC_CAN, fr.host_time_ns, sc.encode_can(fr), now_ns)
    for a in s.arrival_sets:
        f.add(sc.TOPIC_ARRIVALS, a.host_time_ns, sc.encode_arrival(a), now_ns)
    if s.solutions is not None:
        for i, a in enumerate(s.solved_sets[: len(s.solutions)]):
            f.add(sc.TOPIC_SOLUTIONS, a.host_time_ns, sc.encode_solution(a, s.solutions, i), now_ns)
    for trk in s.tracks:
        f.add(sc.TOPIC_TRACKS, trk.host_time_ns, sc.encode_track(trk), now_ns)


def _per_packet(steps: list[Any], rounds: int, label: str) -> dict[str, float]:
    packets = sum(len(s.arrival_sets) for s, _ in steps)
    frames = sum(len(s.frames) for s, _ in steps)
    mav = bytes(range(40))

    def writer(d: Path, *, reference: bool, compression: str, mavlink: bool) -> float:
        f = open_recording(Path(d) / "pp.mcap", {}, _cfg(Path(d), compression=compression))
        t0 = time.thread_time()
        for s, now in steps:
            if reference:
                _write_reference(f, s, now)
            else:
                f.write_step(s, now)
            if mavlink:
                for _ in s.solved_sets:
                    f.write_mavlink("tx", mav, "OBSTACLE_DISTANCE_3D", now)
        f.flush(fsync=False)
        dt = time.thread_time() - t0
        f.finish(fsync=False)
        return dt / packets * 1e6

    def caller(d: Path, *, mavlink: bool) -> float:
        rec = Recorder(_cfg(Path(d), fsync=False), {}, switch_interval_s=None)
        rec.start()
        t0 = time.thread_time()
        for s, now in steps:
            rec.record_step(s, now)
            if mavlink:
                for _ in s.solved_sets:
                    rec.record_mavlink("tx", mav, "OBSTACLE_DISTANCE_3D", now)
        dt = time.thread_time() - t0
        rec.close()
        return dt / packets * 1e6

    def reader(d: Path) -> float:
        t0 = time.thread_time()
        n = sum(1 for _ in read_can_frames(Path(d) / "pp.mcap"))
        assert n == frames, (n, frames)
        return (time.thread_time() - t0) / frames * 1e6

    res: dict[str, list[float]] = collections.defaultdict(list)
    with tempfile.TemporaryDirectory() as d:
        for _ in range(rounds):
            p = Path(d)
            res["steps"].append(writer(p, reference=False, compression="zstd", mavlink=False))
            res["read"].append(reader(p))
            res["steps_caller"].append(caller(p, mavlink=False))
            res["mav"].append(writer(p, reference=False, compression="zstd", mavlink=True))
            res["mav_caller"].append(caller(p, mavlink=True))
            res["none"].append(writer(p, reference=False, compression="none", mavlink=False))
            res["reference"].append(writer(p, reference=True, compression="zstd", mavlink=False))
    m = {k: statistics.median(v) for k, v in res.items()}
    steps_total = m["steps"] + m["steps_caller"]
    mav_total = m["mav"] + m["mav_caller"]
    print(f"per packet, {label} ({packets:,} packets in {len(steps):,} steps, median of {rounds}):")
    print(
        f"  step channels (/uwb/can, arrivals, solutions, tracks): writer {m['steps']:.1f} us"
        f" CPU (zstd; {m['none']:.1f} uncompressed; per-message reference path"
        f" {m['reference']:.1f}), caller {m['steps_caller']:.2f} us; total {steps_total:.1f} us"
        f" = {steps_total * 5500 / 1e4:.1f} % of a core at 5,500 packets/s"
    )
    print(
        f"  plus one /mavlink/tx per packet: writer {m['mav']:.1f} us, caller"
        f" {m['mav_caller']:.2f} us; total {mav_total:.1f} us"
        f" = {mav_total * 5500 / 1e4:.1f} % of a core at 5,500 packets/s"
    )
    print(f"  reading /uwb/can back (read_can_frames): {m['read']:.2f} us CPU per frame")
    return m


def bench_per_packet(seconds: float = 1.0, rounds: int = 5) -> dict[str, dict[str, float]]:
    """CPU microseconds per recorded UWB packet: writer (encode, chunk, compress, on this
    thread's CPU clock) and caller (``record_step``, ``record_mavlink``), on real pipeline
    outputs of 20 neighbours: 2,000 packets/s in 2 ms steps (~4 packets a step), and the
    daemon's case at 5,500 packets/s, ~4 ms steps (~22 packets a step); 5,000 packets/s in
    25 ms steps (~125 packets a step, one track update per neighbour a step: the daemon's
    steps since it reads the slcan adapter in batches, ~40 steps/s in ``bench_daemon.py``);
    and the CPU per frame of reading ``/uwb/can`` back."""
    out = {}
    out["2 ms steps"] = _per_packet(_pipeline_steps(seconds), rounds, "2,000 packets/s, 2 ms steps")
    daemon = _pipeline_steps(seconds, rate_hz=275.0, step_ns=4_000_000)
    out["4 ms steps"] = _per_packet(daemon, rounds, "5,500 packets/s, 4 ms steps (the daemon's)")
    batched = _pipeline_steps(2 * seconds, rate_hz=250.0, step_ns=25_000_000)
    out["25 ms steps"] = _per_packet(
        batched, rounds, "5,000 packets/s, 25 ms steps (bench_daemon's ~40 steps/s)"
    )
    return out


def _fed_steps(seconds: float) -> list[tuple[Any, int, list[Any]]]:
    """Real 25 ms steps at 5,000 packets/s (20 neighbours), with the tracks of the scene due
    at each (10 Hz, as the daemon's ``record_scene``), else an empty list."""
    from tests.recording.simrun import sim_config
    from uwb_companion.pipeline import Pipeline
    from uwb_companion.sim.board import SimBoard
    from uwb_companion.sim.swarm import Swarm

    cfg = sim_config(neighbours=20, rate_hz=250.0)
    pipe = Pipeline(cfg)
    swarm = Swarm(cfg.sim, pipe.receivers_m, rng=np.random.default_rng(1))
    board = SimBoard(cfg.can.base_id, cfg.sim.fd, len(pipe.receivers_m), clock=swarm.clock)
    out: list[tuple[Any, int, list[Any]]] = []
    t = 0
    step_ns = 25_000_000
    while t < seconds * 1e9:
        t += step_ns
        now = t + 100_000
        s = pipe.step(board.frames(swarm.advance(t), t), now)
        out.append((s, now, pipe.tracks(now) if (t // step_ns) % 4 == 0 else []))
    return out


def bench_fed(seconds: float = 3.0, rounds: int = 3) -> dict[str, dict[str, float]]:
    """A ``Recorder`` fed like the daemon, on one core: every 25 ms a step of 5,000
    packets/s (``record_step``), one ``record_mavlink`` a packet, the scene at 10 Hz, the
    feeding thread busy 20 % of each period (a Python loop holding the GIL) and asleep the
    rest. Measured: the writer thread's CPU (``pthread_getcpuclockid``) and the feeding
    thread's ``record_*`` calls per packet, and how late each period's work starts (p50/p99,
    the GIL held by the writer)."""
    with contextlib.suppress(AttributeError, OSError):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[-1]})  # threads inherit it
    steps = _fed_steps(seconds)
    packets = sum(len(s.arrival_sets) for s, _, _ in steps)
    mav = bytes(range(40))
    period_s = 0.025
    busy_s = 0.2 * period_s
    res: dict[str, list[float]] = collections.defaultdict(list)
    for _ in range(rounds):
        with tempfile.TemporaryDirectory() as d:
            rec = Recorder(_cfg(Path(d), fsync=False), {})
            rec.start()
            time.sleep(0.5)  # the writer's warm-up (numba cache) before the clock starts
            [writer] = [t for t in threading.enumerate() if t.name == "mcap-writer"]
            assert writer.ident is not None
            wclock = time.pthread_getcpuclockid(writer.ident)
            w0 = time.clock_gettime(wclock)
            calls = 0.0
            late: list[float] = []
            t_next = time.perf_counter()
            for s, now, tracks in steps:
                t_next += period_s
                start = time.perf_counter()
                late.append(start - (t_next - period_s))
                while time.perf_counter() - start < busy_s:
                    pass
                c0 = time.thread_time()
                rec.record_step(s, now)
                for _ in s.solved_sets:
                    rec.record_mavlink("tx", mav, "OBSTACLE_DISTANCE_3D", now)
                if tracks:
                    rec.record_scene(tracks, np.eye(3), now)
                calls += time.thread_time() - c0
                time.sleep(max(0.0, t_next - time.perf_counter()))
            while rec.queue_depth() > 0:
                time.sleep(0.005)
            w = time.clock_gettime(wclock) - w0
            res["queue_max"].append(rec.counters()["queue_max"])
            rec.close()
            res["writer"].append(w / packets * 1e6)
            res["caller"].append(calls / packets * 1e6)
            res["late_p50"].append(_pct(late, 50) * 1e6)
            res["late_p99"].append(_pct(late, 99) * 1e6)
    m = {k: statistics.median(v) for k, v in res.items()}
    print(
        f"fed like the daemon (one core, {packets:,} packets in {len(steps)} steps of 25 ms,"
        f" median of {rounds}): writer {m['writer']:.1f} us a packet, caller {m['caller']:.2f};"
        f" a period's work starts late by p50 {m['late_p50']:.0f} us, p99 {m['late_p99']:.0f} us;"
        f" queue at most {m['queue_max']:,.0f} messages"
    )
    return {"fed": m}


_JSON_TAG = "per-packet-json "


def bench_repos(repos: list[str], repeat: int, only: str = "per-packet") -> None:
    """The per-packet (or fed) benchmark on each checkout's code, alternating (old against
    new in one run); the medians of ``repeat`` runs each (each run a median of its rounds)."""
    runs: dict[str, list[dict[str, dict[str, float]]]] = {r: [] for r in repos}
    for k in range(repeat):
        for repo in repos:
            proc = subprocess.run(
                [sys.executable, __file__, "--only", only, "--code-root", repo],
                capture_output=True,
                text=True,
                check=True,
            )
            [line] = [x for x in proc.stdout.splitlines() if x.startswith(_JSON_TAG)]
            runs[repo].append(json.loads(line.removeprefix(_JSON_TAG)))
            print(f"  run {k + 1}/{repeat}: {repo} done", flush=True)
    if only == "fed":
        print(f"fed like the daemon, us CPU a packet, median of {repeat} runs:")
        for repo in repos:
            fm = {
                k: statistics.median(r["fed"][k] for r in runs[repo]) for k in runs[repo][0]["fed"]
            }
            print(
                f"  {repo:28s} writer {fm['writer']:6.2f}  caller {fm['caller']:5.2f}  late p50"
                f" {fm['late_p50']:5.0f} us  p99 {fm['late_p99']:5.0f} us  queue max"
                f" {fm['queue_max']:7,.0f}"
            )
        return
    cols = [
        ("steps", "writer"),
        ("steps_caller", "caller"),
        ("mav", "writer+mav"),
        ("mav_caller", "caller+mav"),
        ("none", "writer,none"),
    ]
    print(f"per packet, us CPU, median of {repeat} runs (each a median of 5 rounds):")
    for label in runs[repos[0]][0]:
        print(f"  {label}:")
        med: dict[str, dict[str, float]] = {}
        for repo in repos:
            med[repo] = {
                key: statistics.median(r[label][key] for r in runs[repo]) for key, _ in cols
            }
            cells = "  ".join(f"{name} {med[repo][key]:6.2f}" for key, name in cols)
            total = med[repo]["mav"] + med[repo]["mav_caller"]
            print(f"    {repo:28s} {cells}  total+mav {total:6.2f}")
        if len(repos) == 2:
            a, b = (med[r] for r in repos)
            ratio = (b["mav"] + b["mav_caller"]) / (a["mav"] + a["mav_caller"])
            print(f"    new/old total+mav {ratio:.2f}, writer {b['steps'] / a['steps']:.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short runs")
    ap.add_argument(
        "--only",
        choices=["per-packet", "fed", "replay"],
        help="run one benchmark only (per-packet CPU cost, fed like the daemon, replay speed)",
    )
    ap.add_argument(
        "--repos",
        help="per-packet or fed: comma-separated checkouts (old,new) whose code to compare",
    )
    ap.add_argument("--repeat", type=int, default=3, help="--repos: runs per checkout")
    ap.add_argument("--code-root", help=argparse.SUPPRESS)
    ap.add_argument("--sigkill-child", nargs=2, metavar=("DIR", "RATE"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.sigkill_child:
        sigkill_child(args.sigkill_child[0], float(args.sigkill_child[1]))
        return
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")
    if args.only in ("per-packet", "fed") and args.repos:
        repos = [str(Path(r).resolve()) for r in args.repos.split(",")]
        bench_repos(repos, args.repeat, args.only)
        return
    if args.only == "fed":
        fed = bench_fed()
        if args.code_root:
            print(_JSON_TAG + json.dumps(fed))
        return
    if args.only == "per-packet":
        res = bench_per_packet()
        if args.code_root:
            print(_JSON_TAG + json.dumps(res))
        return
    if args.only == "replay":
        bench_replay(args.quick)
        return
    dur = 3.0 if args.quick else 10.0
    bench_throughput(dur)
    bench_paced_and_stall(dur)
    ratios = []
    for _ in range(1 if args.quick else 3):
        got, due, ratio = bench_sigkill(2.5 if args.quick else 4.0)
        ratios.append(ratio)
        print(
            f"SIGKILL at {TARGET_MSGS_S:,} msgs/s: {got:,} messages recovered; of the {due:,}"
            f" handed over up to 1 s before the kill: {ratio:.1%}"
        )
    if len(ratios) > 1:
        print(f"SIGKILL recovery median: {statistics.median(ratios):.1%}")
    bench_replay(args.quick)


if __name__ == "__main__":
    main()
