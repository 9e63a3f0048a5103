"""Logging set-up, journald-friendly.

Under systemd (stderr connected to the journal: `$JOURNAL_STREAM` set) every
line starts with its syslog priority `<N>` and carries no timestamp — the
journal adds its own — so `journalctl -p warning` filters correctly.
Elsewhere lines get a wall-clock timestamp for humans.
Every line, including each line of a traceback, carries the level and the
logger name, so `grep` on one line never loses context.
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Mapping
from typing import TextIO

# logging level -> syslog priority (sd-daemon.h: SD_ERR 3, SD_WARNING 4, SD_INFO 6, SD_DEBUG 7)
_PRIORITY = {
    logging.CRITICAL: 2,
    logging.ERROR: 3,
    logging.WARNING: 4,
    logging.INFO: 6,
    logging.DEBUG: 7,
}


def syslog_priority(levelno: int) -> int:
    """The syslog priority for a logging level (levels in between round to the more severe)."""
    for level in sorted(_PRIORITY, reverse=True):
        if levelno >= level:
            return _PRIORITY[level]
    return 7


class JournalFormatter(logging.Formatter):
    """`<N>logger: LEVEL message`, every line of a multi-line record prefixed the same way."""

    def __init__(self, journal: bool) -> None:
        super().__init__()
        self.journal = journal

    def format(self, record: logging.LogRecord) -> str:
        text = record.getMessage()
        if record.exc_info:
            text += "\n" + self.formatException(record.exc_info)
        if record.stack_info:
            text += "\n" + self.formatStack(record.stack_info)
        if self.journal:
            head = f"<{syslog_priority(record.levelno)}>{record.name}: {record.levelname} "
        else:
            stamp = self.formatTime(record, "%Y-%m-%d %H:%M:%S")
            head = f"{stamp}.{int(record.msecs):03d} {record.name}: {record.levelname} "
        return "\n".join(head + line for line in text.splitlines() or [""])


def under_journal(env: Mapping[str, str] | None = None) -> bool:
    """True when stderr goes to the systemd journal."""
    env = os.environ if env is None else env
    return bool(env.get("JOURNAL_STREAM"))


class _Handler(logging.StreamHandler[TextIO]):
    """falconryd's own stderr handler (so a second setup replaces it, not others')."""


def setup_logging(level: str = "info", *, journal: bool | None = None) -> None:
    """Configure the root logger for the daemon or a CLI command (idempotent)."""
    handler = _Handler(sys.stderr)
    handler.setFormatter(JournalFormatter(under_journal() if journal is None else journal))
    root = logging.getLogger()
    for h in list(root.handlers):
        if isinstance(h, _Handler):
            root.removeHandler(h)
    root.addHandler(handler)
    root.setLevel(getattr(logging, level.upper(), logging.INFO))
    # cflib logs every supervisor poll (5 Hz) at INFO: keep the journal readable unless debugging.
    logging.getLogger("cflib").setLevel(logging.DEBUG if level == "debug" else logging.WARNING)
