"""The pre-flight checklist: what must hold before `start` (in the spirit of PX4's arming checks).

Pure: `run_checks(cfg, scene, telemetry, now, ...)` reads the tracker's scene
and the backend's telemetry and returns a `Checklist` — every check with
its value, its limit, and, when it fails, one sentence in the operator's
words ("the drone is not level (tilted 14°)"). `start` is
refused unless every check passes; `falconryd preflight` prints the list;
`status` says `ready` only when it passes.

Checks, in the order the operator fixes them:

* the radio link is up and the vehicle was heard within `radio.link_timeout_s`, answers
  fast enough (`radio.link_rtt_max_s`) and often enough (`radio.link_min_answered` of our
  probes: a link lossier than that is refused, not flown);
* the vehicle is not locked (an emergency stop or its watchdog fired: only a
  power cycle of the drone clears it, the firmware's rule);
* drone, palm and chest are tracked and fresh;
* the drone rests on the floor (not when relaunching from the palm), level,
  inside the fence;
* the on-board position estimate agrees with the mocap (the estimator has
  converged on the forwarded pose);
* the battery is at or above `preflight.min_battery_v`;
* the user (chest and palm) stands inside the room's fence;
* the flight log is recording (`flightlog.recorder.flight_log_problem`, passed in);
* the daemon itself runs on time: no fault of its own timing (a loop stall, a late
  tick) is still held by the monitor — a flight started then would go straight to
  its failsafe (`held_faults`, passed in: `Monitor.held_faults`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from falconryd.config import Config
from falconryd.geometry import is_finite, norm, quat_tilt
from falconryd.safety.battery import OK
from falconryd.safety.monitor import Fault
from falconryd.scene import BodyState, Scene
from falconryd.setpoint import Telemetry

# Vehicle state words (radio backends) that mean: locked until cleared on the vehicle itself.
LOCKED_STATES = frozenset({"locked", "crashed", "terminated"})


@dataclass(frozen=True, slots=True)
class Check:
    """One line of the checklist."""

    key: str  # stable identifier: "link", "drone_tracked", ...
    label: str  # what is checked, in the operator's words
    ok: bool
    value: str  # what was measured ("–" when nothing could be)
    limit: str  # what it must be
    problem: str = ""  # when failed: one sentence for the operator

    def as_dict(self) -> dict[str, Any]:
        return {
            "key": self.key,
            "label": self.label,
            "ok": self.ok,
            "value": self.value,
            "limit": self.limit,
            "problem": self.problem or None,
        }


@dataclass(frozen=True, slots=True)
class Checklist:
    checks: tuple[Check, ...]

    @property
    def passed(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def failed(self) -> tuple[Check, ...]:
        return tuple(c for c in self.checks if not c.ok)

    def refusal(self) -> str:
        """One line naming every failed check: why `start` is refused."""
        problems = [c.problem for c in self.failed if c.problem]
        return "not ready to fly: " + "; ".join(dict.fromkeys(problems))

    def as_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "failed": [c.key for c in self.failed],
            "checks": [c.as_dict() for c in self.checks],
        }


def _fmt(x: float | None, unit: str, digits: int = 2) -> str:
    if x is None or not math.isfinite(x):
        return "–"
    sep = "" if unit == "°" else " "
    return f"{x:.{digits}f}{sep}{unit}".rstrip()


def _vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{float(x):.2f}" for x in v) + ")"


def _check(key: str, label: str, ok: bool, value: str, limit: str, problem: str) -> Check:
    return Check(key, label, ok, value, limit, "" if ok else problem)


def _tracked(role: str, b: BodyState | None, max_age_s: float) -> Check:
    label = f"{role} tracked and fresh"
    limit = f"trusted, age ≤ {max_age_s * 1000:.0f} ms"
    if b is None:
        return _check(f"{role}_tracked", label, False, "never seen", limit,
                      f"the {role} is not seen by the mocap")  # fmt: skip
    age = b.age_s
    value = f"{'trusted' if b.trusted else 'untrusted'}, age {_fmt(age * 1000, 'ms', 0)}"
    ok = b.trusted and math.isfinite(age) and age <= max_age_s and is_finite(b.position)
    if not b.trusted:
        why = f"the {role} is not tracked reliably (markers hidden?)"
    else:
        why = f"the {role}'s mocap data is stale ({_fmt(age, 's')} old)"
    return _check(f"{role}_tracked", label, ok, value, limit, why)


def _inside(p: np.ndarray, lo: np.ndarray, hi: np.ndarray, axes: slice = slice(0, 3)) -> bool:
    return bool(np.all(p[axes] >= lo[axes]) and np.all(p[axes] <= hi[axes]))


def run_checks(
    cfg: Config,
    scene: Scene,
    telemetry: Telemetry | None,
    now: float,
    *,
    from_palm: bool = False,
    flightlog_error: str | None = None,
    held_faults: tuple[Fault, ...] = (),
    battery_level: str = OK,
) -> Checklist:
    """`flightlog_error`: why no flight log is being written (None: it is); `held_faults`:
    the monitor's faults reported from outside the scene and still held; `battery_level`:
    the battery watch's latched level (`safety.battery`: it clears only on a pack swap)."""
    pf = cfg.preflight
    checks: list[Check] = []
    # --- the radio link and the vehicle's own state
    timeout = cfg.radio.link_timeout_s
    tel = telemetry
    age = tel.age(now) if tel is not None else math.inf
    link_ok = tel is not None and tel.connected and age <= timeout
    if tel is None:
        why = "the radio is not connected yet"
    elif not math.isfinite(age):
        why = "nothing heard from the drone over the radio"
    else:
        why = f"the radio link is down (nothing heard from the drone for {age:.1f} s)"
    checks.append(_check("link", "radio link up", link_ok,
                         "not connected" if tel is None else f"heard {_fmt(age, 's')} ago",
                         f"≤ {timeout:.2f} s", why))  # fmt: skip
    # A link that answers, but late: the drone would fly on poses that old (radio.round_trip).
    rtt = tel.rtt_s if tel is not None else None
    rtt_max = cfg.radio.link_rtt_max_s
    checks.append(_check("link_fast", "radio link fast", rtt is None or rtt <= rtt_max,
                         "not measured" if rtt is None else f"round trip {rtt * 1000:.0f} ms",
                         f"≤ {rtt_max * 1000:.0f} ms",
                         f"the radio link is slow (round trip {(rtt or 0) * 1000:.0f} ms, at most "
                         f"{rtt_max * 1000:.0f} ms): the drone would fly on late poses; move "
                         "the radio closer or away from interference"))  # fmt: skip
    # A link that answers, but loses much of what we send: commands would need many tries
    # and the keep-alives could lapse (the share of our probes answered, `ack_quality`).
    answered = tel.ack_quality if tel is not None else None
    least = cfg.radio.link_min_answered
    checks.append(_check("link_clean", "radio link not too lossy",
                         answered is None or answered >= least,
                         "not measured" if answered is None
                         else f"{answered * 100:.0f} % of requests answered",
                         f"≥ {least * 100:.0f} %",
                         f"the radio link loses too much ({(answered or 0) * 100:.0f} % of our "
                         f"requests answered, at least {least * 100:.0f} %): move the radio "
                         "closer or away from interference"))  # fmt: skip
    state = tel.state if tel is not None else "unknown"
    locked = state in LOCKED_STATES
    checks.append(_check("vehicle_unlocked", "drone not locked", not locked, state,
                         "not locked",
                         "the drone is locked (emergency stop or its watchdog fired): "
                         "power-cycle it"))  # fmt: skip
    # --- the bodies
    s = cfg.safety
    drone_tracked = _tracked("drone", scene.drone, s.drone_stale_brake_s)
    checks.append(drone_tracked)
    checks.append(_tracked("palm", scene.palm, s.user_stale_s))
    checks.append(_tracked("chest", scene.chest, s.user_stale_s))
    lo = np.asarray(s.fence.min_m, dtype=float)
    hi = np.asarray(s.fence.max_m, dtype=float)
    d = scene.drone
    # The checks on the drone's pose say nothing more when it is not tracked (named above).
    dp = d.position if drone_tracked.ok and d is not None else None
    # --- the drone's pose
    if not from_palm:
        z = float(dp[2]) if dp is not None else None
        checks.append(_check("drone_on_floor", "drone on the floor",
                             z is not None and z <= pf.floor_height_m, f"height {_fmt(z, 'm')}",
                             f"≤ {pf.floor_height_m:.2f} m",
                             "the drone is not on the floor" if z is not None else ""))  # fmt: skip
    tilt = (
        math.degrees(quat_tilt(d.quaternion))
        if dp is not None
        and d is not None
        and is_finite(d.quaternion)
        and np.linalg.norm(d.quaternion) > 0.5
        else None
    )
    checks.append(_check("drone_level", "drone level",
                         tilt is not None and tilt < pf.max_tilt_deg, _fmt(tilt, "°", 1),
                         f"< {pf.max_tilt_deg:g}°",
                         f"the drone is not level (tilted {_fmt(tilt, '°', 0)})"
                         if tilt is not None else ""))  # fmt: skip
    inside = dp is not None and _inside(dp, lo, hi)
    checks.append(_check("drone_in_fence", "drone inside the fence", inside,
                         "–" if dp is None else f"{_vec(dp)} m",
                         f"{_vec(lo)}..{_vec(hi)} m",
                         "the drone is outside the fence" if dp is not None else ""))  # fmt: skip
    # --- the on-board estimator against the mocap
    est = tel.position if tel is not None else None
    err = (
        norm(np.asarray(est, dtype=float) - dp)
        if est is not None and dp is not None and is_finite(np.asarray(est, dtype=float))
        else None
    )
    checks.append(_check("estimate_agrees", "on-board estimate agrees with mocap",
                         err is not None and err <= pf.max_estimate_error_m,
                         _fmt(None if err is None else err * 100, "cm", 1),
                         f"≤ {pf.max_estimate_error_m * 100:.0f} cm",
                         f"the drone's own position estimate is {err * 100:.0f} cm off the mocap "
                         "(estimator not converged)" if err is not None
                         else "the drone reports no position estimate" if dp is not None
                         else ""))  # fmt: skip
    # --- the battery
    # A pack that went low in flight reads higher again at rest: its latched level, not
    # its resting voltage, says whether it may fly (it clears only on a swap).
    v = tel.battery_v if tel is not None else None
    latched = battery_level != OK
    v_ok = v is not None and math.isfinite(v) and v >= pf.min_battery_v and not latched
    if latched:
        why = f"the battery went {battery_level} in flight: swap the pack"
    elif v is not None:
        why = f"the battery is low ({v:.2f} V)"
    else:
        why = "the drone reports no battery voltage"
    checks.append(_check("battery", "battery charged", v_ok,
                         _fmt(v, "V") + (f" ({battery_level})" if latched else ""),
                         f"≥ {pf.min_battery_v:.2f} V, not low in flight", why))  # fmt: skip
    # --- the user
    user = [b.position for b in (scene.chest, scene.palm) if b is not None]
    room = bool(user) and all(is_finite(p) and _inside(p, lo, hi, slice(0, 2)) for p in user)
    where = (
        "–"
        if scene.chest is None
        else "chest (" + ", ".join(f"{x:.2f}" for x in scene.chest.position[:2]) + ") m"
    )
    checks.append(_check("user_in_room", "user inside the room", room, where,
                         "chest and palm inside the fence",
                         "the user is outside the room (fence)" if user
                         else "the user is not seen"))  # fmt: skip
    # --- the flight log
    checks.append(_check("flightlog", "flight log recording", flightlog_error is None,
                         "recording" if flightlog_error is None else "not recording",
                         "recording to daemon.flightlog_dir",
                         f"{flightlog_error}"))  # fmt: skip
    # --- the daemon's own timing: a stall seen just now is still held as a fault, and a
    # flight started under it would brake or land at once (seen: cflib's connect-time work
    # stalled the loop 0.74 s right before a `start`).
    worst = max(held_faults, key=lambda f: f.action, default=None)
    checks.append(_check("daemon_on_time", "daemon running on time", worst is None,
                         "on time" if worst is None else worst.reason,
                         "no timing fault held",
                         f"{worst.reason} just now (a busy computer?): try again in a moment"
                         if worst is not None else ""))  # fmt: skip
    return Checklist(tuple(checks))


def problems(checklist: dict[str, Any]) -> list[str]:
    """The failed checks' sentences of a checklist as the daemon sends it, each once."""
    checks = checklist.get("checks") or []
    return list(dict.fromkeys(str(c["problem"]) for c in checks if c.get("problem")))


def render(checklist: dict[str, Any]) -> str:
    """A checklist (`Checklist.as_dict()`, as the daemon sends it) as the operator reads it."""
    checks = checklist.get("checks") or []
    width = max((len(str(c.get("label", ""))) for c in checks), default=0)
    lines = []
    for c in checks:
        mark = "✓" if c.get("ok") else "✗"
        lines.append(f"{mark} {c.get('label', ''):<{width}}  {c.get('value', ''):<24}  "
                     f"limit {c.get('limit', '')}")  # fmt: skip
    failed = problems(checklist)
    lines.append("ready to fly" if not failed else "not ready: " + "; ".join(failed))
    return "\n".join(lines)
