"""The control socket protocol: commands, bad input, concurrency, urgency, permissions."""

from __future__ import annotations

import asyncio
import json
import os
import stat

import pytest

from falconryd.control import ControlError, ControlServer, arequest, request

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

COMMANDS = ("status", "start", "stop", "land", "estop", "reset")


class Recorder:
    """Handlers that record what was called, in order."""

    def __init__(self) -> None:
        self.calls: list[str] = []
        self.release = asyncio.Event()
        self.release.set()

    def handlers(self):
        def make(name):
            async def handler(req):
                self.calls.append(name)
                if name == "start":
                    await self.release.wait()
                if name == "land" and req.get("refuse"):
                    raise ControlError("cannot land: on the ground")
                if name == "reset" and req.get("crash"):
                    raise RuntimeError("handler bug")
                return {"did": name, "arg": req.get("arg")}

            return handler

        return {name: make(name) for name in COMMANDS}


@pytest.fixture
async def served(tmp_path):
    rec = Recorder()
    path = tmp_path / "run" / "sub" / "control.sock"  # parent dirs do not exist yet
    server = ControlServer(path, rec.handlers(), mode=0o660)
    await server.start()
    yield server, rec, path
    await server.close()


async def open_conn(path):
    return await asyncio.open_unix_connection(str(path))


async def ask(reader, writer, line: bytes) -> dict:
    writer.write(line + b"\n")
    await writer.drain()
    return json.loads(await asyncio.wait_for(reader.readline(), 5))


async def test_every_command_gets_its_response(served):
    _server, rec, path = served
    for name in COMMANDS:
        resp = await arequest(path, name, arg=7)
        assert resp == {"ok": True, "result": {"did": name, "arg": 7}}
    assert rec.calls == list(COMMANDS)


async def test_socket_mode_and_parent_dir(served):
    _server, _rec, path = served
    st = os.stat(path)
    assert stat.S_ISSOCK(st.st_mode)
    assert stat.S_IMODE(st.st_mode) == 0o660
    assert path.parent.is_dir()


async def test_other_mode_is_honoured(tmp_path):
    path = tmp_path / "c.sock"
    server = ControlServer(path, {"status": lambda r: "up"}, mode=0o600)
    await server.start()
    try:
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
        assert (await arequest(path, "status"))["result"] == "up"
    finally:
        await server.close()
    assert not path.exists()


async def test_bad_json_and_unknown_command_keep_the_connection(served):
    _server, _rec, path = served
    reader, writer = await open_conn(path)
    bad = await ask(reader, writer, b"{not json")
    assert bad["ok"] is False and "bad JSON" in bad["error"]
    arr = await ask(reader, writer, b"[1, 2]")
    assert arr["ok"] is False and "JSON object" in arr["error"]
    missing = await ask(reader, writer, b'{"id": 3}')
    assert missing == {"ok": False, "error": "missing 'cmd' (a string)", "id": 3}
    unknown = await ask(reader, writer, b'{"cmd": "fly", "id": "x"}')
    assert unknown["ok"] is False and unknown["id"] == "x"
    assert "unknown command 'fly'" in unknown["error"] and "estop" in unknown["error"]
    binary = await ask(reader, writer, b"\xff\xfe")
    assert binary["ok"] is False
    # same connection still works
    good = await ask(reader, writer, b'{"cmd": "status", "id": 9}')
    assert good["ok"] is True and good["id"] == 9
    writer.close()
    # and the server still serves new clients
    assert (await arequest(path, "status"))["ok"] is True


async def test_handler_errors_become_error_responses(served):
    _server, _rec, path = served
    refused = await arequest(path, "land", refuse=True)
    assert refused == {"ok": False, "error": "cannot land: on the ground"}
    crashed = await arequest(path, "reset", crash=True)
    assert crashed["ok"] is False and "handler bug" in crashed["error"]
    assert (await arequest(path, "status"))["ok"] is True


async def test_overlong_line_closes_only_that_connection(served):
    _server, _rec, path = served
    reader, writer = await open_conn(path)
    writer.write(b'{"cmd": "status", "pad": "' + b"x" * 70000 + b'"}\n')
    await writer.drain()
    resp = json.loads(await asyncio.wait_for(reader.readline(), 5))
    assert resp["ok"] is False and "longer than" in resp["error"]
    assert await asyncio.wait_for(reader.read(), 5) == b""  # closed
    assert (await arequest(path, "status"))["ok"] is True


