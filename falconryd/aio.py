"""Small asyncio helpers the edges share."""

from __future__ import annotations

import asyncio


async def wait_event(event: asyncio.Event, timeout_s: float) -> bool:
    """Wait for `event` at most `timeout_s` seconds; True if it is set.

    Not `asyncio.wait_for(event.wait(), t)`: on Python 3.11 that returns normally when the
    task is cancelled in the same loop iteration as the event is set, swallowing the
    cancellation. A loop that waits like this again and again (the daemon's timer, woken
    by every datagram) then outlives its TaskGroup, and SIGTERM never ends the process.
    `asyncio.timeout` counts cancellations and re-raises the one that was not its own.
    """
    if event.is_set():
        return True
    try:
        async with asyncio.timeout(max(0.0, timeout_s)):
            await event.wait()
    except TimeoutError:
        return False
    return True
