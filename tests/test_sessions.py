"""Study sessions (issue 13 item 6) and one log per flight from a real daemon (item 3).

* Three trials flown in lockstep through the daemon's own flight-log writer
  (`FlightLogs`, the Station's records, the session store) make three tagged logs,
  and `falconryd session summary` one CSV row per trial, from `compute_metrics`.
* A real `falconryd run` against the simulated world (wall clock): a session of two
  flights makes two logs named by participant and trial, `status` names the log being
  written, `log list` shows them with their outcomes, bad arguments get one line.
"""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from test_daemon import SHUTDOWN_TIMEOUT_S, DaemonProc
from test_daemon import daemon_factory as daemon_factory  # the fixture
from test_daemon import world as world  # the fixture

from falconryd.cli import main
from falconryd.config import replace
from falconryd.flightlog.catalog import list_logs
from falconryd.flightlog.flights import FlightLogs, Kind
from falconryd.flightlog.messages import run_msg
from falconryd.flightlog.metrics import compute_metrics
from falconryd.flightlog.session import SUMMARY_COLUMNS, SessionStore
from falconryd.sim.lockstep import Lockstep

ROOT = Path(__file__).resolve().parents[1]
LANDED = ("landed", "failsafe landing")


def test_a_session_of_three_lockstep_trials_is_a_three_row_csv(tmp_path: Path) -> None:
    flights = tmp_path / "flights"
    store = SessionStore(flights)
    session = store.start("P07", "smooth", arm_length_m=0.62)
    base = [0.0]
    run: list[Lockstep] = []
    cfg = replace(Lockstep("palm-landing").cfg, **{"daemon.flightlog_dir": str(flights)})

    def run_record(kind: Kind, stamp: str, tags: Any) -> dict[str, Any]:
        session = None if tags is None else dict(tags)
        return run_msg(run[-1].cfg if run else cfg, mode="lockstep", log_kind=kind.value,
                       log_started_utc=stamp, session=session)  # fmt: skip

    logs = FlightLogs(
        cfg, run_msg=run_record, next_trial=store.next_trial,
        clock=lambda: base[0] + (run[-1].now if run else 0.0), background=False,
    )  # fmt: skip
    for seed in (1, 2, 3):
        r = Lockstep("palm-landing", seed=seed)
        run.append(r)
        r.log = logs  # the Station's records go to the daemon's writer
        res = r.run()
        assert res.final_state == "landed_on_palm", res.final_state
        base[0] += r.now + 10.0  # the next flight begins later on the same clock
    logs.close()
    names = sorted(p.name for p in flights.glob("flight-*.mcap"))
    assert [n[-14:] for n in names] == ["-P07-t001.mcap", "-P07-t002.mcap", "-P07-t003.mcap"]
    out = tmp_path / "summary.csv"
    assert main(["session", "summary", str(flights), "--csv", str(out)]) == 0
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 3 and list(rows[0]) == list(SUMMARY_COLUMNS)
    assert [r["trial"] for r in rows] == ["1", "2", "3"]
    assert {r["session"] for r in rows} == {session.id}
    assert {(r["participant"], r["condition"]) for r in rows} == {("P07", "smooth")}
    assert all(r["outcome"] == "landed on palm" for r in rows)
    for r, name in zip(rows, names, strict=True):
        assert r["log_file"] == name
        m = compute_metrics(flights / name)  # the summary's numbers are the metrics' own
        for key in ("time_to_land_s", "stop_distance_m", "min_chest_distance_m",
                    "landing_error_m", "interventions"):  # fmt: skip
            assert r[key] == ("" if m[key] is None else str(m[key])), key
        assert float(r["time_to_land_s"]) > 0 and float(r["min_chest_distance_m"]) > 0
    # the same rows by session id from the configured directory (no DIR)
    cfg_file = tmp_path / "falconryd.yaml"
    cfg_file.write_text(f"daemon:\n  flightlog_dir: {flights}\n")
    assert main(["session", "summary", "--config", str(cfg_file), "--session", session.id]) == 0