async def test_several_clients_at_once(served):
    _server, rec, path = served
    conns = [await open_conn(path) for _ in range(8)]
    for i, (_, w) in enumerate(conns):
        w.write(json.dumps({"cmd": "status", "id": i}).encode() + b"\n")
        w.write(json.dumps({"cmd": "reset", "id": i + 100}).encode() + b"\n")
    for _, w in conns:
        await w.drain()
    for i, (r, w) in enumerate(conns):
        first = json.loads(await asyncio.wait_for(r.readline(), 5))
        second = json.loads(await asyncio.wait_for(r.readline(), 5))
        assert (first["id"], second["id"]) == (i, i + 100)  # order kept per connection
        w.close()
    assert rec.calls.count("status") == 8 and rec.calls.count("reset") == 8


async def test_estop_and_land_are_served_ahead_of_a_blocked_command(served):
    _server, rec, path = served
    rec.release.clear()  # "start" will hang until released
    r1, w1 = await open_conn(path)
    w1.write(b'{"cmd": "start"}\n{"cmd": "status"}\n')
    await w1.drain()
    while "start" not in rec.calls:
        await asyncio.sleep(0.01)
    r2, w2 = await open_conn(path)
    land = await ask(r2, w2, b'{"cmd": "land"}')  # urgent: not behind start
    assert land["ok"] is True and land["result"]["did"] == "land"
    r3, w3 = await open_conn(path)
    estop = await ask(r3, w3, b'{"cmd": "estop"}')
    assert estop["ok"] is True and estop["result"]["did"] == "estop"
    assert rec.calls == ["start", "land", "estop"]  # ahead of the queued status
    rec.release.set()
    assert json.loads(await asyncio.wait_for(r1.readline(), 5))["result"]["did"] == "start"
    assert json.loads(await asyncio.wait_for(r1.readline(), 5))["result"]["did"] == "status"
    for w in (w1, w2, w3):
        w.close()


async def test_stale_socket_is_replaced_but_a_live_one_is_not(tmp_path):
    path = tmp_path / "c.sock"
    first = ControlServer(path, {"status": lambda r: 1})
    await first.start()
    second = ControlServer(path, {"status": lambda r: 2})
    with pytest.raises(ControlError, match="another falconryd is listening"):
        await second.start()
    await first.close()
    # a socket file left behind by a killed daemon
    import socket as _s

    s = _s.socket(_s.AF_UNIX, _s.SOCK_STREAM)
    s.bind(str(path))
    s.close()
    await second.start()
    try:
        assert (await arequest(path, "status"))["result"] == 2
    finally:
        await second.close()


async def test_not_a_socket_is_refused(tmp_path):
    path = tmp_path / "c.sock"
    path.write_text("hello")
    with pytest.raises(ControlError, match="not a socket"):
        await ControlServer(path, {}).start()


def test_client_daemon_not_running(tmp_path):
    with pytest.raises(ControlError, match="falconryd is not running") as info:
        request(tmp_path / "nothing.sock", "status")
    assert "\n" not in str(info.value)


# ---------------------------------------------------------------------- hostile clients


async def test_deep_nesting_huge_numbers_and_nan_get_error_replies(served):
    server, _rec, path = served
    reader, writer = await open_conn(path)
    deep = b'{"cmd": "status", "x": ' + b"[" * 30000 + b"]" * 30000 + b"}"
    resp = await ask(reader, writer, deep)
    assert resp["ok"] is False and "nests too deep" in resp["error"]
    nine = b'{"cmd": "status", "x": ' + b"[" * 9 + b"]" * 9 + b"}"  # few brackets, too deep
    resp = await ask(reader, writer, nine)
    assert resp["ok"] is False and "max depth" in resp["error"]
    big = b'{"cmd": "status", "id": ' + b"7" * 5000 + b"}"
    resp = await ask(reader, writer, big)
    assert resp["ok"] is False and "number too long" in resp["error"]
    assert len(json.dumps(resp)) < 300  # the number is not echoed back
    for const in (b"NaN", b"Infinity", b"-Infinity", b"1e400"):
        raw = await _raw_ask(reader, writer, b'{"cmd": "status", "id": ' + const + b"}")
        resp = json.loads(raw, parse_constant=_no_constant)  # strict: no NaN in the reply
        assert resp["ok"] is False and "id" not in resp
    ok = await ask(reader, writer, b'{"cmd": "status", "id": 12345678901234567890}')
    assert ok["ok"] is True and ok["id"] == 12345678901234567890
    writer.close()
    assert server.errors >= 7


def _no_constant(name):
    raise AssertionError(f"reply holds {name}: not JSON")


async def _raw_ask(reader, writer, line: bytes) -> bytes:
    writer.write(line + b"\n")
    await writer.drain()
    return await asyncio.wait_for(reader.readline(), 5)


