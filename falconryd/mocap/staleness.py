"""Late frames: tell a datagram that waited in the socket buffer from a fresh one.

After the daemon stalled (a busy host, SIGSTOP), the kernel hands over every
frame that queued meanwhile, one per loop turn, each stamped with the time it
was *read*: replayed so, old poses would look fresh and drive setpoints. The
sender's own frame time (NatNet `fTimestamp`) tells them apart: the smallest
(read time − frame time) seen is the link's own latency; a frame read later
than that by more than `max_delay_s` waited in the buffer and is dropped.

The reference follows slow clock drift (`drift` s/s) and a restarted sender
(frames late by more than `RESYNC_JUMP_S` for longer than `resync_s` of our own
time are a new clock, not a burst: a burst after a stall is read within
milliseconds). A stream late as a whole by less than that — a starved receiver,
a slow network — is never taken for the new normal: its frames stay late.

`wait_s` is how long the last frame accepted waited beyond the link's own
latency: with Motive's latency, its age when read (`Core` forwards its capture
time, and the pose gate refuses a pose too old to steer the drone).
"""

from __future__ import annotations

import math

MAX_DELAY_S = 0.15  # as long as a loop stall (loop_watchdog.STALL_THRESHOLD_S)
DRIFT = 1e-3  # the reference may rise this fast (s per s): 1000 ppm, far above real clocks
RESYNC_S = 0.3
# Late by more than this, for resync_s: the sender's clock jumped (a restart counts from 0).
# Below it the lateness is real (the frames are old), and followed it would hide their age.
RESYNC_JUMP_S = 1.0


class LateFilter:
    """`late(sent_s, received_s)` → True for a frame that waited in the buffer (drop it)."""

    def __init__(self, max_delay_s: float = MAX_DELAY_S, resync_s: float = RESYNC_S) -> None:
        self.max_delay_s = max_delay_s
        self.resync_s = resync_s
        self.offset: float | None = None  # reference (received − sent), s
        self._offset_at: float = 0.0
        self._late_since: float | None = None
        self.dropped = 0
        self.wait_s = 0.0  # the last accepted frame's wait beyond the link's latency, s

    def late(self, sent_s: float, received_s: float) -> bool:
        if not (math.isfinite(sent_s) and math.isfinite(received_s)):
            self.wait_s = 0.0
            return False
        d = received_s - sent_s
        ref = self.offset
        if ref is not None:
            ref += DRIFT * max(0.0, received_s - self._offset_at)
        if ref is None or d <= ref:
            self._reference(d, received_s)
            return False
        if d - ref <= self.max_delay_s:
            self._late_since = None
            self.wait_s = d - ref
            return False
        if d - ref <= RESYNC_JUMP_S:
            self._late_since = None  # old frames, not a new clock: dropped while they are
        elif self._late_since is None:
            self._late_since = received_s
        elif received_s - self._late_since >= self.resync_s:
            self._reference(d, received_s)  # the sender's clock jumped: start over
            return False
        self.dropped += 1
        return True

    def _reference(self, d: float, now: float) -> None:
        self.wait_s = 0.0
        self.offset = d
        self._offset_at = now
        self._late_since = None
