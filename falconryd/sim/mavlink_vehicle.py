"""A PX4-style MAVLink 2 vehicle driving the simulated Flapper (sans-IO, plus a UDP server).

`MavlinkVehicle.receive(datagram, now)` and `.poll(now)` return the
datagrams to send; they never step the Flapper (the world does) and never
touch a socket. `serve_mavlink(...)` wraps one in an asyncio UDP endpoint.

What it does, as PX4 does it:
- HEARTBEAT at 1 Hz (MAV_AUTOPILOT_PX4, custom mode = PX4 main/sub mode),
  SYS_STATUS, EXTENDED_SYS_STATE, LOCAL_POSITION_NED and ATTITUDE
  (rates changeable with MAV_CMD_SET_MESSAGE_INTERVAL);
- a COMMAND_ACK for every COMMAND_LONG / COMMAND_INT addressed to it;
- arm (refused without a recent external pose, like PX4's "no position
  estimate" preflight check, unless forced with 21196) and disarm (refused
  in the air unless forced: the kill); NAV_TAKEOFF; NAV_LAND; DO_SET_MODE;
  DO_FLIGHTTERMINATION; a small PARAM table;
- a NAV_TAKEOFF in AUTO.TAKEOFF, or a NAV_LAND (or DO_SET_MODE AUTO.LAND) in
  AUTO.LAND, is accepted and changes nothing, as in PX4: Commander accepts the
  mode it is already in, and the Navigator starts a mode (`on_activation`:
  the land's descent from where the drone is) only when the mode changes, so a
  client's retry after a lost COMMAND_ACK never restarts the descent;
- OFFBOARD only while setpoints stream faster than 2 Hz, and the
  offboard-loss failsafe: no setpoint for COM_OF_LOSS_T (1 s) → hold
  (AUTO.LOITER), COM_FAIL_ACT_T (5 s) later → land;
- VISION_POSITION_ESTIMATE / ODOMETRY → `Flapper.external_pose`;
- optional MAVLink 2 signing: unsigned, badly signed or replayed packets
  are dropped and counted (HEARTBEAT and RADIO_STATUS may come unsigned,
  as PX4 allows).

How PX4 setpoints map onto the Crazyflie firmware the Flapper models (so
both backends fly the same controller):
- position (with or without yaw), no velocity → `setpoint_position`: the
  firmware position loop, exactly what the CRTP position setpoint does;
- position + velocity → PX4's own rule `v = v_ff + K·(p_sp − p̂)`
  (K = MPC_XY_P, MPC_Z_P; p̂ the on-board estimate; clipped to the
  firmware's position-mode caps) into `setpoint_velocity_world`, so the
  velocity feed-forward reaches the firmware velocity loop;
- velocity only → `setpoint_velocity_world`; an absolute yaw becomes a
  yaw rate MC_YAW_P·(yaw_sp − yaw).
In OFFBOARD and hold the last setpoint is re-applied at every poll, as
PX4's offboard controller holds it: the firmware's 500 ms setpoint
watchdog is PX4's business here, not the link's.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from falconryd.geometry import (
    Vec,
    enu_to_ned,
    ned_to_enu,
    quat_enu_to_ned,
    quat_from_euler,
    quat_ned_to_enu,
    quat_to_euler,
    quat_yaw,
    wrap_angle,
    wxyz_to_xyzw,
    yaw_ned_to_enu,
)
from falconryd.radio import mavlink_codec as mc
from falconryd.radio.mavlink_codec import MavCodec, mavlink2
from falconryd.sim.stamped_udp import StampedUdp
from falconryd.ticker import Schedule

M = mavlink2
FORCE_MAGIC = 21196  # ARM_DISARM param2: skip the checks (arm) / kill in the air (disarm)

# Messages PX4 accepts unsigned while signing is on (mavlink_sign_control.cpp allows these).
UNSIGNED_OK = (M.MAVLINK_MSG_ID_HEARTBEAT, M.MAVLINK_MSG_ID_RADIO_STATUS)

DEFAULT_PARAMS: dict[str, float] = {
    "MIS_TAKEOFF_ALT": 1.0,  # m above home when NAV_TAKEOFF leaves param7 NaN (PX4: 2.5)
    "MPC_TKO_SPEED": 1.0 / 3.0,  # m/s: 1 m in 3 s, the authors' takeoff
    "MPC_LAND_SPEED": 0.3,  # m/s
    "MPC_XY_P": 1.0,  # the authors' posCtlPid.xKp, so both backends share the gain
    "MPC_Z_P": 5.0,  # Flapper firmware z Kp
    "MC_YAW_P": 2.8,
    "MPC_YAWRAUTO_MAX": 45.0,  # deg/s
    "COM_OF_LOSS_T": 1.0,  # s
    "COM_FAIL_ACT_T": 5.0,  # s of hold before the failsafe lands
    "COM_DISARM_LAND": 2.0,  # s on the ground in AUTO.LAND before auto-disarm
    "COM_ARM_POSE_T": 0.5,  # s: arming needs an external pose younger than this (ours)
    "EKF2_EVP_NOISE": 0.01,  # m
    "EKF2_EVA_NOISE": 0.06,  # rad
}

XY_SPEED_CAP = 2.0  # m/s, firmware position-mode caps
Z_SPEED_CAP = 1.0

MODE_TAKEOFF = (mc.PX4_MAIN_AUTO, mc.PX4_SUB_AUTO_TAKEOFF)
MODE_LOITER = (mc.PX4_MAIN_AUTO, mc.PX4_SUB_AUTO_LOITER)
MODE_LAND = (mc.PX4_MAIN_AUTO, mc.PX4_SUB_AUTO_LAND)
MODE_READY = (mc.PX4_MAIN_AUTO, mc.PX4_SUB_AUTO_READY)
MODE_OFFBOARD = (mc.PX4_MAIN_OFFBOARD, 0)
MODE_POSCTL = (mc.PX4_MAIN_POSCTL, 0)


@dataclass(slots=True)
class _Target:
    """The last offboard setpoint, in the world frame (ENU)."""

    position: Vec | None
    velocity: Vec | None
    yaw: float | None  # rad, ENU
    yaw_rate: float | None  # rad/s


class MavlinkVehicle:
    """PX4-style MAVLink endpoint for one `Flapper` (see the module docstring)."""

    def __init__(
        self,
        flapper: Any,
        signing_key: bytes | None = None,
        *,
        system_id: int = 1,
        component_id: int = 1,
        params: dict[str, float] | None = None,
        unix_offset_s: float | None = None,
        stream: bool = False,
    ) -> None:
        """`stream=True` for a byte stream (serial) instead of one packet set per datagram."""
        self.flapper = flapper
        self.system_id = system_id
        self.component_id = component_id
        self.codec = MavCodec(
            system_id,
            component_id,
            signing_key=signing_key,
            allow_unsigned=UNSIGNED_OK,
            unix_offset_s=unix_offset_s,
            stream=stream,
        )
        self.params = dict(DEFAULT_PARAMS)
        if params:
            unknown = set(params) - set(DEFAULT_PARAMS)
            if unknown:
                raise ValueError(f"MavlinkVehicle: unknown parameters {sorted(unknown)}")
            self.params.update(params)
        self.mode: tuple[int, int] = MODE_READY
        self._armed = False
        self.t0: float | None = None
        self.stats: Counter[str] = Counter()
        self.pose_times: deque[float] = deque(maxlen=2000)  # receive times of external poses
        self.last_pose_usec: int | None = None
        self.last_command: tuple[int, int] | None = None  # (command, result)
        self.last_error: str | None = None
        self.events: list[tuple[float, str]] = []  # mode changes and failsafes, for tests/logs
        self._target: _Target | None = None
        self._setpoint_times: deque[float] = deque(maxlen=8)
        self._hold_point: Vec | None = None
        self._hold_yaw = 0.0
        self._hold_since = 0.0
        self._phase_end = 0.0  # end of the running takeoff
        self._landed_since: float | None = None
        self._last_pose_s: float | None = None
        self._failsafe = False
        self._streams: dict[int, Schedule] = {}
        self._rates_hz = {
            M.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
            M.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
            M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
            M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
            M.MAVLINK_MSG_ID_ATTITUDE: 30.0,
        }

    # ------------------------------------------------------------------ state

    @property
    def mode_name(self) -> str:
        return mc.px4_mode_name(mc.px4_custom_mode(*self.mode))

    @property
    def armed(self) -> bool:
        """PX4's arming state (the Flapper's supervisor can still be locked under it)."""
        f = self.flapper
        return self._armed and bool(f.armed) and not getattr(f, "locked", False)

    def _set_mode(self, mode: tuple[int, int], now: float, why: str) -> None:
        if mode != self.mode:
            self.mode = mode
            self.events.append((now, f"{self.mode_name} ({why})"))

    def _yaw(self) -> float:
        f = self.flapper
        if hasattr(f, "estimate_yaw"):
            return float(f.estimate_yaw)
        return quat_yaw(np.asarray(f.quaternion, dtype=float))

    def _estimate(self) -> Vec:
        return np.asarray(self.flapper.estimate_position, dtype=float)

    def _streaming(self, now: float) -> bool:
        """Setpoints arriving faster than 2 Hz, PX4's precondition for OFFBOARD.

        PX4 implements it as "the newest offboard setpoint is younger than
        0.5 s" (so one fresh setpoint suffices, as MAVSDK relies on)."""
        return bool(self._setpoint_times) and now - self._setpoint_times[-1] < 0.5

    def _enter_hold(self, now: float, why: str, *, streamed: bool = True) -> None:
        """AUTO.LOITER here. After a takeoff the on-board high-level goal already holds
        (streamed=False); after offboard, the hold point is streamed like PX4's hold."""
        self._hold_point = self._estimate() if streamed else None
        self._hold_yaw = self._yaw()
        self._hold_since = now
        self._set_mode(MODE_LOITER, now, why)
        self._apply_hold()

    def _apply_hold(self) -> None:
        if self._hold_point is not None and self.flapper.flying:
            x, y, z = (float(c) for c in self._hold_point)
            self.flapper.setpoint_position(x, y, z, math.degrees(self._hold_yaw))

    def _start_land(self, now: float, ground_z: float | None, why: str) -> None:
        est = self._estimate()
        target = 0.0 if ground_z is None or not math.isfinite(ground_z) else ground_z
        speed = max(0.05, self.params["MPC_LAND_SPEED"])
        duration = max(0.5, (float(est[2]) - target) / speed)
        self._hand_to_high_level()
        self.flapper.hl_land(target, duration)
        self._landed_since = None
        self._set_mode(MODE_LAND, now, why)

    def _hand_to_high_level(self) -> None:
        # Streamed setpoints outrank the on-board planner: release them first, as cflib does.
        self._hold_point = None
        self.flapper.notify_setpoint_stop(0)

    # ------------------------------------------------------------------ sans-IO entry points

    def receive(self, datagram: bytes, now: float) -> list[bytes]:
        """Handle one datagram from a ground station or companion; the replies to send it."""
        if self.t0 is None:
            self.t0 = now
        replies: list[bytes] = []
        before = sum(self.codec.errors.values())
        for msg in self.codec.parse(datagram):
            self.stats[f"rx {msg.get_type()}"] += 1
            handler = self._HANDLERS.get(msg.get_type())
            if handler is not None:
                replies.extend(handler(self, msg, now))
        rejected = sum(self.codec.errors.values()) - before
        if rejected:
            self.stats["rx rejected"] += rejected
        return replies

    def poll(self, now: float) -> list[bytes]:
        """Run the vehicle's own logic due by `now` and return the telemetry due."""
        if self.t0 is None:
            self.t0 = now
        self._supervise(now)
        out: list[bytes] = []
        for msg_id, hz in self._rates_hz.items():
            if hz <= 0:
                continue
            sched = self._streams.get(msg_id)
            if sched is None or sched.period_s != 1.0 / hz:
                sched = self._streams[msg_id] = Schedule(1.0 / hz, now)
            if sched.due(now) is not None:
                msg = self._telemetry(msg_id, now)
                if msg is not None:
                    out.append(self.codec.pack(msg, now))
        return out

    # ------------------------------------------------------------------ vehicle logic

    def supervise(self, now: float) -> None:
        """The vehicle's own logic due by `now` (failsafes, mode changes), no telemetry."""
        self._supervise(now)

    def _supervise(self, now: float) -> None:
        f = self.flapper
        if self._armed and not self.armed:  # the Flapper's supervisor stopped it (estop, lock)
            self._armed = False
        if not self.armed:
            # PX4 may sit in OFFBOARD or hold while disarmed (and take off once armed);
            # a takeoff or landing ends with the motors.
            if self.mode in (MODE_TAKEOFF, MODE_LAND):
                self._set_mode(MODE_READY, now, "disarmed")
            return
        if self.mode == MODE_TAKEOFF and now >= self._phase_end:
            self._enter_hold(now, "takeoff done", streamed=False)
        elif self.mode == MODE_OFFBOARD:
            last = self._setpoint_times[-1] if self._setpoint_times else -math.inf
            if now - last > self.params["COM_OF_LOSS_T"]:
                self._failsafe = True
                self.stats["offboard lost"] += 1
                self._enter_hold(now, "failsafe: offboard setpoints lost")
            else:
                self._apply_target(now)
        elif self.mode == MODE_LOITER:
            if self._failsafe and now - self._hold_since >= self.params["COM_FAIL_ACT_T"]:
                self._start_land(now, None, "failsafe: land")
            else:
                self._apply_hold()
        elif self.mode == MODE_LAND and not f.flying:
            if self._landed_since is None:
                self._landed_since = now
            elif now - self._landed_since >= self.params["COM_DISARM_LAND"]:
                self._armed = False
                f.arm(False)
                self._failsafe = False
                self._set_mode(MODE_READY, now, "landed: auto-disarm")

    def _apply_target(self, now: float) -> None:
        tg = self._target
        if tg is None:
            return
        f = self.flapper
        yaw_now = self._yaw()
        if tg.position is not None and tg.velocity is None:
            yaw = yaw_now if tg.yaw is None else tg.yaw
            x, y, z = (float(c) for c in tg.position)
            f.setpoint_position(x, y, z, math.degrees(yaw))
            return
        v = np.zeros(3) if tg.velocity is None else tg.velocity.copy()
        if tg.position is not None:  # PX4: velocity feed-forward plus P on the position error
            err = tg.position - self._estimate()
            v[:2] += self.params["MPC_XY_P"] * err[:2]
            v[2] += self.params["MPC_Z_P"] * err[2]
        h = math.hypot(v[0], v[1])
        if h > XY_SPEED_CAP:
            v[:2] *= XY_SPEED_CAP / h
        v[2] = max(-Z_SPEED_CAP, min(Z_SPEED_CAP, v[2]))
        cap = self.params["MPC_YAWRAUTO_MAX"]
        if tg.yaw is not None:
            rate = math.degrees(self.params["MC_YAW_P"] * wrap_angle(tg.yaw - yaw_now))
        elif tg.yaw_rate is not None:
            rate = math.degrees(tg.yaw_rate)
        else:
            rate = 0.0
        rate = max(-cap, min(cap, rate))
        f.setpoint_velocity_world(float(v[0]), float(v[1]), float(v[2]), rate)

    # ------------------------------------------------------------------ message handlers

    def _on_heartbeat(self, msg: Any, now: float) -> list[bytes]:
        return []

    def _on_timesync(self, msg: Any, now: float) -> list[bytes]:
        """PX4 answers a TIMESYNC request (tc1 = 0) with its own time in tc1, ts1 echoed."""
        if msg.tc1 != 0:
            return []
        self.stats["timesync replies"] += 1
        reply = M.MAVLink_timesync_message(int(now * 1e9), msg.ts1)
        return [self.codec.pack(reply, now)]

    def _on_pose(self, msg: Any, now: float) -> list[bytes]:
        if msg.get_type() == "ODOMETRY":
            if msg.frame_id not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_LOCAL_FRD):
                self.stats["pose bad frame"] += 1
                return []
            p_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
            q_frd_ned = wxyz_to_xyzw(msg.q)
        else:
            p_ned = np.array([msg.x, msg.y, msg.z], dtype=float)
            q_frd_ned = quat_from_euler(msg.roll, msg.pitch, msg.yaw)
        if not (np.all(np.isfinite(p_ned)) and np.all(np.isfinite(q_frd_ned))):
            self.stats["pose not finite"] += 1
            return []
        n = float(np.linalg.norm(q_frd_ned))
        if n < 1e-6:
            self.stats["pose not finite"] += 1
            return []
        self.flapper.external_pose(ned_to_enu(p_ned), quat_ned_to_enu(q_frd_ned / n))
        self.pose_times.append(now)
        self._last_pose_s = now
        self.last_pose_usec = int(msg.time_usec if msg.get_type() == "ODOMETRY" else msg.usec)
        return []

    def _on_set_position_target(self, msg: Any, now: float) -> list[bytes]:
        if msg.target_system not in (0, self.system_id):
            return []
        if msg.coordinate_frame != M.MAV_FRAME_LOCAL_NED:
            self.stats["setpoint unsupported frame"] += 1
            return []
        mask = int(msg.type_mask)
        pos = None if mask & mc.IGNORE_POSITION else ned_to_enu([msg.x, msg.y, msg.z])
        vel = None if mask & mc.IGNORE_VELOCITY else ned_to_enu([msg.vx, msg.vy, msg.vz])
        yaw = None if mask & mc.IGNORE_YAW else yaw_ned_to_enu(float(msg.yaw))
        # NED yaw rate is clockwise-positive about down; ENU is counter-clockwise about up.
        yaw_rate = None if mask & mc.IGNORE_YAW_RATE else -float(msg.yaw_rate)
        values = [v for v in (pos, vel) if v is not None]
        if (pos is None and vel is None) or not all(np.all(np.isfinite(v)) for v in values):
            self.stats["setpoint rejected"] += 1
            return []
        if yaw is not None and not math.isfinite(yaw):
            yaw = None
        self._target = _Target(pos, vel, yaw, yaw_rate)
        self._setpoint_times.append(now)
        self.stats["setpoints"] += 1
        if self.mode == MODE_OFFBOARD:
            self._apply_target(now)
        return []

    def _on_command(self, msg: Any, now: float) -> list[bytes]:
        if msg.target_system not in (0, self.system_id) or msg.target_component not in (
            0,
            self.component_id,
        ):
            return []
        if msg.get_type() == "COMMAND_INT":
            p = [msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z]
        else:
            p = [msg.param1, msg.param2, msg.param3, msg.param4]
            p += [msg.param5, msg.param6, msg.param7]
        extra: list[bytes] = []
        try:
            result = self._command(int(msg.command), p, now, extra)
        except Exception as exc:
            self.stats["command failed"] += 1
            self.last_error = f"{mc.command_name(int(msg.command))}: {type(exc).__name__}: {exc}"
            result = M.MAV_RESULT_FAILED
        self.last_command = (int(msg.command), result)
        self.stats[f"cmd {mc.command_name(int(msg.command))} {mc.result_name(result)}"] += 1
        ack = M.MAVLink_command_ack_message(
            int(msg.command), result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        return [self.codec.pack(ack, now), *(self.codec.pack(m, now) for m in extra)]

    def _command(self, cmd: int, p: list[float], now: float, extra: list[Any]) -> int:
        f = self.flapper
        ok, denied = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_DENIED
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            force = math.isfinite(p[1]) and round(p[1]) == FORCE_MAGIC
            if p[0] >= 0.5:
                if self.armed:
                    return ok
                if getattr(f, "locked", False):
                    return denied  # the firmware is locked until reboot
                pose_age = math.inf if self._last_pose_s is None else now - self._last_pose_s
                if not force and pose_age > self.params["COM_ARM_POSE_T"]:
                    return denied  # PX4: "Arming denied: no position estimate"
                if not f.arm(True):
                    return M.MAV_RESULT_FAILED
                self._armed = True
                self._failsafe = False
                if self.mode in (MODE_TAKEOFF, MODE_LAND):
                    self._set_mode(MODE_READY, now, "armed")
                return ok
            if not self.armed:
                return ok  # already disarmed (motors may still be spinning down)
            if f.flying and not force:
                return denied  # PX4 refuses to disarm in the air without the kill magic
            if f.flying:
                f.setpoint_stop()
            self._armed = False
            f.arm(False)
            self._set_mode(MODE_READY, now, "disarmed")
            return ok
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            if not self.armed:
                return denied
            if self.mode == MODE_TAKEOFF:
                # PX4's Commander accepts a takeoff while already in AUTO_TAKEOFF (the mode
                # does not change): a client's retry after a lost ack must not fail it.
                return ok
            est = self._estimate()
            alt = p[6]
            target = (
                float(est[2]) + self.params["MIS_TAKEOFF_ALT"] if not math.isfinite(alt) else alt
            )
            if target <= float(est[2]) + 0.05:
                return denied
            duration = (target - float(est[2])) / max(0.05, self.params["MPC_TKO_SPEED"])
            yaw = None if not math.isfinite(p[3]) else yaw_ned_to_enu(math.radians(p[3]))
            self._hand_to_high_level()
            if not f.hl_takeoff(target, duration, yaw):
                return M.MAV_RESULT_TEMPORARILY_REJECTED
            self._phase_end = now + duration
            self._failsafe = False
            self._set_mode(MODE_TAKEOFF, now, "NAV_TAKEOFF")
            return ok
        if cmd == M.MAV_CMD_NAV_LAND:
            if not self.armed:
                return denied
            if self.mode != MODE_LAND:  # PX4: a NAV_LAND in AUTO.LAND leaves the land alone
                self._start_land(now, p[6], "NAV_LAND")
            return ok
        if cmd == M.MAV_CMD_DO_SET_MODE:
            return self._command_set_mode(int(p[1]), int(p[2]), now)
        if cmd == M.MAV_CMD_DO_FLIGHTTERMINATION:
            if p[0] >= 0.5:
                self._armed = False
                f.emergency_stop()
                self._set_mode(MODE_READY, now, "flight termination")
            return ok
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            if msg_id not in self._rates_hz:
                return denied
            if interval_us == 0:  # default rate
                return ok
            self._rates_hz[msg_id] = 0.0 if interval_us < 0 else min(100.0, 1e6 / interval_us)
            self._streams.pop(msg_id, None)
            return ok
        if cmd in (M.MAV_CMD_REQUEST_MESSAGE, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            wanted = M.MAVLINK_MSG_ID_AUTOPILOT_VERSION if cmd != 512 else int(p[0])
            msg = self._telemetry(wanted, now)
            if msg is None:
                return M.MAV_RESULT_UNSUPPORTED
            extra.append(msg)
            return ok
        return M.MAV_RESULT_UNSUPPORTED

    def _command_set_mode(self, main: int, sub: int, now: float) -> int:
        f = self.flapper
        if (main, sub) == MODE_OFFBOARD:
            if not self._streaming(now):
                self.stats["offboard refused: not streaming"] += 1
                return M.MAV_RESULT_DENIED
            self._failsafe = False
            self._set_mode(MODE_OFFBOARD, now, "DO_SET_MODE")
            if self.armed:
                self._apply_target(now)
            return M.MAV_RESULT_ACCEPTED
        if (main, sub) in (MODE_LOITER, MODE_POSCTL):
            if self.armed and f.flying:
                self._failsafe = False
                self._enter_hold(now, "DO_SET_MODE")
            else:
                self._set_mode(MODE_LOITER, now, "DO_SET_MODE")
            return M.MAV_RESULT_ACCEPTED
        if (main, sub) == MODE_LAND:
            if not self.armed:
                return M.MAV_RESULT_DENIED
            if self.mode != MODE_LAND:
                self._start_land(now, None, "DO_SET_MODE")
            return M.MAV_RESULT_ACCEPTED
        if (main, sub) == MODE_READY:
            return M.MAV_RESULT_ACCEPTED
        return M.MAV_RESULT_UNSUPPORTED

    def _on_param_set(self, msg: Any, now: float) -> list[bytes]:
        if msg.target_system not in (0, self.system_id):
            return []
        name = str(msg.param_id)
        value = float(msg.param_value)
        if name not in self.params or not math.isfinite(value):
            self.stats["param set refused"] += 1
            return []  # PX4 stays silent on unknown names: the sender times out
        self.params[name] = value
        return [self._param_value(name, now)]

    def _on_param_request_read(self, msg: Any, now: float) -> list[bytes]:
        names = list(self.params)
        name = str(msg.param_id)
        if msg.param_index >= 0:
            name = names[msg.param_index] if msg.param_index < len(names) else ""
        return [self._param_value(name, now)] if name in self.params else []

    def _on_param_request_list(self, msg: Any, now: float) -> list[bytes]:
        return [self._param_value(name, now) for name in self.params]

    def _param_value(self, name: str, now: float) -> bytes:
        names = list(self.params)
        msg = M.MAVLink_param_value_message(
            name.encode(),
            self.params[name],
            M.MAV_PARAM_TYPE_REAL32,
            len(names),
            names.index(name),
        )
        return self.codec.pack(msg, now)

    _HANDLERS: ClassVar[dict[str, Callable[[MavlinkVehicle, Any, float], list[bytes]]]] = {
        "HEARTBEAT": _on_heartbeat,
        "TIMESYNC": _on_timesync,
        "VISION_POSITION_ESTIMATE": _on_pose,
        "ODOMETRY": _on_pose,
        "SET_POSITION_TARGET_LOCAL_NED": _on_set_position_target,
        "COMMAND_LONG": _on_command,
        "COMMAND_INT": _on_command,
        "PARAM_SET": _on_param_set,
        "PARAM_REQUEST_READ": _on_param_request_read,
        "PARAM_REQUEST_LIST": _on_param_request_list,
    }

    # ------------------------------------------------------------------ telemetry

    def _telemetry(self, msg_id: int, now: float) -> Any | None:
        f = self.flapper
        boot_ms = int(max(0.0, now - (self.t0 or now)) * 1000) & 0xFFFFFFFF
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            if self.mode in (MODE_OFFBOARD, MODE_LOITER, MODE_TAKEOFF, MODE_LAND):
                base |= M.MAV_MODE_FLAG_GUIDED_ENABLED | M.MAV_MODE_FLAG_STABILIZE_ENABLED
            if getattr(f, "locked", False):  # terminated / e-stopped: until a reboot (PX4)
                status = M.MAV_STATE_FLIGHT_TERMINATION
            elif self._failsafe:
                status = M.MAV_STATE_CRITICAL
            elif self.armed:
                status = M.MAV_STATE_ACTIVE
            else:
                status = M.MAV_STATE_STANDBY
            return M.MAVLink_heartbeat_message(
                M.MAV_TYPE_QUADROTOR,
                M.MAV_AUTOPILOT_PX4,
                base,
                mc.px4_custom_mode(*self.mode),
                status,
                3,
            )
        if msg_id == M.MAVLINK_MSG_ID_SYS_STATUS:
            # voltage_battery mV, current_battery cA, battery_remaining % (the LiPo model's).
            volts = float(getattr(f, "battery_v", 4.0) or 0.0)
            lipo = getattr(f, "lipo", None)
            amps = round(lipo.current_a * 100) if lipo is not None else -1
            left = round(lipo.soc * 100) if lipo is not None else -1
            return M.MAVLink_sys_status_message(
                0, 0, 0, 0, max(0, min(int(volts * 1000), 65534)), amps, left, 0, 0, 0, 0, 0, 0
            )
        if msg_id == M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            if not f.flying:
                landed = M.MAV_LANDED_STATE_ON_GROUND
            elif self.mode == MODE_TAKEOFF:
                landed = M.MAV_LANDED_STATE_TAKEOFF
            elif self.mode == MODE_LAND:
                landed = M.MAV_LANDED_STATE_LANDING
            else:
                landed = M.MAV_LANDED_STATE_IN_AIR
            return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, landed)
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            p = enu_to_ned(self._estimate())
            v = enu_to_ned(np.asarray(getattr(f, "estimate_velocity", f.velocity), dtype=float))
            return M.MAVLink_local_position_ned_message(boot_ms, *map(float, p), *map(float, v))
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE:
            q = quat_enu_to_ned(np.asarray(f.quaternion, dtype=float))
            roll, pitch, yaw = quat_to_euler(q)
            return M.MAVLink_attitude_message(boot_ms, roll, pitch, yaw, 0.0, 0.0, 0.0)
        if msg_id == M.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            )
            zeros8 = [0] * 8
            return M.MAVLink_autopilot_version_message(
                caps, 0, 0, 0, 0, zeros8, zeros8, zeros8, 0, 0, self.system_id, [0] * 18
            )
        return None

    # ------------------------------------------------------------------ measurements

    def pose_rate_hz(self, now: float, window_s: float = 2.0) -> float:
        """External poses received per second over the last `window_s`."""
        n = sum(1 for t in self.pose_times if now - window_s < t <= now)
        return n / window_s

    def status(self) -> dict[str, Any]:
        """JSON-able summary (mode, armed, counters) for logs and tests."""
        return {
            "mode": self.mode_name,
            "armed": self.armed,
            "failsafe": self._failsafe,
            "params": dict(self.params),
            "stats": dict(self.stats),
            "rx_errors": dict(self.codec.errors),
        }


