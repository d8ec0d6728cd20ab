"""Daemon throughput, latency, loss, CPU and memory at rising packet rates (issue 6 targets).

Each step runs three processes, as on the drone:
- ``uwb-companion simulate --slcan-pty``: the board and a swarm of 20 neighbours, each emitting
  at rate/20 Hz, as CAN FD frames on an slcan pty (a USB-CAN adapter);
- ``uwb-companion run``: the daemon, reading the pty with ``interface = "slcan"``, recording to
  MCAP, sending MAVLink to ...
- ... a UDP sink in this process that plays the autopilot's socket: it counts what arrives
  and streams HEARTBEAT, ATTITUDE_QUATERNION (50 Hz) and LOCAL_POSITION_NED (10 Hz) back.

Figures per rate, from the daemon's own 1 Hz /diagnostics (read back from its recording) and
psutil on its PID: packets/s solved, loss (board_seq gaps + reader overflow + what the adapter
could not deliver), CPU % of one core, peak RSS, pipeline steps/s (from the recording: the
distinct publish times of ``/uwb/can``), and three latencies (p99, median of the 1 s
windows):

- ``lat``: CAN frame read -> tracks updated (every packet);
- ``out``: CAN frame read -> MAVLink out, per output cycle: the age of the newest packet the
  OBSTACLE_DISTANCE_3D scan carries when it is written (scans are data-aligned: sent right
  after the step that fused fresh packets);
- ``age``: per neighbour in each scan, the age of its newest fused packet; it also holds that
  neighbour's own packet interval (20 neighbours at 500 packets/s send every 40 ms each).

Targets: 5,500 packets/s from 20 neighbours on one core, p99 <= 10 ms frame in -> MAVLink out,
no drops. Run: ``.venv/bin/python benchmarks/bench_daemon.py [--rates 500,2000,5500]
[--seconds 8] [--one-core] [--profile DIR [--gil]] [--threads] [--repos OLD,NEW --repeat 3]``;
``--one-core`` pins the daemon (all its threads) to core 0 and the simulator to the other
cores. ``--repos`` runs the daemon of each source tree back to back at each rate (old code
beside new in one run, medians of ``--repeat``; the simulator is always this tree's: give
``--protocol 1`` for a tree whose daemon predates protocol 2; with two or more trees the CPU of
each run is also paired with the first tree's run of the same round, back to back, so under
about the same load: the paired differences' median and range are printed). ``--threads``
splits the CPU by daemon thread. The daemon's sources are compiled to bytecode first
(checked-hash ``.pyc``, as a pip install writes them): without it, under
``PYTHONDONTWRITEBYTECODE=1`` every start compiles them and the RSS is ~45-65 MB higher
(``--no-bytecode`` measures that).

CPU % is the daemon's CPU time (user + system, all threads) over the wall time of the window:
robust to other load on the machine, as long as core 0 is not saturated.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile, read_topic

REPO = Path(__file__).resolve().parent.parent


def _udp_sink(*, autopilot: bool = True) -> tuple[socket.socket, list[int]]:
    """The autopilot's end of the daemon's ``udpout`` link: counts what arrives and, with
    ``autopilot``, answers as a flying vehicle would: HEARTBEAT at 1 Hz, ATTITUDE_QUATERNION at
    50 Hz (a slow yaw) and LOCAL_POSITION_NED at 10 Hz, so the tracker works on a real own
    state and the recording carries /mavlink/rx like a flight's."""
    from uwb_companion.outputs import dialect

    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.2)
    counts = [0, 0]
    peer: list[tuple[str, int]] = []

    def pump() -> None:
        while True:
            try:
                data, addr = s.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            counts[0] += 1
            counts[1] += len(data)
            if not peer:
                peer.append(addr)

    def fly() -> None:
        codec = dialect.MAVLink(None, 1, 1)
        t0 = time.monotonic()
        k = 0
        while True:
            time.sleep(0.02)
            if not peer:
                continue
            t = time.monotonic() - t0
            ms = int(t * 1000)
            yaw = 0.2 * t
            msgs: list[dialect.MAVLink_message] = [
                dialect.MAVLink_attitude_quaternion_message(
                    ms, math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2), 0.0, 0.0, 0.2
                )
            ]
            if k % 5 == 0:
                msgs.append(
                    dialect.MAVLink_local_position_ned_message(ms, 0.0, 0.0, -10.0, 0.0, 0.0, 0.0)
                )
            if k % 50 == 0:
                msgs.append(
                    dialect.MAVLink_heartbeat_message(
                        dialect.MAV_TYPE_QUADROTOR, dialect.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4, 3
                    )
                )
            k += 1
            try:
                for m in msgs:
                    s.sendto(m.pack(codec), peer[0])
                    codec.seq = (codec.seq + 1) % 256
            except OSError:
                return

    threading.Thread(target=pump, daemon=True).start()
    if autopilot:
        threading.Thread(target=fly, daemon=True).start()
    return s, counts


