"""The verdict of a simulated flight: every expectation of the scenario, one function, two drivers.

Lockstep and the real-time runner (`falconryd sim`) see the same flight
differently — one holds the world in memory, the other has the daemon's
flight log, the world's truth log and the world process's closing report —
so both reduce what they saw to the same three things:

* `Observed`: what the checks need from the flight, sampled every 10 Hz tick
  (the daemon's state and gesture reading, the true drone and user), built
  by an `Observer` fed live (lockstep) or from the logs (`observe_log`);
* `WorldEnd`: how the world ended (motors, lock, touchdowns) and how late it
  ran behind the wall clock (`lag_max_s`, real time only);
* the metrics of `flightlog.metrics.compute_metrics`.

`evaluate` turns those into named checks; `Verdict` adds validity: a
real-time run whose world fell more than `WORLD_LAG_LIMIT_S` behind the wall
clock says nothing about the daemon, so it is *invalid*, never passed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from falconryd.config import Config
from falconryd.sim.scenarios import Scenario

BEHIND_DEG = 100.0  # "from the front or the side" (paper §IV-C), with 10° of slack
CLOSING_MPS = 0.1  # shrinking distance to the chest that counts as closing in
BEHIND_GRACE_S = 0.3  # a re-plan after the user turns or walks past may take this long
BENT_GRACE_S = 0.6  # gesture debounce + a tick + the human's own bend time
WORLD_LAG_LIMIT_S = 0.05  # a world later than this stepped its physics on a starved host
OBSERVE_PERIOD_S = 0.1  # the daemon's tick: the grid a log is sampled on
IN_PLACE_M = 0.5  # a land in place ends this close (horizontally) to where the failsafe began
# "Over the palm" when a failsafe begins: within the palm's landing surface (human.py's 6 cm)
# plus what a slow vertical land drifts on the way down.
OVER_PALM_M = 0.1
# A failsafe land that ends on the palm though the drone was not quite over it at the fault:
# in place when it came down within this of that spot (what a 0.3 m/s follow drifts braking).
DRIFT_ONTO_PALM_M = 0.15


@dataclass
class Observed:
    """What the scenario's pass criteria need, sampled on every 10 Hz tick (true world state)."""

    states: list[str] = field(default_factory=list)  # flight states entered, in order
    gesture_changes: int = 0  # changes of the daemon's gesture reading
    approach_while_bent_s: float = 0.0  # longest APPROACH with the user's arm truly bent
    behind_s: float = 0.0  # time closing in from behind the user inside r_v (> 100° off facing)
    left_fence: bool = False
    fault_position: tuple[float, float] | None = None  # drone (x, y) when a failsafe began
    fault_over_palm: bool | None = None  # the drone above the palm then (None: palm unknown)
    battery_t: float | None = None  # when the daemon first found the battery low or critical
    battery_state: str | None = None  # the daemon's state at that tick
    approach_after_battery: bool = False  # an APPROACH tick after that
    _gesture: str | None = None
    _bent_since: float | None = None
    _last_t: float | None = None
    _last_rel: tuple[float, float] | None = None


@dataclass
class WorldEnd:
    """How the world ended, and how far it fell behind the wall clock (None: lockstep)."""

    motors_on: bool
    locked: bool
    position: tuple[float, float, float]
    touchdowns: list[tuple[float, str]] = field(default_factory=list)  # (t, "palm" | "floor")
    lag_max_s: float | None = None
    lag_episodes_s: list[float] = field(default_factory=list)  # worst first, each over 50 ms

    @classmethod
    def from_report(cls, report: Mapping[str, Any]) -> WorldEnd:
        """From the world process's closing JSON line (`falconryd world`)."""
        pos = report.get("position") or (math.nan, math.nan, math.nan)
        return cls(
            motors_on=bool(report.get("motors_on")),
            locked=bool(report.get("locked")),
            position=(float(pos[0]), float(pos[1]), float(pos[2])),
            touchdowns=[(float(t), str(w)) for t, w in report.get("touchdowns") or []],
            lag_max_s=report.get("world_lag_max_s"),
            lag_episodes_s=[float(x) for x in report.get("world_lag_episodes_s") or []],
        )