# --------------------------------------------------------------------------- asyncio UDP server


class MavlinkServer:
    """A `MavlinkVehicle` on a UDP socket: replies to senders, streams telemetry to every peer.

    Each datagram reaches the vehicle at the time the kernel received it (`sim.stamped_udp`).
    """

    def __init__(
        self,
        vehicle: MavlinkVehicle,
        *,
        clock: Callable[[], float] = time.monotonic,
        step: Callable[[float], None] | None = None,
        poll_hz: float = 100.0,
        remote: tuple[str, int] | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.clock = clock
        self.step = step
        self.poll_hz = poll_hz
        self.peers: dict[tuple[str, int], float] = {}
        if remote is not None:
            self.peers[remote] = clock()
        self.udp: StampedUdp | None = None
        self._task: asyncio.Task[None] | None = None
        self._last_now = -math.inf  # the latest time the vehicle was given
        self.paused = False  # tests: simulate a dead vehicle (drop all traffic both ways)

    @property
    def address(self) -> tuple[str, int]:
        assert self.udp is not None
        return self.udp.address

    def receive_pending(self) -> None:
        """Hand the vehicle every datagram waiting, each at its arrival time."""
        if self.udp is None:
            return
        self.udp.deliver(self.clock, self.on_datagram, lambda: self._last_now)

    def on_datagram(self, data: bytes, addr: tuple[str, int], now: float | None = None) -> None:
        if self.paused:
            return
        now = self.clock() if now is None else now
        self._last_now = now
        if self.step is not None:
            self.step(now)
        self.peers[addr] = now
        for reply in self.vehicle.receive(data, now):
            self._send(reply, addr)

    def _send(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.udp is not None:
            self.udp.sendto(data, addr)

    async def _run(self) -> None:
        sched = Schedule(1.0 / self.poll_hz, self.clock())
        while True:
            await asyncio.sleep(max(0.0, sched.deadline() - self.clock()))
            now = self.clock()
            if sched.due(now) is None or self.paused:
                continue
            if self.step is not None:
                self.step(now)  # delivers what waited, at its arrival times, first
            self._last_now = now
            for data in self.vehicle.poll(now):
                for addr in list(self.peers):
                    self._send(data, addr)

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._run(), name="mavlink-vehicle")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
            self._task = None
        if self.udp is not None:
            asyncio.get_running_loop().remove_reader(self.udp.fileno())
            self.udp.close()
            self.udp = None


async def serve_mavlink(
    vehicle: MavlinkVehicle,
    host: str = "127.0.0.1",
    port: int = 14550,
    *,
    clock: Callable[[], float] = time.monotonic,
    step: Callable[[float], None] | None = None,
    poll_hz: float = 100.0,
    remote: tuple[str, int] | None = None,
) -> MavlinkServer:
    """Serve `vehicle` on UDP host:port (port 0: any free port, see `.address`).

    `step(now)`, when given, advances the simulation before each poll and
    each received datagram (a standalone vehicle; in `falconryd world` the
    world steps the Flapper). `remote` is a peer to stream to before anyone
    has written (PX4 SITL streams to 14540 this way).
    """
    server = MavlinkServer(vehicle, clock=clock, step=step, poll_hz=poll_hz, remote=remote)
    server.udp = StampedUdp(host, port)
    asyncio.get_running_loop().add_reader(server.udp.fileno(), server.receive_pending)
    server.start()
    return server
