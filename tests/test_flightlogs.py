"""One log per flight (issue 13 item 3): boundaries, names, idle decimation, retention, `log list`.

The daemon's writer (`FlightLogs`) is driven here with the Station's typed records on an
injected clock, synchronously (no writer thread), and its files are read back with the
project's reader and catalog; the real daemon's two flights are tests/test_sessions.py's.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from falconryd import events as ev
from falconryd.config import Config, replace
from falconryd.flightlog import retention
from falconryd.flightlog.catalog import flight_outcome, list_logs, read_entry, resolve
from falconryd.flightlog.flights import FlightBoundaries, FlightLogs, Kind, log_name
from falconryd.flightlog.messages import run_msg
from falconryd.flightlog.reader import LogError, load_log
from falconryd.flightlog.session import SessionError, SessionStore
from falconryd.scene import BodyState, Scene

MB = 1_000_000


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _body(p: tuple[float, float, float]) -> BodyState:
    return BodyState(np.array(p), np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), 0.0, True)


def _scene(t: float, z: float = 0.0) -> ev.SceneSample:
    sc = Scene(t, _body((0.0, 0.0, 1.3)), _body((0.4, 0.0, 1.1)), _body((1.0, 0.0, z)))
    return ev.SceneSample(t, sc)


def _state(t: float, prev: str, state: str, event: str) -> ev.StateChanged:
    return ev.StateChanged(t, state, prev, event)


def cfg_for(tmp: Path, **changes: Any) -> Config:
    return replace(
        Config(),
        **{"daemon.flightlog_dir": str(tmp), "daemon.flight_tail_s": 1.0,
           "daemon.idle_log_hz": 2.0, **changes},
    )  # fmt: skip


def make_logs(cfg: Config, clock: Clock, store: SessionStore | None = None) -> FlightLogs:
    def run(kind: Kind, stamp: str, tags: Any) -> dict[str, Any]:
        return run_msg(cfg, mode="test", log_kind=kind.value, log_started_utc=stamp,
                       session=None if tags is None else dict(tags))  # fmt: skip

    return FlightLogs(
        cfg, run_msg=run, next_trial=store.next_trial if store else lambda: None,
        clock=clock, background=False,
    )  # fmt: skip


def fly(logs: FlightLogs, clock: Clock, end: str, seconds: float = 2.0, hz: float = 100) -> None:
    """Scene samples at `hz` around one flight: idle, start, airborne, `end` state, tail."""
    logs.write([ev.CommandHandled(clock.t, "start", True, "takeoff", "idle"),
                _state(clock.t, "idle", "takeoff", "start")])  # fmt: skip
    for _ in range(int(seconds * hz)):
        clock.t += 1 / hz
        logs.write([_scene(clock.t, 0.8)])
    clock.t += 0.01
    logs.write([_state(clock.t, "final", end, "touchdown" if end == "landed_on_palm" else end)])
    for _ in range(int(1.5 * hz)):  # past the 1 s tail: back to an idle log
        clock.t += 1 / hz
        logs.write([_scene(clock.t)])


def idle(logs: FlightLogs, clock: Clock, seconds: float, hz: float = 100) -> None:
    for _ in range(int(seconds * hz)):
        clock.t += 1 / hz
        logs.write([_scene(clock.t)])


# --------------------------------------------------------------------------- boundaries


def test_boundaries_a_flight_from_takeoff_to_rest_then_its_tail_then_idle() -> None:
    b = FlightBoundaries(tail_s=2.0, idle_max_s=60.0, now=0.0)
    assert b.step([_scene(1.0)], 1.0) is None  # idle stays idle
    assert b.step([_state(2.0, "idle", "takeoff", "start")], 2.0) is Kind.FLIGHT
    assert b.step([_state(3.0, "takeoff", "stay", "airborne")], 3.0) is None
    assert b.step([_state(4.0, "stay", "failsafe", "fault")], 4.0) is None
    assert b.step([_state(9.0, "failsafe", "idle", "landed")], 9.0) is None  # tail begins
    assert b.step([_scene(10.9)], 10.9) is None
    assert b.step([_scene(11.0)], 11.0) is Kind.IDLE
    # a relaunch from the palm inside the tail is a new flight at once
    assert b.step([_state(20.0, "idle", "takeoff", "start")], 20.0) is Kind.FLIGHT
    assert b.step([_state(21.0, "final", "landed_on_palm", "touchdown")], 21.0) is None
    assert b.step([_state(21.5, "landed_on_palm", "takeoff", "start")], 21.5) is Kind.FLIGHT
    # an e-stop on the ground (idle → estop) is no flight
    b2 = FlightBoundaries(tail_s=2.0, idle_max_s=60.0, now=0.0)
    assert b2.step([_state(1.0, "idle", "estop", "estop")], 1.0) is None
    assert b2.step([_state(2.0, "estop", "idle", "reset")], 2.0) is None
    # a long idle span is cut into files retention can delete
    assert b2.step([_scene(60.0)], 60.0) is Kind.IDLE
    assert b2.step([_scene(61.0)], 61.0) is None


def test_log_names_carry_time_participant_and_trial() -> None:
    tags = {"participant": "P07", "trial": 3}
    name = log_name(Kind.FLIGHT, "20261217T130501Z", tags)
    assert name == "flight-20261217T130501Z-P07-t003.mcap"
    assert log_name(Kind.FLIGHT, "20261217T130501Z") == "flight-20261217T130501Z.mcap"
    assert log_name(Kind.IDLE, "20261217T130501Z", tags) == "idle-20261217T130501Z.mcap"


@pytest.mark.parametrize(
    ("states", "outcome"),
    [
        (["takeoff", "stay", "approach", "final", "landed_on_palm", "idle"], "landed on palm"),
        (["takeoff", "stay", "landing", "idle"], "landed"),
        (["takeoff", "stay", "failsafe", "landing", "idle"], "failsafe landing"),
        (["takeoff", "stay", "estop", "idle"], "e-stop"),
        (["takeoff", "final", "landed_on_palm", "estop"], "landed on palm, then e-stop"),
        (["takeoff", "landed_on_palm", "takeoff", "estop"], "landed on palm"),
        (["takeoff", "failsafe", "halted"], "halted"),
        (["takeoff", "stay"], "in flight at log end"),
        (["estop", "idle"], "no flight"),
        ([], "no flight"),
    ],
)
def test_the_outcome_is_the_first_rest_state_after_the_air(states: list[str], outcome: str) -> None:
    assert flight_outcome(states) == outcome


# --------------------------------------------------------------------------- the files


def test_two_flights_make_two_logs_each_standing_alone_idle_between(tmp_path: Path) -> None:
    clock = Clock()
    logs = make_logs(cfg_for(tmp_path), clock)
    idle(logs, clock, 3.0)
    fly(logs, clock, "landed_on_palm")
    idle(logs, clock, 2.0)
    fly(logs, clock, "estop")
    logs.close()
    flights = sorted(tmp_path.glob("flight-*.mcap"))
    idles = sorted(tmp_path.glob("idle-*.mcap"))
    assert len(flights) == 2 and len(idles) == 3, [p.name for p in tmp_path.iterdir()]
    for p in flights:
        log = load_log(p)
        assert not log.truncated
        first = min(float(c.t[0]) for c in log.channels.values())
        assert log.channel("/run").t[0] == first  # begins with its own /run
        assert log.run["log_kind"] == "flight" and "config" in log.run
        st = log.channel("/flight/state").strings("state")
        assert st[0] == "takeoff"  # the start is in the flight's own log
        # every sample of the flight, none of the idle span around it (100 Hz for 2 s + tail)
        assert 250 <= len(log.channel("/scene")) <= 360
        assert log.has("/foxglove/tf") and log.has("/foxglove/scene")
    # idle: decimated to 2 Hz per channel, events whole
    first_idle = load_log(idles[0])
    n = len(first_idle.channel("/scene"))
    assert 5 <= n <= 8, n  # 3 s at 2 Hz (the flight's start left in the next file)
    assert first_idle.run["log_kind"] == "idle"
    entries = list_logs(tmp_path)
    assert [e.outcome for e in entries] == ["landed on palm", "e-stop"]
    assert all(e.kind == "flight" and 2.5 < (e.duration_s or 0) < 3.7 for e in entries)
    assert len(list_logs(tmp_path, idle=True)) == 5


def test_a_session_tags_each_flight_and_a_restart_does_not_renumber(tmp_path: Path) -> None:
    clock = Clock()
    cfg = cfg_for(tmp_path)
    store = SessionStore(tmp_path)
    s = store.start("P07", "smooth", arm_length_m=0.62)
    logs = make_logs(cfg, clock, store)
    fly(logs, clock, "landed_on_palm")
    logs.close()
    # the daemon restarts mid-study: the next flight is trial 2
    store2 = SessionStore(tmp_path)
    assert store2.current is not None and store2.current.trials == 1
    logs2 = make_logs(cfg, clock, store2)
    fly(logs2, clock, "landed_on_palm")
    logs2.close()
    names = sorted(p.name for p in tmp_path.glob("flight-*.mcap"))
    assert [n.rsplit("-", 2)[1:] for n in names] == [["P07", "t001.mcap"], ["P07", "t002.mcap"]]
    e = read_entry(tmp_path / names[1])
    assert e.session == {"session": s.id, "participant": "P07", "condition": "smooth",
                         "trial": 2, "arm_length_m": 0.62, "height_m": None}  # fmt: skip
    assert load_log(tmp_path / names[1]).run["session"]["trial"] == 2
    store2.end()
    assert SessionStore(tmp_path).current is None
    with pytest.raises(SessionError, match="no session is open"):
        store2.end()


def test_session_labels_and_one_session_at_a_time(tmp_path: Path) -> None:
    store = SessionStore(tmp_path)
    for bad in ("P 07", "", "../x", "a" * 33, None):
        with pytest.raises(SessionError, match="participant must be"):
            store.start(bad, "smooth")  # type: ignore[arg-type]
    store.start("P07", "smooth")
    with pytest.raises(SessionError, match=r"is open \(P07, smooth, 0 trial\(s\)\): end it first"):
        store.start("P08", "paper")
    (tmp_path / "session.json").write_text("{not json")
    broken = SessionStore(tmp_path)  # an unreadable file: said, and no session resumed
    assert broken.current is None and "unreadable" in (broken.problem or "")


def test_a_directory_that_fails_while_rotating_keeps_the_flight_then_recovers(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    d = tmp_path / "flights"
    clock = Clock()
    logs = make_logs(cfg_for(d), clock)
    idle(logs, clock, 0.5)
    d.rename(tmp_path / "away")
    d.write_text("a file where the directory was")  # root ignores modes: this fails for anyone
    with caplog.at_level(logging.ERROR, "falconryd.flightlog"):
        fly(logs, clock, "landed_on_palm")  # writes on: nothing raises out of the writer
    assert "the flight goes on unrecorded" in caplog.text
    assert logs.recorder is None and "flights" in (logs.status()["flight_log_error"] or "")
    d.unlink()
    d.mkdir()
    idle(logs, clock, 11.0)  # the directory is back: an idle log opens again
    assert logs.recorder is not None and logs.status()["flight_log_error"] is None
    logs.close()
    assert list(d.glob("idle-*.mcap"))


def test_a_log_whose_writer_died_is_listed_unfinished_with_what_it_has(tmp_path: Path) -> None:
    from falconryd.flightlog.recorder import Recorder

    rec = Recorder(tmp_path / "flight-20261217T130501Z.mcap", flush_period_s=0.1)
    rec.write("/run", 1.0, {"log_kind": "flight", "log_started_utc": "20261217T130501Z"})
    for i, state in enumerate(("takeoff", "stay", "approach")):
        rec.write("/flight/state", 1.0 + i, {"state": state})
    rec.flush()  # on disk with the interim tail; never closed (SIGKILL)
    e = read_entry(tmp_path / "flight-20261217T130501Z.mcap")
    assert e.truncated and e.outcome == "in flight at log end" and e.duration_s == 2.0
    assert e.kind == "flight" and e.start_utc == "20261217T130501Z"
    rec.close()
    done = read_entry(tmp_path / "flight-20261217T130501Z.mcap")  # through its summary now
    assert not done.truncated and done.outcome == e.outcome and done.duration_s == 2.0


# --------------------------------------------------------------------------- retention


def _fake(d: Path, name: str, size: int, age_s: float) -> Path:
    p = d / name
    with open(p, "wb") as f:
        f.truncate(size)  # sparse: the size counts, no disk is used
    t = 1_700_000_000 - age_s
    os.utime(p, (t, t))
    return p


def test_retention_deletes_the_oldest_first_never_the_open_file_nor_others(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    old = _fake(tmp_path, "flight-20261201T000000Z.mcap", 40 * MB, 500)
    idle_old = _fake(tmp_path, "idle-20261202T000000Z.mcap", 10 * MB, 400)
    mid = _fake(tmp_path, "flight-20261203T000000Z-P01-t001.mcap", 30 * MB, 300)
    new = _fake(tmp_path, "flight-20261204T000000Z.mcap", 30 * MB, 200)
    writing = _fake(tmp_path, "idle-20261201T000000Z.mcap", 20 * MB, 900)  # oldest, but open
    other = _fake(tmp_path, "notes.mcap", 500 * MB, 1000)  # not the daemon's: not counted
    with caplog.at_level(logging.INFO, "falconryd.flightlog"):
        deleted = retention.enforce(tmp_path, 80 * MB, protect=[writing])
    assert deleted == [old, idle_old]  # 130 MB → 90 → 80: oldest first until it fits
    assert all(p.exists() for p in (mid, new, writing, other))
    assert "deleted flight-20261201T000000Z.mcap (40.0 MB" in caplog.text
    assert "deleted idle-20261202T000000Z.mcap (10.0 MB" in caplog.text
    assert retention.enforce(tmp_path, 80 * MB, protect=[writing]) == []  # within the limit


def test_retention_plan_is_pure_and_stops_when_it_fits() -> None:
    files = [retention.LogFile(Path(f"flight-{i}.mcap"), 10, float(i)) for i in range(5)]
    assert [f.path.name for f in retention.plan(files, 30, [Path("flight-0.mcap")])] == [
        "flight-1.mcap", "flight-2.mcap",
    ]  # fmt: skip
    assert retention.plan(files, 50) == []


# --------------------------------------------------------------------------- naming a flight


def test_log_list_and_flights_named_by_index_or_name(tmp_path: Path, capsys) -> None:
    from falconryd.cli import main

    clock = Clock()
    logs = make_logs(cfg_for(tmp_path), clock)
    fly(logs, clock, "landed_on_palm")
    fly(logs, clock, "estop")
    logs.close()
    flights = list_logs(tmp_path)
    assert resolve("1", tmp_path) == flights[0].path
    assert resolve("-1", tmp_path) == flights[1].path
    assert resolve(flights[0].path.name, tmp_path) == flights[0].path
    with pytest.raises(LogError, match=r"no flight 3 in .* \(2 flight\(s\)"):
        resolve("3", tmp_path)
    with pytest.raises(LogError, match="flight log not found: 'nope'"):
        resolve("nope", tmp_path)
    assert main(["log", "list", str(tmp_path)]) == 0
    out = capsys.readouterr().out.splitlines()
    assert out[0].split()[:3] == ["#", "start", "(UTC)"] and len(out) == 3
    assert "landed on palm" in out[1] and "e-stop" in out[2]
    assert main(["log", "metrics", "-1", "--dir", str(tmp_path), "--json"]) == 0
    assert '"landed": false' in capsys.readouterr().out  # the e-stop flight's own metrics
    assert main(["log", "metrics", "7", "--dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("falconryd: no flight 7") and len(err.splitlines()) == 1
    assert main(["log", "list", str(tmp_path / "missing")]) == 2
    assert "no flight-log directory" in capsys.readouterr().err


def test_a_restarted_daemon_resumes_the_session_and_its_user(tmp_path: Path) -> None:
    from falconryd.control import CommandError
    from falconryd.daemon import Daemon

    flights = tmp_path / "flights"
    SessionStore(flights).start("P07", "smooth", arm_length_m=0.66, height_m=1.75)
    store = SessionStore(flights)
    store.next_trial()  # trial 1 flew before the crash
    cfg = replace(Config(), **{"daemon.flightlog_dir": str(flights),
                               "daemon.control_socket": str(tmp_path / "c.sock"),
                               "radio.uri": "udp://127.0.0.1:9"})  # fmt: skip
    d = Daemon(cfg, test_hooks=False)
    try:
        assert d.station.cfg.user.arm_length_m == 0.66  # the participant's arm, set again
        sess = d.status()["daemon"]["session"]
        assert sess["open"] and sess["trials"] == 1 and sess["participant"] == "P07"
        assert d.flightlogs.status()["flight_log_kind"] == "idle"
        cmds = d._commands()
        with pytest.raises(CommandError, match="end it first"):
            cmds["session_start"]({"participant": "P08", "condition": "paper"})
        with pytest.raises(CommandError, match="participant must be"):
            cmds["session_start"]({"participant": "P 8", "condition": "paper"})
        assert cmds["session_end"]({})["session"]["open"] is False
        with pytest.raises(CommandError, match="arm_length_m"):  # through `user set`: checked
            cmds["session_start"]({"participant": "P08", "condition": "paper",
                                   "arm_length_m": 1.5})  # fmt: skip
        assert SessionStore(flights).current is None  # a refused start opens nothing
        r = cmds["session_start"]({"participant": "P08", "condition": "paper", "height_m": 1.6})
        assert r["session"]["participant"] == "P08" and r["user"]["height_m"] == 1.6
    finally:
        d.flightlogs.close()
    idle_log = load_log(next(flights.glob("idle-*.mcap")))
    assert idle_log.run["user"]["arm_length_m"] == 0.66  # its /run has the resumed user
