"""`wait_event`: a timed wait on an event that never swallows its task's cancellation."""

from __future__ import annotations

import asyncio

import pytest

from falconryd.aio import wait_event


async def _looper(ev: asyncio.Event, wait) -> None:
    while True:  # the daemon timer's shape: wait (woken or timed out), work, again
        await wait(ev, 10.0)
        ev.clear()


async def _cancel_as_the_event_is_set(wait) -> bool:
    """True when the cancelled looper ended (within 1 s), False when it ran on."""
    ev = asyncio.Event()
    task = asyncio.create_task(_looper(ev, wait))
    await asyncio.sleep(0)  # the looper waits
    ev.set()  # a datagram wakes it ...
    task.cancel()  # ... in the same loop iteration as its TaskGroup cancels it
    try:
        async with asyncio.timeout(1.0):
            await task
    except asyncio.CancelledError:
        return True
    except TimeoutError:
        task.cancel()
        return False
    return True


def test_a_cancellation_that_arrives_with_the_event_ends_the_loop() -> None:
    assert asyncio.run(_cancel_as_the_event_is_set(wait_event))


def test_the_wait_times_out_or_sees_the_event() -> None:
    async def main() -> tuple[bool, bool, bool]:
        ev = asyncio.Event()
        timed_out = await wait_event(ev, 0.01)
        asyncio.get_running_loop().call_later(0.01, ev.set)
        woken = await wait_event(ev, 5.0)
        already = await wait_event(ev, 0.0)
        return timed_out, woken, already

    assert asyncio.run(main()) == (False, True, True)


@pytest.mark.parametrize("timeout_s", [-1.0, 0.0])
def test_a_past_deadline_is_a_poll(timeout_s: float) -> None:
    assert asyncio.run(wait_event(asyncio.Event(), timeout_s)) is False
