"""The simulated Flapper Nimble+: rigid-body dynamics and the firmware that flies it.

Truth (world frame, Z up) is a point mass with the Nimble+'s body drag
(the paper's eq. 1): a = T·z_b − g·e_z − B·v + d, with z_b the body's up axis,
B the mass-normalised drag in the body-yaw frame and d a seeded turbulence
(Ornstein–Uhlenbeck) disturbance standing in for the flapping wake. The
inner loops are reduced to their measured responses: roll/pitch follow the
attitude setpoint as 2nd-order systems (the dihedral servo, ωn 40 rad/s,
ζ 0.63), thrust follows the command through the flapping-frequency lag
(τ 0.08 s), yaw rate through the yaw servo (ωn ≈ 10 rad/s). Everything above
them is the firmware's own logic, ported in `falconryd.sim.firmware`: the
commander and its watchdog, the high-level planner, the cascaded PID at
100 Hz. The on-board estimator is a fixed-gain filter fed by the external pose
and propagated with the (slightly biased) accelerometer, so it drifts when the
mocap stops — the firmware has no timeout on external pose.

Integration: fixed step 1/500 s (semi-implicit Euler), controller every 5th
step. Deterministic for a seed. Firmware inputs act at the current sim time
`t`: call `step_to(now)` first, then the input.
"""

from __future__ import annotations

import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from falconryd.geometry import Quat, Vec, quat_from_euler
from falconryd.sim.firmware import (
    ABS,
    DISABLE,
    VELOCITY,
    CascadeController,
    Commander,
    FirmwareGains,
    FwSetpoint,
)
from falconryd.sim.lipo import Lipo, LipoParams

G = 9.81

SupportFn = Callable[[float, float], float | None]


@dataclass
class FlapperParams:
    """Physical and firmware numbers of the Nimble+ (published figures; hover thrust: flights)."""

    mass_kg: float = 0.103
    # B, s⁻¹, body-yaw x/y and world z. The design figures give B_x 4.2; 3.2 makes the paper's
    # planner lag 1.1 s as measured on hardware (4.2 gives 1.33 s): see docs/simulator.md.
    drag: tuple[float, float, float] = (3.2, 1.8, 0.3)
    pitch_wn: float = 40.0  # dihedral servo (pitch), rad/s
    pitch_zeta: float = 0.63
    roll_wn: float = 35.0  # flapping-amplitude roll, rad/s
    roll_zeta: float = 0.7
    thrust_tau_s: float = 0.08  # flapping-frequency lag
    yaw_servo_tau_s: float = 0.1  # yaw servo (ωn ≈ 10 rad/s)
    hover_pwm: float = 36800.0  # PWM that holds the weight at battery_ref_v (recorded hover)
    thrust_exponent: float = 2.0  # lift ∝ flapping frequency², frequency ∝ PWM
    battery_ref_v: float = 7.9
    battery: LipoParams = field(default_factory=LipoParams)  # 2S, sags with thrust (sim/lipo.py)
    turbulence_mps2: tuple[float, float, float] = (0.12, 0.12, 0.08)  # OU std per axis
    turbulence_tau_s: float = 0.4
    est_gain_pos: float = 20.0  # estimator correction, 1/s (continuous-equivalent)
    est_gain_vel: float = 100.0  # 1/s²
    accel_bias_mps2: float = 0.03  # std of the accelerometer bias (drift without mocap)
    gyro_bias_dps: float = 0.3  # yaw drift rate without mocap
    dt_s: float = 0.002  # physics step (500 Hz)
    control_every: int = 5  # controller at 100 Hz
    require_arming: bool = True
    gains: FirmwareGains = field(default_factory=FirmwareGains)


# CRTP parameter names the endpoints may set → FirmwareGains fields.
PARAM_GAINS = {
    "posCtlPid.xKp": "pos_kp_xy",
    "posCtlPid.yKp": "pos_kp_xy",
    "posCtlPid.xKi": "pos_ki_xy",
    "posCtlPid.yKi": "pos_ki_xy",
    "posCtlPid.xKd": "pos_kd_xy",
    "posCtlPid.yKd": "pos_kd_xy",
    "posCtlPid.zKp": "pos_kp_z",
    "posCtlPid.zKi": "pos_ki_z",
    "posCtlPid.thrustBase": "thrust_base",
    "posCtlPid.thrustMin": "thrust_min",
    "posCtlPid.xVelMax": "vel_max_xy",
    "posCtlPid.zVelMax": "vel_max_z",
    "posCtlPid.rLimit": "tilt_limit_deg",
    "velCtlPid.vxKp": "vel_kp_x",
    "velCtlPid.vxKi": "vel_ki_x",
    "velCtlPid.vxKFF": "vel_kff_x",
    "velCtlPid.vyKp": "vel_kp_y",
    "velCtlPid.vyKi": "vel_ki_y",
    "velCtlPid.vyKFF": "vel_kff_y",
    "velCtlPid.vzKp": "vel_kp_z",
    "velCtlPid.vzKi": "vel_ki_z",
}


