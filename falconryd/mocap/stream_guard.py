"""Which NatNet datagrams may become frames: source, sequence and corruption checks.

* **Source.** Frames are accepted only from Motive's address *and* one port,
  learned in the handshake: the data port its SERVERINFO announced (Motive's
  multicast frames leave from it, as a capture of the real traffic shows) or
  its command port; failing both, the port of the first frame after SERVERINFO
  (a server that streams from elsewhere). Locked until the next SERVERINFO: the
  same address from any other port is foreign.
* **Sequence.** Frame numbers rise. A number a little below the last is a
  duplicate or a reordered datagram. A number far off — ahead of what the
  fastest Motive (`max_rate_hz`) could have counted since the last frame, or far
  behind — is held as a *candidate*: dropped, and believed only when the next
  frame continues from it (Motive restarted or renumbered). So one wild number
  costs one frame and can never blank the genuine stream behind it.
* **Corruption.** `corrupt_burst` malformed datagrams within `corrupt_window_s`
  raise the named fault "mocap stream corrupt" for `corrupt_hold_s` after the
  last of them.

Sans-IO: every call takes `now`.
"""

from __future__ import annotations

import math
from collections import deque

RESTART_BACKWARDS_FRAMES = 60  # a step back this large is a Motive restart candidate
CONFIRM_SPAN = 3  # a candidate is confirmed by a frame at most this far after it
CONFIRM_WINDOW_S = 0.5
CORRUPT_FAULT = "mocap stream corrupt"


class StreamGuard:
    """The receiver's gatekeeper (see the module doc)."""

    def __init__(
        self,
        *,
        max_rate_hz: float = 360.0,
        jump_slack: int = 5,
        corrupt_burst: int = 20,
        corrupt_window_s: float = 1.0,
        corrupt_hold_s: float = 1.0,
    ) -> None:
        self.max_rate_hz = max_rate_hz
        self.jump_slack = jump_slack
        self.corrupt_burst = corrupt_burst
        self.corrupt_window_s = corrupt_window_s
        self.corrupt_hold_s = corrupt_hold_s
        self.server: tuple[str, int] | None = None  # (ip, port) frames come from
        self._ip: str | None = None
        self._ports: tuple[int, int] = (0, 0)
        self._last: int | None = None
        self._last_s = -math.inf
        self._cand: int | None = None
        self._cand_s = -math.inf
        self._malformed: deque[float] = deque(maxlen=corrupt_burst)
        self._corrupt_until = -math.inf
        self.counters = dict.fromkeys(
            ("foreign_port", "duplicates", "wild", "renumbered", "malformed", "corrupt_bursts"), 0
        )

    # ------------------------------------------------------------------ source

    def learn(self, server_ip: str, data_port: int, command_port: int) -> None:
        """The handshake's SERVERINFO: where frames may come from; numbering restarts."""
        self._ip = server_ip
        self._ports = (int(data_port), int(command_port))
        self.server = None  # bound by the first frame from Motive's address
        self._last = None
        self._cand = None

    def restart_numbering(self) -> None:
        """A (re)started Motive numbers its frames afresh (SERVERINFO)."""
        self._last = None
        self._cand = None

    def source_ok(self, addr: tuple[str, int]) -> bool:
        """A frame from `addr` may be decoded (Motive's learned address and port only)."""
        if self.server is not None:
            if (addr[0], addr[1]) == self.server:
                return True
            if addr[0] == self._ip and addr[1] in self._ports and self.server[1] not in self._ports:
                self.server = (addr[0], int(addr[1]))  # the announced port beats a guessed one
                return True
        elif self._ip == addr[0]:
            # The first frame after SERVERINFO binds the port: the announced data port or
            # the command port if it is one of them, else whatever this first one uses.
            self.server = (addr[0], int(addr[1]))
            return True
        self.counters["foreign_port"] += 1
        return False

    # ------------------------------------------------------------------ sequence

    def frame_ok(self, number: int, now: float) -> bool:
        """Whether the frame numbered `number`, arriving at `now`, is taken."""
        last = self._last
        if last is None:
            return self._take(number, now)
        if number > last:
            reach = math.ceil(self.max_rate_hz * max(0.0, now - self._last_s)) + self.jump_slack
            if number - last <= reach:
                return self._take(number, now)
        elif last - number < RESTART_BACKWARDS_FRAMES:
            self.counters["duplicates"] += 1
            return False
        # Far off: believe it only if the next frame continues from it.
        cand = self._cand
        if (
            cand is not None
            and 0 < number - cand <= CONFIRM_SPAN
            and now - self._cand_s <= (CONFIRM_WINDOW_S)
        ):
            self.counters["renumbered"] += 1
            return self._take(number, now)
        self._cand, self._cand_s = number, now
        self.counters["wild"] += 1
        return False

    def _take(self, number: int, now: float) -> bool:
        self._last, self._last_s = number, now
        self._cand = None
        return True

    # ------------------------------------------------------------------ corruption

    def malformed(self, now: float) -> None:
        """A datagram from Motive's address that did not decode."""
        self.counters["malformed"] += 1
        q = self._malformed
        q.append(now)
        if len(q) == q.maxlen and now - q[0] <= self.corrupt_window_s:
            if now >= self._corrupt_until:
                self.counters["corrupt_bursts"] += 1
            self._corrupt_until = now + self.corrupt_hold_s

    def fault(self, now: float) -> str | None:
        """ "mocap stream corrupt: …" while a burst of malformed datagrams lasts, else None."""
        if now < self._corrupt_until:
            return (
                f"{CORRUPT_FAULT}: ≥ {self.corrupt_burst} malformed datagrams within "
                f"{self.corrupt_window_s:g} s"
            )
        return None
