"""A port of the parts of the Crazyflie firmware that decide how a Flapper flies.

What is ported, with the firmware file each piece follows:

* `Pid` — `pid.c`: P on the error, D on the error's difference filtered by a
  2nd-order Butterworth (`filter.c` lpf2p), I with a limit, feed-forward on the
  desired value, output limit.
* `CascadeController` — `position_controller_pid.c`: position PID → velocity
  setpoint (body-yaw frame, capped by the position-mode speed caps ×1.1), velocity
  PID with feed-forward → roll/pitch (deg, tilt-limited) and thrust
  (`thrustRaw·1000 + thrustBase`, floored at thrustMin). In position mode the
  setpoint's velocity is *overwritten* by the position PID: no velocity
  feed-forward, which is why following a moving goal lags by about 1/Kp.
* `Commander` — `commander.c`: setpoint priorities (streamed CRTP above the
  high-level commander), the 500 ms level-out and 2 s shutdown watchdog,
  notify-setpoints-stop (relax priority, age the setpoint).
* `HighLevelPlanner` — `planner.c`/`pptraj.c`: takeoff, land and go_to as 7th-order
  polynomial segments (position, velocity, acceleration and jerk continuous);
  a finished landing stops the planner, which asks for motors off.

Sans-IO and allocation-free in the hot path: scalar floats only, `now` passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Setpoint axis modes (firmware stab_mode_t).
DISABLE = 0
ABS = 1
VELOCITY = 2

# Commander priorities (commander.h).
PRIO_DISABLE = 0
PRIO_HIGHLEVEL = 1
PRIO_CRTP = 2

WDT_STABILIZE_S = 0.5  # COMMANDER_WDT_TIMEOUT_STABILIZE
WDT_SHUTDOWN_S = 2.0  # COMMANDER_WDT_TIMEOUT_SHUTDOWN


class Lpf2p:
    """2nd-order Butterworth low-pass (bilinear transform), as the firmware filters D terms."""

    __slots__ = ("a1", "a2", "b0", "b1", "b2", "d1", "d2")

    def __init__(self, sample_hz: float, cutoff_hz: float) -> None:
        ohm = math.tan(math.pi * cutoff_hz / sample_hz)
        c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
        self.b0 = ohm * ohm / c
        self.b1 = 2.0 * self.b0
        self.b2 = self.b0
        self.a1 = 2.0 * (ohm * ohm - 1.0) / c
        self.a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c
        self.d1 = 0.0
        self.d2 = 0.0

    def apply(self, x: float) -> float:
        d0 = x - self.d1 * self.a1 - self.d2 * self.a2
        y = d0 * self.b0 + self.d1 * self.b1 + self.d2 * self.b2
        self.d2 = self.d1
        self.d1 = d0
        return y

    def reset(self) -> None:
        self.d1 = self.d2 = 0.0


class Pid:
    """One firmware PID (pid.c semantics)."""

    __slots__ = (
        "dfilter",
        "dt",
        "i_limit",
        "integ",
        "kd",
        "kff",
        "ki",
        "kp",
        "output_limit",
        "prev_error",
    )

    def __init__(
        self,
        kp: float,
        ki: float,
        kd: float,
        kff: float,
        dt: float,
        cutoff_hz: float | None = None,
        i_limit: float = 5000.0,
        output_limit: float = 0.0,
    ) -> None:
        self.kp, self.ki, self.kd, self.kff = kp, ki, kd, kff
        self.dt = dt
        self.i_limit = i_limit
        self.output_limit = output_limit
        self.dfilter = Lpf2p(1.0 / dt, cutoff_hz) if cutoff_hz else None
        self.integ = 0.0
        self.prev_error = 0.0

    def update(self, desired: float, measured: float) -> float:
        error = desired - measured
        deriv = (error - self.prev_error) / self.dt
        if self.dfilter is not None:
            deriv = self.dfilter.apply(deriv)
        integ = self.integ + error * self.dt
        lim = self.i_limit
        if lim:
            integ = -lim if integ < -lim else (lim if integ > lim else integ)
        self.integ = integ
        out = self.kp * error + self.kd * deriv + self.ki * integ + self.kff * desired
        lim = self.output_limit
        if lim:
            out = -lim if out < -lim else (lim if out > lim else out)
        self.prev_error = error
        return out

    def reset(self, error: float = 0.0) -> None:
        self.integ = 0.0
        self.prev_error = error
        if self.dfilter is not None:
            self.dfilter.reset()


@dataclass(slots=True)
class FwSetpoint:
    """The firmware's setpoint_t, reduced to what the PID controller reads (world, SI, deg)."""

    mode_x: int = DISABLE
    mode_y: int = DISABLE
    mode_z: int = DISABLE
    yaw_mode: int = VELOCITY  # ABS: hold yaw_deg; VELOCITY: turn at yaw_rate_dps
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0
    vy: float = 0.0
    vz: float = 0.0
    yaw_deg: float = 0.0
    yaw_rate_dps: float = 0.0
    velocity_body: bool = False
    roll_deg: float = 0.0  # used when mode_x/mode_y are DISABLE (attitude setpoint)
    pitch_deg: float = 0.0
    motors_off: bool = False  # the null setpoint: thrust 0
    source: str = "none"  # "crtp" | "highlevel" | "levelout" | "null"