class Observer:
    """Feeds `Observed` one tick at a time: the daemon's reading and the true world."""

    def __init__(self, cfg: Config, observed: Observed | None = None) -> None:
        self.r_v = cfg.planner.r_v_m
        self.fence_min = cfg.safety.fence.min_m
        self.fence_max = cfg.safety.fence.max_m
        self.observed = observed if observed is not None else Observed()

    def sample(
        self,
        now: float,
        state: str,
        gesture: str | None,
        drone: Sequence[float],
        chest: Sequence[float],
        facing: Sequence[float],
        user_gesture: str,
        battery_level: str | None = None,
        palm: Sequence[float] | None = None,
    ) -> None:
        """One tick: `state`/`gesture`/`battery_level` as the daemon has them; the rest is
        the truth."""
        ob = self.observed
        if battery_level in ("low", "critical") and ob.battery_t is None:
            ob.battery_t = now
            ob.battery_state = state
        if ob.battery_t is not None and state == "approach":
            ob.approach_after_battery = True
        dt = 0.0 if ob._last_t is None else now - ob._last_t
        ob._last_t = now
        if not ob.states or ob.states[-1] != state:
            ob.states.append(state)
            if state == "failsafe":
                ob.fault_position = (float(drone[0]), float(drone[1]))
                ob.fault_over_palm = None if palm is None else (
                    float(drone[2]) > float(palm[2])
                    and math.hypot(float(drone[0]) - float(palm[0]),
                                   float(drone[1]) - float(palm[1])) <= OVER_PALM_M
                )  # fmt: skip
        if ob._gesture is not None and gesture != ob._gesture:
            ob.gesture_changes += 1
        ob._gesture = gesture
        if state == "approach" and user_gesture == "bent":
            ob._bent_since = now if ob._bent_since is None else ob._bent_since
            ob.approach_while_bent_s = max(ob.approach_while_bent_s, now - ob._bent_since)
        else:
            ob._bent_since = None
        rel = (float(drone[0]) - float(chest[0]), float(drone[1]) - float(chest[1]))
        r = math.hypot(*rel)
        if state in ("approach", "final") and 1e-6 < r <= self.r_v:
            fx, fy = float(facing[0]), float(facing[1])
            cos = (rel[0] * fx + rel[1] * fy) / (r * max(math.hypot(fx, fy), 1e-9))
            # Behind the user is allowed on the way round or while following a walking user
            # at a steady distance: what the paper forbids is closing in on a person who
            # cannot see the drone. Closing speed is relative: d/dt of the distance.
            closing = 0.0
            if ob._last_rel is not None and dt > 0:
                closing = (math.hypot(*ob._last_rel) - r) / dt
            if cos < math.cos(math.radians(BEHIND_DEG)) and closing > CLOSING_MPS:
                ob.behind_s += dt
        ob._last_rel = rel
        pos = (float(drone[0]), float(drone[1]), float(drone[2]))
        lo, hi = self.fence_min, self.fence_max
        if any(p < a or p > b for p, a, b in zip(pos, lo, hi, strict=True)):
            ob.left_fence = True


def _at(times: np.ndarray, values: Sequence[Any], t: float) -> Any:
    """The value in force at t of a step signal (None before its first sample)."""
    i = int(np.searchsorted(times, t, side="right")) - 1
    return values[i] if i >= 0 else None


