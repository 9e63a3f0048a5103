"""The control CLI as a real process against a live control socket served by the daemon's code."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from falconryd.cli import main
from falconryd.config import config_from_mapping
from falconryd.daemon import Daemon

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "falconryd"]


def inproc(capsys, *args: str) -> subprocess.CompletedProcess:
    """The CLI's main() in this process (argparse errors included), output captured."""
    capsys.readouterr()
    try:
        rc = main(list(args))
    except SystemExit as exc:
        rc = int(exc.code or 0)
    out = capsys.readouterr()
    return subprocess.CompletedProcess(args, rc, out.out, out.err)


def cli(*args: str, timeout: float = 20) -> subprocess.CompletedProcess:
    return subprocess.run(
        [*CLI, *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )


class Served:
    """A Daemon object (not running its flight tasks) whose control server runs in a thread."""

    def __init__(self, tmp: Path) -> None:
        self.socket = tmp / "ctl" / "control.sock"
        cfg = config_from_mapping(
            {
                "radio": {"uri": "udp://127.0.0.1:9"},
                "daemon": {
                    "control_socket": str(self.socket),
                    "flightlog_dir": str(tmp / "flights"),
                },
            }
        )
        self.loop = asyncio.new_event_loop()
        self.daemon = Daemon(cfg, test_hooks=False)
        self.started = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        assert self.started.wait(10), "control server did not start"

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)

        async def main() -> None:
            await self.daemon.control.start()
            self.started.set()
            self._stop = asyncio.Event()
            await self._stop.wait()
            await self.daemon.control.close()

        self.loop.run_until_complete(main())

    def close(self) -> None:
        if self.thread.is_alive():
            self.loop.call_soon_threadsafe(self._stop.set)
            self.thread.join(10)
        if self.daemon.recorder is not None:
            self.daemon.recorder.close()


@pytest.fixture
def served(tmp_path):
    s = Served(tmp_path)
    yield s
    s.close()


def one_line_error(proc: subprocess.CompletedProcess) -> str:
    err = proc.stderr.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


@pytest.mark.parametrize("cmd", ["status", "estop"])
def test_daemon_not_running_is_one_line_and_exit_1(tmp_path, cmd):
    proc = cli(cmd, "--socket", str(tmp_path / "none.sock"))
    assert proc.returncode == 1
    err = one_line_error(proc)
    assert "falconryd is not running" in err and "none.sock" in err


def test_status_json_and_table(served):
    proc = cli("status", "--json", "--socket", str(served.socket))
    assert proc.returncode == 0, proc.stderr
    st = json.loads(proc.stdout)
    assert st["state"] == "idle"
    assert st["daemon"]["ready"] is False and "radio" in st["daemon"]["waiting_for"]
    assert set(st["bodies"]) == {"drone", "palm", "chest"}
    assert st["link"]["connected"] is False
    table = cli("status", "--socket", str(served.socket))
    assert table.returncode == 0
    lines = table.stdout.splitlines()
    assert lines[0].split()[:2] == ["state", "idle"]
    for key in ("state", "gesture", "link", "mocap", "drone", "palm", "chest", "daemon"):
        assert key in table.stdout
    assert any(ln.split()[:2] == ["battery", "ok,"] for ln in lines)  # the watch's level
    assert "waiting for" in table.stdout


def test_commands_and_refusals(served, capsys):
    s = str(served.socket)
    start = inproc(capsys, "start", "--socket", s)
    assert start.returncode == 1
    assert "start refused" in one_line_error(start) and "not ready" in start.stderr
    land = inproc(capsys, "land", "--socket", s)  # not legal on the ground
    assert land.returncode == 1
    assert one_line_error(land) == (
        "falconryd: land refused: cannot land now: the drone is on the ground, disarmed; it is "
        "not flying. Possible now: start (take off); estop (cut the motors)"
    )
    estop = inproc(capsys, "estop", "--socket", s)
    assert estop.returncode == 0, estop.stderr
    assert estop.stdout.strip() == "estop: idle → estop"
    assert served.daemon.core.pilot.state.value == "estop"
    reset = inproc(capsys, "reset", "--socket", s, "--json")
    assert reset.returncode == 0
    assert json.loads(reset.stdout)["state"] == "idle"
    stop = inproc(capsys, "stop", "--socket", s)
    assert stop.returncode == 1 and "stop refused" in stop.stderr


def test_socket_from_config_file(served, tmp_path, capsys):
    cfg = tmp_path / "f.yaml"
    cfg.write_text(f"daemon:\n  control_socket: {served.socket}\n")
    proc = inproc(capsys, "status", "--json", "--config", str(cfg))
    assert proc.returncode == 0 and json.loads(proc.stdout)["state"] == "idle"


def _sigint_as_on_a_terminal() -> None:
    # A suite started in the background by a non-interactive shell (`cmd &`) inherits SIGINT
    # ignored, and Python then leaves it ignored: Ctrl-C could never reach the child. The
    # test is of a user's terminal, where SIGINT has its default action.
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_status_watch_refreshes_until_interrupted(served):
    p = subprocess.Popen(
        [*CLI, "status", "--watch", "0.2", "--json", "--socket", str(served.socket)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
        preexec_fn=_sigint_as_on_a_terminal,
    )
    lines = [p.stdout.readline() for _ in range(3)]
    uptimes = [json.loads(x)["daemon"]["uptime_s"] for x in lines]
    assert uptimes == sorted(uptimes) and uptimes[-1] > uptimes[0]
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=20)  # draining stdout meanwhile
    assert p.returncode == 0
    assert "Traceback" not in err


def test_status_watch_ends_with_exit_1_when_the_daemon_goes(served):
    p = subprocess.Popen(
        [*CLI, "status", "--watch", "0.1", "--socket", str(served.socket)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )
    assert "state" in p.stdout.readline()
    served.close()
    t0 = time.monotonic()
    _, err = p.communicate(timeout=30)  # draining stdout meanwhile
    assert p.returncode == 1
    assert time.monotonic() - t0 < 15  # it polls every 0.1 s; generous for a loaded machine
    err = err.strip()
    assert "Traceback" not in err and "falconryd is not running" in err


def test_bad_arguments_and_config_errors(tmp_path, capsys):
    bad = inproc(capsys, "status", "--watch", "0")
    assert bad.returncode == 2 and "positive number of seconds" in bad.stderr
    missing = inproc(capsys, "run", "--config", str(tmp_path / "missing.yaml"))
    assert missing.returncode == 2
    assert "file not found" in missing.stderr and "Traceback" not in missing.stderr
    typo = tmp_path / "typo.yaml"
    typo.write_text("daemon:\n  tick_hz: fast\n")
    wrong = inproc(capsys, "run", "--config", str(typo))
    assert wrong.returncode == 2 and "daemon.tick_hz" in wrong.stderr
