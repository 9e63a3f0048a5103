"""Study sessions: a participant, a condition, numbered trials — one flight log each.

`SessionStore` keeps the session in `session.json` beside the flight logs
(written atomically), so a daemon that restarts mid-study goes on with the
next trial number instead of starting again at 1. The daemon asks it for the
next trial when a flight begins; the flight's log is tagged with it (the
`/session` record and the file name).

`summary_rows(entries)` makes one tidy row per trial from the logs
themselves (`flightlog.metrics.compute_metrics`), for pandas or R.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
from collections.abc import Iterable
from dataclasses import asdict, dataclass, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from falconryd.errors import FalconrydError

log = logging.getLogger("falconryd.session")

STATE_FILE = "session.json"
# Participant and condition end up in file names and CSV cells: letters, digits, - _ .
_LABEL = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,31}$")


class SessionError(FalconrydError):
    """A session command that cannot be done (bad label, none open, one already open)."""


def check_label(what: str, value: Any) -> str:
    """`value` as a participant or condition label, or SessionError naming what is wrong."""
    if not isinstance(value, str) or not _LABEL.match(value):
        raise SessionError(
            f"{what} must be 1–32 letters, digits, '-', '_' or '.' (starting with a letter "
            f"or digit), got {value!r}"
        )
    return value


def utc_stamp(when: datetime | None = None) -> str:
    """The UTC time as the log names write it: 20261217T130501Z."""
    return (when or datetime.now(UTC)).strftime("%Y%m%dT%H%M%SZ")


@dataclass(frozen=True, slots=True)
class Session:
    id: str
    participant: str
    condition: str
    started_utc: str
    arm_length_m: float | None = None
    height_m: float | None = None
    trials: int = 0  # trials begun so far (the last trial's number)
    ended_utc: str | None = None

    @property
    def open(self) -> bool:
        return self.ended_utc is None

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Any) -> Session:
        if not isinstance(data, dict):
            raise SessionError("not a session object")
        try:
            s = cls(
                id=str(data["id"]),
                participant=check_label("participant", data["participant"]),
                condition=check_label("condition", data["condition"]),
                started_utc=str(data["started_utc"]),
                arm_length_m=_opt_float(data.get("arm_length_m")),
                height_m=_opt_float(data.get("height_m")),
                trials=int(data.get("trials", 0)),
                ended_utc=None if data.get("ended_utc") is None else str(data["ended_utc"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise SessionError(f"bad session field: {exc}") from None
        if s.trials < 0:
            raise SessionError(f"bad session field: trials {s.trials} < 0")
        return s


def _opt_float(x: Any) -> float | None:
    return None if x is None else float(x)


def trial_tags(s: Session, trial: int) -> dict[str, Any]:
    """The `/session` record of a flight (and its file-name parts)."""
    return {
        "session": s.id,
        "participant": s.participant,
        "condition": s.condition,
        "trial": trial,
        "arm_length_m": s.arm_length_m,
        "height_m": s.height_m,
    }


class SessionStore:
    """The current (or last) session, kept in `directory/session.json`."""

    def __init__(self, directory: str | Path) -> None:
        self.path = Path(directory) / STATE_FILE
        self.session: Session | None = None
        self.problem: str | None = None  # why the file could not be read or written
        self._load()

    def _load(self) -> None:
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return
        except OSError as exc:
            self.problem = f"cannot read {self.path}: {exc}"
            log.error("session: %s; no session resumed", self.problem)
            return
        try:
            self.session = Session.from_dict(json.loads(text))
        except (ValueError, SessionError) as exc:
            self.problem = f"{self.path} unreadable ({exc})"
            log.error("session: %s; no session resumed", self.problem)
            return
        s = self.session
        if s.open:
            log.info(
                "session %s resumed: participant %s, condition %s, %d trial(s) so far",
                s.id, s.participant, s.condition, s.trials,
            )  # fmt: skip

    @property
    def current(self) -> Session | None:
        """The open session, if any."""
        s = self.session
        return s if s is not None and s.open else None

    def _save(self, s: Session) -> None:
        """Atomically (a new file renamed over the old): a crash of the daemon leaves the old
        file or the new one, never half of one. No fsync: this runs on the event loop when a
        flight begins, and only a power cut (not a crash) could lose the last count."""
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            tmp.write_text(json.dumps(s.as_dict(), indent=1), encoding="utf-8")
            os.replace(tmp, self.path)
        except OSError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            self.problem = f"cannot write {self.path}: {exc}"
            raise SessionError(self.problem) from None
        self.problem = None

    def refuse_if_open(self) -> None:
        """SessionError while a session is open (one at a time)."""
        cur = self.current
        if cur is not None:
            raise SessionError(
                f"session {cur.id} is open ({cur.participant}, {cur.condition}, "
                f"{cur.trials} trial(s)): end it first (falconryd session end)"
            )

    def start(
        self,
        participant: str,
        condition: str,
        arm_length_m: float | None = None,
        height_m: float | None = None,
        when: datetime | None = None,
    ) -> Session:
        """Open a session (SessionError if one is open or a label is bad)."""
        self.refuse_if_open()
        p = check_label("participant", participant)
        c = check_label("condition", condition)
        stamp = utc_stamp(when)
        s = Session(f"{stamp}-{p}", p, c, stamp, arm_length_m, height_m)
        self._save(s)
        self.session = s
        return s

    def end(self, when: datetime | None = None) -> Session:
        """Close the open session (SessionError if none is open)."""
        cur = self.current
        if cur is None:
            raise SessionError("no session is open (falconryd session start)")
        s = replace(cur, ended_utc=utc_stamp(when))
        self._save(s)
        self.session = s
        return s

    def next_trial(self) -> dict[str, Any] | None:
        """A flight begins: the next trial's tags (None outside a session), saved first.

        A file that cannot be written does not stop the flight: the trial is counted in
        memory and the failure is logged (and shown in `status`).
        """
        cur = self.current
        if cur is None:
            return None
        s = replace(cur, trials=cur.trials + 1)
        try:
            self._save(s)
        except SessionError as exc:
            log.error("session: %s; trial %d counted in memory only", exc, s.trials)
        self.session = s
        return trial_tags(s, s.trials)

    def status(self) -> dict[str, Any] | None:
        s = self.session
        if s is None:
            return None
        return {**s.as_dict(), "open": s.open, "problem": self.problem}


# --------------------------------------------------------------------------- summary

# The metrics of a trial's row (docs/metrics.md names them).
METRIC_COLUMNS = (
    "time_to_land_s",
    "stop_distance_m",
    "closing_speed_max_mps",
    "min_chest_distance_m",
    "interventions",
    "landing_error_m",
    "landing_success",
    "planner",
)
# One tidy row per trial: identifiers, then the metrics, then the user.
SUMMARY_COLUMNS = (
    "session",
    "participant",
    "condition",
    "trial",
    "log_file",
    "start_utc",
    "duration_s",
    "outcome",
    *METRIC_COLUMNS,
    "arm_length_m",
    "height_m",
)


def summary_rows(entries: Iterable[Any]) -> list[dict[str, Any]]:
    """One row per trial (catalog entries with a session), in trial order."""
    from falconryd.flightlog.metrics import compute_metrics

    rows = []
    for e in entries:
        tags = e.session or {}
        m = compute_metrics(e.path)
        row: dict[str, Any] = {
            "session": tags.get("session"),
            "participant": tags.get("participant"),
            "condition": tags.get("condition"),
            "trial": tags.get("trial"),
            "log_file": e.path.name,
            "start_utc": e.start_utc,
            "duration_s": None if e.duration_s is None else round(e.duration_s, 3),
            "outcome": e.outcome,
            "arm_length_m": tags.get("arm_length_m"),
            "height_m": tags.get("height_m"),
        }
        row.update({k: m.get(k) for k in METRIC_COLUMNS})
        rows.append({k: row.get(k) for k in SUMMARY_COLUMNS})
    rows.sort(key=lambda r: (str(r["session"]), r["trial"] or 0))
    return rows