class Flapper:
    """One simulated Flapper: call `step_to(t)`, feed firmware inputs, read truth and estimate."""

    def __init__(
        self,
        params: FlapperParams | None = None,
        seed: int = 0,
        position: tuple[float, float, float] | Vec = (0.0, 0.0, 0.0),
        yaw: float = 0.0,
        battery_charge: float = 1.0,
    ) -> None:
        self.params = p = params or FlapperParams()
        self.rng = random.Random(seed)
        self.t = 0.0
        self._k = 0  # physics step counter
        self.px, self.py, self.pz = (float(c) for c in position)
        self.vx = self.vy = self.vz = 0.0
        self.ax = self.ay = self.az = 0.0
        self.roll = self.pitch = 0.0
        self.roll_rate = self.pitch_rate = 0.0
        self.yaw = float(yaw)
        self.yaw_rate = 0.0
        self.thrust_pwm = 0.0  # lagged actuator state
        self.cmd_roll = self.cmd_pitch = 0.0  # rad
        self.cmd_thrust = 0.0  # PWM
        self.cmd_yaw_rate = 0.0  # rad/s
        self.armed = not p.require_arming
        self.locked = False
        self.motors_on = False
        self._support: SupportFn = lambda x, y: 0.0
        self._support_h: float | None = 0.0
        self.resting = self.pz <= 1e-6  # on the floor or a palm
        # Estimator (on-board Kalman, reduced): starts at the truth.
        self.ex, self.ey, self.ez = self.px, self.py, self.pz
        self.evx = self.evy = self.evz = 0.0
        self.eyaw = self.yaw
        self.last_pose_t = -math.inf
        rng = self.rng
        b = p.accel_bias_mps2
        self._bias = (rng.gauss(0, b), rng.gauss(0, b), rng.gauss(0, b))
        self._gyro_bias = math.radians(rng.gauss(0, p.gyro_bias_dps))
        self._turb = [0.0, 0.0, 0.0]
        self.gains = FirmwareGains(**vars(p.gains))
        self.controller = CascadeController(self.gains, dt=p.dt_s * p.control_every)
        self.commander = Commander()
        self.setpoint_source = "none"
        self.params_set: dict[str, float] = {}
        self.battery_sag_v = 0.0  # extra sag (a scenario fault)
        self.lipo = Lipo(p.battery, battery_charge)
        self.events: list[tuple[float, str]] = []  # (t, what): lock, emergency stop, ...
        self.rejected = 0  # inputs dropped as non-finite

    # ----------------------------------------------------------------- truth and estimate

    @property
    def position(self) -> Vec:
        return np.array([self.px, self.py, self.pz])

    @property
    def velocity(self) -> Vec:
        return np.array([self.vx, self.vy, self.vz])

    @property
    def acceleration(self) -> Vec:
        return np.array([self.ax, self.ay, self.az])

    @property
    def quaternion(self) -> Quat:
        return quat_from_euler(self.roll, self.pitch, self.yaw)

    @property
    def attitude_rpy(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) rad, true attitude."""
        return self.roll, self.pitch, self.yaw

    @property
    def flying(self) -> bool:
        """In the air (not resting on the floor or a palm)."""
        return not self.resting

    @property
    def estimate_position(self) -> Vec:
        return np.array([self.ex, self.ey, self.ez])

    @property
    def estimate_velocity(self) -> Vec:
        return np.array([self.evx, self.evy, self.evz])

    @property
    def estimate_yaw(self) -> float:
        return self.eyaw

    @property
    def battery_v(self) -> float:
        """Terminal voltage under the present load (what pm.vbat / SYS_STATUS report)."""
        return self.lipo.voltage() - self.battery_sag_v

    @property
    def battery_current_a(self) -> float:
        return self.lipo.current_a

    @property
    def hl_state(self) -> str:
        """The high-level planner's state: disabled | idle | flying | landing."""
        return self.commander.planner.state

    # ----------------------------------------------------------------- world hooks

    def drop_height(self) -> float:
        """How far above what it would come down on (palm, floor) the drone is now (m)."""
        h = self._support(self.px, self.py)
        return self.pz - (0.0 if h is None else h)

    def set_support(self, fn: SupportFn) -> None:
        """fn(x, y) → height of what the drone can rest on there (floor, palm), or None."""
        self._support = fn
        h = self._support_h = fn(self.px, self.py)
        self.resting = h is not None and self.pz <= h + 1e-6
        if self.resting and h is not None:
            self.pz = h

    def carry(self, dx: float, dy: float, dz: float) -> None:
        """Move a resting drone with what carries it (a palm that moves)."""
        if self.resting:
            self.px += dx
            self.py += dy
            self.pz += dz

    # ----------------------------------------------------------------- firmware inputs

    def _stream(self, sp: FwSetpoint) -> None:
        vals = (sp.x, sp.y, sp.z, sp.vx, sp.vy, sp.vz, sp.yaw_deg, sp.yaw_rate_dps)
        if not all(math.isfinite(v) for v in vals):
            self.rejected += 1  # a NaN would poison the controller for good: drop it
            return
        self.commander.set_streamed(sp, self.t)

    def _finite(self, *vals: float | None) -> bool:
        ok = all(v is None or math.isfinite(v) for v in vals)
        if not ok:
            self.rejected += 1
        return ok

    def setpoint_position(self, x: float, y: float, z: float, yaw_deg: float) -> None:
        """CRTP generic position setpoint (position error only in the PID controller)."""
        self._stream(FwSetpoint(ABS, ABS, ABS, ABS, x=x, y=y, z=z, yaw_deg=yaw_deg, source="crtp"))

    def setpoint_velocity_world(self, vx: float, vy: float, vz: float, yawrate_deg: float) -> None:
        """CRTP velocity-world setpoint (velocity PID with feed-forward)."""
        self._stream(
            FwSetpoint(
                VELOCITY,
                VELOCITY,
                VELOCITY,
                VELOCITY,
                vx=vx,
                vy=vy,
                vz=vz,
                yaw_rate_dps=yawrate_deg,
                source="crtp",
            )
        )

    def setpoint_hover(self, vx: float, vy: float, yawrate_deg: float, z: float) -> None:
        """CRTP hover setpoint: body-frame velocity, absolute height."""
        self._stream(
            FwSetpoint(
                VELOCITY,
                VELOCITY,
                ABS,
                VELOCITY,
                z=z,
                vx=vx,
                vy=vy,
                yaw_rate_dps=yawrate_deg,
                velocity_body=True,
                source="crtp",
            )
        )

    def setpoint_stop(self) -> None:
        """CRTP stop setpoint: motors off now."""
        self._stream(FwSetpoint(motors_off=True, source="crtp-stop"))

    def notify_setpoint_stop(self, remain_valid_ms: int = 0) -> None:
        """Hand control back (to the high-level commander): the stream stays valid this long."""
        self.commander.notify_stop(max(0, remain_valid_ms) / 1000.0, self.t)

    def _est4(self) -> tuple[float, float, float, float]:
        return self.ex, self.ey, self.ez, self.eyaw

    def hl_takeoff(self, height: float, duration_s: float, yaw_rad: float | None = None) -> bool:
        """High-level takeoff to absolute `height` over `duration_s`; False when not allowed."""
        if not self._finite(height, duration_s, yaw_rad) or duration_s <= 0:
            return False
        return self.commander.planner.takeoff(self._est4(), height, duration_s, yaw_rad, self.t)

    def hl_land(self, height: float, duration_s: float, yaw_rad: float | None = None) -> bool:
        """High-level land to absolute `height`; motors stop when the segment ends."""
        if not self._finite(height, duration_s, yaw_rad) or duration_s <= 0:
            return False
        return self.commander.planner.land(self._est4(), height, duration_s, yaw_rad, self.t)

    def hl_goto(
        self,
        x: float,
        y: float,
        z: float,
        yaw_rad: float,
        duration_s: float,
        relative: bool = False,
    ) -> bool:
        """High-level go_to (7th-order segment from the current goal); only while flying."""
        if not self._finite(x, y, z, yaw_rad, duration_s) or duration_s <= 0:
            return False
        return self.commander.planner.go_to(
            self._est4(), (x, y, z, yaw_rad), duration_s, relative, self.t
        )

    def hl_stop(self) -> None:
        """High-level stop: the planner asks for motors off."""
        self.commander.planner.stop()

    def arm(self, on: bool) -> bool:
        """Supervisor arm/disarm; arming a locked drone is refused (False)."""
        if on and self.locked:
            return False
        self.armed = bool(on)
        return True

    def emergency_stop(self) -> None:
        """Supervisor emergency stop: motors off, locked until reboot."""
        self.locked = True
        self.armed = False
        self.events.append((self.t, "emergency_stop"))

    def reboot(self) -> None:
        """Clear a lock (the real drone needs a power cycle); the drone stays where it is."""
        self.locked = False
        self.armed = not self.params.require_arming
        self.commander = Commander()
        self.controller.reset(self.ex, self.ey, self.ez)

    def set_param(self, name: str, value: float) -> bool:
        """A firmware parameter write; gains take effect at once. False if unknown to the model."""
        if not self._finite(float(value)):
            return False
        self.params_set[name] = float(value)
        attr = PARAM_GAINS.get(name)
        if attr is None:
            return False
        self.controller.set_gains(**{attr: float(value)})
        return True

    def external_pose(self, position: Vec | tuple[float, ...], quaternion: Quat | None) -> None:
        """Mocap pose for the on-board estimator (extpose), fused at the current time."""
        mx, my, mz = (float(c) for c in position)
        if not (math.isfinite(mx) and math.isfinite(my) and math.isfinite(mz)):
            self.rejected += 1
            return
        dt = self.t - self.last_pose_t
        dt = 0.01 if not math.isfinite(dt) else min(max(dt, 0.002), 0.05)
        p = self.params
        kp = min(p.est_gain_pos * dt, 1.0)
        kv = p.est_gain_vel * dt
        ix, iy, iz = mx - self.ex, my - self.ey, mz - self.ez
        self.ex += kp * ix
        self.ey += kp * iy
        self.ez += kp * iz
        self.evx += kv * ix
        self.evy += kv * iy
        self.evz += kv * iz
        if quaternion is not None:
            qx, qy, qz, qw = (float(c) for c in quaternion)
            yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
            if math.isfinite(yaw):
                self.eyaw = yaw
        self.last_pose_t = self.t

    # ----------------------------------------------------------------- simulation

    def step_to(self, t: float) -> None:
        """Integrate up to time `t` (s) in fixed steps."""
        dt = self.params.dt_s
        while self.t + dt <= t + 1e-9:
            if self._k % self.params.control_every == 0:
                self._control()
            self._physics(dt)
            self._k += 1
            self.t = self._k * dt

    def _control(self) -> None:
        """The firmware's 100 Hz part: commander, controller, supervisor."""
        p = self.params
        sp, shutdown = self.commander.get(self.t)
        if shutdown and self.flying and not self.locked:
            self.locked = True
            self.events.append((self.t, "locked: setpoint watchdog"))
        self.setpoint_source = sp.source
        on = self.armed and not self.locked and not sp.motors_off
        self.motors_on = on
        if not on:
            self.cmd_thrust = 0.0
            self.cmd_roll = self.cmd_pitch = 0.0
            self.cmd_yaw_rate = 0.0
            self.controller.reset(self.ex, self.ey, self.ez)
        else:
            roll_d, pitch_d, thrust = self.controller.update(
                sp, self.ex, self.ey, self.ez, self.evx, self.evy, self.evz, self.eyaw
            )
            self.cmd_roll = math.radians(roll_d)
            self.cmd_pitch = math.radians(pitch_d)
            self.cmd_thrust = thrust
            g = self.gains
            if sp.yaw_mode == ABS and sp.mode_x != DISABLE:
                err = math.remainder(math.radians(sp.yaw_deg) - self.eyaw, 2 * math.pi)
                rate = g.yaw_kp * err
            else:
                rate = math.radians(sp.yaw_rate_dps) if sp.source != "levelout" else 0.0
            rmax = math.radians(g.yaw_rate_max_dps)
            self.cmd_yaw_rate = -rmax if rate < -rmax else (rmax if rate > rmax else rate)
        # Turbulence (OU) and slow sensor drift, advanced at the control rate.
        h = p.dt_s * p.control_every
        a = math.exp(-h / p.turbulence_tau_s)
        s = math.sqrt(1.0 - a * a)
        turb = self._turb
        sig = p.turbulence_mps2
        gauss = self.rng.gauss
        for i in range(3):
            turb[i] = a * turb[i] + s * sig[i] * gauss(0.0, 1.0)
        if self.t - self.last_pose_t > 0.1:  # no mocap: yaw drifts on the gyro
            self.eyaw += self._gyro_bias * h

    def _physics(self, dt: float) -> None:
        # The hot loop (500 Hz): attributes read once into locals, every expression the same
        # as the plain form, in the same order, so the same numbers to the last bit.
        p = self.params
        # Actuators.
        wn, z = p.pitch_wn, p.pitch_zeta
        pitch_rate = (
            self.pitch_rate
            + (wn * wn * (self.cmd_pitch - self.pitch) - 2 * z * wn * self.pitch_rate) * dt
        )
        pitch = self.pitch + pitch_rate * dt
        wn, z = p.roll_wn, p.roll_zeta
        roll_rate = (
            self.roll_rate
            + (wn * wn * (self.cmd_roll - self.roll) - 2 * z * wn * self.roll_rate) * dt
        )
        roll = self.roll + roll_rate * dt
        thrust_pwm = self.thrust_pwm + (self.cmd_thrust - self.thrust_pwm) * (dt / p.thrust_tau_s)
        yaw_rate = self.yaw_rate + (self.cmd_yaw_rate - self.yaw_rate) * (dt / p.yaw_servo_tau_s)
        self.pitch_rate, self.pitch, self.roll_rate, self.roll = pitch_rate, pitch, roll_rate, roll
        self.thrust_pwm, self.yaw_rate = thrust_pwm, yaw_rate
        # Forces.
        cr, sr = math.cos(roll), math.sin(roll)
        cp, sp = math.cos(pitch), math.sin(pitch)
        yaw = self.yaw
        cy, sy = math.cos(yaw), math.sin(yaw)
        lipo = self.lipo
        volt = (lipo.voltage() - self.battery_sag_v) / p.battery_ref_v  # battery_v
        thrust = G * (thrust_pwm / p.hover_pwm * volt) ** p.thrust_exponent
        bx, by, bz = p.drag
        vx, vy, vz = self.vx, self.vy, self.vz
        vbx = cy * vx + sy * vy
        vby = -sy * vx + cy * vy
        dbx, dby = bx * vbx, by * vby
        ax = thrust * (cy * sp * cr + sy * sr) - (cy * dbx - sy * dby)
        ay = thrust * (sy * sp * cr - cy * sr) - (sy * dbx + cy * dby)
        az = thrust * cp * cr - G - bz * vz
        if self.motors_on:  # the flapping wake's disturbance
            turb = self._turb
            ax += turb[0]
            ay += turb[1]
            az += turb[2]
            lipo.draw(lipo.flapping_current(thrust_pwm / p.hover_pwm), dt)
        else:
            lipo.draw(p.battery.idle_current_a, dt)
        # Contact with the floor or a palm.
        h = self._support(self.px, self.py)
        self._support_h = h
        resting = self.resting
        if resting:
            if az > 0.0:
                resting = self.resting = False
            else:
                ax = ay = az = 0.0
                vx = vy = vz = self.vx = self.vy = self.vz = 0.0
                self.roll_rate = self.pitch_rate = self.yaw_rate = 0.0
                self.roll = self.pitch = 0.0
        if not resting:
            vx += ax * dt
            vy += ay * dt
            vz += az * dt
            self.vx, self.vy, self.vz = vx, vy, vz
            self.px += vx * dt
            self.py += vy * dt
            self.pz += vz * dt
            self.yaw += self.yaw_rate * dt
            if h is not None and self.pz <= h and vz <= 0.0:
                self.pz = h
                self.vx = self.vy = self.vz = 0.0
                self.resting = resting = True
        self.ax, self.ay, self.az = ax, ay, az
        # Estimator prediction with the accelerometer (true acceleration + bias).
        b = self._bias
        evx = self.evx + (ax + b[0]) * dt
        evy = self.evy + (ay + b[1]) * dt
        evz = self.evz + (az + b[2]) * dt
        self.evx, self.evy, self.evz = evx, evy, evz
        self.ex += evx * dt
        self.ey += evy * dt
        self.ez += evz * dt
        if resting:
            self.yaw_rate = 0.0
