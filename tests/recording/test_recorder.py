from __future__ import annotations

import errno
import io
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Literal

import numpy as np
import pytest
from mcap.reader import make_reader

from tests.recording import fakes
from uwb_companion.config import Config, RecordingConfig
from uwb_companion.io import schemas as sc
from uwb_companion.io.mcap_source import McapFile, read_can_frames, read_metadata, read_topic
from uwb_companion.io.recorder import Recorder, build_metadata


def _cfg(tmp_path: Path, **kw: object) -> RecordingConfig:
    base: dict[str, object] = {"dir": str(tmp_path), "flush_interval_s": 0.05, "fsync": False}
    base.update(kw)
    return RecordingConfig(**base)  # type: ignore[arg-type]


@dataclass(frozen=True, slots=True, kw_only=True)
class _Truth:
    emitter_id: int
    seq: int
    time_ns: int
    position_body_m: np.ndarray
    arrival: object = None


def _record_some(rec: Recorder, steps: int = 20) -> list[fakes.FakeStep]:
    rng = np.random.default_rng(1)
    out = []
    for k in range(steps):
        s = fakes.step(k, 1_000_000_000 + k * 10_000_000, rng)
        rec.record_step(s, 1_000_000_000 + k * 10_000_000 + 5)
        out.append(s)
    return out


def _wait_flushed(rec: Recorder, timeout_s: float = 10.0) -> None:
    """Until everything enqueued is written and a periodic flush came after it."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        c = rec.counters()
        if c["written"] == c["enqueued"]:
            break
        time.sleep(0.01)
    flushes = rec.counters()["flushes"]
    while time.monotonic() < deadline and rec.counters()["flushes"] < flushes + 2:
        time.sleep(0.01)


def test_clean_close_writes_an_indexed_mcap_with_every_topic(tmp_path: Path) -> None:
    md = build_metadata(Config(), seed="7")
    rec = Recorder(_cfg(tmp_path), md)
    rec.start()
    steps = _record_some(rec)
    rec.record_mavlink("rx", b"\xfd\x01\x02", "HEARTBEAT", 5)
    rec.record_mavlink("tx", b"\xfd\x03", "OBSTACLE_DISTANCE_3D", 6)
    rec.record_diagnostics({"pipeline.frames": 80, "nested": {"x": 1.5}}, 7)
    rec.record_truth([_Truth(emitter_id=1, seq=2, time_ns=8, position_body_m=np.ones(3))])
    rec.record_scene([fakes.track(0x101, 9)], np.eye(3) * 0.25, 9)
    rec.close()
    assert rec.state == "closed"
    assert not list(tmp_path.glob("*.part"))
    [path] = list(tmp_path.glob("*.mcap"))
    assert rec.path == path
    # The library's indexed reader accepts it (summary, index, statistics).
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        stats = summary.statistics
        assert stats is not None
        topics = {c.id: c.topic for c in summary.channels.values()}
        counts = {topics[k]: v for k, v in stats.channel_message_counts.items()}
        assert set(topics.values()) == set(sc.ALL_TOPICS)
    assert counts[sc.TOPIC_CAN] == 80
    assert counts[sc.TOPIC_ARRIVALS] == 80
    assert counts[sc.TOPIC_SOLUTIONS] == 80
    assert counts[sc.TOPIC_TRACKS] == 20
    for t in (sc.TOPIC_MAVLINK_RX, sc.TOPIC_MAVLINK_TX, sc.TOPIC_DIAGNOSTICS, sc.TOPIC_SCENE):
        assert counts[t] == 1
    frames = list(read_can_frames(path))
    assert frames == [f for s in steps for f in s.frames]
    meta = read_metadata(path)["run"]
    assert meta["software_version"]
    assert meta["dialect_version"]
    assert '"recording"' in meta["config"]
    assert meta["seed"] == "7"
    [(_, diag)] = list(read_topic(path, sc.TOPIC_DIAGNOSTICS))
    assert diag["stats"]["nested"]["x"] == 1.5
    assert diag["recording"]["recording"] == 1
    [(_, sol0), *_] = list(read_topic(path, sc.TOPIC_SOLUTIONS))
    assert sol0["residual_s"] is None  # NaN is written as null (strict JSON)
    assert rec.counters()["written"] == rec.counters()["enqueued"]


def test_part_file_is_readable_while_recording(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path), {})
    rec.start()
    try:
        _record_some(rec, 10)
        _wait_flushed(rec)
        part = rec.path
        assert part is not None
        assert part.name.endswith(".mcap.part")
        mf = McapFile(part)
        n = sum(1 for m in mf.messages() if m.topic == sc.TOPIC_CAN)
        assert n == 40
        assert mf.truncated
        assert not mf.complete
    finally:
        rec.close()


class _FullDisk(io.RawIOBase):
    """A file that accepts ``limit`` bytes, then fails with ENOSPC."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.n = 0

    def writable(self) -> bool:
        return True

    def write(self, b: object) -> int:
        data = bytes(b)  # type: ignore[call-overload]
        if self.n + len(data) > self.limit:
            raise OSError(errno.ENOSPC, "No space left on device")
        self.n += len(data)
        return len(data)


