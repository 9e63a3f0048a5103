"""The flight recorder: MCAP written with JSON-schema channels, read back by the mcap
reader and by load_log, including the log of a writer that died mid-flight."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from falconryd.flightlog.reader import LogError, load_log
from falconryd.flightlog.recorder import CHANNEL_SCHEMAS, MemoryRecorder, Recorder, RecorderError

ROOT = Path(__file__).resolve().parents[1]
EPOCH_NS = 1_765_900_800 * 10**9  # t = 0 of the sample logs: 2025-12-16 16:00 UTC


def _sample_log(path: Path, background: bool = False, period_s: float = 0.02) -> Path:
    meta = {"scenario": "palm-landing", "seed": 7}
    with Recorder(
        path,
        metadata=meta,
        background=background,
        writer_period_s=period_s,
        epoch_offset_ns=EPOCH_NS,
    ) as rec:
        rec.write("/run", 0.0, {"scenario": "palm-landing", "seed": 7, "planner": "smooth"})
        for i in range(300):
            t = i / 100
            rec.write(
                "/mocap/bodies",
                t,
                {
                    "body": "drone",
                    "x": t,
                    "y": 2.0,
                    "z": 1.0,
                    "qx": 0.0,
                    "qy": 0.0,
                    "qz": 0.0,
                    "qw": 1.0,
                    "valid": True,
                },
            )
            rec.write(
                "/scene",
                t,
                {
                    "chest": np.array([0.0, 0.0, 1.3]),
                    "palm": [0.6, 0.0, 1.0],
                    "drone": np.array([t, 2.0, 1.0]),
                    "drone_vel": (1.0, 0.0, 0.0),
                    "d": np.float32(0.5),
                    "r": None,
                },
            )
        rec.write("/flight/state", 1.5, {"state": "approach", "prev": "hover", "event": "gesture"})
        rec.write("/custom/thing", 2.0, {"n": 3, "label": "x", "nested": {"a": [1, 2]}})
    return path


def test_mcap_reader_reads_every_channel_with_a_json_schema(tmp_path: Path) -> None:
    path = _sample_log(tmp_path / "a.mcap")
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/run", "/mocap/bodies", "/scene", "/flight/state", "/custom/thing"}
        for ch in topics.values():
            assert ch.message_encoding == "json"
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema"
            body = json.loads(schema.data)
            assert body["type"] == "object"
        # one schema per channel, the known ones from CHANNEL_SCHEMAS
        assert len({c.schema_id for c in topics.values()}) == len(topics)
        scene_schema = json.loads(summary.schemas[topics["/scene"].schema_id].data)
        assert scene_schema == CHANNEL_SCHEMAS["/scene"]
        custom = json.loads(summary.schemas[topics["/custom/thing"].schema_id].data)
        assert custom["properties"]["n"] == {"type": "number"}
        msgs = [(c.topic, m.log_time, json.loads(m.data)) for _, c, m in reader.iter_messages()]
    assert summary.statistics.message_count == 1 + 300 + 300 + 1 + 1
    scene = [m for topic, _, m in msgs if topic == "/scene"]
    assert scene[10]["drone"] == pytest.approx([0.1, 2.0, 1.0])
    assert scene[10]["d"] == pytest.approx(0.5)
    state = next((t, m) for topic, t, m in msgs if topic == "/flight/state")
    # Log times are Unix-epoch ns (viewers show the date), the offset in the metadata.
    assert state == (
        EPOCH_NS + 1_500_000_000,
        {"state": "approach", "prev": "hover", "event": "gesture"},
    )
    meta = {m.name: m.metadata for m in make_reader(open(path, "rb")).iter_metadata()}  # noqa: SIM115
    assert meta["falconryd"] == {"scenario": "palm-landing", "seed": "7"}
    assert meta["falconryd.clock"] == {"epoch_offset_ns": str(EPOCH_NS)}


def test_load_log_gives_arrays_per_channel(tmp_path: Path) -> None:
    log = load_log(_sample_log(tmp_path / "b.mcap"))
    assert not log.truncated and log.problem is None
    assert log.channel("/flight/state").t[0] == pytest.approx(1.5)  # the loop clock again
    scene = log.channel("/scene")
    assert len(scene) == 300
    assert scene.t[:3] == pytest.approx([0.0, 0.01, 0.02])
    drone = scene.vec("drone")
    assert drone.shape == (300, 3)
    assert drone[150] == pytest.approx([1.5, 2.0, 1.0])
    assert np.all(np.isnan(scene.scalar("r")))  # logged null
    assert log.channel("/flight/state").strings("state") == ["approach"]
    assert log.run["scenario"] == "palm-landing"
    assert not log.channel("/nothing")
    cols = log.channel("/custom/thing").columns()
    assert cols == {"t": [2.0], "n": [3], "label": ["x"], "nested.a.x": [1], "nested.a.y": [2]}
    assert log.t_range == (0.0, 2.99)


def test_nan_becomes_null_and_numpy_is_accepted(tmp_path: Path) -> None:
    path = tmp_path / "nan.mcap"
    with Recorder(path) as rec:
        rec.write("/scene", 0.0, {"drone": np.array([1.0, math.nan, 2.0]), "d": math.inf})
        rec.write("/scene", 0.1, {"drone": [np.float64(1.0), np.int64(2), 3.0], "d": 0.2})
    scene = load_log(path).channel("/scene")
    assert scene.messages[0] == {"drone": [1.0, None, 2.0], "d": None}
    v = scene.vec("drone")
    assert np.isnan(v[0, 1]) and v[1] == pytest.approx([1, 2, 3])


@pytest.mark.parametrize("background", [False, True], ids=["sync", "background"])
def test_bad_writes_are_refused_with_the_channel_named(tmp_path: Path, background: bool) -> None:
    rec = Recorder(tmp_path / "bad.mcap", background=background)
    with pytest.raises(RecorderError, match=r"/scene.*time"):
        rec.write("/scene", -1.0, {})
    with pytest.raises(RecorderError, match=r"/scene.*time"):
        rec.write("/scene", math.nan, {})
    with pytest.raises(RecorderError, match="/x: cannot log a object"):
        rec.write("/x", 0.0, {"o": object()})
    rec.write("/ok", 0.0, {"a": 1})
    rec.close()
    rec.close()  # idempotent
    with pytest.raises(RecorderError, match="closed"):
        rec.write("/ok", 1.0, {"a": 1})
    assert len(load_log(tmp_path / "bad.mcap").channel("/ok")) == 1
    with pytest.raises(RecorderError, match="cannot create flight log"):
        Recorder(tmp_path / "bad.mcap" / "inside")
    with pytest.raises(RecorderError, match="queue_size"):
        Recorder(tmp_path / "q.mcap", background=background, queue_size=0)
    with pytest.raises(RecorderError, match="writer_period_s"):
        Recorder(tmp_path / "q.mcap", background=background, writer_period_s=math.nan)


def test_not_a_log_is_named(tmp_path: Path) -> None:
    p = tmp_path / "junk.mcap"
    p.write_bytes(b"hello world, not mcap at all")
    with pytest.raises(LogError, match=r"junk\.mcap"):
        load_log(p)
    with pytest.raises(LogError, match="not found"):
        load_log(tmp_path / "missing.mcap")


def test_every_cut_of_a_log_reads_back_as_far_as_it_got(tmp_path: Path) -> None:
    """A log cut anywhere (writer killed mid-write) loads; more bytes never give fewer messages."""
    full = tmp_path / "full.mcap"
    with Recorder(full, flush_period_s=0.2) as rec:
        for i in range(400):
            rec.write("/scene", i / 100, {"drone": [i / 100, 0.0, 1.0], "d": 0.5})
    data = full.read_bytes()
    counts = []
    for frac in np.linspace(0.05, 0.999, 25):
        cut = tmp_path / "cut.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        log = load_log(cut)
        assert log.truncated
        n = len(log.channel("/scene"))
        if n:  # what it kept is correct and in order
            assert log.channel("/scene").vec("drone")[:, 0] == pytest.approx(np.arange(n) / 100)
        counts.append(n)
    assert counts == sorted(counts)
    assert counts[-1] >= 300  # flushed every 0.2 s: the last cut loses at most one chunk


def _mcap_count(path: Path) -> int:
    """Messages the standard `mcap` reader yields (make_reader, as Foxglove's tools open it)."""
    from mcap.reader import make_reader

    with path.open("rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


CRASHER = textwrap.dedent(
    """
    import os, signal, sys
    from falconryd.flightlog.recorder import Recorder
    rec = Recorder(sys.argv[1], flush_period_s=0.5)
    for i in range(1000):
        rec.write("/scene", i / 100, {"drone": [i / 100, 0.0, 1.0]})
    print("written", flush=True)
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_log_of_a_killed_writer_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "crash.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-c", CRASHER, str(path)], capture_output=True, env=env, timeout=60
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    assert b"written" in proc.stdout
    log = load_log(path)
    assert log.truncated
    scene = log.channel("/scene")
    # 10 s of log time, flushed every 0.5 s: at most the last half second is lost
    assert len(scene) >= 950
    assert _mcap_count(path) == len(scene)  # the standard reader opens it too
    assert scene.t[-1] >= 9.49
    assert scene.vec("drone")[:, 0] == pytest.approx(scene.t)


@pytest.mark.parametrize("compression", ["zstd", "none"])
def test_fast_message_path_writes_the_libraries_bytes(tmp_path: Path, compression: str) -> None:
    """The recorder's one-pack Message append and mcap's own `add_message` write the same file,
    byte for byte: several chunks, interleaved channels, times out of order, a flush mid-way."""
    files = []
    for fast in (True, False):
        path = tmp_path / f"{'fast' if fast else 'mcap'}.mcap"
        rec = Recorder(path, chunk_size=4096, compression=compression, epoch_offset_ns=EPOCH_NS)
        assert rec._append is not None  # this mcap version has the state it keeps
        if not fast:
            rec._append = None
        for i in range(900):
            t = i / 120 + (0.003 if i % 7 == 0 else 0.0)  # a few late stamps: min/max times
            rec.write("/mocap/bodies", t, {"frame": i, "bodies": [{"id": 1, "p": [t, 0.5, 1]}]})
            if i % 3 == 0:
                rec.write("/truth", t - 0.001, {"t": t, "drone": [i * 1e-3, 0.0, 0.2]})
            if i == 450:
                rec.flush()
        rec.close()
        files.append(path.read_bytes())
    assert files[0] == files[1]
    with open(tmp_path / "fast.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == 900 + 300
    assert len(summary.chunk_indexes) > 3


@pytest.mark.parametrize("background", [False, True], ids=["sync", "background"])
def test_write_is_cheap(tmp_path: Path, background: bool) -> None:
    import time

    with Recorder(tmp_path / "speed.mcap", background=background) as rec:
        msg = {
            "body": "drone",
            "x": 1.0,
            "y": 2.0,
            "z": 3.0,
            "qx": 0.0,
            "qy": 0.0,
            "qz": 0.0,
            "qw": 1.0,
            "valid": True,
        }
        # the calling thread's CPU time: what a write costs the loop, which a loaded machine
        # does not inflate the way it does wall time (354 µs wall measured at load 22)
        t0 = time.thread_time()
        for i in range(5000):
            rec.write("/mocap/bodies", i / 120, msg)
        per_write = (time.thread_time() - t0) / 5000
    # 120 + 50 + 10 Hz of writes must stay a small share of the 10 Hz loop's process
    assert per_write < 200e-6


def test_export_writes_one_csv_per_channel(tmp_path: Path) -> None:
    import csv

    from falconryd.cli import main

    log = _sample_log(tmp_path / "e.mcap")
    assert main(["log", "export", str(log), "--csv", str(tmp_path / "csv")]) == 0
    names = sorted(p.name for p in (tmp_path / "csv").iterdir())
    assert names == [
        "custom_thing.csv",
        "flight_state.csv",
        "mocap_bodies.csv",
        "run.csv",
        "scene.csv",
    ]
    with open(tmp_path / "csv" / "scene.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 300
    assert list(rows[0])[:8] == [
        "t",
        "chest.x",
        "chest.y",
        "chest.z",
        "palm.x",
        "palm.y",
        "palm.z",
        "drone.x",
    ]
    assert float(rows[150]["t"]) == 1.5 and float(rows[150]["drone.x"]) == 1.5
    assert rows[0]["r"] == ""  # null → empty cell


def test_log_info_and_a_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    from falconryd.cli import main

    log = _sample_log(tmp_path / "i.mcap")
    assert main(["log", "info", str(log)]) == 0
    out = capsys.readouterr().out
    assert "/scene" in out and "300 messages" in out and "100.0 Hz" in out
    assert main(["log", "info", str(tmp_path / "nope.mcap")]) == 2
    assert "flight log not found" in capsys.readouterr().err


def test_messages_of_the_core_types_round_trip_through_a_log(tmp_path: Path) -> None:
    from falconryd.config import Config, config_from_mapping, replace
    from falconryd.flightlog.messages import (
        mocap_msgs,
        reference_msg,
        run_msg,
        scene_msg,
        setpoint_msg,
    )
    from falconryd.flightlog.metrics import config_of
    from falconryd.scene import BodyState, MocapFrame, RigidBodySample, Scene
    from falconryd.setpoint import Setpoint, SetpointKind

    def body(p, v):
        return BodyState(
            np.array(p, float), np.array(v, float), np.array([0, 0, 0, 1.0]), 0.01, True
        )

    scene = Scene(
        3.0,
        body([0, 0, 1.3], [0, 0, 0]),
        body([0.6, 0, 1.0], [0.1, 0, 0]),
        body([2.0, 0.5, 1.0], [-0.5, 0, 0]),
    )
    frame = MocapFrame(
        7, 1.0, 1.001, (RigidBodySample(1, np.array([1.0, 2, 3]), np.array([0, 0, 0.6, 0.8])),)
    )
    cfg = replace(Config(), **{"planner.kind": "paper", "safety.v_max_mps": 1.2})
    path = tmp_path / "core.mcap"
    with Recorder(path) as rec:
        rec.write("/run", 0.0, run_msg(cfg, scenario="palm-landing", seed=4, backend="crazyradio"))
        rec.write("/scene", 3.0, scene_msg(scene))
        for m in mocap_msgs(frame, {1: "drone"}):
            rec.write("/mocap/bodies", 1.0, m)
        rec.write(
            "/setpoint",
            3.0,
            setpoint_msg(Setpoint(SetpointKind.POSITION, np.array([1.0, 2, 3]), yaw_rad=0.5)),
        )
        ref = reference_msg((np.zeros(3), np.ones(3), np.zeros(3)), "paper")
        assert ref is not None and reference_msg(None, "paper") is None
        rec.write("/planner/reference", 3.0, ref)
    log = load_log(path)
    assert config_of(log) == (cfg, None)  # the whole config survives JSON
    assert config_from_mapping(log.run["config"]).safety.v_max_mps == 1.2
    assert log.run["planner"] == "paper" and log.run["seed"] == 4
    s = log.channel("/scene")
    assert s.vec("drone")[0] == pytest.approx([2.0, 0.5, 1.0])
    assert s.scalar("d")[0] == pytest.approx(math.hypot(0.6, 0.3))
    assert s.scalar("r")[0] == pytest.approx(math.hypot(2.0, 0.5))
    assert s.messages[0]["trusted"] == {"chest": True, "palm": True, "drone": True}
    mb = log.channel("/mocap/bodies").messages[0]
    assert mb["body"] == "drone" and mb["qz"] == pytest.approx(0.6) and mb["frame"] == 7
    sp = log.channel("/setpoint").messages[0]
    assert sp["kind"] == "position" and sp["yaw"] == 0.5
    assert log.channel("/planner/reference").vec("v")[0] == pytest.approx([1, 1, 1])


# --------------------------------------------------------------------------- background mode


@pytest.mark.parametrize("period_s", [0.02, 0.0], ids=["batched", "per-message"])
def test_background_log_is_the_same_file_as_the_synchronous_one(
    tmp_path: Path, period_s: float
) -> None:
    """The writer thread applies the same operations in the same order: identical bytes."""
    sync = _sample_log(tmp_path / "sync.mcap")
    bg = _sample_log(tmp_path / "bg.mcap", background=True, period_s=period_s)
    assert bg.read_bytes() == sync.read_bytes()
    log = load_log(bg)
    assert not log.truncated and len(log.channel("/scene")) == 300


def test_background_write_encodes_at_once_so_later_mutation_is_not_logged(tmp_path: Path) -> None:
    drone = np.array([1.0, 2.0, 3.0])
    with Recorder(tmp_path / "m.mcap", background=True) as rec:
        rec.write("/scene", 0.0, {"drone": drone})
        drone[0] = 99.0  # the caller reuses its array before the thread writes
        rec.write("/scene", 0.1, {"drone": drone})
    assert load_log(tmp_path / "m.mcap").channel("/scene").vec("drone")[:, 0].tolist() == [
        1.0,
        99.0,
    ]


@pytest.fixture
def stalled_writer(monkeypatch: pytest.MonkeyPatch):
    """The MCAP writer blocks adding a message until released (a disk that stopped): mcap's
    add_message and the recorder's own append of a message to the chunk."""
    import threading

    from mcap.writer import Writer

    from falconryd.flightlog.recorder import _ChunkAppender

    release = threading.Event()
    entered = threading.Event()

    def stalling(real):
        def stalled(self, *args, **kwargs):
            entered.set()
            release.wait(30)
            return real(self, *args, **kwargs)

        return stalled

    monkeypatch.setattr(Writer, "add_message", stalling(Writer.add_message))
    monkeypatch.setattr(_ChunkAppender, "add", stalling(_ChunkAppender.add))
    yield entered, release
    release.set()


def test_a_stalled_writer_drops_counts_and_warns_but_never_blocks(
    tmp_path: Path, stalled_writer, caplog: pytest.LogCaptureFixture
) -> None:
    import time

    entered, release = stalled_writer
    path = tmp_path / "full.mcap"
    rec = Recorder(path, background=True, queue_size=16)
    rec.write("/scene", 0.0, {"i": 0})
    assert entered.wait(10)  # the thread holds message 0 and stops
    worst = 0.0
    with caplog.at_level("WARNING", logger="falconryd.flightlog.recorder"):
        for i in range(1, 200):
            t0 = time.perf_counter()
            rec.write("/scene", i / 100, {"i": i})
            worst = max(worst, time.perf_counter() - t0)
        rec.write("/scene", 6.0, {"i": 600})  # 5 s of log time later: warned again
    # never waits for the writer (which is stalled for good: a blocking write would hang);
    # the bound only has to stay far from "forever" on a loaded machine
    assert worst < 1.0
    assert rec.count == 1 + 16 and rec.dropped == 200 - 16
    warnings = [r.getMessage() for r in caplog.records if "dropped" in r.getMessage()]
    assert len(warnings) == 2, warnings
    assert "full.mcap" in warnings[0] and "1 dropped" in warnings[0]
    assert "184 dropped" in warnings[1]
    release.set()
    rec.close()
    log = load_log(path)
    assert not log.truncated
    assert [m["i"] for m in log.channel("/scene").messages] == list(range(17))
    with open(path, "rb") as f:  # the MCAP sequence numbers show the drops
        seqs = [m.sequence for _, _, m in make_reader(f).iter_messages()]
    assert seqs == list(range(17))  # 0..16 were taken; the 600 one was dropped too


def test_close_does_not_hang_on_a_stalled_writer(tmp_path: Path, stalled_writer) -> None:
    import time

    entered, release = stalled_writer
    path = tmp_path / "slow.mcap"
    rec = Recorder(path, background=True, close_timeout_s=0.2)
    for i in range(10):
        rec.write("/scene", i / 100, {"i": i})
    assert entered.wait(10)
    t0 = time.perf_counter()
    rec.close()
    assert time.perf_counter() - t0 < 2.0 and rec.closed
    with pytest.raises(RecorderError, match="closed"):
        rec.write("/scene", 1.0, {"i": 1})
    release.set()  # the thread still owns the file and finishes it
    assert rec._thread is not None
    rec._thread.join(10)
    log = load_log(path)
    assert not log.truncated and len(log.channel("/scene")) == 10


BG_CRASHER = textwrap.dedent(
    """
    import sys, time
    from falconryd.flightlog.recorder import Recorder
    rec = Recorder(sys.argv[1], flush_period_s=0.5, background=True)
    i = 0
    while True:  # killed by the test while the writer thread is busy
        rec.write("/scene", i / 100, {"drone": [i / 100, 0.0, 1.0]})
        i += 1
        if i == 1000:
            assert rec.drain(30)  # the thread has taken 10 s of log (not a flush)
            print("written", flush=True)
        if i % 20 == 0:
            time.sleep(0.0005)  # the loop idles between frames
    """
)


def test_log_of_a_killed_background_writer_reads_back(tmp_path: Path) -> None:
    path = tmp_path / "bgcrash.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-c", BG_CRASHER, str(path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        env=env,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()  # EOF if it died
    finally:
        proc.kill()
        _, err = proc.communicate(timeout=60)
    assert line == b"written\n", err.decode()
    assert proc.returncode == -signal.SIGKILL
    log = load_log(path)
    assert log.truncated
    scene = log.channel("/scene")
    # flushed by the thread every 0.5 s of log time: at most the last half second lost
    assert len(scene) >= 950
    assert _mcap_count(path) == len(scene)  # the standard reader opens it too
    assert scene.t[-1] >= 9.49
    assert scene.vec("drone")[:, 0] == pytest.approx(scene.t)
    assert np.all(np.diff(scene.t) > 0)


FULL_DISK = textwrap.dedent(
    """
    import resource, signal, sys
    from falconryd.flightlog.recorder import Recorder, RecorderError
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # EFBIG instead of a signal
    resource.setrlimit(resource.RLIMIT_FSIZE, (20000, 20000))
    background = sys.argv[2] == "background"
    rec = Recorder(sys.argv[1], flush_period_s=0.1, compression="none", background=background)
    for i in range(100000):
        rec.write("/scene", i / 100, {"drone": [i / 100, 0.0, 1.0]})  # never raises
        if i % 100 == 0:
            rec.drain(10)
    print("all written; failure:", rec.failure, "lost:", rec.lost > 0, flush=True)
    try:
        rec.close()
    except RecorderError as exc:
        print("close:", exc, flush=True)
    """
)


@pytest.mark.parametrize("mode", ["background", "synchronous"])
def test_a_full_disk_keeps_a_readable_file_and_names_the_cause(tmp_path: Path, mode: str) -> None:
    """The file system refuses a write (EFBIG): write() goes on quietly (the flight must not
    notice), `failure` and one journal line name the cause, close() reports it, and the file
    keeps every flushed chunk in a form the standard mcap reader opens."""
    from mcap.reader import make_reader

    path = tmp_path / "efbig.mcap"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.run(
        [sys.executable, "-c", FULL_DISK, str(path), mode],
        capture_output=True,
        env=env,
        timeout=60,
    )
    out, err = proc.stdout.decode(), proc.stderr.decode()
    assert proc.returncode == 0, err
    lines = out.splitlines()
    assert lines[0].startswith("all written; failure: OSError") and "too large" in lines[0]
    assert lines[0].endswith("lost: True")
    assert lines[1].startswith("close: ") and "the writer stopped" in lines[1]
    assert err.count("flight log lost") == 1 and "Traceback" not in err
    assert path.stat().st_size <= 20000
    with path.open("rb") as f:  # the standard reader, as any tool would open it
        n = sum(1 for _ in make_reader(f).iter_messages())
    log = load_log(path)
    scene = log.channel("/scene")
    assert log.truncated
    assert len(scene) == n > 100  # what reached the file reads back, in order
    assert scene.vec("drone")[:, 0] == pytest.approx(np.arange(len(scene)) / 100)


def test_log_recover_makes_a_torn_file_readable_by_the_standard_reader(tmp_path: Path) -> None:
    """A file torn mid-chunk (an older recorder, a copy cut short): `falconryd log recover`
    rewrites what is readable as a finished MCAP with a summary."""
    from mcap.reader import make_reader

    full = tmp_path / "full.mcap"
    with Recorder(full, flush_period_s=0.2, metadata={"scenario": "x"}) as rec:
        for i in range(400):
            rec.write("/scene", i / 100, {"drone": [i / 100, 0.0, 1.0]})
            rec.write("/events", i / 100, {"kind": "tick"})
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(full.read_bytes()[: int(full.stat().st_size * 0.7)])
    with torn.open("rb") as f, pytest.raises(Exception):  # noqa: B017 (any mcap error)
        list(make_reader(f).iter_messages())
    want = load_log(torn)
    r = subprocess.run(
        [sys.executable, "-m", "falconryd", "log", "recover", str(torn)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    out = tmp_path / "torn.recovered.mcap"
    n = sum(len(c) for c in want.channels.values())
    assert f"{n} messages recovered" in r.stdout and "torn" in r.stdout
    assert _mcap_count(out) == n > 300
    got = load_log(out)
    assert not got.truncated and got.metadata == want.metadata
    assert got.channel("/scene").vec("drone")[:, 0] == pytest.approx(want.channel("/scene").t)
    again = subprocess.run(
        [sys.executable, "-m", "falconryd", "log", "recover", str(torn)],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert again.returncode == 2 and "not overwritten" in again.stderr


def test_the_memory_recorder_reads_back_what_the_file_does(tmp_path: Path) -> None:
    msgs = [
        ("/truth", 0.5, {"drone": [0.1, 0.2, 1 / 3], "on_palm": False, "v": float("nan")}),
        ("/scene", 0.25, {"drone": np.array([1.0, 2.0, 3.0]), "n": 2**70}),
        ("/truth", 0.1, {"drone": [0.0, 0.0, 0.0], "on_palm": True, "v": 1.5}),
    ]
    rec, mem = Recorder(tmp_path / "f.mcap", keep=True, epoch_offset_ns=7), MemoryRecorder()
    for channel, t, msg in msgs:
        rec.write(channel, t, msg)
        mem.write(channel, t, msg)
    rec.close()
    mem.close()
    on_disk, kept = load_log(tmp_path / "f.mcap"), mem.flight_log()
    assert set(kept.channels) == set(on_disk.channels) == {"/truth", "/scene"}
    for name, ch in on_disk.channels.items():
        assert repr(kept.channel(name).messages) == repr(ch.messages)
        assert np.array_equal(kept.channel(name).t, ch.t)
    assert not list(tmp_path.glob("*"))[1:]  # the memory recorder wrote no file


def test_the_memory_recorder_refuses_what_the_recorder_refuses() -> None:
    mem = MemoryRecorder()
    for channel, t, msg in [
        ("/x", -1.0, {}),
        ("/x", math.nan, {}),
        ("", 0.0, {}),
        ("/x", 0, {"o": object()}),
    ]:
        with pytest.raises(RecorderError):
            mem.write(channel, t, msg)
    mem.close()
    with pytest.raises(RecorderError, match="closed"):
        mem.write("/x", 0.0, {})
