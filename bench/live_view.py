"""What the Foxglove channels and the live view cost the daemon's loop (python3 bench/live_view.py).

Flies one lockstep palm landing to get a flight's messages, then replays the
project's channels (not the derived /foxglove/* ones) in real time, as the
daemon's loop writes them, through five set-ups:

    recorder             Recorder(background=True) alone (the daemon before issue 13)
    + foxglove           FoxgloveTap around it (the /foxglove/* channels derived and written)
    + live, no viewer    and a LiveView nobody is connected to
    + live, 1 viewer     one WebSocket viewer subscribed to everything, reading
    + live, stuck viewer and a second viewer subscribed to everything that never reads

For each it prints the wall time of one `write()` on the loop's thread (p50,
p99, p99.9, max, calls over 1 ms), the loop time spent writing per second of
flight, and what the viewers got. The tick, the setpoints and the mocap
callbacks share that thread, so this is the time taken from them.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import socket
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import websockets

from falconryd.config import Config, LiveSettings
from falconryd.flightlog.foxglove import FoxgloveTap
from falconryd.flightlog.live import LiveView
from falconryd.flightlog.reader import load_log
from falconryd.flightlog.recorder import Recorder
from falconryd.sim.lockstep import run_scenario

SUBPROTOCOLS = ["foxglove.websocket.v1", "foxglove.sdk.v1"]


def _messages(seconds: float) -> list[tuple[float, str, dict]]:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "f.mcap"
        run_scenario("palm-landing", seed=1, log_path=path)
        log = load_log(path)
    out = []
    for name, ch in log.channels.items():
        if name.startswith("/foxglove/") or name in ("/truth", "/run"):
            continue
        out += [(float(t), name, m) for t, m in zip(ch.t, ch.messages, strict=True)]
    out.sort(key=lambda x: x[0])
    t0 = out[0][0]
    return [(t - t0, c, m) for t, c, m in out if t - t0 <= seconds]


class _Viewers:
    """Viewers on their own thread: one reading everything, optionally one stuck."""

    def __init__(self, port: int, stuck: bool) -> None:
        self.port, self.stuck = port, stuck
        self.ready = threading.Event()
        self.done = threading.Event()
        self.got = 0
        self.thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)
        self.thread.start()

    async def _sub(self, ws: Any) -> None:
        chans: dict[str, int] = {}
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:  # take what is advertised within 2 s
            try:
                m = await asyncio.wait_for(ws.recv(), 0.2)
            except TimeoutError:
                continue
            if isinstance(m, str) and json.loads(m).get("op") == "advertise":
                chans.update({c["topic"]: c["id"] for c in json.loads(m)["channels"]})
        subs = [{"id": i + 1, "channelId": c} for i, c in enumerate(chans.values())]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def _run(self) -> None:
        url = f"ws://127.0.0.1:{self.port}"
        fast = await websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None)
        await self._sub(fast)
        if self.stuck:
            raw = socket.create_connection(("127.0.0.1", self.port))
            raw.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            st = await websockets.connect(
                url, subprotocols=SUBPROTOCOLS, sock=raw, max_queue=1, max_size=None
            )
            await self._sub(st)
        self.ready.set()
        while not self.done.is_set():
            try:
                m = await asyncio.wait_for(fast.recv(), 0.2)
                self.got += isinstance(m, bytes)
            except TimeoutError:
                continue
            except websockets.ConnectionClosed:
                break


def _replay(msgs: list[tuple[float, str, dict]], mode: str, port: int) -> dict[str, Any]:
    cfg = Config()
    with tempfile.TemporaryDirectory() as d:
        rec = Recorder(Path(d) / "r.mcap", background=True)
        writer: Any = rec
        view = viewers = None
        if mode != "recorder":
            writer = FoxgloveTap(rec, cfg)
        if mode.startswith("+ live"):
            view = LiveView(
                LiveSettings(enabled=True, port=port), epoch_offset_ns=rec.epoch_offset_ns
            )
            writer.add_live(view)
            for t, c, m in msgs[:2000]:  # open (advertise) the channels before viewers join
                view.write(c, t, m)
            for t, c, m in msgs[:2000]:
                if c == "/scene":
                    writer.write(c, t, m)
                    break
        if mode in ("+ live, 1 viewer", "+ live, stuck viewer"):
            viewers = _Viewers(view.port, stuck=mode.endswith("stuck viewer"))
            assert viewers.ready.wait(10.0)
        # Write() on this thread, paced: the loop idles between messages, as in the daemon.
        times = np.empty(len(msgs))
        base = time.monotonic() + 0.1
        for i, (t, c, m) in enumerate(msgs):
            wait = base + t - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            s = time.perf_counter()
            writer.write(c, t, m)
            times[i] = time.perf_counter() - s
        dur = msgs[-1][0]
        if viewers is not None:
            time.sleep(0.5)
            viewers.done.set()
            viewers.thread.join(5.0)
        writer.close()
    us = times * 1e6
    return {
        "p50": np.percentile(us, 50),
        "p99": np.percentile(us, 99),
        "p999": np.percentile(us, 99.9),
        "max": us.max(),
        "over_1ms": int((us > 1000).sum()),
        "ms_per_s": times.sum() * 1e3 / dur,
        "viewer_got": None if viewers is None else viewers.got,
        "sent": None if view is None else view.sent,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="flight seconds replayed (15)")
    ap.add_argument("--port", type=int, default=0, help="live view port (0: any free)")
    args = ap.parse_args()
    msgs = _messages(args.seconds)
    print(f"{len(msgs)} messages over {msgs[-1][0]:.1f} s of flight, replayed in real time\n")
    print(f"{'set-up':<22} {'p50 µs':>7} {'p99':>7} {'p99.9':>7} {'max':>8} {'>1ms':>5} "
          f"{'loop ms/s':>9} {'viewer got':>10} {'live sent':>9}")  # fmt: skip
    for mode in ("recorder", "+ foxglove", "+ live, no viewer", "+ live, 1 viewer",
                 "+ live, stuck viewer"):  # fmt: skip
        r = _replay(msgs, mode, args.port)
        got = "" if r["viewer_got"] is None else r["viewer_got"]
        sent = "" if r["sent"] is None else r["sent"]
        print(f"{mode:<22} {r['p50']:7.1f} {r['p99']:7.1f} {r['p999']:7.1f} {r['max']:8.1f} "
              f"{r['over_1ms']:5d} {r['ms_per_s']:9.2f} {got!s:>10} {sent!s:>9}")  # fmt: skip


if __name__ == "__main__":
    main()
