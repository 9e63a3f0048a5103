"""The systemd unit (systemd-analyze verify, no warning tolerated) and the sd_notify client."""

from __future__ import annotations

import asyncio
import logging
import os
import re
import shutil
import socket
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

from falconryd.config import Config
from falconryd.logs import JournalFormatter, syslog_priority, under_journal
from falconryd.systemd import Notifier, watchdog_loop

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "systemd" / "falconryd.service"
SYSUSERS = ROOT / "systemd" / "falconryd-sysusers.conf"
ANALYZE = shutil.which("systemd-analyze")


@pytest.fixture
def analyze() -> str:
    if ANALYZE is None:  # a failure, not a skip: the unit must be verified
        pytest.fail("systemd-analyze not found: apt-get install systemd (.ci/run does)")
    return ANALYZE


def parse_unit(text: str) -> dict[str, dict[str, list[str]]]:
    sections: dict[str, dict[str, list[str]]] = {}
    current = None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            current = sections.setdefault(line.strip("[]"), {})
            continue
        key, _, value = line.partition("=")
        current.setdefault(key.strip(), []).append(value.strip())
    return sections


def one(unit, section, key):
    values = unit[section].get(key)
    assert values, f"[{section}] {key}= missing"
    return values[-1]


def verify(tmp_path: Path, text: str, name: str = "falconryd.service") -> str:
    """Run systemd-analyze verify on `text`; returns everything it printed."""
    path = tmp_path / name
    path.write_text(text)
    proc = subprocess.run(
        [ANALYZE, "verify", str(path)], capture_output=True, text=True, timeout=60
    )
    return (proc.stdout + proc.stderr).strip() + (
        "" if proc.returncode == 0 else f"\nrc={proc.returncode}"
    )


OPERATOR = ROOT / "docs" / "operator.md"


def documented_venv() -> str:
    """The virtualenv the operator guide installs into (`python3 -m venv DIR`)."""
    m = re.search(r"^python3 -m venv (\S+)$", OPERATOR.read_text(), flags=re.M)
    assert m, "docs/operator.md no longer says where to install"
    return m.group(1)


def installed_unit_text() -> str:
    """The unit as the documented steps install it, on this machine.

    The documented venv is not on this machine; this test's venv was made the same way
    (`pip install` into a venv), so its entry point stands in for the documented one: the
    shipped ExecStart must be exactly `<documented venv>/bin/falconryd`, and verify then
    checks that pip's entry point exists and is executable.
    """
    unit = parse_unit(UNIT.read_text())
    documented = f"{documented_venv()}/bin/falconryd"
    assert one(unit, "Service", "ExecStart").split()[0] == documented
    entry = Path(sysconfig.get_path("scripts")) / "falconryd"  # what pip made here
    assert entry.is_file(), f"no pip entry point at {entry}: pip install -e '.[test]'"
    return UNIT.read_text().replace(f"ExecStart={documented} ", f"ExecStart={entry} ", 1)


def test_unit_verifies_without_any_warning(tmp_path, analyze):
    out = verify(tmp_path, installed_unit_text())
    assert out == "", f"systemd-analyze verify printed:\n{out}"


def test_verify_check_catches_typos_and_missing_executables(tmp_path, analyze):
    """The check above can fail: a typo (exit 0!) and a missing ExecStart both print warnings."""
    typo = installed_unit_text().replace("Type=notify", "Type=notfy")
    assert "notfy" in verify(tmp_path, typo)
    missing = installed_unit_text().replace(
        "ExecStart=", "ExecStart=/nonexistent/falconryd-missing ", 1
    )
    assert verify(tmp_path, missing, "other.service") != ""


def test_unit_has_what_the_issue_asks():
    unit = parse_unit(UNIT.read_text())
    svc = unit["Service"]
    assert one(unit, "Service", "Type") == "notify"
    assert int(one(unit, "Service", "WatchdogSec")) >= 2
    assert one(unit, "Service", "Restart") == "on-failure"
    assert "StartLimitIntervalSec" in unit["Unit"] and "StartLimitBurst" in unit["Unit"]
    assert "StartLimitIntervalSec" not in svc  # belongs in [Unit]
    stop = int(one(unit, "Service", "TimeoutStopSec"))
    assert stop > Config().daemon.shutdown_timeout_s + Config().flight.landing_duration_s
    assert one(unit, "Service", "User") == one(unit, "Service", "Group") == "falconryd"
    assert one(unit, "Service", "RuntimeDirectory") == "falconryd"
    assert Path(Config().daemon.control_socket).parent == Path("/run/falconryd")
    for key in ("NoNewPrivileges", "ProtectHome", "PrivateTmp"):
        assert one(unit, "Service", key) == "yes"
    assert one(unit, "Service", "ProtectSystem") == "strict"
    assert one(unit, "Service", "CapabilityBoundingSet") == ""
    assert set(one(unit, "Service", "RestrictAddressFamilies").split()) == {
        "AF_UNIX",
        "AF_INET",
        "AF_INET6",
        "AF_NETLINK",
    }
    assert one(unit, "Service", "DevicePolicy") == "closed"
    assert any("usb" in v for v in svc["DeviceAllow"])
    assert one(unit, "Service", "SupplementaryGroups") == "plugdev"
    assert "--config /etc/falconryd/falconryd.yaml" in one(unit, "Service", "ExecStart")
    # the flight-log directory is writable under ProtectSystem=strict via StateDirectory=
    assert Config().daemon.flightlog_dir.startswith(
        "/var/lib/" + one(unit, "Service", "StateDirectory")
    )


