"""Scenarios as data: the human's script, the drone's start, noise, faults and expectations.

A scenario is a YAML file (schema: `docs/scenarios.md`); the built-in ones ship
inside the package in `falconryd/sim/scenarios/`. Any number in it may be a
randomisation range `{range: [lo, hi]}` (uniform) or `{choice: [a, b, ...]}`:
`load_scenario()` gives the nominal scenario (range midpoints, first choices)
and `Scenario.resolve(seed)` draws one sample per seed, deterministically, for
50-seed batteries. Unknown keys and wrong types raise `ScenarioError` naming
the key path.
"""

from __future__ import annotations

import difflib
import math
import random
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from falconryd.config import parse_yaml, quote, read_text_file
from falconryd.errors import ConfigError, FalconrydError
from falconryd.sim.human import HumanSpec, ScriptStep

FAULT_KINDS = (
    "mocap_dropout",  # a body's frames are missing from the stream
    "occlusion",  # a body is streamed with tracking-valid off
    "mocap_latency",  # extra delay (+ jitter) on the mocap stream
    "mocap_bunched",  # frames held and released in bursts every `period_s` (a starved receiver)
    "mocap_freeze",  # Motive repeats the last frame
    "mocap_offset",  # a body streamed displaced by `offset` (bad solve, swapped body, forgery)
    "packet_loss",  # datagrams dropped on a link (radio | mocap)
    "duplication",  # datagrams duplicated on a link
    "link_latency",  # extra delay (+ jitter) on a link
    "radio_silence",  # nothing passes the radio link, both ways
    "battery_sag",  # the battery loses `volts`
    "sigterm",  # the daemon receives SIGTERM at t
)
BODIES = ("drone", "palm", "chest")
LINKS = ("radio", "mocap")
ACTIONS = ("stand", "stretch", "bend", "reach", "walk", "turn", "face_drone")


class ScenarioError(FalconrydError):
    """A scenario file is wrong; the message names the file and key path."""


@dataclass(frozen=True)
class Fault:
    """One scheduled fault, active on [t, t + duration_s) (sigterm and battery_sag: from t on)."""

    kind: str
    t: float
    duration_s: float = math.inf
    body: str | None = None
    link: str | None = None
    rate: float = 1.0
    extra_s: float = 0.0
    jitter_s: float = 0.0
    volts: float = 0.0
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)  # mocap_offset: added to the pose [m]
    period_s: float = 0.0  # mocap_bunched: frames are released together every period_s

    def active(self, t: float) -> bool:
        return self.t <= t < self.t + self.duration_s


@dataclass(frozen=True)
class MocapSpec:
    rate_hz: float = 120.0
    noise_m: float = 0.0005  # position noise std per axis (Motive: sub-millimetre)
    noise_rad: float = 0.002  # orientation noise std
    latency_s: float = 0.004  # capture → datagram
    jitter_s: float = 0.0005
    drop_rate: float = 0.0  # fraction of frames lost at random


@dataclass(frozen=True)
class RadioSpec:
    latency_s: float = 0.002
    jitter_s: float = 0.0005
    loss_rate: float = 0.0
    duplicate_rate: float = 0.0


@dataclass(frozen=True)
class OperatorSpec:
    start_s: float = 2.0  # when the operator sends "start"
    commands: tuple[tuple[float, str], ...] = ()  # further (t, command): land, stop, estop, ...


@dataclass(frozen=True)
class DroneSpec:
    position: tuple[float, float, float] = (2.5, 0.0, 0.0)
    yaw_deg: float = 180.0
    battery_charge: float = 1.0  # state of charge of the 2S LiPo at the start (0–1)


@dataclass
class Scenario:
    """A resolved scenario (no ranges left)."""

    name: str
    description: str
    duration_s: float
    operator: OperatorSpec
    drone: DroneSpec
    human: HumanSpec
    mocap: MocapSpec
    radio: RadioSpec
    faults: list[Fault]
    expect: dict[str, Any]
    raw: dict[str, Any] = field(repr=False, default_factory=dict)
    source: str = ""
    seed: int | None = None

    def resolve(self, seed: int | None) -> Scenario:
        """This scenario with its ranges drawn for `seed` (None: nominal)."""
        return build_scenario(self.raw, self.source, seed)

    def faults_at(self, t: float) -> list[Fault]:
        return [f for f in self.faults if f.active(t)]


