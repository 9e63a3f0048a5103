"""A progress bar for long batches of flights (rich, on stderr): count, elapsed, ETA.

    with flight_progress(len(jobs), "lockstep flights") as advance:
        for job in jobs:
            ...
            advance()  # or advance(note="pass 99.5 %"): a short text shown after the count

On a terminal it redraws in place; otherwise (a log, CI) it prints a plain line
at every tenth of the batch, so a long run still says how far it got.
"""

from __future__ import annotations

import contextlib
import sys
import time
from collections.abc import Callable, Iterator


@contextlib.contextmanager
def flight_progress(
    total: int, what: str, *, enabled: bool = True
) -> Iterator[Callable[..., None]]:
    """A context giving `advance(note="")`, to call once per finished flight."""
    if not enabled or total <= 0:
        yield lambda note="": None
        return
    if not sys.stderr.isatty():
        yield _plain(total, what)
        return
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("flights"),
        TextColumn("{task.fields[note]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=Console(stderr=True), transient=False) as bar:
        task = bar.add_task(what, total=total, note="")
        yield lambda note="": bar.update(task, advance=1, note=note)


def _plain(total: int, what: str) -> Callable[..., None]:
    t0 = time.monotonic()
    done = [0]
    step = max(1, total // 10)

    def advance(note: str = "") -> None:
        done[0] += 1
        n = done[0]
        if n % step and n != total:
            return
        elapsed = time.monotonic() - t0
        eta = elapsed / n * (total - n)
        print(
            f"{what}: {n}/{total} flights{', ' + note if note else ''}, {elapsed:.0f} s elapsed, "
            f"ETA {eta:.0f} s",
            file=sys.stderr,
            flush=True,
        )

    return advance
