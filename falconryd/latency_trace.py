"""Optional end-to-end latency trace of the running daemon: `FALCONRYD_LATENCY_TRACE=PATH`.

Off by default (nothing is stamped). When the variable names a file, the
daemon appends one CSV line per traced output:

    arrival_ns,kind,sent_ns,start_ns,call_ns

    arrival_ns  when the NatNet datagram whose data the output used arrived
                (the receiver's `datagram_received`: `MocapFrame.received_s`)
    kind        `setpoint` or `pose`
    sent_ns     when the datagram left the backend: CRTP, cflib's `send_packet`
                returned in the sender thread (for `udp://` that is the
                `socket.send`); MAVLink, `transport.sendto` returned
    start_ns    when the daemon began the work that produced it: setpoint, the
                stream tick fired; pose, the frame consumer took the frame
    call_ns     when the backend's `send_setpoint` / `send_pose` was entered

"The setpoint that used a frame" is the first setpoint sent after the frame
was ingested; its latency is `sent_ns - arrival_ns` of the newest frame
ingested before it was computed. A setpoint computed from the same newest
frame as the one before it (no new frame in between) is not traced again,
and frames superseded before any setpoint are used by none. Every forwarded
pose is traced (it is computed from its own frame).

All stamps are CLOCK_MONOTONIC (`time.monotonic_ns`), the daemon's clock.
Stamping is a tuple appended to a list (GIL-atomic from the sender thread);
a task writes the buffer once a second in an executor thread, off the loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import os
import time
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

ENV = "FALCONRYD_LATENCY_TRACE"
HEADER = "arrival_ns,kind,sent_ns,start_ns,call_ns\n"
FLUSH_PERIOD_S = 1.0
KINDS = ("setpoint", "pose")

# (arrival_ns, start_ns, call_ns): what a backend carries from send_* to the wire
Tag = tuple[int, int, int]


class LatencyTrace:
    """Buffered writer of latency records, and the hand-over of stamps daemon → backend."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("a", encoding="ascii")
        if self._file.tell() == 0:
            self._file.write(HEADER)
        self._buf: list[tuple[int, str, int, int, int]] = []
        self._offered: dict[str, tuple[int, int]] = {}
        self.records = 0

    # --- daemon side (event loop) -------------------------------------------------------------

    def offer(self, kind: str, arrival_ns: int, start_ns: int) -> None:
        """The next `kind` the backend sends uses data that arrived at `arrival_ns`."""
        self._offered[kind] = (arrival_ns, start_ns)

    def withdraw(self, kind: str) -> None:
        """Drop an offer the backend did not take (it sent nothing, or raised)."""
        self._offered.pop(kind, None)

    # --- backend side -------------------------------------------------------------------------

    def take(self, kind: str) -> Tag | None:
        """In the backend's send_*: the stamps to carry to the wire, or None (not traced)."""
        offered = self._offered.pop(kind, None)
        if offered is None:
            return None
        return offered[0], offered[1], time.monotonic_ns()

    def sent(self, kind: str, tag: Tag, sent_ns: int | None = None) -> None:
        """The datagram carrying `tag` left now (any thread)."""
        sent = time.monotonic_ns() if sent_ns is None else sent_ns
        self._buf.append((tag[0], kind, sent, tag[1], tag[2]))

    # --- writing ------------------------------------------------------------------------------

    def _write(self, batch: list[tuple[int, str, int, int, int]]) -> None:
        self._file.write("".join(f"{a},{k},{s},{b},{c}\n" for a, k, s, b, c in batch))
        self._file.flush()

    def flush(self) -> int:
        """Write what is buffered now (blocking); the number of records written."""
        batch, self._buf = self._buf, []
        if batch and not self._file.closed:
            self._write(batch)
            self.records += len(batch)
        return len(batch)

    async def run(self, period_s: float = FLUSH_PERIOD_S) -> None:
        """Flush every `period_s` in an executor thread until cancelled."""
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(period_s)
            await loop.run_in_executor(None, self.flush)

    def close(self) -> None:
        with contextlib.suppress(OSError, ValueError):
            self.flush()
            self._file.close()


def from_env() -> LatencyTrace | None:
    """The trace `FALCONRYD_LATENCY_TRACE` asks for, or None (unset, or the file is unusable)."""
    path = os.environ.get(ENV, "").strip()
    if not path:
        return None
    try:
        trace = LatencyTrace(path)
    except OSError as exc:
        log.error("latency trace disabled: %s (%s)", exc, ENV)
        return None
    log.warning("latency trace on: %s (%s; for benchmarks, not for flights)", path, ENV)
    return trace


def load(path: str | Path) -> dict[str, np.ndarray]:
    """A trace file → {kind: int64 array of rows (arrival_ns, sent_ns, start_ns, call_ns)}.

    Raises ValueError naming the line on a malformed record.
    """
    rows: dict[str, list[tuple[int, int, int, int]]] = {k: [] for k in KINDS}
    with Path(path).open(encoding="ascii") as f:
        for n, line in enumerate(f, 1):
            if n == 1 and line == HEADER:
                continue
            parts = line.rstrip("\n").split(",")
            if len(parts) != 5 or parts[1] not in rows:
                raise ValueError(f"{path}:{n}: not a latency record: {line!r}")
            try:
                a, s, b, c = (int(parts[i]) for i in (0, 2, 3, 4))
            except ValueError:
                raise ValueError(f"{path}:{n}: non-integer stamp in {line!r}") from None
            rows[parts[1]].append((a, s, b, c))
    return {k: np.array(v, dtype=np.int64).reshape(-1, 4) for k, v in rows.items()}