# --------------------------------------------------------------------------- parsing


class _Ctx:
    def __init__(self, source: str, seed: int | None) -> None:
        self.source = source
        self.rng = random.Random(seed) if seed is not None else None

    def fail(self, path: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {path}: {msg}")

    def value(self, v: Any, path: str) -> Any:
        """Resolve {range: [lo, hi]} / {choice: [...]} against the seed."""
        if isinstance(v, dict) and set(v) == {"range"}:
            r = v["range"]
            if (
                not isinstance(r, list)
                or len(r) != 2
                or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in r)
                or r[0] > r[1]
            ):
                raise self.fail(
                    path, f"range must be [lo, hi] numbers with lo ≤ hi, got {quote(r)}"
                )
            lo, hi = float(r[0]), float(r[1])
            return (lo + hi) / 2 if self.rng is None else self.rng.uniform(lo, hi)
        if isinstance(v, dict) and set(v) == {"choice"}:
            c = v["choice"]
            if not isinstance(c, list) or not c:
                raise self.fail(path, f"choice must be a non-empty list, got {quote(c)}")
            return c[0] if self.rng is None else self.rng.choice(c)
        return v

    def num(self, m: dict, key: str, path: str, default: float | None = None,
            lo: float | None = None, hi: float | None = None) -> float:  # fmt: skip
        where = f"{path}.{key}" if path else key
        if key not in m:
            if default is None:
                raise self.fail(where, "missing (a number)")
            return default
        v = self.value(m[key], where)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise self.fail(where, f"expected a number, got {quote(v)}")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.fail(where, f"expected a number in [{lo}, {hi}], got {quote(v)}")
        return float(v)

    def vec(self, m: dict, key: str, path: str, n: tuple[int, ...], default: tuple) -> tuple:
        where = f"{path}.{key}" if path else key
        if key not in m:
            return default
        v = self.value(m[key], where)
        if not isinstance(v, list) or len(v) not in n:
            raise self.fail(
                where, f"expected a list of {' or '.join(map(str, n))} numbers, got {quote(v)}"
            )
        out = []
        for i, x in enumerate(v):
            x = self.value(x, f"{where}[{i}]")
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise self.fail(f"{where}[{i}]", f"expected a number, got {quote(x)}")
            out.append(float(x))
        return tuple(out)

    def mapping(self, m: Any, path: str, allowed: tuple[str, ...]) -> dict:
        if m is None:
            return {}
        if not isinstance(m, dict):
            raise self.fail(path, f"expected a mapping, got {quote(m)}")
        for k in m:
            if k not in allowed:
                near = difflib.get_close_matches(str(k)[:80], allowed, n=1)
                hint = f" (did you mean '{near[0]}'?)" if near else ""
                shown = k if isinstance(k, str) and len(k) <= 80 else quote(k)
                raise self.fail(f"{path}.{shown}" if path else shown, f"unknown key{hint}")
        return m