def run_rate(
    rate: float,
    seconds: float,
    work: Path,
    profile: Path | None = None,
    one_core: bool = False,
    protocol: int | None = None,
    threads: bool = False,
    daemon_repo: Path = REPO,
    gil: bool = False,
) -> dict[str, float]:
    link = work / f"tty-{int(rate)}"
    logs = work / f"logs-{int(rate)}"
    sink, counts = _udp_sink()
    port = sink.getsockname()[1]
    cfg = work / f"cfg-{int(rate)}.toml"
    cfg.write_text(
        f"""
[can]
interface = "slcan"
channel = "{link}"
fd = true
[mavlink]
url = "udpout:127.0.0.1:{port}"
system_id = 1  # the sink answers as system 1 (HEARTBEAT, attitude, position)
[recording]
dir = "{logs}"
"""
    )
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sim = subprocess.Popen(
        [sys.executable, "-m", "uwb_companion", "simulate", "--slcan-pty", "--slcan-link",
         str(link), "--neighbours", "20", "--rate-hz", f"{rate / 20:g}", "--fd",
         "--duration-s", f"{seconds + 90:g}",
         *(() if protocol is None else ("--protocol", str(protocol)))],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    assert sim.stdout is not None
    sim.stdout.readline()  # "slcan pty: ..."
    daemon = subprocess.Popen(
        [sys.executable, "-m", "uwb_companion", "run", "--config", str(cfg)],
        cwd=daemon_repo, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    ps = psutil.Process(daemon.pid)
    if one_core:
        # the daemon on core 0 only (threads included), the simulator and this process on the
        # others: "sustained on one core" is then what the daemon does with one core
        ps.cpu_affinity([0])
        others = list(range(1, os.cpu_count() or 2))
        psutil.Process(sim.pid).cpu_affinity(others)
        psutil.Process().cpu_affinity(others)
    deadline = time.monotonic() + 60
    while not list(logs.glob("*.part")) and time.monotonic() < deadline:
        time.sleep(0.1)  # start-up (imports)
    time.sleep(2.0)  # first packets, tracks created
    spy = None
    if profile is not None:  # collapsed stacks of every thread, for _top_functions
        spy = subprocess.Popen(
            [str(Path(sys.executable).parent / "py-spy"), "record", "--pid", str(daemon.pid),
             "--duration", f"{seconds:g}", "--rate", "200", "--threads", "--nonblocking",
             "--format", "raw", "--output", str(profile), *(("--gil",) if gil else ())],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
    names = _thread_names(daemon.pid) if threads else {}
    th0 = {t.id: t for t in ps.threads()} if threads else {}
    ctx0 = ps.num_ctx_switches()
    cpu0 = ps.cpu_times()
    t0 = time.monotonic()
    rss: list[float] = []
    while time.monotonic() - t0 < seconds:
        time.sleep(0.5)
        rss.append(ps.memory_info().rss / 2**20)
    cpu1 = ps.cpu_times()
    ctx1 = ps.num_ctx_switches()
    th1 = {t.id: t for t in ps.threads()} if threads else {}
    wall = time.monotonic() - t0
    if spy is not None:
        spy.wait(timeout=30)
    cpu_pct = 100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / wall
    per_thread: dict[str, float] = {}
    for tid, t in th1.items():
        b = th0.get(tid)
        user = t.user_time - (b.user_time if b else 0.0)
        system = t.system_time - (b.system_time if b else 0.0)
        name = names.get(tid, "other threads")
        for key, v in ((f"{name} user", user), (f"{name} sys", system)):
            per_thread[key] = per_thread.get(key, 0.0) + 100.0 * v / wall
    daemon.send_signal(signal.SIGTERM)
    _, daemon_err = daemon.communicate(timeout=15)
    sim.send_signal(signal.SIGTERM)
    _out, sim_err = sim.communicate(timeout=15)
    sink.close()
    files = sorted(logs.glob("*.mcap"))
    if not files:
        raise SystemExit(f"no recording in {logs}; daemon stderr:\n{daemon_err[-3000:]}")
    diags = [{**m["stats"], "_log_ns": t} for t, m in read_topic(files[-1], "/diagnostics")]
    # steady state: the diagnostics inside the measured window
    window = diags[3:-1] if len(diags) > 5 else diags
    solved_rate = (window[-1]["pipeline.solved"] - window[0]["pipeline.solved"]) / max(
        1, len(window) - 1
    )
    p99 = [d["latency.p99_ms"] for d in window if "latency.p99_ms" in d]
    age99 = [d["output_age.p99_ms"] for d in window if "output_age.p99_ms" in d]
    out99 = [d["output_latency.p99_ms"] for d in window if "output_latency.p99_ms" in d]
    last = diags[-1]
    span_s: float = max((window[-1]["_log_ns"] - window[0]["_log_ns"]) / 1e9, 1e-9)

    def rate_of(key: str) -> float:
        delta: float = window[-1].get(key, 0) - window[0].get(key, 0)
        return delta / span_s

    # pipeline steps/s in the window: /uwb/can's publish time is its step's
    lo_ns, hi_ns = window[0]["_log_ns"], window[-1]["_log_ns"]
    step_times = {
        m.publish_time_ns
        for m in McapFile(files[-1]).messages([sc.TOPIC_CAN])
        if lo_ns <= m.publish_time_ns < hi_ns
    }
    steps_per_s = len(step_times) / max((hi_ns - lo_ns) / 1e9, 1e-9)
    # what the simulated adapter could not deliver while the daemon's end was open
    adapter_drops = sum(
        int(n) for n in re.findall(r"pty\.frames_dropped_(?!closed)\w* (\d+)", sim_err)
    )
    return {
        "rate": rate,
        "solved_per_s": solved_rate,
        "lost_board_seq": float(last.get("board.frames_lost", 0)),
        "dropped_reader": float(last.get("can.dropped_overflow", 0)),
        "adapter_drops": float(adapter_drops),
        "latency_p99_ms": statistics.median(p99) if p99 else float("nan"),
        "output_age_p99_ms": statistics.median(age99) if age99 else float("nan"),
        "output_latency_p99_ms": statistics.median(out99) if out99 else float("nan"),
        "cpu_pct": cpu_pct,
        "steps_per_s": steps_per_s,
        "rss_mb": max(rss),
        "mavlink_datagrams": float(counts[0]),
        "can_reads_per_s": rate_of("can.batches"),
        "outputs_per_s": rate_of("mavlink.outputs_data_aligned"),
        "ctx_switches_per_s": (
            (ctx1.voluntary - ctx0.voluntary) + (ctx1.involuntary - ctx0.involuntary)
        )
        / wall,
        **{f"thread {k}": v for k, v in per_thread.items()},
    }


def _thread_names(pid: int) -> dict[int, str]:
    """Native thread id -> Python thread name, from one ``py-spy dump`` (empty without it)."""
    exe = Path(sys.executable).parent / "py-spy"
    try:
        out = subprocess.run(
            [str(exe), "dump", "--pid", str(pid), "--nonblocking"],
            capture_output=True, text=True, timeout=20, check=False,
        ).stdout  # fmt: skip
    except (OSError, subprocess.TimeoutExpired):
        return {}
    names: dict[int, str] = {}
    for m in re.finditer(r"^Thread (0x[0-9A-Fa-f]+|\d+) \([^)]*\): \"([^\"]*)\"", out, re.M):
        tid = int(m.group(1), 0)
        names[tid] = m.group(2)
    return names


def _top_functions(collapsed: Path, n: int = 30) -> str:
    """Inclusive and self share of samples per function, from py-spy's collapsed stacks."""
    incl: dict[str, int] = {}
    own: dict[str, int] = {}
    total = 0
    for line in collapsed.read_text().splitlines():
        stack, _, count_s = line.rpartition(" ")
        if not stack:
            continue
        count = int(count_s)
        total += count
        frames = stack.split(";")
        for f in set(frames[1:]):
            incl[f] = incl.get(f, 0) + count
        own[frames[-1]] = own.get(frames[-1], 0) + count
    lines = [f"{total} samples; inclusive % / self % (threads are the first frame)"]
    for f, c in sorted(incl.items(), key=lambda kv: -kv[1])[:n]:
        lines.append(f"{100 * c / total:6.1f} {100 * own.get(f, 0) / total:6.1f}  {f[:110]}")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rates", default="500,1000,2000,4000,5500")
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--quick", action="store_true", help="two rates, 4 s each")
    p.add_argument(
        "--one-core",
        action="store_true",
        help="pin the daemon to core 0 and everything else to the other cores",
    )
    p.add_argument(
        "--profile", type=Path, help="py-spy the daemon at each rate; collapsed stacks go here"
    )
    p.add_argument(
        "--protocol",
        type=int,
        choices=(1, 2),
        default=None,
        help="the simulated board's protocol (default: simulate's, 2: each packet's payload "
        "is one more frame, and an FD bus carries ~4,000 packets/s with them)",
    )
    p.add_argument(
        "--threads",
        action="store_true",
        help="CPU %% of one core per daemon thread (user and system time; names from py-spy "
        "dump) and context switches/s",
    )
    p.add_argument(
        "--gil",
        action="store_true",
        help="with --profile: sample only the thread holding the GIL (py-spy --gil); on one "
        "core a runnable thread waiting for the core otherwise counts as busy",
    )
    p.add_argument(
        "--repos",
        default="",
        help="comma-separated source trees whose daemon to run, back to back at each rate "
        "(old code beside new in one run; the simulator is always this tree's); default: "
        "this tree",
    )
    p.add_argument("--repeat", type=int, default=1, help="runs per rate and tree; medians")
    p.add_argument(
        "--no-bytecode",
        action="store_true",
        help="do not compile the daemon's sources to bytecode first (with "
        "PYTHONDONTWRITEBYTECODE=1 every start then compiles them: ~45 MB more RSS; a pip "
        "install writes the bytecode)",
    )
    args = p.parse_args()
    rates = [500.0, 5500.0] if args.quick else [float(r) for r in args.rates.split(",")]
    seconds = 4.0 if args.quick else args.seconds
    repos = [Path(r).resolve() for r in args.repos.split(",") if r] or [REPO]
    if not args.no_bytecode:
        for repo in repos:  # as pip does; checked-hash: a stale .pyc is never used
            subprocess.run(
                [sys.executable, "-m", "compileall", "-q", "--invalidation-mode",
                 "checked-hash", "uwb_companion"],
                cwd=repo, check=True, stdout=subprocess.DEVNULL,
            )  # fmt: skip
    print(
        f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}"
        + (", daemon pinned to core 0" if args.one_core else "")
    )
    labels = {repo: tree_label(repo) for repo in repos}
    width = max(len(v) for v in labels.values())
    header = (
        f"{'tree':<{width}} {'offered/s':>9} {'solved/s':>9} {'lost':>6} {'reader':>6} "
        f"{'adapter':>7} {'lat p99 ms':>10} {'out p99 ms':>10} {'age p99 ms':>10} "
        f"{'CPU %':>6} {'RSS MB':>7} {'steps/s':>7}"
    )
    print(header)
    results: dict[tuple[Path, float], list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rate in rates:
            for k in range(args.repeat):
                for repo in repos:
                    prof = None
                    if args.profile is not None:
                        args.profile.mkdir(parents=True, exist_ok=True)
                        prof = args.profile / f"daemon-{labels[repo]}-{int(rate)}-{k}.txt"
                    r = run_rate(
                        rate, seconds, Path(tmp), prof, args.one_core, args.protocol,
                        args.threads, repo, args.gil,
                    )  # fmt: skip
                    results.setdefault((repo, rate), []).append(r)
                    print(_row(labels[repo], width, r), flush=True)
                    if args.threads:
                        _print_threads(r)
                    if prof is not None and prof.exists():
                        print(_top_functions(prof), flush=True)
                    with contextlib.suppress(OSError):
                        (Path(tmp) / f"tty-{int(rate)}").unlink()
    if args.repeat > 1 or len(repos) > 1:
        print(f"medians of {args.repeat}:")
        print(header)
        for (repo, _rate), runs in results.items():
            keys = {key for r in runs for key in r}
            med = {key: statistics.median(r.get(key, 0.0) for r in runs) for key in keys}
            print(_row(labels[repo], width, med))
            if args.threads:
                _print_threads(med)
        if len(repos) > 1:
            _print_paired(rates, repos, labels, results)


def _print_paired(
    rates: list[float],
    repos: list[Path],
    labels: dict[Path, str],
    results: dict[tuple[Path, float], list[dict[str, float]]],
) -> None:
    """Each tree's CPU beside the first tree's run of the same round (back to back, so under
    about the same load from the machine's other jobs): the median and range of the paired
    differences, and each tree's lowest CPU (its quietest run)."""
    base = repos[0]
    for rate in rates:
        ref = [r["cpu_pct"] for r in results[(base, rate)]]
        print(f"CPU % at {rate:.0f}/s, lowest run: {labels[base]} {min(ref):.1f}", end="")
        for repo in repos[1:]:
            cpu = [r["cpu_pct"] for r in results[(repo, rate)]]
            diffs = [b - a for a, b in zip(ref, cpu, strict=True)]
            print(
                f"; {labels[repo]} {min(cpu):.1f}, paired difference median "
                f"{statistics.median(diffs):+.1f} (range {min(diffs):+.1f} to {max(diffs):+.1f})",
                end="",
            )
        print()


def tree_label(repo: Path) -> str:
    """``name@sha`` of a source tree, ``+`` when its package has uncommitted changes (the
    benchmarks that run old code beside new label their rows with it)."""
    sha = subprocess.run(
        ["git", "-C", str(repo), "rev-parse", "--short", "HEAD"],
        capture_output=True, text=True, check=False,
    ).stdout.strip()  # fmt: skip
    dirty = subprocess.run(
        ["git", "-C", str(repo), "status", "--porcelain", "--untracked-files=no", "--",
         "uwb_companion"],
        capture_output=True, text=True, check=False,
    ).stdout.strip()  # fmt: skip
    return f"{repo.name}@{sha or '?'}{'+' if dirty else ''}"


def _row(label: str, width: int, r: dict[str, float]) -> str:
    return (
        f"{label:<{width}} {r['rate']:9.0f} {r['solved_per_s']:9.0f} "
        f"{r['lost_board_seq']:6.0f} {r['dropped_reader']:6.0f} {r['adapter_drops']:7.0f} "
        f"{r['latency_p99_ms']:10.2f} {r['output_latency_p99_ms']:10.2f} "
        f"{r['output_age_p99_ms']:10.2f} {r['cpu_pct']:6.1f} {r['rss_mb']:7.0f} "
        f"{r.get('steps_per_s', float('nan')):7.0f}"
    )


def _print_threads(r: dict[str, float]) -> None:
    print(
        f"  context switches/s {r['ctx_switches_per_s']:.0f}, CAN reads/s "
        f"{r.get('can_reads_per_s', 0.0):.0f}, data-aligned output cycles/s "
        f"{r.get('outputs_per_s', 0.0):.0f}"
    )
    for k, v in sorted(r.items()):
        if k.startswith("thread "):
            print(f"  {k[7:]:<32} {v:5.1f} %")


if __name__ == "__main__":
    main()