def test_unit_points_at_our_docs_and_runs_at_the_documented_priority():
    unit = parse_unit(UNIT.read_text())
    docs = one(unit, "Unit", "Documentation").split()
    guide = OPERATOR.read_text()
    assert "install -D -m 0644 -t /usr/share/doc/falconryd docs/*.md" in guide
    for uri in docs:  # each one a page of ours, where the guide installs them
        assert uri.startswith("file:/usr/share/doc/falconryd/"), uri
        assert (ROOT / "docs" / Path(uri).name).is_file(), uri
    assert one(unit, "Service", "CPUSchedulingPolicy") == "fifo"
    prio = one(unit, "Service", "CPUSchedulingPriority")
    assert f"chrt -f {prio}" in guide and "`CPUSchedulingPolicy=fifo`" in guide


def test_sysusers_declares_the_units_user():
    """verify does not check User=; the shipped sysusers.d file must create exactly that user."""
    unit = parse_unit(UNIT.read_text())
    fields = [ln.split() for ln in SYSUSERS.read_text().splitlines() if ln.startswith("u ")]
    assert [f[1] for f in fields] == [one(unit, "Service", "User")]
    sysusers = shutil.which("systemd-sysusers")
    if sysusers:
        proc = subprocess.run(
            [sysusers, "--dry-run", str(SYSUSERS)], capture_output=True, text=True, timeout=30
        )
        assert proc.returncode == 0, proc.stderr
        assert "Failed" not in proc.stderr and "ignoring" not in proc.stderr.lower()


# ---------------------------------------------------------------------- sd_notify


@pytest.fixture(params=["path", "abstract"])
def notify_socket(request, tmp_path):
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if request.param == "path":
        addr = str(tmp_path / "notify.sock")
        sock.bind(addr)
        name = addr
    else:
        tag = f"falconryd-test-{os.getpid()}-{id(sock)}"
        sock.bind(b"\0" + tag.encode())
        name = "@" + tag
    sock.settimeout(2)
    yield sock, name
    sock.close()


def test_notify_messages_reach_the_socket(notify_socket):
    sock, name = notify_socket
    n = Notifier({"NOTIFY_SOCKET": name})
    assert n.enabled
    assert n.ready("mocap and radio up")
    assert sock.recv(4096) == b"READY=1\nSTATUS=mocap and radio up"
    n.status("flying\nsecond line")
    assert sock.recv(4096) == b"STATUS=flying second line"
    n.watchdog()
    assert sock.recv(4096) == b"WATCHDOG=1"
    n.stopping("landing")
    assert sock.recv(4096) == b"STOPPING=1\nSTATUS=landing"
    n.close()


def test_notify_is_a_noop_without_systemd_and_survives_a_dead_socket(tmp_path):
    assert Notifier({}).ready() is False
    n = Notifier({"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.ready() is False  # logged once, never raised
    assert n.watchdog() is False


def test_watchdog_interval_honours_watchdog_pid():
    assert Notifier({"WATCHDOG_USEC": "3000000"}).watchdog_s == 3.0
    mine = {"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid())}
    assert Notifier(mine).watchdog_s == 3.0
    other = {"WATCHDOG_USEC": "3000000", "WATCHDOG_PID": str(os.getpid() + 1)}
    assert Notifier(other).watchdog_s is None
    assert Notifier({"WATCHDOG_USEC": "soon"}).watchdog_s is None
    assert Notifier({"WATCHDOG_USEC": "0"}).watchdog_s is None


async def test_watchdog_loop_pings_only_while_healthy(notify_socket):
    sock, name = notify_socket
    sock.setblocking(False)
    n = Notifier({"NOTIFY_SOCKET": name, "WATCHDOG_USEC": "40000"})  # ping every 20 ms
    healthy = {"ok": True}
    task = asyncio.create_task(watchdog_loop(n, lambda now: healthy["ok"]))

    def drain() -> list[bytes]:
        out = []
        while True:
            try:
                out.append(sock.recv(4096))
            except BlockingIOError:
                return out

    await asyncio.sleep(0.25)
    pings = drain()
    assert len(pings) >= 4 and set(pings) == {b"WATCHDOG=1"}
    healthy["ok"] = False
    await asyncio.sleep(0.05)
    drain()
    await asyncio.sleep(0.25)
    assert drain() == []  # stalled: no pings
    healthy["ok"] = True
    await asyncio.sleep(0.15)
    assert drain()  # recovered
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


# ---------------------------------------------------------------------- journald logging


def _record(level: int, msg: str, exc: bool = False) -> logging.LogRecord:
    exc_info = None
    if exc:
        try:
            raise ValueError("boom")
        except ValueError:
            exc_info = sys.exc_info()
    return logging.LogRecord("falconryd.x", level, __file__, 1, msg, None, exc_info)


def test_journal_lines_carry_priority_and_no_timestamp():
    f = JournalFormatter(journal=True)
    assert f.format(_record(logging.WARNING, "mocap lost")) == "<4>falconryd.x: WARNING mocap lost"
    assert f.format(_record(logging.INFO, "up")).startswith("<6>")
    assert f.format(_record(logging.DEBUG, "x")).startswith("<7>")
    lines = f.format(_record(logging.ERROR, "task failed", exc=True)).splitlines()
    assert len(lines) > 3 and all(ln.startswith("<3>falconryd.x: ERROR ") for ln in lines)
    assert lines[-1].endswith("ValueError: boom")
    assert syslog_priority(logging.CRITICAL) == 2 and syslog_priority(logging.WARNING + 1) == 4


def test_terminal_lines_carry_a_timestamp():
    line = JournalFormatter(journal=False).format(_record(logging.INFO, "up"))
    assert re.match(r"\d{4}-\d\d-\d\d \d\d:\d\d:\d\d\.\d{3} falconryd.x: INFO up$", line)
    assert under_journal({"JOURNAL_STREAM": "8:1"}) and not under_journal({})