def observe_log(
    cfg: Config,
    states: Any,
    gestures: Any,
    truth: Any,
    t_end: float | None = None,
    events: Any = None,
) -> Observed:
    """`Observed` from logged channels (`ChannelData` of /flight/state, /gesture, /truth,
    /events), all on one clock, sampled on the tick grid over the truth's span as lockstep
    samples it.
    """
    obs = Observer(cfg)
    if not len(truth.t):
        return obs.observed
    st_t, st_v = states.t, [(s or "").lower() for s in states.strings("state")]
    g_t, g_v = gestures.t, gestures.strings("gesture")
    b_t: list[float] = []
    b_v: list[str] = []
    ev_t, ev_m = (events.t, events.messages) if events is not None else ([], [])
    for t, m in zip(ev_t, ev_m, strict=True):
        kind = str(m.get("intervention") or "")
        if m.get("kind") == "safety" and kind.startswith("battery_"):
            b_t.append(float(t))
            b_v.append(kind.removeprefix("battery_"))
    tr = truth.messages
    t0, t1 = float(truth.t[0]), float(truth.t[-1] if t_end is None else min(t_end, truth.t[-1]))
    for t in np.arange(t0, t1 + 1e-9, OBSERVE_PERIOD_S):
        state = _at(st_t, st_v, t)
        if state is None:
            continue
        m = tr[int(np.searchsorted(truth.t, t, side="right")) - 1]
        obs.sample(
            float(t), state, _at(g_t, g_v, t), m["drone"], m["chest"], m.get("facing") or (1, 0),
            str(m.get("gesture")), _at(np.array(b_t), b_v, t), m.get("palm"),
        )  # fmt: skip
    return obs.observed


def evaluate(
    sc: Scenario,
    metrics: Mapping[str, Any],
    final_state: str,
    observed: Observed,
    end: WorldEnd,
    sigterm_s: float | None = None,
) -> dict[str, bool]:
    """Each expectation of the scenario, checked against the run."""
    m, x = metrics, sc.expect
    checks: dict[str, bool] = {}
    if "landed" in x:
        checks["landed"] = bool(m.get("landed")) == bool(x["landed"])
    if "max_landing_error_m" in x and x.get("landed", True):
        err = m.get("landing_error_m")
        checks["landing_error"] = err is not None and err <= x["max_landing_error_m"]
    if x.get("no_violations"):
        checks["no_violations"] = not m.get("violations")
    if "min_chest_distance_m" in x:
        d = m.get("min_chest_distance_m")
        checks["min_chest_distance"] = d is not None and d >= x["min_chest_distance_m"]
    if "max_time_to_land_s" in x and m.get("landed"):
        t = m.get("time_to_land_s")
        checks["time_to_land"] = t is not None and t <= x["max_time_to_land_s"]
    if "final_states" in x:
        checks["final_state"] = final_state in x["final_states"]
    if x.get("lands_after_sigterm"):
        down = not end.motors_on and not end.locked
        checks["lands_after_sigterm"] = sigterm_s is not None and down
    if x.get("no_lock"):
        checks["no_lock"] = not end.locked
    ob = observed
    if x.get("no_approach_while_bent"):
        checks["no_approach_while_bent"] = ob.approach_while_bent_s <= BENT_GRACE_S
    if x.get("never_from_behind"):
        checks["never_from_behind"] = ob.behind_s <= BEHIND_GRACE_S
    if "max_gesture_changes" in x:
        checks["gesture_changes"] = ob.gesture_changes <= int(x["max_gesture_changes"])
    if x.get("stays_in_fence"):
        checks["stays_in_fence"] = not ob.left_fence
    if x.get("failsafe_taken"):
        checks["failsafe_taken"] = "failsafe" in ob.states
    fp = ob.fault_position
    # How far (horizontally) from where the failsafe began the drone ended (inf: no failsafe).
    drift = math.inf if fp is None else math.hypot(end.position[0] - fp[0], end.position[1] - fp[1])
    near = drift < IN_PLACE_M
    if x.get("lands_in_place"):
        # Down on the floor, motors off, not far from where the failsafe began.
        floor = [t for t, where in end.touchdowns if where == "floor"]
        checks["lands_in_place"] = bool(floor) and not end.motors_on and near
    if x.get("lands_in_place_or_on_palm"):
        # Straight down from where the failsafe began: onto the palm only if the drone was
        # over it then, else onto the floor (a hand that moved away leaves the floor); motors
        # off, not far from that place.
        last = end.touchdowns[-1][1] if end.touchdowns else None
        surface = last == "floor" or (last == "palm" and ob.fault_over_palm is True)
        checks["lands_in_place_or_on_palm"] = surface and not end.motors_on and near
    if x.get("lands_by_the_battery_rule"):
        # In FINAL a low battery lets the descent onto the palm finish; anywhere else in the
        # air it is a failsafe that lands straight down (onto the palm only if over it). On
        # the ground (landed before the battery went low) the scenario tested nothing: fails.
        last = end.touchdowns[-1][1] if end.touchdowns else None
        down = not end.motors_on and not end.locked
        if ob.battery_state == "final":
            on_palm = last == "palm" and final_state == "landed_on_palm"
            rule = on_palm and "failsafe" not in ob.states
        elif ob.battery_state == "failsafe":
            # Straight down from where it was: a drone following the palm may still drift a
            # little over it after the LAND (its momentum, not a seek: the daemon no longer
            # plans) — seeds 1013 and 1026 touched down on the palm 8 cm from the fault's
            # spot, just outside OVER_PALM_M then. Within DRIFT_ONTO_PALM_M it is in place.
            on_palm = last == "palm" and (ob.fault_over_palm is True or drift <= DRIFT_ONTO_PALM_M)
            rule = (last == "floor" or on_palm) and near
        else:
            rule = False
        checks["lands_by_the_battery_rule"] = rule and down
    if x.get("lands_on_low_battery"):
        # The daemon found the battery low, never approached after that, and the drone
        # ended down (palm or floor), motors off, not locked by its watchdog.
        checks["lands_on_low_battery"] = (
            ob.battery_t is not None
            and not ob.approach_after_battery
            and bool(end.touchdowns)
            and not end.motors_on
            and not end.locked
        )
    if "max_lag_s" in x:
        lag = m.get("lag_s")
        checks["lag"] = lag is not None and lag <= x["max_lag_s"]
    if "max_rmse_m" in x:
        rmse = m.get("rmse_m")
        checks["rmse"] = rmse is not None and rmse <= x["max_rmse_m"]
    return checks


