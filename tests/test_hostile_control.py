"""The control-socket attacks of issue 12, replayed against a real `falconryd run` process.

A real world process (fake Motive over NatNet, a Crazyflie over CRTP/UDP) and
a real daemon; the attacker speaks to the daemon's real unix socket. Latency
bounds here are generous (a loaded 2-core CI machine); the 50 ms figure is
measured by `bench/control_flood.py`.
"""

from __future__ import annotations

import json
import socket
import threading
import time

import pytest
from test_daemon import DaemonProc, world  # noqa: F401  (the module-scoped world fixture)

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

GENEROUS_S = 1.0  # land/estop answer bound under flood on a busy CI box (bench: < 50 ms)


@pytest.fixture
def daemon(world, tmp_path):  # noqa: F811
    d = DaemonProc(tmp_path, world)
    try:
        d.notify.wait_for("READY=1", 30)
        yield d
    finally:
        d.close()


def _rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise AssertionError("no VmRSS")


def _raw(path, line: bytes, timeout: float = 5.0) -> bytes:
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout)
        s.connect(str(path))
        s.sendall(line + b"\n")
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
        return buf


def _flood(path, stop: threading.Event) -> None:
    """Pipeline 42k `status` lines and never read a reply."""
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(str(path))
    try:
        s.sendall(b'{"cmd": "status"}\n' * 42_000)
        stop.wait(30)
    except OSError:
        pass  # dropped by the daemon: what we want
    finally:
        s.close()


def test_flood_in_flight_land_is_prompt_and_the_drone_lands(daemon):
    d = daemon
    d.wait_ready()  # every pre-flight check passes (the estimator has converged)
    d.start_flight()
    d.wait_state({"stay", "approach", "final"}, 20)
    rss0 = _rss_kb(d.proc.pid)
    stop = threading.Event()
    flooders = [threading.Thread(target=_flood, args=(d.socket, stop)) for _ in range(2)]
    for t in flooders:
        t.start()
    try:
        time.sleep(0.5)  # the floods are in
        lat = []
        for _ in range(10):
            t0 = time.monotonic()
            assert d.call("status", timeout_s=5)["ok"]
            lat.append(time.monotonic() - t0)
        t0 = time.monotonic()
        land = d.call("land", timeout_s=5)
        land_s = time.monotonic() - t0
        assert land["ok"], land
        assert land_s < GENEROUS_S, land_s
        assert max(lat) < GENEROUS_S, lat
        st = d.wait_state({"idle"}, 20)  # landed in place and disarmed: the drone never fell
        assert st["last_fault"] is None or "estop" not in str(st["last_fault"])
        ctl = st["daemon"]["control"]
        assert ctl["dropped_clients"] >= 1 and ctl["rate_limited"] > 0, ctl
        assert _rss_kb(d.proc.pid) - rss0 < 50_000  # kB: the floods are not buffered
    finally:
        stop.set()
        for t in flooders:
            t.join(10)
    log = d.log()
    assert "Traceback" not in log, log[-3000:]
    assert "dropped a client" in log
    assert "→ landing (land)" in log and "landing → idle" in log


def test_malformed_requests_and_200_clients(daemon):
    d = daemon
    deep = _raw(d.socket, b'{"cmd": "status", "x": ' + b"[" * 30000 + b"]" * 30000 + b"}")
    assert json.loads(deep) == {
        "ok": False,
        "error": "request nests too deep (more than 64 brackets)",
    }
    big = json.loads(_raw(d.socket, b'{"cmd": "status", "id": ' + b"9" * 5000 + b"}"))
    assert big["ok"] is False and "number too long" in big["error"]
    nan = _raw(d.socket, b'{"cmd": "status", "id": NaN}')
    strict = {"parse_constant": lambda c: pytest.fail(f"{c} in a reply")}
    nan_reply = json.loads(nan, **strict)
    assert nan_reply == {"ok": False, "error": "NaN is not JSON"}  # no id echoed
    status = _raw(d.socket, b'{"cmd": "status", "id": 1}')
    assert json.loads(status, **strict)["ok"] is True

    # 200 clients connect at once: none is refused, every one is answered
    results: list[bool] = []
    barrier = threading.Barrier(200)

    def one() -> None:
        barrier.wait(10)
        try:
            results.append(json.loads(_raw(d.socket, b'{"cmd": "status"}', timeout=20))["ok"])
        except OSError as exc:
            results.append(False)
            print("client failed:", exc)

    threads = [threading.Thread(target=one) for _ in range(200)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert results.count(True) == 200, results.count(False)
    assert d.call("status")["ok"]
    assert "Traceback" not in d.log()