def _script(ctx: _Ctx, items: Any, path: str) -> list[ScriptStep]:
    if items is None:
        return []
    if not isinstance(items, list):
        raise ctx.fail(path, "expected a list of steps")
    out = []
    keys = ("t", "action", "duration_s", "to", "path", "speed_mps", "facing_deg", "rate_dps", "d_m")
    for i, it in enumerate(items):
        p = f"{path}[{i}]"
        m = ctx.mapping(it, p, keys)
        action = ctx.value(m.get("action"), f"{p}.action")
        if action not in ACTIONS:
            raise ctx.fail(
                f"{p}.action", f"expected one of {', '.join(ACTIONS)}, got {quote(action)}"
            )
        to = ctx.vec(m, "to", p, (2,), None) if "to" in m else None  # type: ignore[arg-type]
        path: list[tuple[float, float]] = []
        if "path" in m:
            pts = ctx.value(m["path"], f"{p}.path")
            if not isinstance(pts, list) or not pts:
                raise ctx.fail(f"{p}.path", "expected a list of [x, y] points")
            path = [
                ctx.vec({f"path[{j}]": pt}, f"path[{j}]", p, (2,), ()) for j, pt in enumerate(pts)
            ]  # type: ignore[misc]
        if action == "walk" and to is None and not path:
            raise ctx.fail(p, "a walk needs 'to: [x, y]' or 'path: [[x, y], ...]'")
        if action == "reach" and "d_m" not in m:
            raise ctx.fail(p, "a reach needs 'd_m' (chest–palm distance)")
        out.append(
            ScriptStep(
                t=ctx.num(m, "t", p, lo=0),
                action=action,
                duration_s=ctx.num(m, "duration_s", p, lo=0.05, hi=10)
                if "duration_s" in m
                else None,
                to=to,
                path=tuple(path),
                speed_mps=ctx.num(m, "speed_mps", p, 1.0, lo=0.05, hi=1.5),
                facing_deg=ctx.num(m, "facing_deg", p) if "facing_deg" in m else None,
                rate_dps=ctx.num(m, "rate_dps", p, 120.0, lo=1, hi=720),
                d_m=ctx.num(m, "d_m", p, lo=0.1, hi=0.9) if "d_m" in m else None,
            )
        )
    return out


def _human(ctx: _Ctx, raw: Any) -> HumanSpec:
    keys = (
        "height_m", "arm_length_m", "position", "facing_deg", "gesture", "palm_lateral_m",
        "palm_radius_m", "stretch_s", "bend_s", "tremor_m", "sway_m", "face_travel", "script",
        "replay",
    )  # fmt: skip
    m = ctx.mapping(raw, "human", keys)
    gesture = ctx.value(m.get("gesture", "bent"), "human.gesture")
    if gesture not in ("bent", "stretched"):
        raise ctx.fail("human.gesture", f"expected 'bent' or 'stretched', got {quote(gesture)}")
    replay = None
    offset_s = 0.0
    if "replay" in m:
        from falconryd.sim.recorded import RecordingError, load_flight

        r = ctx.mapping(m["replay"], "human.replay", ("flight", "body", "from_s", "origin"))
        name = r.get("flight")
        if not isinstance(name, str):
            raise ctx.fail("human.replay.flight", "expected a flight name")
        try:
            flight = load_flight(name)
        except RecordingError as exc:
            raise ctx.fail("human.replay.flight", str(exc)) from None
        body = r.get("body", "chest")
        if body not in flight.tracks:
            raise ctx.fail("human.replay.body", f"flight {name} has no body {quote(body)}")
        tr = flight.tracks[body]
        offset_s = ctx.num(r, "from_s", "human.replay", float(tr.t[0]))
        origin = ctx.vec(r, "origin", "human.replay", (2,), (0.0, 0.0))
        start = tr.position_at(offset_s)
        pos = tr.position.copy()
        pos[:, 0] += origin[0] - start[0]
        pos[:, 1] += origin[1] - start[1]
        replay = type(tr)(tr.body, tr.t, pos, tr.quaternion)
    return HumanSpec(
        height_m=ctx.num(m, "height_m", "human", 1.70, lo=1.2, hi=2.1),
        arm_length_m=ctx.num(m, "arm_length_m", "human", 0.65, lo=0.4, hi=0.9),
        position=ctx.vec(m, "position", "human", (2,), (0.0, 0.0)),  # type: ignore[arg-type]
        facing_deg=ctx.num(m, "facing_deg", "human", 0.0),
        gesture=gesture,
        palm_lateral_m=ctx.num(m, "palm_lateral_m", "human", 0.12, lo=0, hi=0.3),
        palm_radius_m=ctx.num(m, "palm_radius_m", "human", 0.06, lo=0.02, hi=0.15),
        stretch_s=ctx.num(m, "stretch_s", "human", 0.6, lo=0.1, hi=3),
        bend_s=ctx.num(m, "bend_s", "human", 0.4, lo=0.1, hi=3),
        tremor_m=ctx.num(m, "tremor_m", "human", 0.001, lo=0, hi=0.02),
        sway_m=ctx.num(m, "sway_m", "human", 0.004, lo=0, hi=0.05),
        face_travel=bool(m.get("face_travel", True)),
        script=_script(ctx, m.get("script"), "human.script"),
        replay=replay,
        replay_offset_s=offset_s,
    )