def test_session_summary_bad_arguments_are_one_line(tmp_path: Path, capsys) -> None:
    assert main(["session", "summary", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no flight-log directory" in err
    tmp_path.joinpath("flights").mkdir()
    assert main(["session", "summary", str(tmp_path / "flights"), "--session", "X"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no trials of session 'X'" in err
    cfg_file = tmp_path / "falconryd.yaml"
    cfg_file.write_text(f"daemon:\n  flightlog_dir: {tmp_path / 'flights'}\n")
    assert main(["session", "summary", "--config", str(cfg_file)]) == 2
    assert "give --session ID or a DIR" in capsys.readouterr().err


def cli(d: DaemonProc, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "falconryd", *args, "--socket", str(d.socket)],
        capture_output=True, text=True, timeout=30, cwd=ROOT,
    )  # fmt: skip


def one_line(p: subprocess.CompletedProcess[str]) -> str:
    err = p.stderr.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def wait_for(d: DaemonProc, ok: Any, timeout: float, what: str) -> dict:
    end = time.monotonic() + timeout
    st: dict = {}
    while time.monotonic() < end:
        st = d.call("status")["result"]
        if ok(st):
            return st
        time.sleep(0.1)
    raise AssertionError(f"{what}: {st.get('state')} {st.get('daemon', {}).get('flight_log')}"
                         f"\n{d.log()[-3000:]}")  # fmt: skip


def fly_one(d: DaemonProc, trial: int) -> str:
    """One short flight (start, airborne, land); the path of its log."""
    d.wait_ready()
    d.start_flight()
    st = d.wait_state({"stay", "approach", "final"}, 20)
    fl = st["daemon"]
    assert fl["flight_log_kind"] == "flight" and fl["flight_log_trial"] == trial
    assert fl["flight_log"].endswith(f"-P07-t{trial:03d}.mcap")  # status names it
    assert fl["session"]["trials"] == trial and fl["session"]["open"]
    table = cli(d, "status").stdout  # the operator's table names the log, the session
    assert f"(flight, trial {trial})" in table and f"P07 (smooth), {trial} trial(s)" in table
    if trial == 1:  # no session change in flight: one line
        refused = cli(d, "session", "end")
        assert refused.returncode == 1 and "not while flying" in one_line(refused)
    assert d.call("land")["ok"]
    d.wait_state({"idle"}, 30)
    # the flight's log ends its tail after the landing; an idle log follows
    wait_for(d, lambda s: s["daemon"]["flight_log_kind"] == "idle", 15, "back to idle log")
    return str(fl["flight_log"])


@pytest.mark.wallclock
def test_a_daemon_session_of_two_flights_makes_two_logs(world, daemon_factory) -> None:
    d = daemon_factory(world)
    d.notify.wait_for("READY=1", 30)
    st = d.call("status")["result"]
    assert st["daemon"]["flight_log_kind"] == "idle" and "/idle-" in st["daemon"]["flight_log"]
    bad = cli(d, "session", "start", "--participant", "P 07", "--condition", "smooth")
    assert bad.returncode == 2 and "participant must be" in one_line(bad)
    assert cli(d, "session", "end").returncode == 1  # none open
    ok = cli(d, "session", "start", "--participant", "P07", "--condition", "smooth",
             "--arm-length", "0.66", "--height", "1.75")  # fmt: skip
    assert ok.returncode == 0, ok.stderr
    assert "participant P07, condition smooth" in ok.stdout and "0 trial(s); open" in ok.stdout
    again = cli(d, "session", "start", "--participant", "P08", "--condition", "paper")
    assert again.returncode == 1 and "end it first" in one_line(again)
    assert d.call("status")["result"]["user"]["arm_length_m"] == 0.66  # set for the session
    paths = [fly_one(d, 1), fly_one(d, 2)]
    end = cli(d, "session", "end")
    assert end.returncode == 0 and "2 trial(s); ended" in end.stdout, end.stderr
    rc, _ = d.terminate_and_wait(SHUTDOWN_TIMEOUT_S + 5)
    assert rc == 0, d.log()[-3000:]
    flights = d.tmp / "flights"
    assert sorted(str(p) for p in flights.glob("flight-*.mcap")) == sorted(paths)
    entries = list_logs(flights)
    assert [e.trial for e in entries] == [1, 2]
    # landed (a loaded host's loop stall may put a failsafe on the way: said so)
    assert all(e.outcome in LANDED and not e.truncated for e in entries), entries
    for e in entries:  # each stands alone: the config with the session's user, the tags
        from falconryd.flightlog.reader import load_log

        log = load_log(e.path)
        assert log.run["config"]["user"]["arm_length_m"] == 0.66
        assert log.channel("/session").messages[0]["condition"] == "smooth"
    listed = subprocess.run([sys.executable, "-m", "falconryd", "log", "list", str(flights)],
                            capture_output=True, text=True, timeout=30)  # fmt: skip
    assert listed.returncode == 0, listed.stderr
    lines = listed.stdout.splitlines()
    assert len(lines) == 3 and all("P07" in ln and " land" in ln for ln in lines[1:]), lines
    as_json = subprocess.run(
        [sys.executable, "-m", "falconryd", "log", "list", str(flights), "--all", "--json"],
        capture_output=True, text=True, timeout=30,
    )  # fmt: skip
    kinds = [e["kind"] for e in json.loads(as_json.stdout)]
    assert kinds.count("flight") == 2 and kinds.count("idle") >= 3
    assert "flight log retention" not in d.log()  # far below 5 GB: nothing deleted
