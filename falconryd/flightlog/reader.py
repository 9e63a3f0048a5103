"""Read a flight log (MCAP, JSON channels) into numpy arrays per channel.

`load_log(path)` reads the file sequentially, so a log whose writer died
(no summary, a torn last record) still loads as far as it got; `truncated`
says so. `FlightLog.channel(name)` gives a `ChannelData`: its times `t` and
field accessors `vec("drone")` (N×3, NaN where null), `scalar("d")`,
`strings("state")`, and `columns()` (flattened `p.x`, `p.y`, ... for CSV).
"""

from __future__ import annotations

import contextlib
import json
import math
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import InvalidMagic
from mcap.records import Channel, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from falconryd.errors import FalconrydError

CLOCK_METADATA = "falconryd.clock"  # the recorder's epoch offset of the log times


class LogError(FalconrydError):
    """A flight log cannot be read."""


_AXES = {2: "xy", 3: "xyz", 4: "xyzw"}


def _flatten(prefix: str, value: Any, out: dict[str, Any]) -> None:
    if isinstance(value, Mapping):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif (
        isinstance(value, list)
        and value
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value)
    ):
        names = _AXES.get(len(value))
        for i, x in enumerate(value):
            out[f"{prefix}.{names[i] if names else i}"] = x
    elif isinstance(value, list):
        out[prefix] = json.dumps(value)
    else:
        out[prefix] = value


@dataclass
class ChannelData:
    """All messages of one channel, in log-time order."""

    name: str
    t: np.ndarray
    messages: list[dict[str, Any]]

    def __len__(self) -> int:
        return len(self.messages)

    def __bool__(self) -> bool:
        return bool(self.messages)

    def has(self, key: str) -> bool:
        """True if any message has a non-null `key`."""
        return any(m.get(key) is not None for m in self.messages)

    def vec(self, key: str, dim: int = 3) -> np.ndarray:
        """Field `key` as an (N, dim) float array; NaN rows where missing or malformed."""
        out = np.full((len(self.messages), dim), np.nan)
        for i, m in enumerate(self.messages):
            v = m.get(key)
            if isinstance(v, list) and len(v) == dim:
                with contextlib.suppress(TypeError, ValueError):
                    out[i] = [np.nan if x is None else float(x) for x in v]
        return out

    def scalar(self, key: str) -> np.ndarray:
        """Field `key` as an (N,) float array; NaN where missing or not a number."""
        out = np.full(len(self.messages), np.nan)
        for i, m in enumerate(self.messages):
            v = m.get(key)
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                out[i] = v
            elif isinstance(v, bool):
                out[i] = float(v)
        return out

    def strings(self, key: str) -> list[str | None]:
        """Field `key` of every message, as a string (None where missing)."""
        return [None if m.get(key) is None else str(m.get(key)) for m in self.messages]

    def values(self, key: str) -> list[Any]:
        """Field `key` of every message, as logged."""
        return [m.get(key) for m in self.messages]

    def columns(self) -> dict[str, list[Any]]:
        """Flattened columns (`t`, then `p.x`, `p.y`, ... in order of first appearance)."""
        flat = []
        names: dict[str, None] = {}
        for m in self.messages:
            row: dict[str, Any] = {}
            _flatten("", m, row)
            flat.append(row)
            for k in row:
                names.setdefault(k, None)
        cols: dict[str, list[Any]] = {"t": [float(x) for x in self.t]}
        for k in names:
            cols[k if k != "t" else "msg.t"] = [row.get(k) for row in flat]
        return cols


@dataclass
class FlightLog:
    """A loaded flight log."""

    path: Path
    channels: dict[str, ChannelData]
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    truncated: bool = False
    problem: str | None = None  # why reading stopped early, if it did

    def channel(self, name: str) -> ChannelData:
        """The channel `name` (empty when the log has none)."""
        ch = self.channels.get(name)
        if ch is None:
            return ChannelData(name, np.zeros(0), [])
        return ch

    def has(self, name: str) -> bool:
        return bool(self.channels.get(name))

    @property
    def run(self) -> dict[str, Any]:
        """The `/run` message (scenario, seed, planner, backend, config), or {}."""
        ch = self.channels.get("/run")
        return dict(ch.messages[0]) if ch else {}

    @property
    def t_range(self) -> tuple[float, float] | None:
        ts = [c.t for c in self.channels.values() if len(c.t)]
        if not ts:
            return None
        return min(float(t[0]) for t in ts), max(float(t[-1]) for t in ts)


UNFINISHED = "not closed: the recorder stopped before its summary (killed, or the disk full)"


def _records(path: Path) -> Iterator[Any]:
    with open(path, "rb") as f:
        yield from StreamReader(f, validate_crcs=True).records


def load_log(path: str | Path) -> FlightLog:
    """Load a flight log; a torn tail (crashed writer) ends the read, keeping what came before."""
    p = Path(path)
    if not p.is_file():
        raise LogError(f"flight log not found: {p}")
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    rows: dict[str, list[tuple[int, dict[str, Any]]]] = {}
    metadata: dict[str, dict[str, str]] = {}
    truncated, problem, bad = False, None, 0
    seen_header = False
    it = _records(p)
    while True:
        try:
            rec = next(it)
        except StopIteration:
            break
        except InvalidMagic:
            raise LogError(f"{p}: not an MCAP flight log (bad magic)") from None
        except Exception as exc:  # a torn chunk fails in any decoder (struct, zstd, crc)
            if not seen_header:
                raise LogError(f"{p}: not a readable MCAP file ({exc})") from None
            truncated, problem = True, f"{type(exc).__name__}: {exc}".rstrip(": ")
            break
        if isinstance(rec, Header):
            seen_header = True
        elif isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Metadata):
            metadata[rec.name] = dict(rec.metadata)
        elif isinstance(rec, Footer) and rec.summary_start == 0:
            # The recorder's interim tail: the process died, or the disk filled, before close.
            truncated, problem = True, UNFINISHED
        elif isinstance(rec, Message):
            ch = channels.get(rec.channel_id)
            if ch is None:
                bad += 1
                continue
            try:
                msg = json.loads(rec.data)
            except (ValueError, UnicodeDecodeError):
                bad += 1
                continue
            if not isinstance(msg, dict):
                msg = {"value": msg}
            rows.setdefault(ch.topic, []).append((rec.log_time, msg))
    if bad and problem is None:
        problem = f"{bad} undecodable message(s) skipped"
    # Log times are Unix-epoch ns; t is the writer's loop clock (older logs: offset 0).
    try:
        offset = int(metadata.get(CLOCK_METADATA, {}).get("epoch_offset_ns", 0))
    except ValueError:
        offset, problem = 0, problem or f"bad {CLOCK_METADATA} metadata: times are epoch"
    out: dict[str, ChannelData] = {}
    for topic, items in rows.items():
        items.sort(key=lambda x: x[0])  # stable: equal times keep their order
        out[topic] = ChannelData(
            topic, np.array([(ns - offset) / 1e9 for ns, _ in items]), [m for _, m in items]
        )
    return FlightLog(p, out, metadata, truncated, problem)


def nan_to_none(x: float | None) -> float | None:
    """For JSON output: NaN and inf become None."""
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None
