"""The flight log's channels as Foxglove well-known messages (JSON encoding).

Foxglove's 3D panel draws only its own schemas, so beside the project's
channels a flight log (and the live view) carries:

    /foxglove/tf            foxglove.FrameTransforms   world → drone, chest, palm   (≤ 50 Hz)
    /foxglove/pose/<body>   foxglove.PoseInFrame       drone, chest, palm           (≤ 50 Hz)
    /foxglove/scene         foxglove.SceneUpdate       drone, chest, palm, reference path (≤ 20 Hz)
    /foxglove/room          foxglove.SceneUpdate       fence box; keep-out sphere and r_s / r_p /
                                                       r_v circles locked to the chest (≤ 2 Hz)
    /foxglove/log           foxglove.Log               events and safety interventions

`FoxgloveScene` is sans-IO: `feed(channel, t, msg)` takes one project message
(`/scene`, `/planner/reference`, `/flight/state`, `/events`,
`/safety/intervention`, `/run`) and returns the Foxglove messages it implies.
Their `timestamp`s are Unix epoch (t + the recorder's epoch offset), as the
MCAP log times are; `t` stays the loop clock. `FoxgloveTap` wraps a flight-log
writer so every driver gets these channels without changing its calls.
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable, Mapping
from typing import Any, Protocol

from falconryd.config import Config
from falconryd.planner.domains import Geometry

log = logging.getLogger(__name__)

WORLD = "world"
TF_TOPIC = "/foxglove/tf"
SCENE_TOPIC = "/foxglove/scene"
ROOM_TOPIC = "/foxglove/room"
LOG_TOPIC = "/foxglove/log"
POSE_TOPIC = "/foxglove/pose/{}"
BODIES = ("drone", "chest", "palm")
TF_RATE_HZ = 50.0  # /scene comes at mocap rate (≤ 250 Hz); 50 Hz moves smoothly in the panel
SCENE_RATE_HZ = 20.0  # twice the live view's 10 Hz floor
ROOM_RATE_HZ = 2.0  # fence, keep-out, circles: ~10 kB of JSON (~0.2 ms to encode) each
REFERENCE_PATH_S = 3.0  # the reference path drawn: its last 3 s
CIRCLE_POINTS = 48

# foxglove.LogLevel
DEBUG, INFO, WARNING, ERROR = 1, 2, 3, 4


def _schema(name: str, doc: str) -> dict[str, Any]:
    """The schema record of a well-known message: its name is what Foxglove recognises.

    The full definitions are foxglove-sdk's schemas/jsonschema/<name>.json; the tests
    validate every message against them (tests/data/foxglove/).
    """
    return {
        "title": f"foxglove.{name}",
        "description": f"{doc} (Foxglove well-known schema, JSON encoding)",
        "type": "object",
    }


SCHEMAS: dict[str, dict[str, Any]] = {
    TF_TOPIC: _schema("FrameTransforms", "world → body frames of drone, chest, palm"),
    SCENE_TOPIC: _schema("SceneUpdate", "drone, chest, palm and the planner's reference path"),
    ROOM_TOPIC: _schema("SceneUpdate", "fence, keep-out sphere, r_s / r_p / r_v circles"),
    LOG_TOPIC: _schema("Log", "flight events and safety interventions"),
    **{
        POSE_TOPIC.format(b): _schema("PoseInFrame", f"the {b}'s filtered pose, world frame")
        for b in BODIES
    },
}

_IDENTITY = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def stamp(epoch_ns: int) -> dict[str, int]:
    """A foxglove `time` from Unix-epoch nanoseconds."""
    sec, nsec = divmod(max(0, int(epoch_ns)), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def _v3(p: Iterable[float]) -> dict[str, float]:
    x, y, z = p
    return {"x": float(x), "y": float(y), "z": float(z)}


def _quat(q: Iterable[float] | None) -> dict[str, float]:
    if q is None:
        return dict(_IDENTITY)
    x, y, z, w = q
    return {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


def _pose(p: Iterable[float], q: Iterable[float] | None = None) -> dict[str, Any]:
    return {"position": _v3(p), "orientation": _quat(q)}


def _line(
    kind: int,
    points: list[list[float]],
    color: dict[str, float],
    thickness: float,
    at: Iterable[float] = (0.0, 0.0, 0.0),
) -> dict[str, Any]:
    """A LinePrimitive (0 strip, 1 loop, 2 list), its points relative to `at`."""
    return {
        "type": kind,
        "pose": _pose(at),
        "thickness": thickness,
        "scale_invariant": False,
        "points": [_v3(p) for p in points],
        "color": color,
        "colors": [],
        "indices": [],
    }


def _entity(ts: dict[str, int], eid: str, frame: str = WORLD, **prims: Any) -> dict[str, Any]:
    ent: dict[str, Any] = {
        "timestamp": ts,
        "frame_id": frame,
        "id": eid,
        "lifetime": {"sec": 0, "nsec": 0},  # until replaced by the next update
        "frame_locked": frame != WORLD,  # follows its body's transform between updates
        "metadata": [],
    }
    for kind in ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts"):
        ent[kind] = prims.get(kind, [])
    ent["models"] = []
    return ent


def _finite3(v: Any) -> list[float] | None:
    if isinstance(v, list) and len(v) == 3 and all(isinstance(x, (int, float)) for x in v):
        return [float(x) for x in v] if all(math.isfinite(x) for x in v) else None
    return None


def _circle(radius: float) -> list[list[float]]:
    """A horizontal circle about the origin (placed by its LinePrimitive's pose)."""
    return [
        [
            radius * math.cos(2 * math.pi * i / CIRCLE_POINTS),
            radius * math.sin(2 * math.pi * i / CIRCLE_POINTS),
            0.0,
        ]
        for i in range(CIRCLE_POINTS)
    ]


def _box_edges(lo: Iterable[float], hi: Iterable[float]) -> list[list[float]]:
    """The 12 edges of an axis-aligned box, as a LINE_LIST's point pairs."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    corners = [[x, y, z] for x in (x0, x1) for y in (y0, y1) for z in (z0, z1)]
    out = []
    for i, a in enumerate(corners):
        for b in corners[i + 1 :]:
            if sum(p != q for p, q in zip(a, b, strict=True)) == 1:  # differ in one axis: an edge
                out += [a, b]
    return out


_DOMAIN_COLORS = {
    "r_s": _rgba(0.2, 0.8, 0.2),
    "r_p": _rgba(0.2, 0.5, 1.0),
    "r_v": _rgba(0.9, 0.9, 0.2),
}
_LEVELS_BY_STATE = {"failsafe": WARNING, "estop": ERROR}


class FoxgloveScene:
    """Project messages in, Foxglove messages out (see the module doc). Pure: no I/O, no clock."""

    def __init__(self, cfg: Config, epoch_offset_ns: int) -> None:
        self.epoch_offset_ns = int(epoch_offset_ns)
        self._set_config(cfg)
        self._bodies: dict[str, list[float] | None] = dict.fromkeys(BODIES)
        self._drone_q: list[float] | None = None
        self._scene_msg: Mapping[str, Any] | None = None  # the newest /scene, not yet read
        self.state: str | None = None
        self.reference: deque[tuple[float, list[float]]] = deque()
        self._next_tf = -math.inf
        self._next_scene = -math.inf
        self._next_room = -math.inf

    def set_config(self, cfg: Config) -> None:
        """Draw this config's geometry from now on (what a `/run` record's config does, without
        parsing it: the daemon's next flight, its user set)."""
        self._set_config(cfg)

    def _set_config(self, cfg: Config) -> None:
        geo = Geometry.from_config(cfg)
        self.radii = (("r_s", geo.r_s), ("r_p", geo.r_p), ("r_v", geo.r_v))
        self.keep_out_m = cfg.safety.keep_out_radius_m
        fence = _box_edges(cfg.safety.fence.min_m, cfg.safety.fence.max_m)
        # Built once: the fence never moves, the circles move with the chest's frame.
        self._fence_line = _line(2, fence, _rgba(0.7, 0.7, 0.7, 0.6), 0.01)
        self._circles = [
            (_line(1, _circle(r), _DOMAIN_COLORS[name], 0.01), name) for name, r in self.radii
        ]

    def _ts(self, t: float) -> dict[str, int]:
        return stamp(round(t * 1e9) + self.epoch_offset_ns)

    # ------------------------------------------------------------------ input

    def feed(
        self, channel: str, t: float, msg: Mapping[str, Any]
    ) -> list[tuple[str, dict[str, Any]]]:
        """The Foxglove messages (topic, payload) that `msg` on `channel` at `t` implies."""
        if channel == "/scene":
            return self._on_scene(t, msg)
        if channel == "/planner/reference":
            p = _finite3(msg.get("p"))
            if p is not None and (not self.reference or t - self.reference[-1][0] >= 0.05):
                self.reference.append((t, p))
            return []
        if channel == "/flight/state":
            self.state = str(msg.get("state"))
            return []  # its /events twin makes the Log line
        if channel == "/events":
            return self._on_event(t, msg)
        if channel == "/safety/intervention":
            text = f"safety: {msg.get('kind')} — {msg.get('reason')}"
            if msg.get("value") is not None:
                text += f" (value {msg.get('value')})"
            return [(LOG_TOPIC, self.log_msg(t, WARNING, text))]
        if channel == "/run":
            return self._on_run(msg)
        return []

    def _on_run(self, msg: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        data = msg.get("config")
        if isinstance(data, Mapping):  # the run's own geometry (arm length, fence, ...)
            from falconryd.config import config_from_mapping
            from falconryd.errors import ConfigError

            try:
                self._set_config(config_from_mapping(dict(data), "/run config"))
            except ConfigError as exc:
                log.warning("foxglove scene: /run config unreadable (%s): geometry kept", exc)
        return []

    def _on_event(self, t: float, ev: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        kind = ev.get("kind")
        if kind == "safety":
            return []  # logged from /safety/intervention
        level = INFO
        if kind == "state":
            text = f"flight: {ev.get('prev')} → {ev.get('state')} ({ev.get('event')})"
            level = _LEVELS_BY_STATE.get(str(ev.get("state")), INFO)
        elif kind == "gesture":
            text = f"gesture: {ev.get('gesture')} (d = {_num(ev.get('d'))} m)"
        elif kind == "command":
            text = f"operator: {ev.get('command')}"
            if ev.get("ok") is False:
                text += f" refused: {ev.get('error')}"
                level = WARNING
            level = ERROR if ev.get("command") == "estop" else level
        elif kind == "action":
            text = f"radio: {ev.get('action')}"
            level = ERROR if ev.get("action") == "emergency_stop" else INFO
        else:
            text = f"{kind}: " + ", ".join(f"{k}={v}" for k, v in ev.items() if k not in ("kind",))
        return [(LOG_TOPIC, self.log_msg(t, level, text))]

    def log_msg(self, t: float, level: int, text: str) -> dict[str, Any]:
        """A foxglove.Log line; `t` (loop clock) is kept in the text's prefix."""
        return {
            "timestamp": self._ts(t),
            "level": level,
            "message": f"[t={t:.3f}] {text}",
            "name": "falconryd",
            "file": "",
            "line": 0,
        }

    @property
    def bodies(self) -> dict[str, list[float] | None]:
        """Drone, chest and palm positions of the newest /scene (None: absent or not finite)."""
        self._read_scene()
        return self._bodies

    @property
    def drone_q(self) -> list[float] | None:
        """The drone's quaternion of the newest /scene."""
        self._read_scene()
        return self._drone_q

    def _read_scene(self) -> None:
        # /scene comes at the mocap rate, the outputs that read it at 50 Hz at most: a message
        # is read when one is due (or `bodies` is asked for), never one another replaced.
        msg = self._scene_msg
        if msg is None:
            return
        self._scene_msg = None
        for b in BODIES:
            self._bodies[b] = _finite3(msg.get(b))
        q = msg.get("drone_q")
        ok_q = isinstance(q, list) and len(q) == 4 and all(isinstance(x, (int, float)) for x in q)
        self._drone_q = [float(x) for x in q] if ok_q and q is not None else None

    def _on_scene(self, t: float, msg: Mapping[str, Any]) -> list[tuple[str, dict[str, Any]]]:
        self._scene_msg = msg
        out: list[tuple[str, dict[str, Any]]] = []
        if t >= self._next_tf:
            self._next_tf = max(self._next_tf + 1 / TF_RATE_HZ, t + 0.8 / TF_RATE_HZ)
            out += self._poses(t)
        if t >= self._next_scene:
            self._next_scene = max(self._next_scene + 1 / SCENE_RATE_HZ, t + 0.8 / SCENE_RATE_HZ)
            out.append((SCENE_TOPIC, self.scene_update(t)))
        if t >= self._next_room:
            self._next_room = max(self._next_room + 1 / ROOM_RATE_HZ, t + 0.8 / ROOM_RATE_HZ)
            out.append((ROOM_TOPIC, self.room_update(t)))
        return out

    # ------------------------------------------------------------------ output

    def _poses(self, t: float) -> list[tuple[str, dict[str, Any]]]:
        ts = self._ts(t)
        tfs: list[dict[str, Any]] = []
        out: list[tuple[str, dict[str, Any]]] = []
        for b in BODIES:
            p = self.bodies[b]
            if p is None:
                continue
            q = self.drone_q if b == "drone" else None
            tfs.append(
                {
                    "timestamp": ts,
                    "parent_frame_id": WORLD,
                    "child_frame_id": b,
                    "translation": _v3(p),
                    "rotation": _quat(q),
                }
            )
            out.append(
                (POSE_TOPIC.format(b), {"timestamp": ts, "frame_id": WORLD, "pose": _pose(p, q)})
            )
        if tfs:
            out.insert(0, (TF_TOPIC, {"transforms": tfs}))
        return out

    def room_update(self, t: float) -> dict[str, Any]:
        """The still parts: fence (world), keep-out sphere and r_s / r_p / r_v circles.

        The sphere and the circles are in the chest's frame, locked to it: they follow
        the chest's transform (50 Hz) between these updates. r is horizontal, so the
        circles lie in the chest's horizontal plane.
        """
        ts = self._ts(t)
        ents = [_entity(ts, "fence", lines=[self._fence_line])]
        if self.bodies["chest"] is not None:
            d = 2 * self.keep_out_m
            sphere = {
                "pose": _pose((0.0, 0.0, 0.0)),
                "size": _v3((d, d, d)),
                "color": _rgba(1.0, 0.1, 0.1, 0.15),
            }
            ents.append(_entity(ts, "keep_out", "chest", spheres=[sphere]))
            lines = [line for line, _ in self._circles]
            ents.append(_entity(ts, "domains", "chest", lines=lines))
        return {"deletions": [], "entities": ents}

    def scene_update(self, t: float) -> dict[str, Any]:
        """The moving parts as one foxglove.SceneUpdate: bodies and the reference path."""
        ts = self._ts(t)
        ents = []
        drone, chest, palm = (self.bodies[b] for b in BODIES)
        if drone is not None:
            label = {
                "pose": _pose((drone[0], drone[1], drone[2] + 0.25)),
                "billboard": True,
                "font_size": 14.0,
                "scale_invariant": True,
                "color": _rgba(1, 1, 1),
                "text": (self.state or "").upper(),
            }
            ents.append(
                _entity(
                    ts,
                    "drone",
                    cubes=[
                        {
                            "pose": _pose(drone, self.drone_q),
                            "size": _v3((0.30, 0.30, 0.08)),
                            "color": _rgba(1.0, 0.45, 0.0, 0.9),
                        }
                    ],
                    texts=[label],
                )
            )
        if chest is not None:
            ents.append(
                _entity(
                    ts,
                    "chest",
                    spheres=[
                        {
                            "pose": _pose(chest),
                            "size": _v3((0.3, 0.3, 0.3)),
                            "color": _rgba(0.6, 0.6, 0.6),
                        }
                    ],
                )
            )
        if palm is not None:
            ents.append(
                _entity(
                    ts,
                    "palm",
                    spheres=[
                        {
                            "pose": _pose(palm),
                            "size": _v3((0.1, 0.1, 0.03)),
                            "color": _rgba(0.1, 0.9, 0.3),
                        }
                    ],
                )
            )
        while self.reference and t - self.reference[0][0] > REFERENCE_PATH_S:
            self.reference.popleft()
        path = [p for _, p in self.reference]
        prims: dict[str, Any] = {}
        if len(path) >= 2:
            prims["lines"] = [_line(0, path, _rgba(0.1, 0.6, 1.0), 0.015)]
        if path:
            prims["spheres"] = [
                {
                    "pose": _pose(path[-1]),
                    "size": _v3((0.06, 0.06, 0.06)),
                    "color": _rgba(0.1, 0.6, 1.0),
                }
            ]
        ents.append(_entity(ts, "reference", WORLD, **prims))
        return {"deletions": [], "entities": ents}


def _num(x: Any) -> str:
    return f"{x:.3f}" if isinstance(x, (int, float)) and math.isfinite(x) else "—"


class Sink(Protocol):
    def write(self, channel: str, t: float, msg: Mapping[str, Any]) -> None: ...

    def declare(self, channel: str, schema: Mapping[str, Any]) -> None: ...


class FoxgloveTap:
    """A flight-log writer that also writes the Foxglove messages of what passes through.

    `write(channel, t, msg)` goes to the recorder unchanged, then the messages
    `FoxgloveScene` derives are written too; every message also goes to the `live`
    sinks (the WebSocket server). A recorder failure propagates (the Core stops
    recording and flies on); a live sink that fails is dropped with one error line,
    the recording goes on. Other attributes (`path`, `close`, `flight_log`, ...) are
    the recorder's.
    """

    def __init__(
        self,
        recorder: Any,
        cfg: Config,
        *,
        live: Iterable[Sink] = (),
        epoch_offset_ns: int | None = None,
    ) -> None:
        self.recorder = recorder
        self.live: list[Sink] = list(live)
        if epoch_offset_ns is None:
            epoch_offset_ns = getattr(recorder, "epoch_offset_ns", 0)
        self.scene = FoxgloveScene(cfg, int(epoch_offset_ns))
        for sink in (recorder, *self.live):
            if sink is not None:
                self._declare(sink)

    @staticmethod
    def _declare(sink: Sink) -> None:
        for topic, schema in SCHEMAS.items():
            sink.declare(topic, schema)

    def set_recorder(self, recorder: Any) -> None:
        """Write to `recorder` from now on (the daemon's next flight log), schemas declared."""
        if recorder is not None:
            self._declare(recorder)
        self.recorder = recorder

    def add_live(self, sink: Sink) -> None:
        """Feed `sink` too from now on (a live view opened after the recorder)."""
        self._declare(sink)
        self.live.append(sink)

    def write(self, channel: str, t: float, msg: Mapping[str, Any]) -> None:
        derived = self.scene.feed(channel, t, msg)
        if self.recorder is not None:
            self.recorder.write(channel, t, msg)
            for topic, payload in derived:
                self.recorder.write(topic, t, payload)
        for sink in list(self.live):
            try:
                sink.write(channel, t, msg)
                for topic, payload in derived:
                    sink.write(topic, t, payload)
            except Exception as exc:
                log.error(
                    "live view: %s failed (%s); it is switched off, recording goes on", sink, exc
                )
                self.live.remove(sink)

    @property
    def path(self) -> Any:
        """The recorder's file (None when only the live view is fed)."""
        return None if self.recorder is None else self.recorder.path

    def close(self) -> None:
        """Close the recorder, then the live sinks."""
        try:
            if self.recorder is not None:
                self.recorder.close()
        finally:
            for sink in self.live:
                close = getattr(sink, "close", None)
                if close is not None:
                    close()

    def __getattr__(self, name: str) -> Any:
        if name == "recorder":  # not set yet (during __init__): no recursion
            raise AttributeError(name)
        return getattr(self.recorder, name)