async def test_replies_are_strict_json_and_unencodable_results_are_errors(tmp_path):
    class Loop:
        def __repr__(self):
            raise RuntimeError("no repr either")

    circular: list = []
    circular.append(circular)
    handlers = {
        "status": lambda r: {"x": float("nan"), "y": [1.0, float("inf")], "z": 2.5},
        "stop": lambda r: circular,
        "reset": lambda r: Loop(),
    }
    path = tmp_path / "c.sock"
    server = ControlServer(path, handlers)
    await server.start()
    try:
        reader, writer = await open_conn(path)
        raw = await _raw_ask(reader, writer, b'{"cmd": "status", "id": 1}')
        resp = json.loads(raw, parse_constant=_no_constant)
        assert resp == {"ok": True, "result": {"x": None, "y": [1.0, None], "z": 2.5}, "id": 1}
        for cmd in (b"stop", b"reset"):
            raw = await _raw_ask(reader, writer, b'{"cmd": "' + cmd + b'", "id": 2}')
            resp = json.loads(raw)
            assert resp["ok"] is False and "internal error" in resp["error"] and resp["id"] == 2
        assert (await ask(reader, writer, b'{"cmd": "status"}'))["ok"] is True
        writer.close()
    finally:
        await server.close()


async def test_pipelined_flood_that_never_reads_is_dropped_and_starves_no_one(served):
    """The issue's attack: one client pipelines 42k `status` lines and never reads."""
    server, rec, path = served
    _flood_r, flood_w = await open_conn(path)
    line = b'{"cmd": "status"}\n'
    flood_w.write(line * 42_000)  # not drained on purpose: the kernel buffer fills

    # Meanwhile others are served (generous bounds: a loaded 2-core CI box; bench/ measures).
    latencies = []
    for _ in range(20):
        t0 = asyncio.get_running_loop().time()
        r, w = await open_conn(path)
        assert (await ask(r, w, b'{"cmd": "status"}'))["ok"] is True
        estop = await ask(r, w, b'{"cmd": "estop"}')
        assert estop["ok"] is True
        latencies.append(asyncio.get_running_loop().time() - t0)
        w.close()
        await asyncio.sleep(0.05)
    assert max(latencies) < 2.0, latencies
    # the flood is rate limited, then dropped for not reading its replies
    for _ in range(200):
        if server.dropped:
            break
        await asyncio.sleep(0.05)
    assert server.dropped == 1 and server.rate_limited > 0
    assert rec.calls.count("status") < 2_000  # nowhere near 42k handled
    flood_w.transport.abort()


async def test_rate_limit_answers_at_once_and_recovers():
    bucket_clock = [0.0]
    from falconryd.control import ORDINARY_LIMIT, TokenBucket

    bucket = TokenBucket(ORDINARY_LIMIT, bucket_clock[0])
    granted = sum(bucket.take(0.0) for _ in range(1000))
    assert granted == ORDINARY_LIMIT.burst
    assert not bucket.take(0.0)
    assert bucket.take(1.0 / ORDINARY_LIMIT.per_s)  # one token back after one period
    assert not bucket.take(1.0 / ORDINARY_LIMIT.per_s)
    assert sum(bucket.take(100.0) for _ in range(1000)) == ORDINARY_LIMIT.burst  # capped


async def test_ordinary_commands_are_taken_round_robin(served):
    """Two clients with queued work alternate; a long queue does not delay a short one."""
    _server, rec, path = served
    rec.release.clear()  # the first start blocks the worker while both queues fill
    ra, wa = await open_conn(path)
    wa.write(b'{"cmd": "start"}\n' + b'{"cmd": "status"}\n' * 10)
    await wa.drain()
    while "start" not in rec.calls:
        await asyncio.sleep(0.01)
    rb, wb = await open_conn(path)
    wb.write(b'{"cmd": "reset"}\n')
    await wb.drain()
    await asyncio.sleep(0.1)
    rec.release.set()
    assert json.loads(await asyncio.wait_for(rb.readline(), 5))["result"]["did"] == "reset"
    assert rec.calls[:3] == ["start", "status", "reset"]  # B's one request went second
    for _ in range(11):
        await asyncio.wait_for(ra.readline(), 5)
    wa.close()
    wb.close()


async def test_two_hundred_concurrent_clients_all_connect_and_are_answered(served):
    _server, _rec, path = served

    async def one(i):
        r, w = await open_conn(path)
        resp = await ask(r, w, json.dumps({"cmd": "status", "id": i}).encode())
        w.close()
        return resp["id"]

    ids = await asyncio.gather(*(one(i) for i in range(200)))
    assert sorted(ids) == list(range(200))