NULL_SETPOINT = FwSetpoint(motors_off=True, source="null")


class CascadeController:
    """position_controller_pid.c at 100 Hz: returns (roll_deg, pitch_deg, thrust_pwm).

    Signs are in our FLU/ZYX convention (positive pitch accelerates +x body,
    positive roll accelerates −y body); the firmware's legacy pitch sign flip
    is absorbed here.
    """

    def __init__(self, p: FirmwareGains, dt: float = 0.01) -> None:
        self.p = p
        self.dt = dt
        hz = 1.0 / dt
        self.pid_x = Pid(p.pos_kp_xy, p.pos_ki_xy, p.pos_kd_xy, 0.0, dt, p.pos_filt_hz)
        self.pid_y = Pid(p.pos_kp_xy, p.pos_ki_xy, p.pos_kd_xy, 0.0, dt, p.pos_filt_hz)
        self.pid_z = Pid(p.pos_kp_z, p.pos_ki_z, 0.0, 0.0, dt, p.pos_filt_hz)
        self.pid_vx = Pid(p.vel_kp_x, p.vel_ki_x, 0.0, p.vel_kff_x, dt, p.vel_filt_hz)
        self.pid_vy = Pid(p.vel_kp_y, p.vel_ki_y, 0.0, p.vel_kff_y, dt, p.vel_filt_hz)
        self.pid_vz = Pid(p.vel_kp_z, p.vel_ki_z, 0.0, 0.0, dt, p.vel_filt_hz)
        del hz
        self.apply_limits()

    def apply_limits(self) -> None:
        """Output limits from the caps (firmware sets them on every call)."""
        p = self.p
        self.pid_x.output_limit = p.vel_max_xy * 1.1
        self.pid_y.output_limit = p.vel_max_xy * 1.1
        self.pid_z.output_limit = max(p.vel_max_z, 0.5) * 1.1
        self.pid_vx.output_limit = p.tilt_limit_deg * 1.1
        self.pid_vy.output_limit = p.tilt_limit_deg * 1.1
        self.pid_vz.output_limit = 65535 / 2 / 1000.0

    def set_gains(self, **gains: float) -> None:
        """Live gain change (a parameter write): pos_kp_xy, pos_kd_xy, vel_kp_x, ..."""
        for name, value in gains.items():
            setattr(self.p, name, value)
        p = self.p
        self.pid_x.kp = self.pid_y.kp = p.pos_kp_xy
        self.pid_x.ki = self.pid_y.ki = p.pos_ki_xy
        self.pid_x.kd = self.pid_y.kd = p.pos_kd_xy
        self.pid_z.kp, self.pid_z.ki = p.pos_kp_z, p.pos_ki_z
        self.pid_vx.kp, self.pid_vx.ki, self.pid_vx.kff = p.vel_kp_x, p.vel_ki_x, p.vel_kff_x
        self.pid_vy.kp, self.pid_vy.ki, self.pid_vy.kff = p.vel_kp_y, p.vel_ki_y, p.vel_kff_y
        self.pid_vz.kp, self.pid_vz.ki = p.vel_kp_z, p.vel_ki_z
        self.apply_limits()

    def reset(self, x: float, y: float, z: float) -> None:
        """positionControllerResetAllPID: on the ground / motors off."""
        for pid in (self.pid_x, self.pid_y, self.pid_z, self.pid_vx, self.pid_vy, self.pid_vz):
            pid.reset()
        del x, y, z

    def update(
        self,
        sp: FwSetpoint,
        x: float,
        y: float,
        z: float,
        vx: float,
        vy: float,
        vz: float,
        yaw_rad: float,
    ) -> tuple[float, float, float]:
        cy = math.cos(yaw_rad)
        sy = math.sin(yaw_rad)
        # Velocity setpoint in the body-yaw frame.
        if sp.velocity_body:
            svx, svy = sp.vx, sp.vy
        else:
            svx = sp.vx * cy + sp.vy * sy
            svy = sp.vy * cy - sp.vx * sy
        svz = sp.vz
        if sp.mode_x == ABS:
            svx = self.pid_x.update(sp.x * cy + sp.y * sy, x * cy + y * sy)
        if sp.mode_y == ABS:
            svy = self.pid_y.update(-sp.x * sy + sp.y * cy, -x * sy + y * cy)
        if sp.mode_z == ABS:
            svz = self.pid_z.update(sp.z, z)
        bvx = vx * cy + vy * sy
        bvy = -vx * sy + vy * cy
        lim = self.p.tilt_limit_deg
        pitch = self.pid_vx.update(svx, bvx)
        roll = -self.pid_vy.update(svy, bvy)
        pitch = -lim if pitch < -lim else (lim if pitch > lim else pitch)
        roll = -lim if roll < -lim else (lim if roll > lim else roll)
        thrust = self.pid_vz.update(svz, vz) * 1000.0 + self.p.thrust_base
        if thrust < self.p.thrust_min:
            thrust = self.p.thrust_min
        if thrust > 65535.0:
            thrust = 65535.0
        if sp.mode_x == DISABLE and sp.mode_y == DISABLE:
            roll, pitch = sp.roll_deg, sp.pitch_deg
        return roll, pitch, thrust