def test_disk_full_stops_recording_reports_once_and_never_raises(tmp_path: Path) -> None:
    files: list[_FullDisk] = []

    def opener(p: Path) -> IO[bytes]:
        p.touch()
        f = _FullDisk(20_000)
        files.append(f)
        return f  # type: ignore[return-value]

    rec = Recorder(_cfg(tmp_path), {}, open_file=opener)
    rec.start()
    deadline = time.monotonic() + 10
    k = 0
    while rec.state == "recording" and time.monotonic() < deadline:
        _record_some(rec, 5)
        k += 1
        time.sleep(0.01)
    assert rec.state == "stopped"
    assert rec.disk_full
    fault = rec.fault
    assert fault is not None
    assert "disk full" in fault
    assert rec.take_fault() == fault
    assert rec.take_fault() is None
    before = rec.counters()["dropped_stopped"]
    _record_some(rec, 3)  # keeps being harmless
    c = rec.counters()
    assert c["dropped_stopped"] == before + 3 * 13
    assert c["disk_full"] == 1
    assert c["recording"] == 0
    rec.close()


class _StuckFile(io.RawIOBase):
    """A disk that hangs until ``release`` is set."""

    def __init__(self, release: threading.Event) -> None:
        self.release = release

    def writable(self) -> bool:
        return True

    def write(self, b: object) -> int:
        self.release.wait(10)
        return len(bytes(b))  # type: ignore[call-overload]


def _stuck(p: Path, release: threading.Event) -> IO[bytes]:
    p.touch()
    return _StuckFile(release)  # type: ignore[return-value]


def test_slow_disk_drops_and_counts_without_blocking_the_caller(tmp_path: Path) -> None:
    release = threading.Event()
    rec = Recorder(
        _cfg(tmp_path, queue_messages=500, chunk_kib=4),
        {},
        open_file=lambda p: _stuck(p, release),
    )
    rec.start()
    rng = np.random.default_rng(0)
    worst = 0.0
    for k in range(400):
        s = fakes.step(k, k * 1000, rng)
        t0 = time.perf_counter()
        rec.record_step(s, k * 1000)
        worst = max(worst, time.perf_counter() - t0)
    c = rec.counters()
    assert c["dropped_queue_full"] > 0
    assert c["queue_depth"] <= 500
    assert worst < 0.5  # never waits for the stuck disk (it would be 10 s)
    release.set()
    rec.close(timeout_s=30)
    assert rec.state == "closed"


def test_rotation_by_size_and_duration_and_quota(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path, max_file_mb=0.02, chunk_kib=8), {})
    rec.start()
    for _ in range(10):
        _record_some(rec, 20)
        # each round written and flushed (the size check runs at a flush) before the next, so
        # a starved writer thread on a loaded machine cannot fold rounds into fewer files
        _wait_flushed(rec)
    rec.close()
    files = sorted(tmp_path.glob("*.mcap"))
    assert len(files) >= 3
    assert rec.files == files
    total = 0
    for p in files:
        with open(p, "rb") as f:
            s = make_reader(f).get_summary()
            assert s is not None
            assert s.statistics is not None
            total += s.statistics.channel_message_counts.get(1, 0)
    assert total == 10 * 20 * 4  # every CAN frame in exactly one file

    rec2 = Recorder(_cfg(tmp_path / "d", max_file_s=0.1), {})
    rec2.start()
    for _ in range(6):
        _record_some(rec2, 2)
        time.sleep(0.06)
    rec2.close()
    assert len(list((tmp_path / "d").glob("*.mcap"))) >= 2

    # keep_gb: a tiny budget keeps only the newest files.
    rec3 = Recorder(_cfg(tmp_path, max_file_mb=0.02, chunk_kib=8, keep_gb=0.05 / 1024), {})
    rec3.start()
    for _ in range(5):
        _record_some(rec3, 20)
        _wait_flushed(rec3)
    rec3.close()
    assert rec3.counters()["files_deleted"] > 0
    left = sum(p.stat().st_size for p in tmp_path.glob("*.mcap"))
    assert left <= 0.05 * 1024 * 1024 + 64 * 1024  # the open file may push it over once


