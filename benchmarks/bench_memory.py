"""Where the daemon's memory goes, at load, old code beside new and under allocator settings.

As ``bench_daemon`` (whose simulator, config and autopilot sink it reuses): the simulated board
and 20 neighbours on an slcan FD pty in another process, the daemon reading it, recording to
MCAP, sending MAVLink to a UDP sink in this process. At the end of the window, with the daemon
running, it reads the daemon's ``/proc/<pid>/status`` and ``smaps``:

- ``RSS`` peak over the window (psutil, every 0.5 s) and at the end; ``anon`` (RssAnon: heap,
  Python objects, numba's JIT code: what only the daemon uses) and ``file`` (RssFile: mapped
  library pages, shared and reclaimable page cache) at the end; ``PSS``;
- ``llvm``: the resident pages of LLVM's library (``libllvmlite.so``), ``heap``: ``[heap]``
  plus anonymous mappings (glibc arenas, Python's obmalloc arenas, numba's JIT);
- CPU % of one core over the window, threads.

Variants: source trees (``--repos OLD,NEW``: each tree's daemon; the simulator is this
tree's) times environments (``--env "" --env MALLOC_ARENA_MAX=2``: each a comma-separated list
of NAME=VALUE, "" for none), run back to back ``--repeat`` times; medians. The daemon's
sources are compiled to bytecode first (as a pip install has them; see bench_daemon).

Run: ``nice .venv/bin/python benchmarks/bench_memory.py --rate 5000 --seconds 8 --one-core
--repos /tmp/old,. --env "" --env MALLOC_ARENA_MAX=2 --repeat 3``.
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))  # run as a script: benchmarks/ is a namespace package of the repo

from benchmarks import bench_daemon  # noqa: E402


def _status_kb(pid: int) -> dict[str, int]:
    out: dict[str, int] = {}
    with open(f"/proc/{pid}/status", encoding="ascii") as f:
        for line in f:
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM", "RssAnon", "RssFile", "Threads"):
                out[key] = int(value.split()[0])
    return out


def _smaps_kb(pid: int) -> dict[str, int]:
    """Rss (kB) of LLVM's library, of [heap] + anonymous mappings, and the PSS."""
    llvm = heap = pss = 0
    where = ""
    with open(f"/proc/{pid}/smaps", encoding="ascii", errors="replace") as f:
        for line in f:
            fields = line.split()
            if not fields:
                continue
            if "-" in fields[0] and not fields[0].endswith(":"):
                path = fields[5] if len(fields) >= 6 else ""
                where = (
                    "llvm" if "libllvmlite" in path else "heap" if path in ("", "[heap]") else ""
                )
            elif fields[0] == "Rss:":
                kb = int(fields[1])
                if where == "llvm":
                    llvm += kb
                elif where == "heap":
                    heap += kb
            elif fields[0] == "Pss:":
                pss += int(fields[1])
    return {"llvm": llvm, "heap": heap, "pss": pss}


