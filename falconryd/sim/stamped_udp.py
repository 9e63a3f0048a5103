"""A UDP socket that says when each datagram arrived: the kernel's receive time.

Why: the simulated drone lives in the world process. When the host stops
that process (a starved machine, `--stall-world`), datagrams from the daemon
wait in the socket buffer; read at wake-up and stamped "now", they would
reach the drone all at once, late — to its firmware, a radio silence as long
as the stall, which no real drone ever had (the radio does not stop because
a simulator did). With the kernel's timestamp (`SO_TIMESTAMPNS`), the world
catching up delivers each one at the moment it really arrived: the stall is
the simulator's, and the daemon is not blamed for it.

Linux gives the stamp on the wall clock (CLOCK_REALTIME); `read()` turns it
into an age, so callers subtract it from whichever clock they run on. Where
the option is missing, datagrams are stamped when read (age 0), as before.
"""

from __future__ import annotations

import math
import socket
import struct
import sys
import time
from collections.abc import Callable

# asm-generic/socket.h: SO_TIMESTAMPNS (_OLD) = 35, SCM_TIMESTAMPNS the same; Python does not
# export it. The control message carries a struct timespec of two C longs.
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TIMESPEC = struct.Struct("@ll")
MAX_DATAGRAM = 65535

Addr = tuple[str, int]


class StampedUdp:
    """A bound, non-blocking UDP socket; `read()` drains it with each datagram's age."""

    def __init__(self, host: str, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._delivering = False
        try:
            self.sock.setblocking(False)
            self.stamped = False
            if SO_TIMESTAMPNS is not None:
                try:
                    self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
                    self.stamped = True
                except OSError:
                    pass  # an old kernel: stamp on read
            self.sock.bind((host, port))
        except OSError:
            self.sock.close()
            raise

    @property
    def address(self) -> Addr:
        host, port = self.sock.getsockname()[:2]
        return host, port

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> list[tuple[float, bytes, Addr]]:
        """Every datagram waiting, oldest first: (seconds since it arrived, bytes, sender)."""
        out: list[tuple[float, bytes, Addr]] = []
        cmsg_space = socket.CMSG_SPACE(_TIMESPEC.size) if self.stamped else 0
        while True:
            try:
                data, ancdata, _flags, addr = self.sock.recvmsg(MAX_DATAGRAM, cmsg_space)
            except (BlockingIOError, InterruptedError):
                return out
            except OSError:
                return out  # e.g. ECONNREFUSED (an earlier send to a closed peer): nothing more
            age = 0.0
            for level, kind, payload in ancdata:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack(payload[: _TIMESPEC.size])
                    age = max(0.0, time.time() - (sec + nsec * 1e-9))
            out.append((age, data, (addr[0], addr[1])))

    def arrivals(
        self, clock: Callable[[], float], not_before: float = -math.inf
    ) -> list[tuple[float, bytes, Addr]]:
        """Every datagram waiting, oldest first, with its arrival on `clock` (never before
        `not_before`: what the vehicle was last told; a poll may have run since it came)."""
        waiting = self.read()
        read_at = clock()  # the ages are as of now (each delivery after this takes time)
        return [(max(read_at - age, not_before), data, addr) for age, data, addr in waiting]

    def deliver(
        self,
        clock: Callable[[], float],
        to: Callable[[bytes, Addr, float], None],
        not_before: Callable[[], float] = lambda: -math.inf,
    ) -> None:
        """`to(data, sender, arrival)` for every waiting datagram, oldest first, until none
        waits. A call from inside a delivery does nothing — a delivery steps the world, which
        drains its endpoints first: reading again there would hand over a newer datagram
        before the older ones of this batch."""
        if self._delivering:
            return
        self._delivering = True
        try:
            while batch := self.arrivals(clock, not_before()):
                for now, data, addr in batch:
                    to(data, addr, now)
        finally:
            self._delivering = False

    def sendto(self, data: bytes, addr: Addr) -> None:
        try:
            self.sock.sendto(data, addr)
        except (BlockingIOError, InterruptedError):
            pass  # the send buffer is full: lost, as on a radio
        except OSError:
            pass  # the peer went away (ECONNREFUSED on loopback): lost

    def close(self) -> None:
        self.sock.close()