def test_start_recovers_leftover_part_files(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path), {"k": "v"})
    rec.start()
    _record_some(rec, 10)
    _wait_flushed(rec)
    part = rec.path
    assert part is not None
    leftover = tmp_path / "uwb-old-001.mcap.part"
    leftover.write_bytes(part.read_bytes()[:-7])  # a crash: no summary, last bytes cut
    rec.close()
    rec2 = Recorder(_cfg(tmp_path), {})
    rec2.start()
    rec2.close()
    assert not leftover.exists()
    out = tmp_path / "uwb-old-001.mcap"
    assert out.exists()
    assert rec2.counters()["recovered_files"] == 1
    with open(out, "rb") as f:
        summ = make_reader(f).get_summary()
        assert summ is not None
        assert summ.statistics is not None
        assert summ.statistics.message_count == 130
    md = read_metadata(out)
    assert md["run"]["k"] == "v"
    assert md["recovery"]["messages"] == "130"


def test_disabled_recorder_is_a_no_op(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path / "x", enabled=False), {})
    rec.start()
    _record_some(rec, 3)
    rec.close()
    assert rec.state == "disabled"
    assert not (tmp_path / "x").exists()
    assert rec.counters()["dropped_stopped"] == 0


def test_unwritable_directory_stops_without_raising(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rec = Recorder(_cfg(blocker / "sub"), {})
    rec.start()
    deadline = time.monotonic() + 5
    while rec.state == "recording" and time.monotonic() < deadline:
        time.sleep(0.01)
    assert rec.state == "stopped"
    assert rec.fault is not None
    _record_some(rec, 1)
    rec.close()


def test_record_calls_from_several_threads_are_counted(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path), {})
    rec.start()

    def work() -> None:
        for i in range(200):
            rec.record_mavlink("rx", b"abc", "ATTITUDE", i)

    ts = [threading.Thread(target=work) for _ in range(4)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    rec.close()
    assert rec.counters()["written"] == 800
    assert rec.path is not None
    assert sum(1 for _ in read_topic(rec.path, sc.TOPIC_MAVLINK_RX)) == 800


def test_files_pass_the_mcap_library_indexed_reader_with_crcs(tmp_path: Path) -> None:
    rec = Recorder(_cfg(tmp_path, chunk_kib=4), {"x": "y"})
    rec.start()
    _record_some(rec, 40)
    rec.close()
    assert rec.path is not None
    with open(rec.path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        msgs = list(reader.iter_messages(log_time_order=True))
        assert len(msgs) == 40 * 13
        times = [m.log_time for _, _, m in msgs]
        assert times == sorted(times)
        can = list(reader.iter_messages(topics=[sc.TOPIC_CAN]))
        assert len(can) == 160
        md = {m.name: m.metadata for m in reader.iter_metadata()}
        assert md["run"]["x"] == "y"
        s = reader.get_summary()
        assert s is not None
        assert len(s.chunk_indexes) > 3


def test_switch_interval_lowered_while_recording_and_restored(tmp_path: Path) -> None:
    import sys

    before = sys.getswitchinterval()
    rec = Recorder(_cfg(tmp_path), {}, switch_interval_s=0.0005)
    rec.start()
    assert sys.getswitchinterval() <= 0.0005 + 1e-9
    rec.close()
    assert sys.getswitchinterval() == pytest.approx(before)


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_batched_messages_write_the_same_file_as_one_call_per_message(compression: str) -> None:
    """``add_messages`` closes chunks where ``add_message`` does: the files are identical,
    and the batch spans chunk boundaries here (1 KiB chunks)."""
    from uwb_companion.io.mcap_wire import McapChunkWriter
    from uwb_companion.io.recorder import _CountingFile

    rng = np.random.default_rng(2)
    batches = [
        (
            int(rng.integers(1, 4)),
            [(int(t), bytes(rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8)))
             for t in rng.integers(0, 10**9, int(rng.integers(0, 12)))],
        )
        for _ in range(200)
    ]  # fmt: skip
    outs = []
    for batched in (False, True):
        raw = io.BytesIO()
        w = McapChunkWriter(_CountingFile(raw), chunk_size=1024, compression=compression)
        w.start("test")
        for cid in (1, 2, 3):
            w.add_schema(cid, "s", "jsonschema", b"{}")
            w.add_channel(cid, f"/t{cid}", "json", cid)
        seqs = [0, 0, 0, 0]
        for k, (cid, msgs) in enumerate(batches):
            if batched:
                w.add_messages(cid, msgs, k, seqs[cid])
            else:
                for j, (t, data) in enumerate(msgs):
                    w.add_message(cid, t, data, k, seqs[cid] + j)
            seqs[cid] += len(msgs)
        w.finish()
        outs.append(raw.getvalue())
    assert outs[0] == outs[1]
    reader = make_reader(io.BytesIO(outs[1]), validate_crcs=True)
    n = sum(1 for _ in reader.iter_messages(log_time_order=False))
    assert n == sum(len(m) for _, m in batches) > 0


def test_mavlink_packets_keep_their_order_with_the_can_frames(tmp_path: Path) -> None:
    """Runs of queued MAVLink packets are written with one call; file order of /uwb/can and
    /mavlink/* (what replay relies on) is the order of the record calls, and each channel's
    sequence counts up from 0."""
    rec = Recorder(_cfg(tmp_path), {})
    rng = np.random.default_rng(3)
    expected: list[tuple[str, int]] = []
    rec.start()
    for k in range(30):
        t = 1_000_000 + k * 1000
        s = fakes.step(k, t, rng, packets=2)
        rec.record_step(s, t + 5)
        expected += [(sc.TOPIC_CAN, fr.host_time_ns) for fr in s.frames]
        for j in range(k % 4):
            direction: Literal["rx", "tx"] = "rx" if j % 2 else "tx"
            rec.record_mavlink(direction, bytes([k, j]), f"MSG{j}", t + 10 + j)
            topic = sc.TOPIC_MAVLINK_RX if direction == "rx" else sc.TOPIC_MAVLINK_TX
            expected.append((topic, t + 10 + j))
    rec.close()
    assert rec.path is not None
    topics = [sc.TOPIC_CAN, sc.TOPIC_MAVLINK_RX, sc.TOPIC_MAVLINK_TX]
    got = list(McapFile(rec.path).messages(topics))
    assert [(m.topic, m.log_time_ns) for m in got] == expected
    for topic in topics:
        assert [m.sequence for m in got if m.topic == topic] == list(
            range(sum(1 for t, _ in expected if t == topic))
        )
    tx = [m.decode() for m in got if m.topic == sc.TOPIC_MAVLINK_TX]
    assert tx[0] == {"host_time_ns": 1_001_010, "name": "MSG0", "length": 2, "data": "0100"}
    assert rec.counters()["written"] == rec.counters()["enqueued"]


def test_derived_topics_keep_their_step_publish_time_across_deferred_batches(
    tmp_path: Path,
) -> None:
    """The derived topics of many steps are written in batches (DEFER_ROWS): every record
    still carries its own step's publish_time and log time, in order, sequences consecutive."""
    from uwb_companion.io.recorder import DEFER_ROWS, open_recording

    rng = np.random.default_rng(5)
    f = open_recording(tmp_path / "x.mcap", {})
    expected: dict[str, list[tuple[int, int]]] = {
        sc.TOPIC_ARRIVALS: [],
        sc.TOPIC_SOLUTIONS: [],
        sc.TOPIC_TRACKS: [],
    }
    for k in range(3 * DEFER_ROWS // 4):
        t = 1_000_000 + k * 1000
        now = t + 7
        s = fakes.step(k, t, rng, packets=1 + k % 3)
        f.write_step(s, now)
        expected[sc.TOPIC_ARRIVALS] += [(a.host_time_ns, now) for a in s.arrival_sets]
        expected[sc.TOPIC_SOLUTIONS] += [(a.host_time_ns, now) for a in s.solved_sets]
        expected[sc.TOPIC_TRACKS] += [(trk.host_time_ns, now) for trk in s.tracks]
    f.finish(fsync=False)
    for topic, times in expected.items():
        got = list(McapFile(tmp_path / "x.mcap").messages([topic]))
        assert [(m.log_time_ns, m.publish_time_ns) for m in got] == times, topic
        assert [m.sequence for m in got] == list(range(len(times)))
    assert f.messages == sum(len(v) for v in expected.values()) + len(expected[sc.TOPIC_ARRIVALS])


def test_mavlink_records_are_counted_as_every_record(tmp_path: Path) -> None:
    """``record_mavlink`` (its own copy of the queue's rules): nothing counted while disabled,
    dropped and counted as stopped before ``start``, dropped and counted when the queue is
    full, the rest queued in order."""
    off = Recorder(_cfg(tmp_path, enabled=False), {})
    off.record_mavlink("tx", b"x", "HEARTBEAT", 1)
    assert off.counters()["dropped_stopped"] == 0
    assert off.counters()["enqueued"] == 0
    release = threading.Event()
    rec = Recorder(_cfg(tmp_path, queue_messages=100), {}, open_file=lambda p: _stuck(p, release))
    rec.record_mavlink("tx", b"x", "HEARTBEAT", 1)
    assert rec.counters()["dropped_stopped"] == 1
    rec.start()  # the writer hangs on the file's first write: nothing leaves the queue
    for k in range(150):
        rec.record_mavlink("rx" if k % 2 else "tx", bytearray([k]), "HEARTBEAT", k)  # type: ignore[arg-type]
    c = rec.counters()
    assert (c["enqueued"], c["queue_depth"], c["dropped_queue_full"]) == (100, 100, 50)
    assert [it[3] for it in rec._queue] == [bytes([k]) for k in range(100)]
    release.set()
    rec.close(timeout_s=30)
    assert rec.counters()["written"] == 100