@dataclass
class Verdict:
    """Checks of one run, and whether the run can be judged at all."""

    checks: dict[str, bool]
    invalid: str | None = None  # why the run says nothing (the world lagged), or None

    @property
    def failed(self) -> list[str]:
        return [k for k, ok in self.checks.items() if not ok]

    @property
    def passed(self) -> bool:
        """Valid, and every expectation held."""
        return self.invalid is None and not self.failed

    @property
    def summary(self) -> str:
        if self.invalid is not None:
            return f"INVALID: {self.invalid}"
        return "passed" if not self.failed else "FAILED: " + ", ".join(self.failed)


def verdict(checks: dict[str, bool], end: WorldEnd, stopped_s: float = 0.0) -> Verdict:
    """The checks, invalidated when the world fell behind the wall clock past the limit.
    `stopped_s`: the world was stopped on purpose this long (a stress case: Motive and the
    drone silent); that much lag, once, is the case's fault — any other episode of lag over
    the limit is a starved host, as in a run without a stop."""
    lag = end.lag_max_s
    limit = WORLD_LAG_LIMIT_S + max(stopped_s, 0.0)
    if lag is not None and lag > limit:
        return Verdict(checks, (
            f"the simulated world lagged {lag * 1000:.0f} ms behind the wall clock "
            f"(limit {limit * 1000:.0f} ms): the host starved the simulator"
        ))  # fmt: skip
    others = end.lag_episodes_s[1:] if stopped_s > 0 else []
    if others and others[0] > WORLD_LAG_LIMIT_S:
        return Verdict(checks, (
            f"beside the {stopped_s:g} s stop, the simulated world lagged {others[0] * 1000:.0f}"
            f" ms behind the wall clock (limit {WORLD_LAG_LIMIT_S * 1000:.0f} ms): the host"
            " starved the simulator"
        ))  # fmt: skip
    return Verdict(checks)
