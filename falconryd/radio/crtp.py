"""Sans-IO CRTP: setpoints, poses and actions to Crazyflie packets, and packets to telemetry.

One datagram is one CRTP packet: header byte `(port << 4) | 0x0C | channel`
then up to 30 payload bytes, little-endian (cflib's `udp://` wire format).
The encoders produce exactly the bytes cflib 0.1.34's `Commander`,
`Localization`, `HighLevelCommander` and `Supervisor` send for protocol
version 12 (checked against cflib itself in tests/test_crtp_golden.py), so the
lockstep simulation and the real backend put the same bytes on the wire.

Nothing here touches a socket or a clock: every call takes `now` (s).
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from falconryd.errors import BackendError
from falconryd.events import VehicleRefused
from falconryd.geometry import Quat, Vec, is_finite, quat_yaw, wrap_angle
from falconryd.radio.round_trip import RoundTrips
from falconryd.radio.streamed_takeoff import StreamedTakeoff
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, SetpointKind, Telemetry
from falconryd.ticker import Decimator

if TYPE_CHECKING:
    from falconryd.config import CrazyflieParams, RadioSettings

# Ports (crtp.h / cflib CRTPPort)
PORT_CONSOLE = 0x0
PORT_PARAM = 0x2
PORT_COMMANDER = 0x3
PORT_MEM = 0x4
PORT_LOG = 0x5
PORT_LOCALIZATION = 0x6
PORT_COMMANDER_GENERIC = 0x7
PORT_SETPOINT_HL = 0x8
PORT_SUPERVISOR = 0x9
PORT_PLATFORM = 0xD
PORT_LINKCTRL = 0xF
LINKCTRL_CH_ECHO = 0

MAX_PAYLOAD = 30

# Generic commander (port 7) setpoint types, channel 0
TYPE_STOP = 0
TYPE_POSITION = 7
TYPE_VELOCITY_WORLD = 8
TYPE_HOVER = 10
# channel 1 meta command
META_NOTIFY_SETPOINT_STOP = 0
# Localization generic channel (port 6/1)
LOC_EXT_POSE = 8
# High-level commander (port 8/0)
HL_STOP = 3
HL_GO_TO = 4
HL_TAKEOFF_2 = 7
HL_LAND_2 = 8
HL_GO_TO_2 = 12
HL_ALL_GROUPS = 0
# Supervisor (port 9): channel 0 info, channel 1 command; replies set bit 7
SUP_ARM = 0x01
SUP_RECOVER = 0x02
SUP_EMERGENCY_STOP = 0x03
SUP_EMERGENCY_STOP_WATCHDOG = 0x04
SUP_GET_STATE_BITFIELD = 0x0C
SUP_BIT_ARMED = 1 << 1
SUP_BIT_CAN_FLY = 1 << 3
SUP_BIT_FLYING = 1 << 4
SUP_BIT_LOCKED = 1 << 6
SUP_BIT_CRASHED = 1 << 7
# Log (port 5): channel 1 settings, channel 2 data
LOG_CH_SETTINGS = 1
LOG_CH_DATA = 2
LOG_CMD_DELETE_BLOCK = 2
LOG_CMD_START = 3
LOG_CMD_CREATE_BLOCK_V2 = 6
LOG_TYPE_FLOAT = 0x07
# Param (port 2): channel 3 misc
PARAM_CH_MISC = 3
PARAM_MISC_SETBYNAME = 0

# The block id this protocol uses for its telemetry log block (cflib numbers its own from 1).
TELEMETRY_BLOCK_ID = 0x7A
TELEMETRY_VARS = ("stateEstimate.x", "stateEstimate.y", "stateEstimate.z", "pm.vbat")

# No emergency-stop watchdog keep-alive is ever sent (`supervisor_watchdog` exists for the
# simulated firmware and its tests): once armed, that 1 s compile-time watchdog stays armed for
# the session, and a host frozen for 1 s would cut the motors in the air. The take-off is
# streamed instead (`radio.streamed_takeoff`), so the commander's own watchdog (level out at
# 0.5 s, motors off at 2 s) is the dead-man in every airborne phase.
# The supervisor state request doubles as the uplink probe: its reply is the vehicle's
# acknowledgement of what we send (udp:// has no link-layer acks). 20 Hz: with 30 % loss each
# way a request is answered half the time, so `ack_timeout_s` (1 s) sees ~16 tries.
BITFIELD_PERIOD_S = 0.05
# The round-trip probe (`radio.round_trip`): an echo on the link-control port (the firmware
# echoes channel 0 as it is) carrying our send time, with every RTT_PROBE_EVERY-th state
# request (10 Hz, no poll of its own). cflib's own latency ping uses the same channel with
# header 0 and a wall-clock time; ours has its own header, and the same 9-byte shape, so
# each side ignores the other's answers.
RTT_PROBE_EVERY = 2
RTT_PROBE_HEADER = 0xFA
# ARM on a lossy link: the supervisor's state (20 Hz) says whether it took; until it does, the
# arm request goes again every ARM_RESEND_PERIOD_S, for ARM_RESEND_S in all (the supervisor
# answers a repeated arm request again, arming once). Unconfirmed by then: a refusal.
ARM_RESEND_PERIOD_S = 0.2
ARM_RESEND_S = 2.0
# STOP_MOTORS on a lossy link (a touchdown on the palm): until the supervisor's state says it
# no longer flies, the stop setpoint goes again every STOP_RESEND_PERIOD_S, for STOP_RESEND_S at
# most. One lost stop let the drone fly on over a palm that moved away: an 8 cm drop when the
# Pilot's own resend came (lockstep, 30 % loss, seed 13).
STOP_RESEND_PERIOD_S = 0.05
STOP_RESEND_S = 1.0
# LAND on a lossy link: the hand-over (notify-setpoint-stop, then the on-board land) goes
# again every LAND_RESEND_PERIOD_S for LAND_RESEND_S. The stream stops at the LAND, so a lost
# hand-over left the drone to its 2 s setpoint watchdog: motors off at 1.29 m (lockstep, 30 %
# loss + 100 ms, seed 1). Nothing on board says the land took before it visibly descends; a
# repeat is harmless (planner.c: plan_land is ignored while landing; a repeated notify only
# relaxes a priority the planner takes again).
LAND_RESEND_PERIOD_S = 0.1
LAND_RESEND_S = 0.5
# Vehicle lock bits (supervisor.h): locked or crashed stay so until a reboot.
SUP_LOCK_BITS = SUP_BIT_LOCKED | SUP_BIT_CRASHED
# Yaw hold for velocity setpoints: the firmware's velocity mode takes a yaw *rate*.
YAW_HOLD_GAIN = 2.0  # (rad/s)/rad
YAW_RATE_MAX_RPS = math.radians(90.0)

_PARAM_TYPES: dict[str, tuple[int, str]] = {
    "uint8_t": (0x08, "B"),
    "uint16_t": (0x09, "H"),
    "uint32_t": (0x0A, "L"),
    "int8_t": (0x00, "b"),
    "int16_t": (0x01, "h"),
    "int32_t": (0x02, "i"),
    "float": (0x06, "f"),
}


class CrtpError(BackendError):
    """A CRTP packet cannot be built or parsed (a BackendError, like every protocol's)."""


def _next_on_grid(due: float, period: float, now: float) -> float:
    """The next due time on the grid `due + k·period` (after a late poll: `now + period`)."""
    nxt = due + period
    return nxt if nxt > now else now + period


def header(port: int, channel: int) -> int:
    """The CRTP header byte (bits 2–3 set, as cflib and the firmware do)."""
    return ((port & 0x0F) << 4) | 0x0C | (channel & 0x03)


def packet(port: int, channel: int, payload: bytes = b"") -> bytes:
    """One CRTP packet as a datagram; CrtpError if the payload is too long."""
    if len(payload) > MAX_PAYLOAD:
        raise CrtpError(f"CRTP port {port} channel {channel}: payload {len(payload)} B > 30 B")
    return bytes((header(port, channel),)) + payload


def split(datagram: bytes) -> tuple[int, int, bytes]:
    """(port, channel, payload) of a datagram; CrtpError if it is empty or too long."""
    if not datagram:
        raise CrtpError("empty CRTP datagram")
    if len(datagram) > MAX_PAYLOAD + 1:
        raise CrtpError(f"CRTP datagram of {len(datagram)} B (at most 31)")
    h = datagram[0]
    return (h >> 4) & 0x0F, h & 0x03, bytes(datagram[1:])


# --- encoders (byte-identical to cflib 0.1.34, protocol version ≥ 12) -------------------------


def position_setpoint(x: float, y: float, z: float, yaw_deg: float) -> bytes:
    return packet(PORT_COMMANDER_GENERIC, 0, struct.pack("<Bffff", TYPE_POSITION, x, y, z, yaw_deg))


def velocity_world_setpoint(vx: float, vy: float, vz: float, yawrate_deg: float) -> bytes:
    payload = struct.pack("<Bffff", TYPE_VELOCITY_WORLD, vx, vy, vz, yawrate_deg)
    return packet(PORT_COMMANDER_GENERIC, 0, payload)


def hover_setpoint(vx: float, vy: float, yawrate_deg: float, z: float) -> bytes:
    return packet(
        PORT_COMMANDER_GENERIC, 0, struct.pack("<Bffff", TYPE_HOVER, vx, vy, yawrate_deg, z)
    )


def stop_setpoint() -> bytes:
    return packet(PORT_COMMANDER_GENERIC, 0, struct.pack("<B", TYPE_STOP))


def notify_setpoint_stop(remain_valid_ms: int = 0) -> bytes:
    payload = struct.pack("<BI", META_NOTIFY_SETPOINT_STOP, remain_valid_ms)
    return packet(PORT_COMMANDER_GENERIC, 1, payload)


def extpose(position: Sequence[float] | Vec, quaternion: Sequence[float] | Quat) -> bytes:
    x, y, z = position
    qx, qy, qz, qw = quaternion
    payload = struct.pack("<Bfffffff", LOC_EXT_POSE, x, y, z, qx, qy, qz, qw)
    return packet(PORT_LOCALIZATION, 1, payload)


def _hl_vertical(command: int, height_m: float, duration_s: float, yaw_rad: float | None) -> bytes:
    """TAKEOFF_2 / LAND_2 share one layout; yaw None keeps the current yaw."""
    use_current = yaw_rad is None
    yaw = 0.0 if yaw_rad is None else yaw_rad
    payload = struct.pack("<BBff?f", command, HL_ALL_GROUPS, height_m, yaw, use_current, duration_s)
    return packet(PORT_SETPOINT_HL, 0, payload)


def hl_takeoff(height_m: float, duration_s: float, yaw_rad: float | None = 0.0) -> bytes:
    return _hl_vertical(HL_TAKEOFF_2, height_m, duration_s, yaw_rad)


def hl_land(height_m: float, duration_s: float, yaw_rad: float | None = 0.0) -> bytes:
    return _hl_vertical(HL_LAND_2, height_m, duration_s, yaw_rad)


def hl_go_to(
    x: float,
    y: float,
    z: float,
    yaw_rad: float,
    duration_s: float,
    relative: bool = False,
    linear: bool = False,
) -> bytes:
    payload = struct.pack(
        "<BBBBfffff", HL_GO_TO_2, HL_ALL_GROUPS, relative, linear, x, y, z, yaw_rad, duration_s
    )
    return packet(PORT_SETPOINT_HL, 0, payload)


def hl_stop() -> bytes:
    return packet(PORT_SETPOINT_HL, 0, struct.pack("<BB", HL_STOP, HL_ALL_GROUPS))


def supervisor_arm(on: bool) -> bytes:
    return packet(PORT_SUPERVISOR, 1, bytes((SUP_ARM, int(bool(on)))))


def supervisor_emergency_stop() -> bytes:
    return packet(PORT_SUPERVISOR, 1, bytes((SUP_EMERGENCY_STOP,)))


def supervisor_watchdog() -> bytes:
    return packet(PORT_SUPERVISOR, 1, bytes((SUP_EMERGENCY_STOP_WATCHDOG,)))


def supervisor_bitfield_request() -> bytes:
    return packet(PORT_SUPERVISOR, 0, bytes((SUP_GET_STATE_BITFIELD,)))


def param_set_by_name(name: str, ctype: str, value: float) -> bytes:
    """Set a parameter without its TOC id (cflib's `set_value_raw` format, param misc channel)."""
    if ctype not in _PARAM_TYPES:
        raise CrtpError(f"parameter {name}: unknown type {ctype!r}; known: {sorted(_PARAM_TYPES)}")
    type_id, fmt = _PARAM_TYPES[ctype]
    chars = name.replace(".", "\0").encode() + b"\0"
    v = float(value) if fmt == "f" else int(value)
    payload = struct.pack(f"<B{len(chars)}sB{fmt}", PARAM_MISC_SETBYNAME, chars, type_id, v)
    return packet(PORT_PARAM, PARAM_CH_MISC, payload)


def log_create_block(
    block_id: int, var_ids: Sequence[int], fetch_type: int = LOG_TYPE_FLOAT
) -> bytes:
    """Create a log block of TOC variables (V2 ids), stored and fetched as `fetch_type`."""
    payload = bytearray((LOG_CMD_CREATE_BLOCK_V2, block_id))
    for ident in var_ids:
        payload += bytes(((fetch_type << 4) | fetch_type, ident & 0xFF, (ident >> 8) & 0xFF))
    return packet(PORT_LOG, LOG_CH_SETTINGS, bytes(payload))


def log_start_block(block_id: int, period_ms: int) -> bytes:
    period = max(1, min(255, round(period_ms / 10)))
    return packet(PORT_LOG, LOG_CH_SETTINGS, bytes((LOG_CMD_START, block_id, period)))


# --- the protocol object ------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class CrtpParam:
    """A firmware parameter the backend sets: full name, C type, value."""

    name: str
    ctype: str
    value: float


# The firmware parameters this backend writes, with their C types (set-by-name needs them).
PARAM_CTYPES: dict[str, str] = {
    "stabilizer.estimator": "uint8_t",
    "stabilizer.controller": "uint8_t",
    "locSrv.extQuatStdDev": "float",
    "locSrv.extPosStdDev": "float",
    "posCtlPid.xKp": "float",
    "posCtlPid.yKp": "float",
    "posCtlPid.xKd": "float",
    "posCtlPid.yKd": "float",
    "pid_attitude.pitch_kp": "float",
}


def crazyflie_params(s: CrazyflieParams) -> list[CrtpParam]:
    """The parameters to set from `cfg.radio.crazyflie` (the authors' Flapper settings)."""
    values: dict[str, float] = {
        "stabilizer.estimator": s.estimator,
        "stabilizer.controller": s.controller,
        "locSrv.extQuatStdDev": s.ext_quat_std_dev,
        "locSrv.extPosStdDev": s.ext_pos_std_dev,
        "posCtlPid.xKp": s.pos_kp_xy,
        "posCtlPid.yKp": s.pos_kp_xy,
        "posCtlPid.xKd": s.pos_kd_xy,
        "posCtlPid.yKd": s.pos_kd_xy,
        "pid_attitude.pitch_kp": s.pitch_kp,
    }
    return [CrtpParam(name, PARAM_CTYPES[name], v) for name, v in values.items()]


@dataclass
class _Resend:
    """A request sent again every `period_s` until the vehicle's state confirms it, for
    `budget_s` at most (an ARM, a motor stop on a lossy link)."""

    period_s: float
    budget_s: float
    until: float | None = None  # None: nothing pending
    next_s: float = math.inf

    def start(self, now: float) -> None:
        self.until, self.next_s = now + self.budget_s, now + self.period_s

    def cancel(self) -> None:
        self.until = None

    def poll(self, now: float, confirmed: bool) -> str | None:
        """ "send" when due again, "expired" once when the budget is spent, else None."""
        if self.until is None:
            return None
        if confirmed or now >= self.until:
            expired = not confirmed
            self.until = None
            return "expired" if expired else None
        if now < self.next_s - 1e-6:
            return None
        self.next_s = _next_on_grid(self.next_s, self.period_s, now)
        return "send"

    def deadline(self) -> float:
        return math.inf if self.until is None else min(self.next_s, self.until)


class CrtpProtocol:
    """Sans-IO Crazyflie link: what to send for each request, and telemetry from what comes back.

    * `setpoint(sp, now)`: one generic-commander packet (VELOCITY gets a yaw
      rate from a yaw hold on `sp.yaw_rad` against the last forwarded pose;
      HOVER is a position setpoint at the point latched when the hover began).
    * `pose(p, q, t, now)`: one extpose packet, decimated to `pose_rate_hz`
      (the only pose decimator on the way to the drone).
    * `action(a, now)`: supervisor / high-level packets. TAKEOFF is streamed
      (`radio.streamed_takeoff`: position setpoints from `poll`, until the
      flight's own setpoints or another action take over); LAND is the
      on-board land, preceded by notify-setpoint-stop.
    * `poll(now)`: the streamed take-off's setpoints, supervisor state requests
      and link health, due by `now`; `next_deadline()` says when that is.
    * `receive(datagram, now)`: supervisor replies, the telemetry log block,
      anything heard at all (link health).
    """

    def __init__(
        self,
        pose_rate_hz: float = 100.0,
        link_timeout_s: float = 0.5,
        position_gain_per_s: float = 1.0,
        ack_timeout_s: float = 1.0,
    ) -> None:
        self._pose_gate = Decimator(pose_rate_hz)
        self.link_timeout_s = link_timeout_s
        self.position_gain_per_s = position_gain_per_s
        self.ack_timeout_s = ack_timeout_s
        self.tel = Telemetry()
        self.tel.counters.update(
            setpoints_sent=0,
            poses_sent=0,
            poses_skipped=0,
            actions_sent=0,
            rx=0,
            rx_bad=0,
            link_losses=0,
            probes_sent=0,
            probes_acked=0,
            arm_replies=0,
            rtt_probes_sent=0,
            arm_resent=0,
            stop_resent=0,
            land_resent=0,
        )
        self._yaw_est: float | None = None
        self._pose_p: Vec | None = None
        self._hover: tuple[Vec, float] | None = None  # latched hold point and yaw
        self._climb: StreamedTakeoff | None = None  # the streamed take-off under way
        self._arm = _Resend(ARM_RESEND_PERIOD_S, ARM_RESEND_S)  # until the state says armed
        self._stop = _Resend(STOP_RESEND_PERIOD_S, STOP_RESEND_S)  # ... no longer flying
        self._land = _Resend(LAND_RESEND_PERIOD_S, LAND_RESEND_S)  # a burst, not confirmed
        self._handover: list[bytes] = []  # the LAND's packets, for its repeats
        self._bitfield_next_s = -math.inf
        self._bitfield: int | None = None
        self._link_lost = False
        self._ack_ratio: float | None = None  # EWMA of answered probes, for link quality
        self._rtt = RoundTrips()
        self.arm_reply: tuple[float, bool, bool] | None = None  # (when, success, armed)
        self._refusals: list[VehicleRefused] = []

    # outgoing ----------------------------------------------------------------------------------

    def setpoint(self, sp: Setpoint, now: float) -> list[bytes]:
        """The packet for one streamed setpoint; CrtpError on a non-finite value."""
        if not is_finite(sp.position, sp.velocity, sp.yaw_rad, sp.yaw_rate_rps):
            raise CrtpError(f"setpoint {sp.kind.value}: non-finite value")
        p, v = sp.position, sp.velocity
        self._climb = None  # the flight's own setpoints take over from the streamed take-off
        self._land.cancel()  # ... and from a land's repeats (they would hand over again)
        if sp.kind is SetpointKind.POSITION:
            out = position_setpoint(p[0], p[1], p[2], math.degrees(sp.yaw_rad))
        elif sp.kind is SetpointKind.VELOCITY:
            rate = sp.yaw_rate_rps
            if self._yaw_est is not None:
                rate += YAW_HOLD_GAIN * wrap_angle(sp.yaw_rad - self._yaw_est)
            rate = max(-YAW_RATE_MAX_RPS, min(YAW_RATE_MAX_RPS, rate))
            out = velocity_world_setpoint(v[0], v[1], v[2], math.degrees(rate))
        elif sp.kind is SetpointKind.HOVER:
            # Hold where the vehicle is when the hover begins (the core sends a bare HOVER):
            # a position setpoint at the latched on-board estimate, else the last mocap pose.
            if self._hover is None:
                est = self.tel.position if self.tel.position is not None else self._pose_p
                point = np.array(est if est is not None else p, dtype=float)
                yaw = self._yaw_est if self._yaw_est is not None else sp.yaw_rad
                self._hover = (point, yaw)
            point, yaw = self._hover
            out = position_setpoint(point[0], point[1], point[2], math.degrees(yaw))
        else:
            out = stop_setpoint()
        if sp.kind is not SetpointKind.HOVER:
            self._hover = None
        self.tel.counters["setpoints_sent"] += 1
        return [out]

    def pose(self, position: Vec, quaternion: Quat, timestamp_s: float, now: float) -> list[bytes]:
        """An extpose packet if one is due at `now` (≤ pose_rate_hz), else nothing."""
        if not is_finite(position, quaternion):
            raise CrtpError("pose: non-finite position or quaternion")
        self._yaw_est = quat_yaw(np.asarray(quaternion, dtype=float))
        self._pose_p = np.array(position, dtype=float)
        if not self._pose_gate.due(now):
            self.tel.counters["poses_skipped"] += 1
            return []
        self.tel.counters["poses_sent"] += 1
        return [extpose(position, quaternion)]

    def action(self, a: RadioAction, now: float) -> list[bytes]:
        """The packets for one discrete action."""
        k = a.kind
        out: list[bytes]
        if k is not ActionKind.ARM:
            self._climb = None  # any other command ends a streamed take-off
            if k is not ActionKind.TAKEOFF:
                self._arm.cancel()  # ... and a pending ARM
        if k not in (ActionKind.STOP_MOTORS, ActionKind.DISARM, ActionKind.EMERGENCY_STOP):
            self._stop.cancel()  # flying again (a relaunch, a land): no more stops
        self._land.cancel()  # any command ends a land's repeats (a LAND starts its own)
        if k is ActionKind.ARM:
            out = [supervisor_arm(True)]
            self._arm.start(now)
        elif k is ActionKind.DISARM:
            out = [supervisor_arm(False)]
        elif k is ActionKind.EMERGENCY_STOP:
            out = [supervisor_emergency_stop()]
        elif k is ActionKind.STOP_MOTORS:
            out = [hl_stop(), stop_setpoint()]
            self._stop.start(now)
        elif k is ActionKind.TAKEOFF:
            out = self._start_climb(a, now)
        else:
            # Hand over to the on-board high-level commander: the streamed setpoints must
            # yield priority first.
            out = [notify_setpoint_stop(0)]
            if k is ActionKind.LAND:
                out.append(hl_land(a.height_m, a.duration_s, a.yaw_rad))
                self._handover = list(out)
                self._land.start(now)
            elif k is ActionKind.GOTO:
                if a.position is None:
                    raise CrtpError("GOTO action without a position")
                x, y, z = (float(c) for c in a.position)
                out.append(hl_go_to(x, y, z, a.yaw_rad, a.duration_s))
            else:  # pragma: no cover - enum exhausted
                raise CrtpError(f"unknown action {k}")
        self.tel.counters["actions_sent"] += 1
        return out

    def _start_climb(self, a: RadioAction, now: float) -> list[bytes]:
        """TAKEOFF: a streamed climb from where the drone stands (its estimate, else the pose
        last forwarded), heading held; the first setpoint goes out now."""
        start = self.tel.position if self.tel.position is not None else self._pose_p
        if start is None or not is_finite(start, a.height_m, a.duration_s):
            raise CrtpError("takeoff: the drone's position is unknown (no estimate, no pose)")
        yaw = self._yaw_est if self._yaw_est is not None else a.yaw_rad
        self._climb = StreamedTakeoff(start, a.height_m, a.duration_s, yaw, now)
        return self._climb_setpoint(now)

    def _climb_setpoint(self, now: float) -> list[bytes]:
        """The streamed take-off's setpoint if one is due at `now`. Until the drone is known
        armed the climb waits at its start (a disarmed drone ignores setpoints: a climb that
        ran on meanwhile would be a step when the arm lands)."""
        climb = self._climb
        if climb is None or not climb.is_due(now):
            return []
        if not self._armed():
            climb.restart(now)
        climb.due(now)  # the next one, on the climb's grid
        x, y, z = (float(c) for c in climb.point(now))
        self.tel.counters["setpoints_sent"] += 1
        return [position_setpoint(x, y, z, math.degrees(climb.yaw_rad))]

    def _armed(self) -> bool:
        """The supervisor's state says so."""
        b = self._bitfield
        return b is not None and bool(b & SUP_BIT_ARMED)

    def _resends(self, now: float) -> list[bytes]:
        """A pending ARM or motor stop, sent again until the supervisor's state confirms it
        (an ARM still unconfirmed after its budget is a refusal); a LAND's hand-over repeats."""
        out: list[bytes] = []
        arm = self._arm.poll(now, self._armed())
        if arm == "send":
            self.tel.counters["arm_resent"] += 1
            out.append(supervisor_arm(True))
        elif arm == "expired":
            self._refusals.append(VehicleRefused(
                now, "SUPERVISOR_ARM", ActionKind.ARM, None,
                f"the drone did not confirm arming within {ARM_RESEND_S:g} s (a lossy link?)",
            ))  # fmt: skip
        b = self._bitfield
        if self._stop.poll(now, b is not None and not b & SUP_BIT_FLYING) == "send":
            self.tel.counters["stop_resent"] += 1
            out.append(stop_setpoint())
        if self._land.poll(now, False) == "send":
            self.tel.counters["land_resent"] += 1
            out += self._handover
        return out

    @property
    def climbing(self) -> bool:
        """True while the protocol streams a take-off of its own."""
        return self._climb is not None

    @classmethod
    def from_settings(cls, settings: RadioSettings) -> CrtpProtocol:
        return cls(
            pose_rate_hz=settings.pose_rate_hz,
            link_timeout_s=settings.link_timeout_s,
            position_gain_per_s=settings.crazyflie.pos_kp_xy,
            ack_timeout_s=settings.ack_timeout_s,
        )

    def emergency_stop(self, now: float) -> list[bytes]:
        """The supervisor's emergency stop (latched on board)."""
        return self.action(RadioAction(ActionKind.EMERGENCY_STOP), now)

    def configure(self, params: Mapping[str, float], now: float) -> list[bytes]:
        """Set-by-name packets for `params` (names of PARAM_CTYPES; no TOC needed)."""
        unknown = sorted(set(params) - set(PARAM_CTYPES))
        if unknown:
            raise CrtpError(f"parameter(s) {', '.join(unknown)}: type unknown to falconryd")
        return [param_set_by_name(n, PARAM_CTYPES[n], v) for n, v in params.items()]

    def start_telemetry(
        self, log_toc: Mapping[str, int], now: float, period_ms: int = 100
    ) -> list[bytes]:
        """Create + start the telemetry log block, given the log TOC ids of TELEMETRY_VARS."""
        missing = [n for n in TELEMETRY_VARS if n not in log_toc]
        if missing:
            raise CrtpError(f"log TOC lacks {', '.join(missing)}")
        ids = [log_toc[n] for n in TELEMETRY_VARS]
        return [
            log_create_block(TELEMETRY_BLOCK_ID, ids),
            log_start_block(TELEMETRY_BLOCK_ID, period_ms),
        ]

    def poll(self, now: float) -> list[bytes]:
        """Take-off setpoints and state requests due by `now`; updates link health."""
        out = self._resends(now) + self._climb_setpoint(now)
        if now >= self._bitfield_next_s:
            out.append(supervisor_bitfield_request())
            self.tel.counters["probes_sent"] += 1
            self._ack_ratio = 0.95 * (1.0 if self._ack_ratio is None else self._ack_ratio)
            # on a grid (not "now + period"): polled at 50 Hz, that would be 16.7 Hz
            self._bitfield_next_s = _next_on_grid(self._bitfield_next_s, BITFIELD_PERIOD_S, now)
            if self.tel.counters["probes_sent"] % RTT_PROBE_EVERY == 1:
                probe = struct.pack("<Bd", RTT_PROBE_HEADER, now)
                out.append(packet(PORT_LINKCTRL, LINKCTRL_CH_ECHO, probe))
                self.tel.counters["rtt_probes_sent"] += 1
        self.tel.rtt_s = self._rtt.value(now)
        self.check_link(now)
        return out

    def next_deadline(self) -> float:
        """When `poll` must next run: a take-off setpoint, a state request or a link-loss check."""
        t = self._bitfield_next_s
        if self._climb is not None:
            t = min(t, self._climb.next_s)
        t = min(t, self._arm.deadline(), self._stop.deadline(), self._land.deadline())
        if self.tel.last_rx_s is not None and not self._link_lost:
            # Just past the timeout (check_link counts a loss strictly after it).
            t = min(t, self.tel.last_rx_s + self.link_timeout_s + 1e-6)
        if self.tel.last_ack_s is not None and not self._link_lost:
            t = min(t, self.tel.last_ack_s + self.ack_timeout_s + 1e-6)
        return t

    # incoming ----------------------------------------------------------------------------------

    def ack_age(self, now: float) -> float:
        """Seconds since the vehicle last answered a request of ours (inf if never)."""
        return self.tel.ack_age(now)

    def _uplink_ok(self, now: float) -> bool:
        """The vehicle answers what we send, within `ack_timeout_s` (before its first answer
        there is nothing to judge by: only what arrives counts)."""
        last = self.tel.last_ack_s
        return last is None or now - last <= self.ack_timeout_s

    def check_link(self, now: float) -> bool:
        """Mark the link lost after `link_timeout_s` of silence, or `ack_timeout_s` without an
        answer to our requests (the vehicle no longer hears us); True while it is up."""
        heard = self.tel.age(now) <= self.link_timeout_s
        up = heard and self._uplink_ok(now)
        if not up and self.tel.last_rx_s is not None and not self._link_lost:
            self._link_lost = True
            self.tel.counters["link_losses"] += 1
            if heard:
                self.tel.last_error = (
                    f"link lost: the drone answered none of our requests for "
                    f"{self.ack_age(now):.2f} s"
                )
            else:
                self.tel.last_error = f"link lost: nothing heard for {self.tel.age(now):.2f} s"
            self.tel.state = "link lost"
        self.tel.connected = up
        return up

    def receive(self, datagram: bytes, now: float) -> None:
        """Update telemetry from one packet; a bad packet is counted, never raised."""
        try:
            port, channel, payload = split(datagram)
        except CrtpError:
            self.tel.counters["rx_bad"] += 1
            return
        self.tel.counters["rx"] += 1
        self.tel.last_rx_s = now
        try:
            if port == PORT_SUPERVISOR and payload and payload[0] & 0x80:
                self._supervisor_reply(payload, now)
            elif (
                port == PORT_LOG
                and channel == LOG_CH_DATA
                and payload[:1] == bytes((TELEMETRY_BLOCK_ID,))
            ):
                x, y, z, vbat = struct.unpack_from("<4f", payload, 4)
                self.tel.position = np.array([x, y, z])
                self.tel.battery_v = vbat
            elif (
                port == PORT_LINKCTRL
                and channel == LINKCTRL_CH_ECHO
                and len(payload) == 9
                and payload[0] == RTT_PROBE_HEADER
            ):
                (sent,) = struct.unpack_from("<d", payload, 1)
                self._rtt.add(now - sent, now)
        except (struct.error, IndexError):
            self.tel.counters["rx_bad"] += 1
        if self._uplink_ok(now):
            self.tel.connected = True
            if self._link_lost:
                self._link_lost = False
                self.tel.last_error = None
                self.tel.state = self._state_word()

    def _supervisor_reply(self, payload: bytes, now: float) -> None:
        cmd = payload[0] & 0x7F
        if cmd == SUP_GET_STATE_BITFIELD and len(payload) >= 3:
            self._bitfield = int.from_bytes(payload[1:3], "little")
            self.tel.state = self._state_word()
            self._ack(now)
        elif cmd == SUP_ARM and len(payload) >= 3:
            self.arm_reply = (now, bool(payload[1]), bool(payload[2]))
            self.tel.counters["arm_replies"] += 1
            self._ack(now)
            if not payload[1]:
                self.tel.last_error = "arming refused by the supervisor"
                locked = " (the drone is locked: power-cycle it)" if self._locked() else ""
                self._refusals.append(
                    VehicleRefused(now, "SUPERVISOR_ARM", ActionKind.ARM, "refused",
                                   f"refused by the supervisor{locked}")
                )  # fmt: skip

    def _ack(self, now: float) -> None:
        self.tel.last_ack_s = now
        self.tel.counters["probes_acked"] += 1
        # Each probe decays the ratio by 5 %, each answer adds 5 %: a link answering every
        # probe sits at 1, one answering none falls to 0 (udp:// reports no quality itself).
        r = self._ack_ratio if self._ack_ratio is not None else 0.95
        self._ack_ratio = min(1.0, r + 0.05)
        self.tel.ack_quality = round(self._ack_ratio, 3)

    def _locked(self) -> bool:
        return self._bitfield is not None and bool(self._bitfield & SUP_LOCK_BITS)

    def take_refusals(self) -> list[VehicleRefused]:
        """The actions the vehicle refused since the last call (the supervisor's arm reply)."""
        out, self._refusals = self._refusals, []
        return out

    def _state_word(self) -> str:
        b = self._bitfield
        if b is None:
            return "connected"
        if b & SUP_BIT_CRASHED:
            return "crashed"
        if b & SUP_BIT_LOCKED:
            return "locked"
        if b & SUP_BIT_FLYING:
            return "flying"
        if b & SUP_BIT_ARMED:
            return "armed"
        return "disarmed"

    @property
    def supervisor_bits(self) -> int | None:
        """The last supervisor state bitfield heard (None before the first reply)."""
        return self._bitfield

    def telemetry(self) -> Telemetry:
        return self.tel

    def busy(self) -> bool:
        """Nothing waits for an answer: CRTP actions are not acknowledged."""
        return False
