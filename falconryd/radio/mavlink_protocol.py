"""The MAVLink backend's wire logic, sans-IO: setpoints, poses and actions in, datagrams out.

`MavlinkProtocol` never touches a socket or a clock: every method takes
`now` (loop or simulated seconds) and returns the datagrams to send, so the
asyncio backend (`radio/mavlink.py`) and the lockstep simulation share it.

- World frame (ENU, Z up) → MAVLink local NED here and only here, through
  `geometry.enu_to_ned` / `yaw_enu_to_ned` / `quat_enu_to_ned`.
- Setpoints: SET_POSITION_TARGET_LOCAL_NED, position + velocity
  feed-forward + yaw (type mask 0x09C0) for POSITION, velocity + yaw for
  VELOCITY, position + yaw at the held point for HOVER.
- OFFBOARD with setpoints streaming first: once a setpoint has been sent,
  the protocol asks for OFFBOARD (MAV_CMD_DO_SET_MODE) only after
  `OFFBOARD_MIN_SETPOINTS` setpoints spanning `OFFBOARD_MIN_STREAM_S`,
  and asks again if the vehicle leaves OFFBOARD while we still stream
  (never after a LAND / TAKEOFF / DISARM of ours).
- Mocap pose: ODOMETRY (quaternion, covariance) or VISION_POSITION_ESTIMATE,
  stamped with the capture time, decimated to `mavlink_pose_rate_hz` by
  `ticker.Decimator` (the only pose decimator on the way to the vehicle).
- Commands: COMMAND_LONG with retries (`confirmation` counts them) until
  COMMAND_ACK or `COMMAND_RETRIES` timeouts — a flight action's command on a
  lossy link (the vehicle heard, our probes answered < 90 %) until
  `COMMAND_BUDGET_S` after its first send; an ARM/DISARM, NAV_TAKEOFF or
  NAV_LAND whose effect the vehicle's HEARTBEAT shows counts as accepted (its
  ACKs may all be lost); a failed ARM drops the take-off queued behind it;
  each outcome goes to
  `on_command_result(command, result | None)` (None: no ACK). A refused or
  unacknowledged command, and a PARAM_SET never echoed, is a typed
  `events.VehicleRefused` record (`take_refusals`).
- Heartbeat at 1 Hz; the link counts as lost when nothing came from the
  vehicle for `link_timeout_s`; `telemetry()` is kept current;
  `next_deadline()` says when `poll` must next run.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from falconryd.errors import BackendError
from falconryd.events import VehicleRefused
from falconryd.geometry import (
    Quat,
    Vec,
    enu_to_ned,
    ned_to_enu,
    quat_enu_to_ned,
    quat_to_euler,
    xyzw_to_wxyz,
    yaw_enu_to_ned,
)
from falconryd.radio import mavlink_codec as mc
from falconryd.radio.mavlink_codec import MavCodec, OnCommandResult
from falconryd.radio.round_trip import RoundTrips
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, SetpointKind, Telemetry
from falconryd.ticker import Decimator

if TYPE_CHECKING:
    from falconryd.config import RadioSettings

M = mavlink2
FORCE_MAGIC = 21196
NAN = float("nan")

COMMAND_TIMEOUT_S = 0.25  # resend a COMMAND_LONG not acknowledged within this
COMMAND_RETRIES = 4  # sends in all before giving up
# A flight action's command (ARM/DISARM, NAV_TAKEOFF, NAV_LAND, flight termination) on a lossy
# link — the vehicle still heard, but answering fewer than LOSSY_ANSWER_SHARE of our probes or
# with packets missing — keeps being resent, every COMMAND_TIMEOUT_S, until this long after its
# first send: at 30 % loss each way one send in two is answered, and four tries missed one
# take-off in sixteen (bench/stress.py `loss`: "ARM: no acknowledgement after 4 tries").
# PX4 answers a repeated one without doing it twice (Commander: ARM when armed, NAV_TAKEOFF in
# AUTO.TAKEOFF and NAV_LAND in AUTO.LAND are ACCEPTED and change nothing).
COMMAND_BUDGET_S = 2.5
LOSSY_ANSWER_SHARE = 0.9
_PERSISTENT = frozenset({
    M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_NAV_TAKEOFF, M.MAV_CMD_NAV_LAND,
    M.MAV_CMD_DO_FLIGHTTERMINATION,
})  # fmt: skip
PARAM_TIMEOUT_S = 0.25
OFFBOARD_MIN_SETPOINTS = 5
OFFBOARD_MIN_STREAM_S = 0.2
OFFBOARD_RETRY_S = 1.0  # at most one OFFBOARD request per this long
MAX_REFUSALS = 64  # refusals kept until taken (the newest)
# Mode the vehicle is in once it accepts a command (until its next HEARTBEAT says so itself).
_MODE_AFTER = {22: "AUTO.TAKEOFF", 21: "AUTO.LAND"}
HEARTBEAT_PERIOD_S = 1.0
# The uplink probe: a TIMESYNC request the vehicle answers (PX4 does), at 10 Hz; its answers,
# and the COMMAND_ACKs and PARAM_VALUEs of what we asked, show the vehicle hears us.
PROBE_PERIOD_S = 0.1
# The vehicle's horizontal position gain (MPC_XY_P, 1/s) the setpoint gate assumes: what
# falconryd's simulated vehicle and the lab's PX4 configuration set (the Crazyflie's
# posCtlPid.xKp, so both backends fly the same loop); PX4's default 0.95 is within 5 %.
MPC_XY_P = 1.0

PoseMessage = Literal["odometry", "vision_position_estimate"]
# The action a refused command was (ARM_DISARM: by its first parameter).
_ACTION_OF: dict[int, ActionKind] = {
    M.MAV_CMD_NAV_TAKEOFF: ActionKind.TAKEOFF,
    M.MAV_CMD_NAV_LAND: ActionKind.LAND,
}


@dataclass(frozen=True, slots=True)
class _Command:
    """The key of a COMMAND_LONG in flight (one per command id)."""

    command: int

    @property
    def wire_name(self) -> str:
        return mc.command_name(self.command)


@dataclass(frozen=True, slots=True)
class _ParamSet:
    """The key of a PARAM_SET in flight (one per parameter)."""

    name: str

    @property
    def wire_name(self) -> str:
        return f"PARAM_SET {self.name}"


_Key = _Command | _ParamSet
# pymavlink's messages are untyped: a message is what its generated classes build.
MavMessage = Any


@dataclass(slots=True)
class _Pending:
    """A command or parameter write waiting for its acknowledgement."""

    key: _Key
    build: Callable[[int], MavMessage]  # (confirmation) -> message
    sent_s: float
    attempts: int
    timeout_s: float
    params: tuple[float, ...] = ()
    urgent: bool = False  # sent at once, ahead of the queue (emergency stop)
    first_s: float = math.nan  # its first send (the retry budget counts from it)


class MavlinkProtocol:
    """Sans-IO MAVLink 2 ground side of one vehicle (see the module docstring)."""

    def __init__(
        self,
        *,
        pose_rate_hz: float = 50.0,
        pose_message: PoseMessage = "odometry",
        link_timeout_s: float = 1.0,
        ack_timeout_s: float = 1.0,
        pos_std_m: float = 0.01,
        att_std_rad: float = 0.06,
        signing_key: bytes | None = None,
        system_id: int = 255,
        component_id: int = M.MAV_COMP_ID_ONBOARD_COMPUTER,
        target_system: int = 1,
        target_component: int = 1,
        on_command_result: OnCommandResult | None = None,
        unix_offset_s: float | None = None,
        stream: bool = False,
        position_gain_per_s: float = 1.0,
    ) -> None:
        if pose_message not in ("odometry", "vision_position_estimate"):
            raise BackendError(
                f"MAVLink pose message {pose_message!r}: odometry or vision_position_estimate"
            )
        self.codec = MavCodec(
            system_id,
            component_id,
            signing_key=signing_key,
            allow_unsigned=(),
            unix_offset_s=unix_offset_s,
            stream=stream,
        )
        self._pose_gate = Decimator(pose_rate_hz)
        self.pose_message = pose_message
        self.link_timeout_s = link_timeout_s
        self.ack_timeout_s = ack_timeout_s
        self.pos_var = pos_std_m**2
        self.att_var = att_std_rad**2
        self.target_system = target_system
        self.target_component = target_component
        self.on_command_result = on_command_result
        self.tel = Telemetry()
        self.counters: Counter[str] = Counter()
        self.tel.counters = self.counters  # a Counter is the dict[str, int] Telemetry holds
        self.position_gain_per_s = position_gain_per_s
        self.armed = False
        self.mode = "unknown"  # PX4 mode name from the vehicle's HEARTBEAT
        self.landed_state: int | None = None
        self.vehicle_attitude: tuple[float, float, float] | None = None  # ENU roll, pitch, yaw
        self.params: dict[str, float] = {}  # PARAM_VALUEs heard
        self.results: dict[int, int | None] = {}  # command → last result (None: timed out)
        # In flight: at most one ordinary command or parameter write at a time (plus urgent
        # ones), so the vehicle sees ARM before TAKEOFF even when datagrams overtake each
        # other; the rest wait in order in the queue and go out from poll().
        self._pending: dict[_Key, _Pending] = {}
        self._queue: deque[_Pending] = deque()
        self._next_heartbeat = -math.inf
        self._stream_first_s: float | None = None  # first setpoint of the current stream
        self._stream_count = 0
        self._last_setpoint_s = -math.inf
        self._want_offboard = False
        self._last_offboard_request = -math.inf
        self._hover_point: Vec | None = None
        self._last_yaw = 0.0
        self._last_seq: int | None = None
        self._rx_ok = 0.0  # exponentially weighted packet counts, for link quality
        self._rx_lost = 0.0
        self._was_connected = False
        self.terminated = False  # the vehicle's HEARTBEAT says MAV_STATE_FLIGHT_TERMINATION
        # Refused / unacknowledged since last taken; bounded: a standalone backend never takes.
        self._refusals: deque[VehicleRefused] = deque(maxlen=MAX_REFUSALS)
        self._next_probe = -math.inf
        self._probes: dict[int, float] = {}  # ts1 → when sent (recent ones only)
        self._rtt = RoundTrips()  # their answers' round trips
        self._ack_ratio = 0.95

    # ------------------------------------------------------------------ helpers

    def _pack(self, msg: MavMessage, now: float) -> bytes:
        return self.codec.pack(msg, now)

    def _boot_ms(self, now: float) -> int:
        return int(now * 1000) & 0xFFFFFFFF

    def _submit(self, entry: _Pending, now: float) -> list[bytes]:
        """Send `entry` now if nothing ordinary is in flight (or it is urgent), else queue it."""
        busy = any(not p.urgent for p in self._pending.values())
        if busy and not entry.urgent:
            self._queue.append(entry)
            return []
        entry.sent_s = entry.first_s = now
        self._pending[entry.key] = entry
        if isinstance(entry.key, _Command):
            self.counters["commands_sent"] += 1
        return [self._pack(entry.build(0), now)]

    def _start_queued(self, now: float) -> list[bytes]:
        if self._queue and not any(not p.urgent for p in self._pending.values()):
            return self._submit(self._queue.popleft(), now)
        return []

    def _command(
        self, now: float, command: int, *params: float, urgent: bool = False
    ) -> list[bytes]:
        """COMMAND_LONG, tracked for retries until its ACK (queued behind earlier ones)."""
        p = [*params, *([0.0] * (7 - len(params)))]

        def build(confirmation: int) -> MavMessage:
            return M.MAVLink_command_long_message(
                self.target_system, self.target_component, command, confirmation, *p
            )

        entry = _Pending(_Command(command), build, now, 1, COMMAND_TIMEOUT_S, tuple(p), urgent)
        return self._submit(entry, now)

    def _param_set(self, now: float, name: str, value: float) -> list[bytes]:
        """PARAM_SET, tracked until the vehicle echoes PARAM_VALUE."""

        def build(_confirmation: int) -> MavMessage:
            return M.MAVLink_param_set_message(
                self.target_system,
                self.target_component,
                name.encode(),
                float(value),
                M.MAV_PARAM_TYPE_REAL32,
            )

        return self._submit(_Pending(_ParamSet(name), build, now, 1, PARAM_TIMEOUT_S), now)

    def pending(self) -> list[str]:
        """What still waits for an acknowledgement, in flight then queued (for status, errors)."""
        return [k.wire_name for k in (*self._pending, *(e.key for e in self._queue))]

    def _waiting_for(self, key: _Key) -> bool:
        return key in self._pending or any(e.key == key for e in self._queue)

    # ------------------------------------------------------------------ outgoing

    def setpoint(self, sp: Setpoint, now: float) -> list[bytes]:
        """SET_POSITION_TARGET_LOCAL_NED for one setpoint (plus OFFBOARD when due)."""
        if sp.kind is SetpointKind.STOP:
            self._end_stream()
            return self._command(now, M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_MAGIC)
        vel = np.zeros(3)
        if sp.kind is SetpointKind.POSITION:
            pos, vel, mask = sp.position, sp.velocity, mc.MASK_POSITION_VELOCITY_YAW
            self._hover_point = None
        elif sp.kind is SetpointKind.VELOCITY:
            pos, vel, mask = np.zeros(3), sp.velocity, mc.MASK_VELOCITY_YAW
            self._hover_point = None
        else:  # HOVER: hold where the vehicle says it is when the hover began
            if self._hover_point is None:
                self._hover_point = (
                    self.tel.position.copy()
                    if self.tel.position is not None
                    else np.asarray(sp.position, dtype=float)
                )
            pos, mask = self._hover_point, mc.MASK_POSITION_YAW
        if not (
            np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and math.isfinite(sp.yaw_rad)
        ):
            self.counters["setpoints_rejected"] += 1
            raise BackendError(f"MAVLink setpoint with a non-finite value: {sp}")
        p, v = enu_to_ned(pos), enu_to_ned(vel)
        self._last_yaw = sp.yaw_rad
        msg = M.MAVLink_set_position_target_local_ned_message(
            self._boot_ms(now),
            self.target_system,
            self.target_component,
            M.MAV_FRAME_LOCAL_NED,
            mask,
            *map(float, p),
            *map(float, v),
            0.0,
            0.0,
            0.0,
            yaw_enu_to_ned(sp.yaw_rad),
            0.0,
        )
        out = [self._pack(msg, now)]
        self.counters["setpoints_sent"] += 1
        if self._stream_first_s is None or now - self._last_setpoint_s > 0.5:
            self._stream_first_s, self._stream_count = now, 0  # a new stream starts
        self._stream_count += 1
        self._last_setpoint_s = now
        self._want_offboard = True
        out += self._maybe_offboard(now)
        return out

    def _end_stream(self) -> None:
        self._want_offboard = False
        self._stream_first_s = None
        self._hover_point = None

    def _maybe_offboard(self, now: float) -> list[bytes]:
        if not self._want_offboard or self.mode == "OFFBOARD":
            return []
        if self._waiting_for(_Command(M.MAV_CMD_DO_SET_MODE)):
            return []
        if now - self._last_offboard_request < OFFBOARD_RETRY_S:
            return []  # asked recently (refused, or the vehicle fell back to hold): not every tick
        if now - self._last_setpoint_s > 0.5 or self._stream_first_s is None:
            return []  # the stream stopped: PX4 would refuse
        if (
            self._stream_count < OFFBOARD_MIN_SETPOINTS
            or now - self._stream_first_s < OFFBOARD_MIN_STREAM_S
        ):
            return []
        self.counters["offboard_requests"] += 1
        self._last_offboard_request = now
        return self._command(
            now,
            M.MAV_CMD_DO_SET_MODE,
            float(M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED),
            float(mc.PX4_MAIN_OFFBOARD),
            0.0,
        )

    def pose(self, position: Vec, quaternion: Quat, timestamp_s: float, now: float) -> list[bytes]:
        """The drone's mocap pose (world frame, captured at `timestamp_s`) for the vehicle's EKF."""
        if not self._pose_gate.due(now):  # the only pose decimator on the way to the vehicle
            self.counters["poses_skipped"] += 1
            return []
        if not (np.all(np.isfinite(position)) and np.all(np.isfinite(quaternion))):
            self.counters["poses_rejected"] += 1
            return []
        p = enu_to_ned(np.asarray(position, dtype=float))
        q = quat_enu_to_ned(np.asarray(quaternion, dtype=float))
        usec = max(0, int(timestamp_s * 1e6))
        if self.pose_message == "odometry":
            cov = [NAN] * 21
            cov[0] = cov[6] = cov[11] = self.pos_var  # upper-triangular 6×6: x, y, z variances
            cov[15] = cov[18] = cov[20] = self.att_var  # roll, pitch, yaw variances
            msg = M.MAVLink_odometry_message(
                usec,
                M.MAV_FRAME_LOCAL_NED,
                M.MAV_FRAME_BODY_FRD,
                *map(float, p),
                list(xyzw_to_wxyz(q)),
                NAN,
                NAN,
                NAN,
                NAN,
                NAN,
                NAN,
                cov,
                [NAN] * 21,
                0,
                M.MAV_ESTIMATOR_TYPE_MOCAP,
                100,
            )
        else:
            roll, pitch, yaw = quat_to_euler(q)
            cov = [0.0] * 21
            cov[0] = cov[6] = cov[11] = self.pos_var
            cov[15] = cov[18] = cov[20] = self.att_var
            msg = M.MAVLink_vision_position_estimate_message(
                usec, *map(float, p), roll, pitch, yaw, cov, 0
            )
        self.counters["poses_sent"] += 1
        return [self._pack(msg, now)]

    def action(self, a: RadioAction, now: float) -> list[bytes]:
        """The datagrams of one discrete action (commands are tracked until acknowledged)."""
        k = a.kind
        if k is ActionKind.ARM:
            return self._command(now, M.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if k is ActionKind.DISARM:
            self._end_stream()
            return self._command(now, M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0)
        if k is ActionKind.TAKEOFF:
            self._end_stream()
            out: list[bytes] = []
            z = self.tel.position[2] if self.tel.position is not None else 0.0
            if a.duration_s > 0:  # the climb rate that makes PX4's takeoff last duration_s
                speed = max(0.05, (a.height_m - float(z)) / a.duration_s)
                out += self._param_set(now, "MPC_TKO_SPEED", speed)
            # param7: altitude; our vehicle's home sits at altitude 0, so absolute z (ENU).
            out += self._command(now, M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, a.height_m)
            return out
        if k is ActionKind.LAND:
            self._end_stream()
            out = []
            if a.duration_s > 0 and self.tel.position is not None:
                speed = max(0.05, (float(self.tel.position[2]) - a.height_m) / a.duration_s)
                out += self._param_set(now, "MPC_LAND_SPEED", speed)
            out += self._command(now, M.MAV_CMD_NAV_LAND, 0, 0, 0, NAN, NAN, NAN, a.height_m)
            self.tel.land_unconfirmed = True
            return out
        if k is ActionKind.GOTO:
            if a.position is None:
                raise BackendError("GOTO action without a position")
            sp = Setpoint(SetpointKind.POSITION, position=a.position, yaw_rad=a.yaw_rad)
            return self.setpoint(sp, now)
        if k is ActionKind.STOP_MOTORS:
            self._end_stream()
            return self._command(now, M.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, FORCE_MAGIC)
        if k is ActionKind.EMERGENCY_STOP:
            return self.emergency_stop(now)
        raise BackendError(f"MAVLink backend: unsupported action {k}")

    def emergency_stop(self, now: float) -> list[bytes]:
        """Flight termination now, ahead of everything (motors off, latched); queued commands
        are dropped (their waiters get None)."""
        self._end_stream()
        self.counters["emergency_stops"] += 1
        dropped, self._queue = self._queue, deque()
        for e in dropped:
            self.counters["commands_cancelled"] += 1
            if isinstance(e.key, _Command) and self.on_command_result is not None:
                self.on_command_result(e.key.command, None)
        return self._command(now, M.MAV_CMD_DO_FLIGHTTERMINATION, 1.0, urgent=True)

    @classmethod
    def from_settings(cls, settings: RadioSettings, **kw: Any) -> MavlinkProtocol:
        """The protocol as `settings` configure it; `kw`: signing key, callbacks, stream."""
        return cls(
            pose_rate_hz=settings.mavlink_pose_rate_hz,
            pose_message=settings.mavlink_pose_message,
            link_timeout_s=settings.link_timeout_s,
            ack_timeout_s=settings.ack_timeout_s,
            pos_std_m=settings.crazyflie.ext_pos_std_dev,
            att_std_rad=settings.crazyflie.ext_quat_std_dev,
            position_gain_per_s=MPC_XY_P,
            **kw,
        )

    def telemetry(self) -> Telemetry:
        return self.tel

    def busy(self) -> bool:
        """True while a command or parameter write waits for its acknowledgement."""
        return bool(self._pending or self._queue)

    def start_telemetry(self, log_toc: Mapping[str, int], now: float) -> list[bytes]:
        """Nothing to ask: a MAVLink vehicle streams its telemetry by itself."""
        return []

    def waiting_for_param(self, name: str) -> bool:
        """True while a PARAM_SET of `name` waits for the vehicle's PARAM_VALUE."""
        return self._waiting_for(_ParamSet(name))

    def configure(self, params: Mapping[str, float], now: float) -> list[bytes]:
        """PARAM_SETs, each tracked until echoed."""
        out: list[bytes] = []
        for name, value in params.items():
            out += self._param_set(now, name, value)
        return out

    # ------------------------------------------------------------------ incoming

    def receive(self, datagram: bytes, now: float) -> int:
        """Take one datagram from the vehicle; telemetry and pending commands update.

        Returns how many of its messages came from the target system (and, on a
        signed link, carried a valid signature): what may bind a listening link.
        """
        accepted = 0
        for msg in self.codec.parse(datagram):
            if msg.get_srcSystem() != self.target_system:
                self.counters["rx_other_system"] += 1
                continue
            if not self.codec.signed or msg.get_signed():
                accepted += 1
            self._count_seq(msg)
            self.tel.last_rx_s = now
            t = msg.get_type()
            self.counters[f"rx_{t.lower()}"] += 1
            if t == "HEARTBEAT":
                if msg.autopilot == M.MAV_AUTOPILOT_INVALID:
                    continue
                self.armed = bool(msg.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)
                self.mode = mc.px4_mode_name(msg.custom_mode)
                self.terminated = msg.system_status == M.MAV_STATE_FLIGHT_TERMINATION
                self.counters["heartbeats_rx"] += 1
                self._confirmed_by_heartbeat(now)
            elif t == "TIMESYNC":
                sent = self._probes.pop(int(msg.ts1), None) if msg.tc1 != 0 else None
                if sent is not None:
                    self._rtt.add(now - sent, now)
                    self._acked(now)
            elif t == "COMMAND_ACK":
                self._acked(now)
                self._on_ack(int(msg.command), int(msg.result), now)
            elif t == "PARAM_VALUE":
                self._acked(now)
                name = str(msg.param_id)
                self.params[name] = float(msg.param_value)
                self._pending.pop(_ParamSet(name), None)
            elif t == "LOCAL_POSITION_NED":
                self.tel.position = ned_to_enu(np.array([msg.x, msg.y, msg.z], dtype=float))
            elif t == "ATTITUDE":
                self.vehicle_attitude = (float(msg.roll), float(msg.pitch), float(msg.yaw))
            elif t == "SYS_STATUS":
                if msg.voltage_battery not in (0, 0xFFFF):
                    self.tel.battery_v = msg.voltage_battery / 1000.0
            elif t == "EXTENDED_SYS_STATE":
                self.landed_state = int(msg.landed_state)
        if self.codec.errors:
            self.counters["rx_errors"] = sum(self.codec.errors.values())
        self.update_state(now)
        return accepted

    def _count_seq(self, msg: MavMessage) -> None:
        seq = msg.get_seq()
        step = 1 if self._last_seq is None else (seq - self._last_seq) % 256
        if step == 0:  # a duplicate
            lost = 0
        elif step > 128:  # a late packet, overtaken by a newer one: it was counted lost
            lost = 0
            if self.counters["rx_lost_packets"] > 0:
                self.counters["rx_lost_packets"] -= 1
                self._rx_lost = max(0.0, self._rx_lost - 1.0)
        else:
            lost = step - 1
            self._last_seq = seq
        decay = 0.98
        self._rx_ok = self._rx_ok * decay + 1.0
        self._rx_lost = self._rx_lost * decay + lost
        self.tel.link_quality = self._rx_ok / (self._rx_ok + self._rx_lost)
        if lost:
            self.counters["rx_lost_packets"] += lost

    def _on_ack(self, command: int, result: int, now: float) -> None:
        if result == M.MAV_RESULT_IN_PROGRESS:
            p = self._pending.get(_Command(command))
            if p is not None:
                p.attempts = 0  # the vehicle is on it: keep waiting, do not resend soon
            return
        sent = self._pending.pop(_Command(command), None)
        if sent is None:
            self.counters["acks_unexpected"] += 1
            return
        self.results[command] = result
        if result != M.MAV_RESULT_ACCEPTED:
            self._refused(sent, mc.result_name(result), now)
        # Until the next HEARTBEAT says so itself, an accepted command's effect is known.
        if result == M.MAV_RESULT_ACCEPTED:
            if command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = sent.params[0] >= 0.5
            elif command == M.MAV_CMD_DO_FLIGHTTERMINATION:
                self.armed = False
            elif command == M.MAV_CMD_DO_SET_MODE and self._want_offboard:
                self.mode = "OFFBOARD"
            elif command in _MODE_AFTER:
                self.mode = _MODE_AFTER[command]
        else:
            self.tel.last_error = f"{mc.command_name(command)}: {mc.result_name(result)}"
            if command == M.MAV_CMD_DO_SET_MODE:
                self.counters["offboard_refused"] += 1
        if self.on_command_result is not None:
            self.on_command_result(command, result)
        if result != M.MAV_RESULT_ACCEPTED:
            self._drop_dependents(sent)

    def _refused(self, p: _Pending, result: str | None, now: float) -> VehicleRefused:
        """Record a refusal (`result`: the vehicle's answer) or the silence (None) of `p`."""
        kind: ActionKind | None = None
        if isinstance(p.key, _Command):
            kind = _ACTION_OF.get(p.key.command)
            if p.key.command == M.MAV_CMD_COMPONENT_ARM_DISARM:
                kind = ActionKind.ARM if p.params and p.params[0] >= 0.5 else ActionKind.DISARM
        why = (
            result
            if result is not None
            else f"no acknowledgement after {p.attempts} tries in {now - p.first_s:.1f} s"
        )
        reason = f"{p.key.wire_name}: {why}"
        refusal = VehicleRefused(now, p.key.wire_name, kind, result, reason)
        self._refusals.append(refusal)
        return refusal

    def take_refusals(self) -> list[VehicleRefused]:
        """What the vehicle refused or never acknowledged since the last call: commands (those
        carrying a flight action name it) and parameter writes."""
        out = list(self._refusals)
        self._refusals.clear()
        return out

    def _acked(self, now: float) -> None:
        self.tel.last_ack_s = now
        self.counters["probes_acked"] += 1
        self._ack_ratio = min(1.0, self._ack_ratio + 0.05)
        self.tel.ack_quality = round(self._ack_ratio, 3)

    def _confirmed_by_heartbeat(self, now: float) -> None:
        """A command whose ACKs were all lost, while the vehicle's HEARTBEAT shows it took
        (armed, disarmed, in AUTO.TAKEOFF or AUTO.LAND): accepted, as its ACK would have said
        — the vehicle's word, on another packet (at 30 % loss each way five ARMs can reach
        PX4 and every ACK be lost)."""
        for key, p in list(self._pending.items()):
            if not isinstance(key, _Command):
                continue
            c = key.command
            if c == M.MAV_CMD_COMPONENT_ARM_DISARM:
                took = self.armed == (bool(p.params) and p.params[0] >= 0.5)
            else:
                took = _MODE_AFTER.get(c) == self.mode
            if took:  # already so before it was sent: PX4 accepts it too, changing nothing
                self.counters["acks_from_heartbeat"] += 1
                self._on_ack(c, M.MAV_RESULT_ACCEPTED, now)

    def _drop_dependents(self, failed: _Pending) -> None:
        """A failed ARM takes the take-off queued behind it along: it must never go out (a
        vehicle that did arm, its ACK lost, would climb while the daemon lands the flight)."""
        arm = isinstance(failed.key, _Command) and failed.key.command == (
            M.MAV_CMD_COMPONENT_ARM_DISARM
        )
        if not arm or not failed.params or failed.params[0] < 0.5:
            return
        takeoff = (_Command(M.MAV_CMD_NAV_TAKEOFF), _ParamSet("MPC_TKO_SPEED"))
        kept: deque[_Pending] = deque()
        for e in self._queue:
            if e.key not in takeoff:
                kept.append(e)
                continue
            self.counters["commands_cancelled"] += 1
            if isinstance(e.key, _Command) and self.on_command_result is not None:
                self.on_command_result(e.key.command, None)
        self._queue = kept

    def lossy(self, now: float) -> bool:
        """The vehicle is heard, but the link loses packets: fewer of our probes answered than
        LOSSY_ANSWER_SHARE, or its own packets missing (their sequence numbers)."""
        tel = self.tel
        if tel.age(now) >= self.link_timeout_s:
            return False  # silent: not a lossy link but none
        return any(q is not None and q < LOSSY_ANSWER_SHARE
                   for q in (tel.ack_quality, tel.link_quality))  # fmt: skip

    def _keep_trying(self, p: _Pending, now: float) -> bool:
        """A flight action's command goes on being resent on a lossy link, within the budget."""
        return (
            isinstance(p.key, _Command)
            and p.key.command in _PERSISTENT
            and now - p.first_s + p.timeout_s <= COMMAND_BUDGET_S + 1e-9
            and self.lossy(now)
        )

    def _uplink_ok(self, now: float) -> bool:
        """The vehicle answers what we send. One that never answered a probe (no TIMESYNC
        support) cannot be judged so: then only what arrives counts."""
        last = self.tel.last_ack_s
        return last is None or now - last <= self.ack_timeout_s

    def _probe(self, now: float) -> list[bytes]:
        """A TIMESYNC request when one is due (10 Hz, on a grid)."""
        if now < self._next_probe:
            return []
        nxt = self._next_probe + PROBE_PERIOD_S
        self._next_probe = nxt if nxt > now else now + PROBE_PERIOD_S
        ts1 = int(now * 1e9) or 1
        self._probes[ts1] = now
        if len(self._probes) > 64:  # answers older than that are no news
            for k in sorted(self._probes)[:-64]:
                del self._probes[k]
        self._ack_ratio *= 0.95
        self.tel.ack_quality = round(self._ack_ratio, 3)
        self.counters["probes_sent"] += 1
        return [self._pack(M.MAVLink_timesync_message(0, ts1), now)]

    def update_state(self, now: float) -> None:
        """Link health and the `telemetry.state` word, as of `now`."""
        tel = self.tel
        tel.rtt_s = self._rtt.value(now)
        tel.land_unconfirmed = self._waiting_for(_Command(M.MAV_CMD_NAV_LAND))
        heard = tel.age(now) < self.link_timeout_s
        connected = heard and self._uplink_ok(now)
        if self._was_connected and not connected:
            self.counters["link_losses"] += 1
            if heard:
                tel.last_error = (
                    f"link lost: the vehicle answered none of our requests for "
                    f"{tel.ack_age(now):.2f} s"
                )
            else:
                tel.last_error = f"link lost: nothing from the vehicle for {tel.age(now):.2f} s"
        self._was_connected = connected
        tel.connected = connected
        if not connected:
            tel.state = "lost" if tel.last_rx_s is not None else "disconnected"
        elif self.terminated:
            tel.state = "terminated"
        elif not self.armed:
            tel.state = "disarmed"
        elif self.landed_state in (None, M.MAV_LANDED_STATE_ON_GROUND):
            tel.state = "armed"
        else:
            tel.state = "flying"

    # ------------------------------------------------------------------ periodic

    def next_deadline(self) -> float:
        """When `poll` must next run: heartbeat, a retry, a queued command, link loss.

        OFFBOARD requests ride on the setpoint stream (`setpoint` asks when due)."""
        t = self._next_heartbeat
        for p in self._pending.values():
            t = min(t, p.sent_s + p.timeout_s)
        if self._queue and not any(not p.urgent for p in self._pending.values()):
            return -math.inf  # a queued command may go out now
        if self.tel.last_rx_s is not None and self._was_connected:
            # just past it: heard means strictly younger than link_timeout_s
            t = min(t, self.tel.last_rx_s + self.link_timeout_s + 1e-6)
        t = min(t, self._next_probe)  # the uplink probe (TIMESYNC)
        if self.tel.last_ack_s is not None and self._was_connected:
            # just past it: the uplink counts as lost strictly after ack_timeout_s
            t = min(t, self.tel.last_ack_s + self.ack_timeout_s + 1e-6)
        return t

    def poll(self, now: float) -> list[bytes]:
        """Heartbeat, command retries and timeouts, OFFBOARD requests and link health due by now."""
        out: list[bytes] = []
        if now >= self._next_heartbeat:
            self._next_heartbeat = (
                now + HEARTBEAT_PERIOD_S
                if now - self._next_heartbeat > HEARTBEAT_PERIOD_S
                else self._next_heartbeat + HEARTBEAT_PERIOD_S
            )
            hb = M.MAVLink_heartbeat_message(
                M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 0, M.MAV_STATE_ACTIVE, 3
            )
            out.append(self._pack(hb, now))
        out += self._probe(now)
        for key, p in list(self._pending.items()):
            if now < p.sent_s + p.timeout_s:  # the same sum as next_deadline's: at that
                continue  # instant it is due (now − sent < timeout can round the other way)
            if p.attempts >= COMMAND_RETRIES and not self._keep_trying(p, now):
                del self._pending[key]
                self.tel.last_error = self._refused(p, None, now).reason
                self.counters["commands_timed_out"] += 1
                if isinstance(key, _Command):
                    self.results[key.command] = None
                    if self.on_command_result is not None:
                        self.on_command_result(key.command, None)
                self._drop_dependents(p)
                continue
            p.attempts += 1
            p.sent_s = now
            self.counters["retries"] += 1
            out.append(self._pack(p.build(p.attempts - 1), now))
        out += self._start_queued(now)
        out += self._maybe_offboard(now)
        self.update_state(now)
        return out
