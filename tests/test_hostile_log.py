"""The flight log is never silently lost: the issue's attacks against a real `falconryd run`.

Read-only log directory → `start` refused, named in status; SIGKILL in flight →
the file opens in the standard `mcap` reader; a full disk (RLIMIT_FSIZE → EFBIG)
in flight → the flight goes on, status and the journal say so, and the file
keeps what was flushed, readable.
"""

from __future__ import annotations

import resource
import signal
import time

import pytest
from mcap.reader import make_reader
from test_daemon import DaemonProc, world  # noqa: F401  (the module-scoped world fixture)

from falconryd.flightlog.reader import load_log

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)


@pytest.fixture
def daemon_in(world, tmp_path):  # noqa: F811
    made: list[DaemonProc] = []

    def make(prepare=None) -> DaemonProc:
        sub = tmp_path / f"d{len(made)}"
        sub.mkdir()
        if prepare is not None:
            prepare(sub)
        d = DaemonProc(sub, world)
        made.append(d)
        d.notify.wait_for("READY=1", 30)
        return d

    yield make
    for d in made:
        d.close()


def _mcap_messages(path) -> int:
    with path.open("rb") as f:
        return sum(1 for _ in make_reader(f).iter_messages())


def test_unwritable_log_dir_refuses_start_and_says_why(daemon_in):
    # The daemon runs as root here, which ignores file modes: a regular file where the
    # directory should be is unwritable for anyone.
    d = daemon_in(lambda sub: (sub / "flights").write_text("not a directory"))
    st = d.call("status")["result"]
    assert st["daemon"]["flight_log"] is None
    assert "flights" in st["daemon"]["flight_log_error"]
    refused = d.call("start")
    assert refused["ok"] is False
    # the pre-flight gate names the failed check in the operator's words
    assert refused["error"].startswith("not ready to fly: ") and "no flight log" in refused["error"]
    assert d.call("status")["result"]["state"] == "idle"
    log = d.log()
    assert "flight log disabled" in log and "Traceback" not in log


def test_sigkill_in_flight_leaves_a_log_the_standard_reader_opens(daemon_in):
    d = daemon_in()
    d.wait_ready()  # every pre-flight check passes (the estimator has converged)
    d.start_flight()
    d.wait_state({"stay", "approach", "final"}, 20)
    time.sleep(1.5)  # a few flushes (every 0.5 s)
    path = d.call("status")["result"]["daemon"]["flight_log"]
    d.proc.send_signal(signal.SIGKILL)
    d.proc.wait(10)
    from pathlib import Path

    n = _mcap_messages(Path(path))
    log = load_log(path)
    assert log.truncated and n == sum(len(c) for c in log.channels.values())
    assert len(log.channel("/scene")) > 100 and log.has("/flight/state")


def test_full_disk_in_flight_keeps_flying_and_says_so(daemon_in):
    d = daemon_in()
    limit = 150_000  # bytes per file: the flight log hits it within seconds
    resource.prlimit(d.proc.pid, resource.RLIMIT_FSIZE, (limit, limit))
    d.wait_ready()  # every pre-flight check passes (the estimator has converged)
    d.start_flight()
    d.wait_state({"stay", "approach", "final"}, 20)
    end = time.monotonic() + 30
    st = d.call("status")["result"]
    while st["daemon"]["flight_log_error"] is None and time.monotonic() < end:
        time.sleep(0.2)
        st = d.call("status")["result"]
    assert st["daemon"]["flight_log_error"] is not None, "the log never filled"
    assert "File too large" in st["daemon"]["flight_log_error"]
    assert st["state"] not in {"idle", "estop"}  # still flying: the log is not a reason to fall
    time.sleep(1.0)
    assert d.call("status")["result"]["daemon"]["flight_log_lost"] > 0
    assert d.call("land")["ok"]
    d.wait_state({"idle"}, 20)
    from pathlib import Path

    path = Path(st["daemon"]["flight_log"])
    assert path.stat().st_size <= limit
    assert _mcap_messages(path) > 100  # what was flushed before, in the standard reader
    log = d.log()
    assert log.count("flight log lost") == 1 and "Traceback" not in log
    assert "landing → idle" in log
