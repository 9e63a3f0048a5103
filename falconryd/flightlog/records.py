"""The Station's records → flight-log channels (interfaces.md): what the drivers write."""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping
from typing import Any, Protocol

from falconryd import events as ev
from falconryd.flightlog.messages import (
    mocap_msgs,
    reference_msg,
    scene_msg,
    setpoint_msg,
    telemetry_msg,
)

log = logging.getLogger("falconryd.flightlog")

Entry = tuple[str, float, Mapping[str, Any]]


class Writer(Protocol):
    def write(self, channel: str, t: float, msg: Mapping[str, Any]) -> None: ...


def entries(record: ev.Record) -> list[Entry]:
    """The (channel, t, message) entries of one record."""
    t = record.t
    match record:
        case ev.FrameSample():
            return [("/mocap/bodies", t, m) for m in mocap_msgs(record.frame, record.names_by_id)]
        case ev.SceneSample():
            return [("/scene", t, scene_msg(record.scene))]
        case ev.TelemetrySample():
            return [("/radio/telemetry", t, telemetry_msg(record.telemetry))]
        case ev.SetpointSample():
            return [("/setpoint", t, setpoint_msg(record.setpoint))]
        case ev.ReferenceSample():
            ref = reference_msg(record.reference, record.planner)
            return [] if ref is None else [("/planner/reference", t, ref)]
        case ev.StateChanged():
            msg = {"state": record.state, "prev": record.prev, "event": record.event}
            return [("/flight/state", t, msg), ("/events", t, record.as_dict())]
        case ev.GestureChanged():
            d = record.as_dict()
            msg = {k: d[k] for k in ("gesture", "d", "d_rate", "reason")}
            return [("/gesture", t, msg), ("/events", t, d)]
        case ev.SafetyIntervention():
            d = record.as_dict()
            msg = {"kind": record.intervention, "reason": record.reason, "value": d["value"]}
            return [("/safety/intervention", t, msg), ("/events", t, d)]
        case _:
            return [("/events", t, record.as_dict())]


class RecordWriter:
    """Writes records to a recorder; a failing recorder (disk full) is logged once and dropped:
    it never stops a flight."""

    def __init__(self, recorder: Writer | None) -> None:
        self.recorder = recorder

    def write(self, records: Iterable[ev.Record]) -> None:
        rec = self.recorder
        if rec is None:
            return
        for record in records:
            for channel, t, msg in entries(record):
                try:
                    rec.write(channel, max(0.0, t), msg)
                except Exception:
                    log.exception("flight log: writing %s failed; recording stops", channel)
                    self.recorder = None
                    return
