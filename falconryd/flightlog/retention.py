"""Retention of the daemon's logs: the directory's total size is bounded, the oldest go first.

`plan(files, limit_bytes, protect)` is pure: which files to delete so the rest fit in
`limit_bytes`, oldest first (modification time, then name), never one in `protect`
(the file being written, files still being closed). `enforce(dir, limit, protect)`
applies it to the daemon's own logs (`flight-*.mcap`, `idle-*.mcap`; nothing else in
the directory is touched) and says in the daemon log what it deleted.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger("falconryd.flightlog")

# The daemon's own logs: retention counts and deletes only these.
PATTERNS = ("flight-*.mcap", "idle-*.mcap")


@dataclass(frozen=True, slots=True)
class LogFile:
    path: Path
    size: int
    mtime: float


def plan(files: Iterable[LogFile], limit_bytes: int, protect: Iterable[Path] = ()) -> list[LogFile]:
    """The files to delete, oldest first, until the total is within `limit_bytes`."""
    keep = {Path(p).resolve() for p in protect}
    files = list(files)
    total = sum(f.size for f in files)
    out: list[LogFile] = []
    for f in sorted(files, key=lambda f: (f.mtime, f.path.name)):
        if total <= limit_bytes:
            break
        if f.path.resolve() in keep:
            continue
        out.append(f)
        total -= f.size
    return out


def scan(directory: Path) -> list[LogFile]:
    """The daemon's logs in `directory` (a file that vanishes meanwhile is skipped)."""
    out = []
    for pattern in PATTERNS:
        for p in directory.glob(pattern):
            try:
                st = p.stat()
            except OSError:
                continue
            out.append(LogFile(p, st.st_size, st.st_mtime))
    return out


def enforce(directory: str | Path, limit_bytes: int, protect: Iterable[Path] = ()) -> list[Path]:
    """Delete the oldest logs until the rest fit; the paths deleted (each one logged)."""
    d = Path(directory)
    files = scan(d)
    doomed = plan(files, limit_bytes, protect)
    deleted = []
    for f in doomed:
        try:
            os.unlink(f.path)
        except FileNotFoundError:
            continue
        except OSError as exc:
            log.error("flight log retention: cannot delete %s: %s", f.path, exc)
            continue
        deleted.append(f.path)
        log.info(
            "flight log retention: deleted %s (%.1f MB; the logs in %s exceed %.3g GB)",
            f.path.name,
            f.size / 1e6,
            d,
            limit_bytes / 1e9,
        )
    return deleted
