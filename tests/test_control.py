"""The control socket protocol: commands, bad input, concurrency, urgency, permissions."""

from __future__ import annotations

import asyncio
import json
import os
import stat

import pytest

from falconryd.control import ControlError, ControlServer, arequest, request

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


async def test_estop_is_served_ahead_of_a_blocked_command(served):
    _server, rec, path = served
    rec.release.clear()  # "start" will hang until released
    r1, w1 = await open_conn(path)
    w1.write(b'{"cmd": "start"}\n{"cmd": "status"}\n')
    await w1.drain()
    while "start" not in rec.calls:
        await asyncio.sleep(0.01)
    r2, w2 = await open_conn(path)
    w2.write(b'{"cmd": "land"}\n')  # queued behind start
    await w2.drain()
    r3, w3 = await open_conn(path)
    estop = await ask(r3, w3, b'{"cmd": "estop"}')
    assert estop["ok"] is True and estop["result"]["did"] == "estop"
    assert rec.calls == ["start", "estop"]  # ahead of the queued status and land
    rec.release.set()
    assert json.loads(await asyncio.wait_for(r1.readline(), 5))["result"]["did"] == "start"
    assert json.loads(await asyncio.wait_for(r1.readline(), 5))["result"]["did"] == "status"
    assert json.loads(await asyncio.wait_for(r2.readline(), 5))["result"]["did"] == "land"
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