@dataclass
class FirmwareGains:
    """Gains, caps and filters of the Flapper's PID controller (platform_defaults_flapper.h)."""

    pos_kp_xy: float = 1.5
    pos_ki_xy: float = 0.0
    pos_kd_xy: float = 0.0
    pos_kp_z: float = 5.0
    pos_ki_z: float = 0.5
    vel_kp_x: float = 15.0
    vel_ki_x: float = 1.0
    vel_kff_x: float = 15.0
    vel_kp_y: float = 10.0
    vel_ki_y: float = 1.0
    vel_kff_y: float = 8.0
    vel_kp_z: float = 12.5
    vel_ki_z: float = 0.5
    vel_max_xy: float = 2.0  # position-mode speed cap (m/s), ×1.1 overhead
    vel_max_z: float = 1.0
    tilt_limit_deg: float = 30.0
    thrust_base: float = 40000.0
    thrust_min: float = 20000.0
    pos_filt_hz: float = 20.0
    vel_filt_hz: float = 10.0
    yaw_kp: float = 3.0  # reduced-order yaw loop: yaw rate (1/s) per rad of yaw error
    yaw_rate_max_dps: float = 90.0


# --------------------------------------------------------------------------- trajectories


def _poly7(p0: float, v0: float, a0: float, p1: float, T: float) -> tuple[float, ...]:
    """Coefficients c0..c7 (in τ = t, seconds) of the 7th-order segment p0,v0,a0,j0=0 → p1,0,0,0."""
    # Closed form of the 4 free coefficients for zero end velocity/acceleration/jerk.
    c0, c1, c2, c3 = p0, v0, a0 / 2.0, 0.0
    # Solve for c4..c7 such that at T: p=p1, v=0, a=0, j=0.
    T2 = T * T
    T3 = T2 * T
    T4 = T3 * T
    T5 = T4 * T
    T6 = T5 * T
    T7 = T6 * T
    r0 = p1 - (c0 + c1 * T + c2 * T2)
    r1 = -(c1 + 2 * c2 * T)
    r2 = -(2 * c2)
    r3 = 0.0
    # Rows: p, v, a, j of [T^4..T^7] terms.
    m = (
        (T4, T5, T6, T7),
        (4 * T3, 5 * T4, 6 * T5, 7 * T6),
        (12 * T2, 20 * T3, 30 * T4, 42 * T5),
        (24 * T, 60 * T2, 120 * T3, 210 * T4),
    )
    c4, c5, c6, c7 = _solve4(m, (r0, r1, r2, r3))
    return (c0, c1, c2, c3, c4, c5, c6, c7)


