"""The live view: a simulated flight served over the Foxglove WebSocket protocol.

An independent client (the `websockets` package, speaking the ws-protocol
`foxglove.websocket.v1` messages; foxglove-sdk's server names the subprotocol
`foxglove.sdk.v1`, so the client offers both) subscribes to the scene while a
lockstep flight runs paced to real time. A second viewer that never reads must
not hold anything up: its messages are dropped, the flight and the first viewer
go on.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import socket
import struct
import threading
import time
from pathlib import Path
from typing import Any

import pytest
import websockets

from falconryd.config import LiveSettings
from falconryd.flightlog.foxglove import SCENE_TOPIC
from falconryd.flightlog.live import LiveError, LiveView
from falconryd.flightlog.reader import load_log
from falconryd.sim.lockstep import Lockstep

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]
pytestmark = pytest.mark.realtime


async def _subscribe(ws: Any, topics: list[str], timeout_s: float = 10.0) -> dict[int, str]:
    """Wait for the server to advertise `topics`; subscribe; subscription id → topic."""
    chans: dict[str, int] = {}
    deadline = time.monotonic() + timeout_s
    while not all(t in chans for t in topics):
        msg = await asyncio.wait_for(ws.recv(), max(0.1, deadline - time.monotonic()))
        if isinstance(msg, str):
            m = json.loads(msg)
            if m.get("op") == "advertise":
                chans.update({c["topic"]: c["id"] for c in m["channels"]})
    subs = {i + 1: t for i, t in enumerate(topics)}
    await ws.send(
        json.dumps(
            {
                "op": "subscribe",
                "subscriptions": [{"id": i, "channelId": chans[t]} for i, t in subs.items()],
            }
        )
    )
    return subs


def _data(frame: bytes) -> tuple[int, int, bytes]:
    """A MessageData frame: (subscription id, log time ns, payload)."""
    assert frame[0] == 0x01
    sub, ns = struct.unpack_from("<IQ", frame, 1)
    return sub, ns, frame[13:]


def test_a_viewer_receives_the_scene_at_10_hz_during_a_flight_and_a_stuck_one_is_dropped(
    tmp_path: Path,
) -> None:
    run = Lockstep("palm-landing", seed=2, log_path=tmp_path / "f.mcap")
    view = LiveView(
        LiveSettings(enabled=True, port=0), epoch_offset_ns=run.recorder.epoch_offset_ns
    )
    run.recorder.add_live(view)
    url = f"ws://127.0.0.1:{view.port}"
    connected = threading.Event()
    done = threading.Event()
    out: dict[str, Any] = {}

    async def viewers() -> None:
        fast = await websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None)
        # The stuck viewer: a 4 kB receive buffer, and its client library stops reading after
        # one queued frame — the server's queue for it fills within the first second.
        raw = socket.create_connection(("127.0.0.1", view.port))
        raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        stuck = await websockets.connect(
            url, subprotocols=SUBPROTOCOLS, sock=raw, max_queue=1, max_size=None
        )
        # The scene is advertised once the first /scene message passed the tap.
        await _subscribe(fast, [SCENE_TOPIC])
        await _subscribe(stuck, [SCENE_TOPIC, "/mocap/bodies", "/foxglove/tf"])
        connected.set()
        got: list[tuple[float, int, bytes]] = []
        while not done.is_set():
            try:
                frame = await asyncio.wait_for(fast.recv(), 0.5)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:  # the run ended: the server stopped
                break
            if isinstance(frame, bytes):
                _, ns, payload = _data(frame)
                got.append((time.monotonic(), ns, payload))
        out["fast"] = got
        out["fast_end"] = time.monotonic()
        n = 0
        try:  # what the stuck viewer still gets: at most its backlog
            while True:
                frame = await asyncio.wait_for(stuck.recv(), 1.0)
                n += isinstance(frame, bytes)
        except (TimeoutError, websockets.ConnectionClosed):
            pass
        out["stuck"] = n
        await fast.close()
        await stuck.close()

    client = threading.Thread(target=lambda: asyncio.run(viewers()), daemon=True)
    client.start()
    wall0: list[float] = []

    def paced(t: float, st: dict[str, Any]) -> None:
        # Real time, as `falconryd sim --lockstep --live` runs; the viewers join at the start.
        if not wall0:
            assert connected.wait(20.0), "viewers did not subscribe"
            wall0.append(time.monotonic() - t)
        time.sleep(max(0.0, wall0[0] + t - time.monotonic()))

    try:
        result = run.run(paced)
        run_end = time.monotonic()
    finally:
        done.set()
        client.join(30.0)
        view.close()
    assert result.passed, result.checks
    fast = out["fast"]
    assert fast, "the viewer received no scene"
    stamps = [ns for _, ns, _ in fast]
    span_s = (stamps[-1] - stamps[0]) / 1e9
    # ≥ 10 Hz in flight time (the scene is published at 20 Hz); no wall-clock rate asserted.
    assert span_s > 10.0 and (len(stamps) - 1) / span_s >= 10.0
    assert max(b - a for a, b in itertools.pairwise(stamps)) < 0.2e9
    assert fast[len(fast) // 2][0] < run_end  # live: received while the flight went on
    scene = json.loads(fast[len(fast) // 2][2])
    assert {"drone", "chest", "palm"} <= {e["id"] for e in scene["entities"]}
    # The same stamps as the flight log's (one clock, Unix epoch).
    log = load_log(tmp_path / "f.mcap")
    log_ns = {round(t * 1e9) + view.epoch_offset_ns for t in log.channel(SCENE_TOPIC).t}
    assert set(stamps) <= log_ns
    offered = sum(len(log.channel(c)) for c in (SCENE_TOPIC, "/mocap/bodies", "/foxglove/tf"))
    # Its messages were dropped, not waited for: it got at most what the kernel's socket
    # buffers and the server's per-viewer backlog held (a third on an idle host; loopback
    # buffers grow with load), never everything.
    assert out["stuck"] < offered / 2


def test_a_taken_port_is_one_clear_error() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(LiveError, match=f"cannot listen on 127.0.0.1:{port}"):
            LiveView(LiveSettings(enabled=True, port=port))


def test_the_daemons_flight_log_writer_carries_the_live_view_when_enabled(tmp_path: Path) -> None:
    from falconryd.config import Config, replace
    from falconryd.flightlog.foxglove import FoxgloveTap
    from falconryd.flightlog.live import tap
    from falconryd.flightlog.recorder import Recorder

    off = tap(Recorder(tmp_path / "a.mcap"), Config())
    assert isinstance(off, FoxgloveTap) and off.live == []  # off by default
    off.close()
    cfg = replace(Config(), **{"live.enabled": True, "live.port": 0})
    rec = Recorder(tmp_path / "b.mcap")
    on = tap(rec, cfg)
    try:
        assert len(on.live) == 1 and on.live[0].epoch_offset_ns == rec.epoch_offset_ns
        assert on.live[0].address == "127.0.0.1"  # loopback unless configured
        assert on.path == rec.path
    finally:
        on.close()