def _faults(ctx: _Ctx, items: Any) -> list[Fault]:
    if items is None:
        return []
    if not isinstance(items, list):
        raise ctx.fail("faults", "expected a list")
    keys = (
        "kind", "t", "duration_s", "body", "link", "rate", "extra_s", "jitter_s", "volts",
        "offset", "period_s",
    )  # fmt: skip
    out = []
    for i, it in enumerate(items):
        p = f"faults[{i}]"
        m = ctx.mapping(it, p, keys)
        kind = ctx.value(m.get("kind"), f"{p}.kind")
        if kind not in FAULT_KINDS:
            raise ctx.fail(
                f"{p}.kind", f"expected one of {', '.join(FAULT_KINDS)}, got {quote(kind)}"
            )
        body = ctx.value(m.get("body"), f"{p}.body")
        if kind in ("mocap_dropout", "occlusion", "mocap_offset") and body not in BODIES:
            raise ctx.fail(f"{p}.body", f"expected one of {', '.join(BODIES)}, got {quote(body)}")
        link = ctx.value(m.get("link"), f"{p}.link")
        if kind in ("packet_loss", "duplication", "link_latency") and link not in LINKS:
            raise ctx.fail(f"{p}.link", f"expected one of {', '.join(LINKS)}, got {quote(link)}")
        period = ctx.num(m, "period_s", p, 0.0, lo=0, hi=5)
        if kind == "mocap_bunched" and not period > 0:
            raise ctx.fail(f"{p}.period_s", "mocap_bunched needs a burst period > 0 s")
        out.append(
            Fault(
                kind=kind,
                t=ctx.num(m, "t", p, lo=0),
                duration_s=ctx.num(m, "duration_s", p, math.inf, lo=0),
                body=body,
                link=link,
                rate=ctx.num(m, "rate", p, 1.0, lo=0, hi=1),
                extra_s=ctx.num(m, "extra_s", p, 0.0, lo=0, hi=5),
                jitter_s=ctx.num(m, "jitter_s", p, 0.0, lo=0, hi=1),
                volts=ctx.num(m, "volts", p, 0.0, lo=0, hi=5),
                offset=ctx.vec(m, "offset", p, (3,), (0.0, 0.0, 0.0)),  # type: ignore[arg-type]
                period_s=period,
            )
        )
    return out


TOP_KEYS = (
    "name", "description", "duration_s", "operator", "drone", "human", "mocap", "radio",
    "faults", "expect",
)  # fmt: skip
EXPECT_KEYS = (
    "landed", "max_landing_error_m", "no_violations", "min_chest_distance_m", "max_time_to_land_s",
    "final_states", "max_rmse_m", "max_lag_s", "stays_in_fence", "never_from_behind",
    "no_approach_while_bent", "lands_in_place", "lands_in_place_or_on_palm",
    "lands_after_sigterm", "max_gesture_changes",
    "no_lock", "failsafe_taken", "lands_on_low_battery", "lands_by_the_battery_rule", "notes",
)  # fmt: skip


def _text(ctx: _Ctx, v: Any, path: str) -> str:
    if not isinstance(v, str):
        raise ctx.fail(path, f"expected a string, got {quote(v)}")
    return v.strip()