def _solve4(m: tuple[tuple[float, ...], ...], r: tuple[float, ...]) -> tuple[float, ...]:
    """Gaussian elimination with partial pivoting of a 4×4 system (runs once per plan)."""
    a = [[*row, ri] for row, ri in zip(m, r, strict=True)]
    n = 4
    for col in range(n):
        piv = max(range(col, n), key=lambda i: abs(a[i][col]))
        a[col], a[piv] = a[piv], a[col]
        for i in range(col + 1, n):
            f = a[i][col] / a[col][col]
            for j in range(col, n + 1):
                a[i][j] -= f * a[col][j]
    x = [0.0] * n
    for i in range(n - 1, -1, -1):
        x[i] = (a[i][n] - sum(a[i][j] * x[j] for j in range(i + 1, n))) / a[i][i]
    return tuple(x)


def _eval7(c: tuple[float, ...], t: float) -> tuple[float, float, float]:
    p = ((((((c[7] * t + c[6]) * t + c[5]) * t + c[4]) * t + c[3]) * t + c[2]) * t + c[1]) * t + c[
        0
    ]
    v = (
        ((((7 * c[7] * t + 6 * c[6]) * t + 5 * c[5]) * t + 4 * c[4]) * t + 3 * c[3]) * t + 2 * c[2]
    ) * t + c[1]
    a = (
        (((42 * c[7] * t + 30 * c[6]) * t + 20 * c[5]) * t + 12 * c[4]) * t + 6 * c[3]
    ) * t + 2 * c[2]
    return p, v, a


class HighLevelPlanner:
    """The on-board high-level commander's planner (planner.c).

    States: "disabled" (a streamed setpoint took over; forgets its plan),
    "idle" (stopped: asks for motors off), "flying" (holding or following a
    segment), "landing" (a land segment; at its end → idle).
    """

    def __init__(self) -> None:
        self.state = "disabled"
        self._coef: list[tuple[float, ...]] = []
        self._t0 = 0.0
        self._dur = 0.0
        self._hold = (0.0, 0.0, 0.0, 0.0)

    @property
    def active(self) -> bool:
        """True when the planner pushes setpoints (not disabled)."""
        return self.state != "disabled"

    def disable(self) -> None:
        self.state = "disabled"

    def stop(self) -> None:
        self.state = "idle"

    def _plan(
        self,
        start: tuple[float, ...],
        goal: tuple[float, float, float, float],
        dur: float,
        now: float,
    ) -> None:
        px, py, pz, yaw, vx, vy, vz, ax, ay, az = start
        dur = max(dur, 0.05)
        # Yaw takes the short way round.
        gyaw = yaw + math.remainder(goal[3] - yaw, 2 * math.pi)
        self._coef = [
            _poly7(px, vx, ax, goal[0], dur),
            _poly7(py, vy, ay, goal[1], dur),
            _poly7(pz, vz, az, goal[2], dur),
            _poly7(yaw, 0.0, 0.0, gyaw, dur),
        ]
        self._t0 = now
        self._dur = dur
        self._hold = (goal[0], goal[1], goal[2], gyaw)

    def takeoff(
        self,
        est: tuple[float, float, float, float],
        height: float,
        dur: float,
        yaw: float | None,
        now: float,
    ) -> bool:
        """plan_takeoff: only from idle/disabled (on the ground)."""
        if self.state in ("flying", "landing"):
            return False
        x, y, z, cyaw = est
        self._plan(
            (x, y, z, cyaw, 0, 0, 0, 0, 0, 0),
            (x, y, height, cyaw if yaw is None else yaw),
            dur,
            now,
        )
        self.state = "flying"
        return True

    def land(
        self,
        est: tuple[float, float, float, float],
        height: float,
        dur: float,
        yaw: float | None,
        now: float,
    ) -> bool:
        """plan_land: from the current goal if flying, else from the estimate; ignored while
        landing (planner.c returns at once: a repeated LAND does not restart the descent)."""
        if self.state == "landing":
            return False
        if self.state == "flying":
            p, v, a, cyaw = self.evaluate(now)
            start = (*p, cyaw, *v, *a)
        else:
            x, y, z, cyaw = est
            start = (x, y, z, cyaw, 0, 0, 0, 0, 0, 0)
        self._plan(start, (start[0], start[1], height, cyaw if yaw is None else yaw), dur, now)
        self.state = "landing"
        return True

    def go_to(
        self,
        est: tuple[float, float, float, float],
        goal: tuple[float, float, float, float],
        dur: float,
        relative: bool,
        now: float,
    ) -> bool:
        """plan_go_to from the current goal (smooth); ignored unless flying."""
        if self.state != "flying":
            return False
        p, v, a, cyaw = self.evaluate(now)
        if relative:
            goal = (p[0] + goal[0], p[1] + goal[1], p[2] + goal[2], cyaw + goal[3])
        self._plan((*p, cyaw, *v, *a), goal, dur, now)
        return True

    def evaluate(
        self, now: float
    ) -> tuple[
        tuple[float, float, float], tuple[float, float, float], tuple[float, float, float], float
    ]:
        """(position, velocity, acceleration, yaw_rad) of the plan at `now`."""
        t = now - self._t0
        if t >= self._dur or not self._coef:
            h = self._hold
            return (h[0], h[1], h[2]), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), h[3]
        t = max(t, 0.0)
        ex = _eval7(self._coef[0], t)
        ey = _eval7(self._coef[1], t)
        ez = _eval7(self._coef[2], t)
        yaw = _eval7(self._coef[3], t)[0]
        return (ex[0], ey[0], ez[0]), (ex[1], ey[1], ez[1]), (ex[2], ey[2], ez[2]), yaw

    def setpoint(self, now: float) -> FwSetpoint | None:
        """The setpoint the planner pushes now (None when disabled)."""
        if self.state == "disabled":
            return None
        if self.state == "landing" and now - self._t0 >= self._dur:
            self.state = "idle"  # landing finished: stop, motors off
        if self.state == "idle":
            return NULL_SETPOINT
        p, v, _a, yaw = self.evaluate(now)
        return FwSetpoint(
            mode_x=ABS,
            mode_y=ABS,
            mode_z=ABS,
            yaw_mode=ABS,
            x=p[0],
            y=p[1],
            z=p[2],
            vx=v[0],
            vy=v[1],
            vz=v[2],
            yaw_deg=math.degrees(yaw),
            source="highlevel",
        )


