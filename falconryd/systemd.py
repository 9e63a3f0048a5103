"""sd_notify, written by hand: READY / STATUS / WATCHDOG / STOPPING to $NOTIFY_SOCKET.

The protocol is one datagram of newline-separated `KEY=value` lines to the
unix socket named by `$NOTIFY_SOCKET` (a path, or an abstract name written
with a leading `@`). Outside systemd the variable is unset and every call
is a no-op. Sending never raises: the service must not die because the
manager's socket is gone.

The watchdog interval comes from `$WATCHDOG_USEC`, and applies to us only
if `$WATCHDOG_PID` is unset or names this process. `watchdog_loop` pings
at half the interval, and only while the caller's `healthy()` says the tick
loop is alive — a stalled loop stops the pings and systemd restarts us.
"""

from __future__ import annotations

import asyncio
import logging
import os
import socket
import time
from collections.abc import Callable, Mapping

log = logging.getLogger("falconryd.systemd")


def _address(name: str) -> str | bytes:
    """A NOTIFY_SOCKET value as a socket address: '@x' is the abstract name '\\0x'."""
    if name.startswith("@"):
        return b"\0" + name[1:].encode()
    return name


class Notifier:
    """Sends sd_notify messages; a no-op when not started by systemd with Type=notify."""

    def __init__(self, env: Mapping[str, str] | None = None) -> None:
        env = os.environ if env is None else env
        self.socket_name = env.get("NOTIFY_SOCKET") or None
        self.watchdog_s = self._watchdog_interval(env)
        self._sock: socket.socket | None = None
        self._warned = False
        self.sent: int = 0

    @staticmethod
    def _watchdog_interval(env: Mapping[str, str]) -> float | None:
        usec = env.get("WATCHDOG_USEC")
        if not usec:
            return None
        pid = env.get("WATCHDOG_PID")
        if pid:
            try:
                if int(pid) != os.getpid():
                    return None  # the watchdog is meant for another process (e.g. our parent)
            except ValueError:
                log.warning("WATCHDOG_PID=%r is not a process id; ignoring the watchdog", pid)
                return None
        try:
            value = int(usec)
        except ValueError:
            log.warning("WATCHDOG_USEC=%r is not an integer; ignoring the watchdog", usec)
            return None
        return value / 1e6 if value > 0 else None

    @property
    def enabled(self) -> bool:
        return self.socket_name is not None

    def send(self, **fields: str | int) -> bool:
        """Send one message, e.g. `send(READY=1, STATUS="up")`; True if it was written."""
        if self.socket_name is None:
            return False
        payload = "\n".join(f"{k}={v}" for k, v in fields.items()).encode()
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # A full manager queue must drop a message, never stall the event loop.
                self._sock.setblocking(False)
            self._sock.sendto(payload, _address(self.socket_name))
        except OSError as exc:
            if not self._warned:  # once: a missing manager socket would otherwise flood the log
                log.warning("sd_notify to %s failed: %s", self.socket_name, exc)
                self._warned = True
            return False
        self.sent += 1
        return True

    def ready(self, status: str | None = None) -> bool:
        fields: dict[str, str | int] = {"READY": 1}
        if status:
            fields["STATUS"] = status
        return self.send(**fields)

    def status(self, text: str) -> bool:
        return self.send(STATUS=text.replace("\n", " "))

    def watchdog(self) -> bool:
        return self.send(WATCHDOG=1)

    def stopping(self, status: str | None = None) -> bool:
        fields: dict[str, str | int] = {"STOPPING": 1}
        if status:
            fields["STATUS"] = status
        return self.send(**fields)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


async def watchdog_loop(
    notifier: Notifier,
    healthy: Callable[[float], bool],
    *,
    clock: Callable[[], float] = time.monotonic,
    interval_s: float | None = None,
) -> None:
    """Ping WATCHDOG=1 at half the watchdog interval while `healthy(now)`; until cancelled."""
    period = interval_s if interval_s is not None else notifier.watchdog_s
    if period is None or not notifier.enabled:
        await asyncio.Event().wait()  # nothing to do; stay alive so the TaskGroup is uniform
        return
    half = period / 2.0
    was_healthy = True
    while True:
        ok = healthy(clock())
        if ok:
            notifier.watchdog()
        elif was_healthy:
            log.error("tick loop unhealthy: withholding WATCHDOG=1 (systemd will restart us)")
        was_healthy = ok
        await asyncio.sleep(half)