def build_scenario(raw: Any, source: str = "scenario", seed: int | None = None) -> Scenario:
    """A Scenario from parsed YAML; ScenarioError names the first problem."""
    ctx = _Ctx(source, seed)
    m = ctx.mapping(raw, "", TOP_KEYS)
    name = m.get("name")
    if not isinstance(name, str) or not name:
        raise ctx.fail("name", "missing (a string)")
    op = ctx.mapping(m.get("operator"), "operator", ("start_s", "commands"))
    cmds = []
    for i, c in enumerate(op.get("commands") or []):
        cm = ctx.mapping(c, f"operator.commands[{i}]", ("t", "command"))
        cmd = cm.get("command")
        if cmd not in ("start", "stop", "land", "estop", "reset"):
            raise ctx.fail(f"operator.commands[{i}].command", f"unknown command {quote(cmd)}")
        cmds.append((ctx.num(cm, "t", f"operator.commands[{i}]", lo=0), cmd))
    dr = ctx.mapping(m.get("drone"), "drone", ("position", "yaw_deg", "battery_charge"))
    pos = ctx.vec(dr, "position", "drone", (2, 3), (2.5, 0.0, 0.0))
    if len(pos) == 2:
        pos = (*pos, 0.0)
    mo = ctx.mapping(m.get("mocap"), "mocap", tuple(MocapSpec.__dataclass_fields__))
    d = MocapSpec()
    mocap = MocapSpec(
        rate_hz=ctx.num(mo, "rate_hz", "mocap", d.rate_hz, lo=30, hi=360),
        noise_m=ctx.num(mo, "noise_m", "mocap", d.noise_m, lo=0, hi=0.1),
        noise_rad=ctx.num(mo, "noise_rad", "mocap", d.noise_rad, lo=0, hi=0.5),
        latency_s=ctx.num(mo, "latency_s", "mocap", d.latency_s, lo=0, hi=1),
        jitter_s=ctx.num(mo, "jitter_s", "mocap", d.jitter_s, lo=0, hi=0.5),
        drop_rate=ctx.num(mo, "drop_rate", "mocap", d.drop_rate, lo=0, hi=1),
    )
    ra = ctx.mapping(m.get("radio"), "radio", tuple(RadioSpec.__dataclass_fields__))
    r = RadioSpec()
    radio = RadioSpec(
        latency_s=ctx.num(ra, "latency_s", "radio", r.latency_s, lo=0, hi=1),
        jitter_s=ctx.num(ra, "jitter_s", "radio", r.jitter_s, lo=0, hi=0.5),
        loss_rate=ctx.num(ra, "loss_rate", "radio", r.loss_rate, lo=0, hi=1),
        duplicate_rate=ctx.num(ra, "duplicate_rate", "radio", r.duplicate_rate, lo=0, hi=1),
    )
    expect = dict(ctx.mapping(m.get("expect"), "expect", EXPECT_KEYS))
    for k, v in list(expect.items()):
        expect[k] = ctx.value(v, f"expect.{k}")
    return Scenario(
        name=name,
        description=_text(ctx, m.get("description", ""), "description"),
        duration_s=ctx.num(m, "duration_s", "", 40.0, lo=1, hi=3600),
        operator=OperatorSpec(
            start_s=ctx.num(op, "start_s", "operator", 2.0, lo=0), commands=tuple(cmds)
        ),
        drone=DroneSpec(
            position=pos,  # type: ignore[arg-type]
            yaw_deg=ctx.num(dr, "yaw_deg", "drone", 180.0),
            battery_charge=ctx.num(dr, "battery_charge", "drone", 1.0, lo=0, hi=1),
        ),
        human=_human(ctx, m.get("human")),
        mocap=mocap,
        radio=radio,
        faults=_faults(ctx, m.get("faults")),
        expect=expect,
        raw=raw,
        source=source,
        seed=seed,
    )


# --------------------------------------------------------------------------- lookup


def _builtin_dir() -> Path:
    return Path(str(resources.files("falconryd.sim") / "scenarios"))


def list_scenarios() -> list[str]:
    """Names of the built-in scenarios."""
    return sorted(p.stem for p in _builtin_dir().glob("*.yaml"))


def load_scenario(name_or_path: str | Path, seed: int | None = None) -> Scenario:
    """A built-in scenario by name, or a YAML file by path; nominal unless `seed` is given."""
    p = Path(name_or_path)
    if not (p.suffix in (".yaml", ".yml") and p.is_file()):
        cand = _builtin_dir() / f"{name_or_path}.yaml"
        if not cand.is_file():
            known = list_scenarios()
            near = difflib.get_close_matches(str(name_or_path), known, n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            raise ScenarioError(
                f"unknown scenario {str(name_or_path)!r}{hint}; built-in: {', '.join(known)}"
            )
        p = cand
    try:
        text = read_text_file(p, "scenario file")  # the config's guards: size, type, UTF-8
        raw = parse_yaml(text, str(p))
    except ConfigError as exc:
        raise ScenarioError(str(exc)) from None
    return build_scenario(raw, str(p), seed)