class Commander:
    """commander.c: which setpoint the controller gets, with priorities and the watchdog."""

    def __init__(self) -> None:
        self.planner = HighLevelPlanner()
        self.priority = PRIO_DISABLE
        self.streamed: FwSetpoint | None = None
        self.stream_time = -math.inf  # timestamp of the streamed setpoint (may be aged)
        self.last_packet = -math.inf  # when the last streamed setpoint arrived (inactivity)

    def set_streamed(self, sp: FwSetpoint, now: float) -> None:
        """A setpoint from the radio (CRTP priority): wins over the planner, which forgets."""
        self.streamed = sp
        self.stream_time = now
        self.last_packet = now
        self.priority = PRIO_CRTP
        self.planner.disable()

    def notify_stop(self, remain_valid_s: float, now: float) -> None:
        """notify-setpoints-stop: relax priority; the streamed setpoint stays valid this long."""
        setback = min(WDT_SHUTDOWN_S - remain_valid_s, now - self.stream_time)
        self.stream_time = now - max(setback, 0.0)
        self.priority = PRIO_DISABLE

    def watchdog_age(self, now: float) -> float:
        return now - self.stream_time

    def get(self, now: float) -> tuple[FwSetpoint, bool]:
        """(setpoint, shutdown) for the controller now; shutdown=True: the 2 s watchdog fired."""
        if self.priority <= PRIO_HIGHLEVEL:
            hl = self.planner.setpoint(now)
            if hl is not None:
                self.priority = PRIO_HIGHLEVEL
                return hl, False
        sp = self.streamed
        if sp is None:
            return NULL_SETPOINT, False
        age = now - self.stream_time
        if age > WDT_SHUTDOWN_S:
            # Motors off; the supervisor locks only on real inactivity (not a notify's setback).
            inactive = now - self.last_packet > WDT_SHUTDOWN_S
            return NULL_SETPOINT, inactive and not sp.motors_off
        if age > WDT_STABILIZE_S:
            # Level out: roll = pitch = 0, stop turning, keep z as it is; the planner may take over.
            self.priority = PRIO_DISABLE
            return (
                FwSetpoint(
                    mode_x=DISABLE,
                    mode_y=DISABLE,
                    mode_z=sp.mode_z,
                    yaw_mode=VELOCITY,
                    z=sp.z,
                    vz=sp.vz if sp.mode_z == VELOCITY else 0.0,
                    motors_off=sp.motors_off,
                    source="levelout",
                ),
                False,
            )
        return sp, False