def run_once(
    rate: float, seconds: float, work: Path, daemon_repo: Path, env_extra: dict[str, str],
    one_core: bool,
) -> dict[str, float]:  # fmt: skip
    tag = f"{int(rate)}-{time.monotonic_ns()}"
    link = work / f"tty-{tag}"
    logs = work / f"logs-{tag}"
    sink, _counts = bench_daemon._udp_sink()  # noqa: SLF001
    port = sink.getsockname()[1]
    cfg = work / f"cfg-{tag}.toml"
    cfg.write_text(
        f"""
[can]
interface = "slcan"
channel = "{link}"
fd = true
[mavlink]
url = "udpout:127.0.0.1:{port}"
system_id = 1
[recording]
dir = "{logs}"
"""
    )
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    sim = subprocess.Popen(
        [sys.executable, "-m", "uwb_companion", "simulate", "--slcan-pty", "--slcan-link",
         str(link), "--neighbours", "20", "--rate-hz", f"{rate / 20:g}", "--fd",
         "--duration-s", f"{seconds + 90:g}"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
    )  # fmt: skip
    assert sim.stdout is not None
    sim.stdout.readline()  # "slcan pty: ..."
    daemon = subprocess.Popen(
        [sys.executable, "-m", "uwb_companion", "run", "--config", str(cfg)],
        cwd=daemon_repo, env={**env, **env_extra}, stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    ps = psutil.Process(daemon.pid)
    if one_core:
        ps.cpu_affinity([0])
        others = list(range(1, os.cpu_count() or 2))
        psutil.Process(sim.pid).cpu_affinity(others)
        psutil.Process().cpu_affinity(others)
    try:
        deadline = time.monotonic() + 120
        while not list(logs.glob("*.part")) and time.monotonic() < deadline:
            if daemon.poll() is not None:
                raise SystemExit(f"daemon exited: {daemon.communicate()[1][-3000:]}")
            time.sleep(0.1)
        time.sleep(2.0)  # first packets, tracks created
        cpu0 = ps.cpu_times()
        t0 = time.monotonic()
        rss: list[float] = []
        while time.monotonic() - t0 < seconds:
            time.sleep(0.5)
            rss.append(ps.memory_info().rss / 2**20)
        cpu1 = ps.cpu_times()
        wall = time.monotonic() - t0
        status = _status_kb(daemon.pid)
        smaps = _smaps_kb(daemon.pid)
    finally:
        daemon.send_signal(signal.SIGTERM)
        daemon.communicate(timeout=20)
        sim.send_signal(signal.SIGTERM)
        sim.communicate(timeout=20)
        sink.close()
    return {
        "rss_peak": max(rss),
        "rss_end": status["VmRSS"] / 1024,
        "anon": status["RssAnon"] / 1024,
        "file": status["RssFile"] / 1024,
        "pss": smaps["pss"] / 1024,
        "llvm": smaps["llvm"] / 1024,
        "heap": smaps["heap"] / 1024,
        "hwm": status["VmHWM"] / 1024,
        "threads": float(status["Threads"]),
        "cpu": 100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / wall,
    }


_COLUMNS = (
    ("rss_peak", "RSS peak"), ("rss_end", "RSS end"), ("anon", "anon"), ("file", "file"),
    ("pss", "PSS"), ("llvm", "llvm"), ("heap", "heap+anon"), ("hwm", "HWM"),
    ("threads", "threads"), ("cpu", "CPU %"),
)  # fmt: skip


def _row(label: str, width: int, r: dict[str, float]) -> str:
    cells = " ".join(f"{r[k]:>{max(len(h), 7)}.1f}" for k, h in _COLUMNS)
    return f"{label:<{width}} {cells}"


def _parse_env(text: str) -> dict[str, str]:
    out: dict[str, str] = {}
    for item in filter(None, (s.strip() for s in text.split(","))):
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--env {text!r}: expected NAME=VALUE[,NAME=VALUE], got {item!r}")
        out[name] = value
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rate", type=float, default=5000.0, help="packets/s from 20 neighbours")
    p.add_argument("--seconds", type=float, default=8.0)
    p.add_argument("--one-core", action="store_true", help="the daemon on core 0 (as bench_daemon)")
    p.add_argument("--repos", default="", help="comma-separated source trees (default: this)")
    p.add_argument(
        "--env",
        action="append",
        default=None,
        help='daemon environment variant, "NAME=VALUE[,NAME=VALUE]" ("" for none); repeatable',
    )
    p.add_argument("--repeat", type=int, default=1)
    args = p.parse_args()
    repos = [Path(r).resolve() for r in args.repos.split(",") if r] or [REPO]
    envs = [_parse_env(e) for e in (args.env if args.env is not None else [""])]
    for repo in repos:
        subprocess.run(
            [sys.executable, "-m", "compileall", "-q", "--invalidation-mode", "checked-hash",
             "uwb_companion"],
            cwd=repo, check=True, stdout=subprocess.DEVNULL,
        )  # fmt: skip
    labels = {}
    for repo in repos:
        for i, env in enumerate(envs):
            envs_text = ",".join(f"{k}={v}" for k, v in env.items())
            labels[(repo, i)] = bench_daemon.tree_label(repo) + (f" {envs_text}" if env else "")
    width = max(len(v) for v in labels.values())
    print(
        f"machine: {os.cpu_count()} cores, load {os.getloadavg()[0]:.1f}; {args.rate:g} "
        f"packets/s, 20 neighbours, {args.seconds:g} s"
        + (", daemon on core 0" if args.one_core else "")
    )
    header = f"{'tree / env':<{width}} " + " ".join(f"{h:>{max(len(h), 7)}}" for _k, h in _COLUMNS)
    print("MB unless said; " + header)
    results: dict[tuple[Path, int], list[dict[str, float]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _k in range(args.repeat):
            for repo in repos:
                for i, env in enumerate(envs):
                    r = run_once(args.rate, args.seconds, Path(tmp), repo, env, args.one_core)
                    results.setdefault((repo, i), []).append(r)
                    print(_row(labels[(repo, i)], width, r), flush=True)
    if args.repeat > 1:
        print(f"medians of {args.repeat}:")
        for key, runs in results.items():
            med = {k: statistics.median(r[k] for r in runs) for k, _h in _COLUMNS}
            print(_row(labels[key], width, med))


if __name__ == "__main__":
    main()
