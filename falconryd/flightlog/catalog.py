"""The flight-log directory as a list of flights: `falconryd log list`, and what a flight names.

Each entry is read from the log itself: its `/run` record (kind, start), its
`/session` record (participant, condition, trial), its span of log times and
its outcome, from the flight's own `/flight/state` changes (`flight_outcome`,
by the state machine's `FlightState` sets). Only those channels are decoded.

A flight is named on the command line by its path, by its file name in the
directory, or by its index in `falconryd log list` (1 = the oldest; -1 the
newest): `resolve(arg, directory)`.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from mcap.reader import make_reader
from mcap.records import Channel, Footer, Message
from mcap.stream_reader import StreamReader

from falconryd.flightlog.reader import LogError
from falconryd.fsm.flight import AIRBORNE_STATES, FlightState

_WANTED = ("/run", "/session", "/flight/state")

# The outcome of a flight, by the first rest state it reached (or what it never reached).
OUTCOMES = {
    FlightState.LANDED_ON_PALM: "landed on palm",
    FlightState.IDLE: "landed",
    FlightState.ESTOP: "e-stop",
    FlightState.HALTED: "halted",
}


def _state(name: Any) -> FlightState | None:
    try:
        return FlightState(name)
    except ValueError:
        return None


def flight_outcome(states: Iterable[Any]) -> str:
    """What a flight came to, from its state changes in order.

    The first rest state after it was airborne names it: landed on palm, landed
    (failsafe landing when a failsafe took over on the way), e-stop, halted; an e-stop
    after that rest, still in the flight's log (motors that would not stop on the palm),
    is added: `landed on palm, then e-stop`. A log that ends airborne says `in flight
    at log end`; one that never flew, `no flight`.
    """
    airborne = failsafe = False
    out: str | None = None
    for name in states:
        st = _state(name)
        if st is None:
            continue
        if out is not None:  # after the rest: only an e-stop still changes the story
            if st in AIRBORNE_STATES:
                break
            if st is FlightState.ESTOP and not out.endswith("e-stop"):
                out += ", then e-stop"
            continue
        if st in AIRBORNE_STATES:
            airborne = True
            failsafe = failsafe or st is FlightState.FAILSAFE
        elif airborne:
            out = "failsafe landing" if st is FlightState.IDLE and failsafe else OUTCOMES[st]
    if out is not None:
        return out
    return "in flight at log end" if airborne else "no flight"


@dataclass(frozen=True, slots=True)
class Entry:
    """One log of the directory."""

    path: Path
    kind: str  # "flight", "idle", or "log" (not the daemon's: a lockstep run, a copy)
    start_utc: str | None
    duration_s: float | None
    outcome: str
    size: int
    session: dict[str, Any] | None  # the /session record (participant, condition, trial)
    truncated: bool  # no summary: still being written, or its writer died
    first_ns: int | None = None  # the first message's log time (Unix epoch ns): the order

    @property
    def participant(self) -> str | None:
        return None if self.session is None else self.session.get("participant")

    @property
    def trial(self) -> int | None:
        return None if self.session is None else self.session.get("trial")

    def as_dict(self) -> dict[str, Any]:
        return {
            "file": str(self.path),
            "kind": self.kind,
            "start_utc": self.start_utc,
            "duration_s": None if self.duration_s is None else round(self.duration_s, 3),
            "outcome": self.outcome,
            "size": self.size,
            "session": self.session,
            "truncated": self.truncated,
        }


def read_entry(path: str | Path) -> Entry:
    """The catalog entry of one log (LogError when it is not a readable MCAP file).

    A finished file is read through its summary: only the chunks that hold `/run`,
    `/session` or `/flight/state` are decompressed (a few of a flight's). A torn or
    unfinished one (no summary) is scanned from the start as far as it goes.
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        f = open(p, "rb")  # noqa: SIM115 (closed below)
    except OSError as exc:
        raise LogError(f"cannot read flight log {p}: {exc}") from None
    with f:
        indexed = _read_indexed(f)
        if indexed is not None:
            found, first, last = indexed
            truncated = False
        else:
            f.seek(0)
            found, first, last, truncated = _scan(f, p)
    run = found["/run"][0] if found["/run"] else {}
    sess = found["/session"][0] if found["/session"] else None
    states = [m.get("state") for m in found["/flight/state"]]
    return Entry(
        path=p,
        kind=str(run.get("log_kind") or "log"),
        start_utc=run.get("log_started_utc") or run.get("started_utc"),
        duration_s=None if first is None or last is None else (last - first) / 1e9,
        outcome=flight_outcome(states),
        size=size,
        session=sess,
        truncated=truncated,
        first_ns=first,
    )


_Found = dict[str, list[dict[str, Any]]]


def _decode(data: bytes) -> dict[str, Any] | None:
    try:
        msg = json.loads(data)
    except ValueError:
        return None
    return msg if isinstance(msg, dict) else None


def _read_indexed(f: Any) -> tuple[_Found, int | None, int | None] | None:
    """Through the summary (None when the file has none, or it is unusable)."""
    try:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None or not summary.chunk_indexes:
            return None
        found: _Found = {t: [] for t in _WANTED}
        for _, channel, message in reader.iter_messages(topics=list(_WANTED)):
            msg = _decode(message.data)
            if msg is not None:
                found[channel.topic].append(msg)
    except Exception:  # a damaged summary: scan instead
        return None
    stats = summary.statistics
    if stats.message_count == 0:
        return found, None, None
    return found, stats.message_start_time, stats.message_end_time


def _scan(f: Any, p: Path) -> tuple[_Found, int | None, int | None, bool]:
    """Record by record from the start; a torn tail ends it (what came before counts)."""
    topics: dict[int, str] = {}
    found: _Found = {t: [] for t in _WANTED}
    first = last = None
    unfinished = False
    try:
        for rec in StreamReader(f, validate_crcs=False).records:
            if isinstance(rec, Footer) and rec.summary_start == 0:
                unfinished = True  # the recorder's interim tail: still written, or killed
            elif isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                first = rec.log_time if first is None else min(first, rec.log_time)
                last = rec.log_time if last is None else max(last, rec.log_time)
                topic = topics.get(rec.channel_id)
                if topic in found:
                    msg = _decode(rec.data)
                    if msg is not None:
                        found[topic].append(msg)
    except Exception as exc:  # a torn tail
        if first is None and not topics:
            raise LogError(f"{p}: not a readable MCAP flight log ({exc})") from None
        return found, first, last, True
    return found, first, last, unfinished


def list_logs(directory: str | Path, *, idle: bool = False) -> list[Entry]:
    """The logs of `directory`, oldest first (by their first message's epoch time; two logs
    begun in the same second have the same name stamp); flights only unless `idle`. An
    unreadable file is skipped."""
    d = Path(directory)
    if not d.is_dir():
        raise LogError(f"no flight-log directory {d}")
    out = []
    for p in d.glob("*.mcap"):
        try:
            e = read_entry(p)
        except LogError:
            continue
        if e.kind == "idle" and not idle:
            continue
        out.append(e)
    out.sort(key=lambda e: (e.first_ns is None, e.first_ns or 0, e.path.name))
    return out


def resolve(arg: str, directory: str | Path) -> Path:
    """The flight log `arg` names: a path, a file name in `directory`, or a `log list` index."""
    p = Path(arg)
    if p.is_file():
        return p
    d = Path(directory)
    if (d / arg).is_file():
        return d / arg
    try:
        index = int(arg)
    except ValueError:
        index = None
    if index is not None and index != 0:
        flights = list_logs(d)
        if not flights:
            raise LogError(f"no flight logs in {d}")
        try:
            return flights[index - 1 if index > 0 else index].path
        except IndexError:
            raise LogError(
                f"no flight {index} in {d} ({len(flights)} flight(s); see falconryd log list)"
            ) from None
    raise LogError(
        f"flight log not found: {arg!r} (a path, a file name in {d} or an index from "
        "falconryd log list)"
    )


def _size(n: int) -> str:
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= k:
            return f"{n / k:.1f} {unit}"
    return f"{n} B"


def _duration(s: float | None) -> str:
    if s is None:
        return "—"
    m, sec = divmod(s, 60.0)
    return f"{int(m)}:{sec:04.1f}" if m else f"{sec:.1f} s"


def _when(stamp: str | None) -> str:
    if not stamp or len(stamp) < 16:
        return stamp or "—"
    return f"{stamp[0:4]}-{stamp[4:6]}-{stamp[6:8]} {stamp[9:11]}:{stamp[11:13]}:{stamp[13:15]}Z"


def format_table(entries: Sequence[Entry]) -> str:
    """`falconryd log list`: one line per log, numbered as `resolve` takes them."""
    head = ("#", "start (UTC)", "participant", "trial", "duration", "outcome", "size", "file")
    rows = [head]
    n = 0
    for e in entries:
        n += e.kind != "idle"
        outcome = e.outcome + (" (unfinished)" if e.truncated else "")
        if e.kind == "idle":
            outcome = "idle"
        rows.append(
            (
                str(n) if e.kind != "idle" else "",
                _when(e.start_utc),
                e.participant or "—",
                "—" if e.trial is None else str(e.trial),
                _duration(e.duration_s),
                outcome,
                _size(e.size),
                e.path.name,
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    return "\n".join(
        "  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in rows
    )
