"""Typed, validated settings: the one place every default is defined.

Each section is a frozen dataclass; each field carries its doc, unit, range
and (where it comes from the paper) the section it comes from, via `opt()`.
`load_config(path)` reads YAML with duplicate keys rejected and no Python
objects constructed, rejects unknown keys, checks every value and reports
every problem of a file at once, each naming its key path:

    planner.k_prime: expected a number in (0, 0.33], got 'fast'

`render_yaml()` writes the commented default file (`etc/falconryd.yaml`),
so the file and the code cannot drift apart; a test checks they agree.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import reprlib
import stat
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar

import yaml

from falconryd.errors import ConfigError, FalconrydError

if TYPE_CHECKING:
    from _typeshed import DataclassInstance

_Settings = TypeVar("_Settings", bound="DataclassInstance")  # Config or one of its sections

# --------------------------------------------------------------------------- fields


@dataclass(frozen=True)
class Check:
    """Range and choice constraints of one field."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def ok(self, x: float) -> bool:
        if self.lo is not None and (x <= self.lo if self.lo_open else x < self.lo):
            return False
        return not (self.hi is not None and (x >= self.hi if self.hi_open else x > self.hi))

    def describe(self) -> str:
        if self.lo is None and self.hi is None:
            return ""
        lo = "-inf" if self.lo is None else f"{self.lo:g}"
        hi = "inf" if self.hi is None else f"{self.hi:g}"
        return f" in {'(' if self.lo_open or self.lo is None else '['}{lo}, {hi}" + (
            ")" if self.hi_open or self.hi is None else "]"
        )


def opt(
    default: Any,
    doc: str,
    *,
    unit: str = "",
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    hi_open: bool = False,
    paper: str = "",
) -> Any:
    """A config field with its documentation and constraints."""
    meta = {
        "doc": doc,
        "unit": unit,
        "check": Check(lo, hi, lo_open, hi_open),
        "paper": paper,
    }
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda: type(default)(default), metadata=meta)
    return field(default=default, metadata=meta)


def section(cls: type, doc: str) -> Any:
    """A nested section field."""
    return field(default_factory=cls, metadata={"doc": doc, "section": True})


Vec3 = tuple[float, float, float]
BodyRef = int | str  # a rigid body by NatNet id or by name

# --------------------------------------------------------------------------- sections


@dataclass(frozen=True)
class BodySettings:
    drone: BodyRef = opt(
        "flapper", "the drone's rigid body, by name or NatNet id (authors' lab: 1)"
    )
    palm: BodyRef = opt("hand", "the wrist/palm device's rigid body (authors' lab: 2)")
    chest: BodyRef = opt("chest", "the chest device's rigid body (authors' lab: 3)")


@dataclass(frozen=True)
class MocapSettings:
    server_address: str = opt("127.0.0.1", "Motive's address; datagrams from elsewhere are dropped")
    local_interface: str = opt(
        "0.0.0.0", "local address of the NIC facing Motive (joins multicast there)"
    )
    multicast: bool = opt(True, "true: Motive streams multicast; false: unicast with keep-alives")
    multicast_group: str = opt("239.255.42.99", "NatNet data multicast group")
    command_port: int = opt(1510, "Motive's command port", lo=1, hi=65535)
    data_port: int = opt(1511, "NatNet data port", lo=0, hi=65535)
    natnet_version: str = opt(
        "auto", "NatNet bitstream version: 'auto' (from SERVERINFO) or 'M.m', e.g. '4.1'"
    )
    up_axis: Literal["z", "y"] = opt("z", "Motive's up axis: 'y' (Motive default) or 'z'")
    bodies: BodySettings = section(BodySettings, "rigid bodies")
    palm_offset_m: Vec3 = opt(
        (0.0, 0.0, 0.0),
        "palm centre relative to the wrist body, in the wrist body frame",
        unit="m",
        lo=-0.5,
        hi=0.5,
    )
    chest_forward_axis: Vec3 = opt(
        (1.0, 0.0, 0.0),
        "the chest body's axis that points where the user faces (body frame; not zero)",
        lo=-1,
        hi=1,
    )
    silence_timeout_s: float = opt(
        1.0, "no frame for this long: reconnect (and the bodies age)", unit="s", lo=0.05, hi=60
    )
    keepalive_period_s: float = opt(1.0, "unicast keep-alive period", unit="s", lo=0.1, hi=60)


@dataclass(frozen=True)
class TrackerSettings:
    model: Literal["ca", "cv"] = opt(
        "ca",
        "Kalman motion model: 'ca' constant acceleration (jerk noise), 'cv' constant velocity",
    )
    jerk_noise_mps3: float = opt(
        4.0,
        "white-jerk noise of the constant-acceleration model",
        unit="m/s³",
        lo=0,
        hi=1000,
        lo_open=True,
    )
    accel_noise_mps2: float = opt(
        8.0,
        "white-acceleration noise of the constant-velocity model",
        unit="m/s²",
        lo=0,
        hi=1000,
        lo_open=True,
    )
    measurement_noise_m: float = opt(
        0.002,
        "position measurement std (floor for Motive's mean marker error)",
        unit="m",
        lo=0,
        hi=0.1,
        lo_open=True,
    )
    gate_sigma: float = opt(
        5.0, "Mahalanobis gate: measurements further than this are outliers", lo=1, hi=20
    )
    reset_after_rejects: int = opt(
        5,
        "re-initialise after this many rejects in a row (never onto a jump while airborne)",
        lo=3,
        hi=100,
    )
    trusted_age_s: float = opt(
        0.1, "a body older than this is not trusted", unit="s", lo=0, hi=0.5, lo_open=True
    )


@dataclass(frozen=True)
class UserSettings:
    arm_length_m: float = opt(
        0.65,
        "r_p: the user's arm length (chest to palm, arm stretched)",
        unit="m",
        lo=0.3,
        hi=1.2,
        paper="§IV-E domain 3",
    )
    elbow_height_m: float | None = opt(
        None,
        "elbow height above the floor; null: chest height − 0.25 m",
        unit="m",
        lo=0.3,
        hi=2.2,
        paper="§IV-B",
    )
    eye_height_m: float | None = opt(
        None,
        "eye height above the floor; null: chest height + 0.30 m",
        unit="m",
        lo=0.5,
        hi=2.5,
        paper="§IV-B",
    )


@dataclass(frozen=True)
class GestureSettings:
    d_th_m: float = opt(
        0.30,
        "chest–hand distance above which the arm counts as stretched (APPROACH)",
        unit="m",
        lo=0.1,
        hi=1.0,
        paper="§III",
    )
    hysteresis_m: float = opt(
        0.03,
        "half-width of the band around d_th inside which the gesture keeps its value",
        unit="m",
        lo=0,
        hi=0.2,
    )
    debounce_s: float = opt(0.1, "a new gesture must hold this long", unit="s", lo=0, hi=2)
    anticipation_s: float = opt(
        0.3,
        "a bend predicted within this horizon (from d's rate) starts braking",
        unit="s",
        lo=0,
        hi=2,
    )


@dataclass(frozen=True)
class PlannerSettings:
    kind: Literal["smooth", "paper"] = opt(
        "smooth", "'smooth' (jerk-limited, default) or 'paper' (the paper's stepped goal)"
    )
    dt_s: float = opt(
        0.1, "Δt: planner period (the 10 Hz tick)", unit="s", lo=0.01, hi=1, paper="§IV-D"
    )
    r_v_m: float = opt(
        1.25,
        "r_v: beyond it fly straight at constant speed",
        unit="m",
        lo=0.5,
        hi=5,
        paper="§IV-A, §IV-E",
    )
    r_s_m: float = opt(
        0.30,
        "r_s: a palm this close to the chest means hold still",
        unit="m",
        lo=0.1,
        hi=1,
        paper="§IV-E domain 4",
    )
    k_prime: float = opt(
        0.2, "k': Weber-law gain, v = k'·d/Δt", lo=0, hi=0.33, lo_open=True, paper="§IV-D eq. 5"
    )
    k_prime_near: float = opt(
        0.5,
        "k' used within `k_prime_switch_m` of the palm",
        lo=0,
        hi=1,
        lo_open=True,
        paper="§V-B2",
    )
    k_prime_switch_m: float = opt(
        0.3,
        "distance to the palm below which k_prime_near applies",
        unit="m",
        lo=0,
        hi=2,
        paper="§V-B2",
    )
    v_max_mps: float = opt(
        1.0, "speed cap of the approach", unit="m/s", lo=0, hi=2, lo_open=True, paper="§IV-D"
    )
    far_speed_mps: float = opt(
        0.5,
        "constant approach speed beyond r_v",
        unit="m/s",
        lo=0,
        hi=2,
        lo_open=True,
        paper="§IV-E domain 1",
    )
    a_max_mps2: float = opt(
        1.5,
        "smooth planner acceleration limit (≤ safety.a_max_mps2)",
        unit="m/s²",
        lo=0,
        hi=5,
        lo_open=True,
    )
    j_max_mps3: float = opt(
        4.0, "smooth planner jerk limit", unit="m/s³", lo=0, hi=50, lo_open=True
    )
    kp_track: float = opt(
        4.0,
        "PC-side position gain on (p_ref − p) added to the velocity feed-forward",
        unit="1/s",
        lo=0,
        hi=10,
    )
    k_accel_ff: float = opt(
        0.25, "acceleration feed-forward k_a in v_ref + k_a·a_ref", unit="s", lo=0, hi=2
    )
    kp_hold: float = opt(
        6.0,
        "smooth planner, STAY/brake and the final descent: horizontal position gain on "
        "(p_ref − p) while braking, holding the rest point and over the palm",
        unit="1/s",
        lo=0,
        hi=10,
    )
    kd_hold: float = opt(
        1.0,
        "smooth planner, STAY/brake and the final descent: horizontal velocity damping on "
        "(v_ref − v_drone), stiffens the hold against hover turbulence",
        lo=0,
        hi=3,
    )
    setpoint_rate_hz: float = opt(
        50.0, "setpoint streaming rate (sampled from the 10 Hz plan)", unit="Hz", lo=1, hi=500
    )
    hover_above_palm_m: float = opt(
        0.25, "height above the palm at which the final descent starts", unit="m", lo=0.05, hi=1
    )
    final_align_m: float = opt(
        0.05,
        "horizontal distance to the palm within which the final descent starts",
        unit="m",
        lo=0.005,
        hi=0.5,
        paper="authors' code: land within 0.05 m",
    )
    descent_speed_mps: float = opt(
        0.15, "final descent speed onto the palm", unit="m/s", lo=0.01, hi=0.5
    )
    touchdown_height_m: float = opt(
        0.03, "drone this close above the palm counts as touched down", unit="m", lo=0, hi=0.2
    )
    touchdown_speed_mps: float = opt(
        0.3, "and slower than this relative to the palm", unit="m/s", lo=0, hi=2
    )


@dataclass(frozen=True)
class FenceSettings:
    min_m: Vec3 = opt(
        (-3.0, -3.0, -0.1),
        "room fence, lower corner (world frame); z a little below the floor, so that a drone "
        "resting on it (mocap noise, ground-plane calibration) is not outside",
        unit="m",
        lo=-50,
        hi=50,
    )
    max_m: Vec3 = opt(
        (3.0, 3.0, 2.5), "room fence, upper corner (world frame)", unit="m", lo=-50, hi=50
    )


@dataclass(frozen=True)
class SafetySettings:
    v_max_mps: float = opt(
        1.0,
        "hard speed cap on every command",
        unit="m/s",
        lo=0,
        hi=3,
        lo_open=True,
        paper="§IV-D",
    )
    a_max_mps2: float = opt(3.0, "hard acceleration cap", unit="m/s²", lo=0, hi=10, lo_open=True)
    keep_out_radius_m: float = opt(
        0.45, "no part of the flight enters this sphere around the chest", unit="m", lo=0.1, hi=2
    )
    corridor_radius_m: float = opt(
        0.12, "radius of the vertical landing corridor above the palm", unit="m", lo=0.02, hi=0.5
    )
    corridor_speed_mps: float = opt(
        0.3,
        "speed cap inside the landing corridor (≤ v_max_mps)",
        unit="m/s",
        lo=0,
        hi=1,
        lo_open=True,
    )
    reaction_time_s: float = opt(
        0.3,
        "speed-and-separation: protective distance grows by closing speed × this",
        unit="s",
        lo=0.1,
        hi=3,
    )
    fence: FenceSettings = section(FenceSettings, "room fence")
    drone_stale_brake_s: float = opt(
        0.1,
        "drone pose older than this: brake and hover on the on-board estimate",
        unit="s",
        lo=0.01,
        hi=5,
    )
    drone_stale_land_s: float = opt(
        0.5,
        "drone pose older than this: descend slowly and land in place",
        unit="s",
        lo=0.05,
        hi=10,
    )
    user_stale_s: float = opt(0.2, "chest or palm older than this: STAY", unit="s", lo=0.01, hi=5)
    battery_low_v: float = opt(
        6.4,
        "filtered battery voltage below this (held battery_hold_s): no new approach, land "
        "(on the palm if over it, else in place)",
        unit="V",
        lo=0,
        hi=30,
        paper="crazyflie-firmware, Flapper platform: DEFAULT_BAT_LOW_VOLTAGE",
    )
    battery_critical_v: float = opt(
        6.0,
        "filtered battery voltage below this: land in place now",
        unit="V",
        lo=0,
        hi=30,
        paper="crazyflie-firmware, Flapper platform: DEFAULT_BAT_CRITICAL_LOW_VOLTAGE",
    )
    battery_hold_s: float = opt(
        5.0,
        "how long the filtered voltage stays below battery_low_v before it counts",
        unit="s",
        lo=0,
        hi=60,
        paper="crazyflie-firmware, Flapper platform: DEFAULT_BAT_LOW_DURATION_TO_TRIGGER_SEC",
    )
    battery_filter_s: float = opt(
        1.0,
        "time constant of the battery voltage low-pass (rejects the sag of a thrust burst)",
        unit="s",
        lo=0,
        hi=30,
    )


@dataclass(frozen=True)
class FlightSettings:
    takeoff_height_m: float = opt(
        1.0, "takeoff height (absolute)", unit="m", lo=0.2, hi=2.5, paper="authors' code: 1.0 m"
    )
    takeoff_duration_s: float = opt(
        3.0,
        "takeoff duration (Crazyflie: a streamed climb; PX4: sets the climb rate)",
        unit="s", lo=0.5, hi=20, paper="authors' code: 3 s",
    )  # fmt: skip
    landing_duration_s: float = opt(
        3.0, "high-level landing duration", unit="s", lo=0.5, hi=20, paper="authors' code: 3 s"
    )
    landing_speed_mps: float = opt(
        0.3, "speed of a failsafe land in place", unit="m/s", lo=0.05, hi=1
    )


@dataclass(frozen=True)
class PreflightSettings:
    floor_height_m: float = opt(
        0.15, "the drone counts as resting on the floor at or below this height", unit="m",
        lo=0, hi=1,
    )  # fmt: skip
    max_tilt_deg: float = opt(10.0, "the drone counts as level below this tilt", unit="°",
                              lo=1, hi=45)  # fmt: skip
    max_estimate_error_m: float = opt(
        0.05, "the on-board position estimate must agree with the mocap within this "
        "(the estimator has converged)", unit="m", lo=0.005, hi=1,
    )  # fmt: skip
    min_battery_v: float = opt(
        7.4, "take-off needs at least this battery voltage (2S LiPo at rest)", unit="V",
        lo=0, hi=30,
    )  # fmt: skip


@dataclass(frozen=True)
class CrazyflieParams:
    estimator: int = opt(2, "stabilizer.estimator (2 = Kalman)", lo=1, hi=3)
    controller: int = opt(1, "stabilizer.controller (1 = PID)", lo=0, hi=4)
    ext_quat_std_dev: float = opt(0.06, "locSrv.extQuatStdDev", lo=0, hi=1, lo_open=True)
    ext_pos_std_dev: float = opt(0.01, "locSrv.extPosStdDev", unit="m", lo=0, hi=1, lo_open=True)
    pos_kp_xy: float = opt(1.0, "posCtlPid.xKp = yKp (authors: 1.0)", lo=0, hi=10, lo_open=True)
    pos_kd_xy: float = opt(0.1, "posCtlPid.xKd = yKd (authors: 0.1)", lo=0, hi=5)
    pitch_kp: float = opt(52.0, "pid_attitude.pitch_kp (authors: 52)", lo=0, hi=500, lo_open=True)


@dataclass(frozen=True)
class RadioSettings:
    uri: str = opt(
        "radio://0/80/2M/E7E7E7E7E7",
        "backend URI: radio://…, udp://HOST:PORT (Crazyflie CRTP), mavlink+udp://HOST:PORT, "
        "mavlink+serial:///dev/ttyACM0?baud=921600",
    )
    connect_timeout_s: float = opt(10.0, "give up connecting after this", unit="s", lo=0.5, hi=120)
    pose_rate_hz: float = opt(
        100.0, "mocap pose forwarding rate to the on-board estimator", unit="Hz", lo=1, hi=100
    )
    mavlink_pose_rate_hz: float = opt(
        50.0,
        "pose forwarding rate for MAVLink vehicles (EKF2 wants 30–50 Hz)",
        unit="Hz",
        lo=1,
        hi=100,
    )
    mavlink_pose_message: Literal["odometry", "vision_position_estimate"] = opt(
        "odometry",
        "MAVLink message carrying the mocap pose (EKF2 fuses both; ODOMETRY keeps the quaternion)",
    )
    signing_key_file: str | None = opt(
        None, "MAVLink: file holding the 32-byte signing key (hex); null: no signing"
    )
    link_timeout_s: float = opt(
        0.5,
        "the backend reports the link lost after this long without a packet from the vehicle",
        unit="s",
        lo=0.1,
        hi=5,
    )
    ack_timeout_s: float = opt(
        1.0,
        "the link also counts as lost when the vehicle has answered none of our requests for "
        "this long (the uplink: CRTP supervisor replies, MAVLink TIMESYNC and command acks)",
        unit="s",
        lo=0.2,
        hi=5,
    )
    link_rtt_max_s: float = opt(
        0.15,
        "a slower link (the probes' round trip, 90th percentile of the last 10) refuses the "
        "take-off and lands a flight in place: poses and setpoints reach the drone too late "
        "(a Crazyradio answers in a few ms)",
        unit="s",
        lo=0.01,
        hi=5,
    )
    link_min_answered: float = opt(
        0.3,
        "take-off is refused while the vehicle answers a smaller share of our requests (its "
        "recent probe answers): a link this lossy drops commands and keep-alives; 30 % loss "
        "each way answers about half",
        lo=0,
        hi=1,
    )
    toc_cache_dir: str | None = opt(
        "/var/lib/falconryd/toc-cache",
        "Crazyflie: read-write cache of the log/param TOCs (cflib); null: download every time",
    )
    crazyflie: CrazyflieParams = section(CrazyflieParams, "Crazyflie parameters set on connect")


@dataclass(frozen=True)
class DaemonSettings:
    tick_hz: float = opt(10.0, "planner tick rate (1/Δt)", unit="Hz", lo=1, hi=1000, paper="§IV-D")
    control_socket: str = opt("/run/falconryd/control.sock", "unix control socket path")
    socket_mode: int = opt(
        0o660,
        "control socket permissions (octal in YAML: 0660); owner rw, never world-writable",
        lo=0,
        hi=0o777,
    )
    flightlog_dir: str = opt("/var/lib/falconryd/flights", "where flight logs are written")
    flightlog_max_gb: float = opt(
        5.0,
        "retention: the daemon's logs in daemon.flightlog_dir may take this much in total; "
        "the oldest are deleted first (never the one being written)",
        unit="GB",
        lo=0.001,
        hi=100000,
    )
    flight_tail_s: float = opt(
        3.0,
        "a flight's log goes on this long after it ends (on the ground, on the palm, e-stop): "
        "the rest on the palm and the fall after an e-stop are in it",
        unit="s",
        lo=0,
        hi=60,
    )
    idle_log_hz: float = opt(
        2.0,
        "between flights: samples (mocap, scene, telemetry) recorded at most this often per "
        "channel; events are all recorded",
        unit="Hz",
        lo=0.01,
        hi=1000,
    )
    idle_log_max_s: float = opt(
        3600.0,
        "an idle log is closed and a new one begun after this long, so retention can reclaim "
        "a daemon left idle for days",
        unit="s",
        lo=10,
        hi=604800,
    )
    shutdown_timeout_s: float = opt(
        15.0, "on SIGTERM: land, and exit after at most this long", unit="s", lo=1, hi=300
    )
    log_level: Literal["debug", "info", "warning", "error"] = opt("info", "log verbosity")
    setpoint_trigger: Literal["timer", "frame"] = opt(
        "timer",
        "timer: setpoints on a free-running planner.setpoint_rate_hz clock; frame: computed "
        "right after the mocap frame that makes one due (≤ that rate; the timer only covers "
        "mocap gaps), so a setpoint never waits for the next tick (see docs/operator.md)",
    )


@dataclass(frozen=True)
class LiveSettings:
    enabled: bool = opt(
        False,
        "serve the flight-log channels live over the Foxglove WebSocket protocol "
        "(needs the live extra: pip install 'falconryd[live]')",
    )
    address: str = opt(
        "127.0.0.1", "address the live view listens on (loopback: only this machine)"
    )
    port: int = opt(8765, "TCP port of the live view (Foxglove's default)", lo=1, hi=65535)
    backlog: int = opt(
        1024,
        "messages buffered per viewer; a viewer that falls further behind loses the oldest",
        lo=16,
        hi=100000,
    )


@dataclass(frozen=True)
class Config:
    """Every setting of falconryd."""

    mocap: MocapSettings = section(MocapSettings, "motion capture (NatNet)")
    tracker: TrackerSettings = section(TrackerSettings, "Kalman filter per body")
    user: UserSettings = section(UserSettings, "the user's body")
    gesture: GestureSettings = section(GestureSettings, "arm gesture, paper §III")
    planner: PlannerSettings = section(PlannerSettings, "approach planning, paper §IV")
    safety: SafetySettings = section(SafetySettings, "safety monitor (the last gate)")
    flight: FlightSettings = section(FlightSettings, "takeoff and landing")
    preflight: PreflightSettings = section(PreflightSettings, "checks before `start`")
    radio: RadioSettings = section(RadioSettings, "radio backend")
    daemon: DaemonSettings = section(DaemonSettings, "service")
    live: LiveSettings = section(LiveSettings, "live view (Foxglove WebSocket)")


# --------------------------------------------------------------------------- YAML

MAX_FILE_BYTES = 1 << 20  # a config or scenario file is a few kB; a bigger one is refused
QUOTE_CHARS = 80  # at most this much of a value goes into an error message

_QUOTER = reprlib.Repr()
_QUOTER.maxlevel = 3
_QUOTER.maxlist = _QUOTER.maxtuple = _QUOTER.maxdict = _QUOTER.maxset = 6
_QUOTER.maxstring = _QUOTER.maxother = _QUOTER.maxlong = QUOTE_CHARS


def quote(value: Any) -> str:
    """A value for an error message: its repr, at most ~`QUOTE_CHARS` characters.

    Bounded work too (reprlib stops at depth and length), so an alias bomb —
    a small file whose value expands to gigabytes — is quoted in microseconds.
    """
    try:
        text = _QUOTER.repr(value)
    except Exception:  # a repr that fails must not hide the real problem
        text = f"<{type(value).__name__}>"
    return text if len(text) <= QUOTE_CHARS else text[: QUOTE_CHARS - 3] + "..."


def read_text_file(path: str | Path, what: str = "file") -> str:
    """A small UTF-8 file's text; ConfigError (one line) if missing, unreadable or too big."""
    p = Path(path)
    try:
        st = p.stat()
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError([f"{what} {p}: not a regular file"], str(p))
        if st.st_size > MAX_FILE_BYTES:
            raise ConfigError(
                [f"{what} {p}: {st.st_size} bytes, more than {MAX_FILE_BYTES} (not a {what}?)"],
                str(p),
            )
        with p.open("rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
        if len(data) > MAX_FILE_BYTES:
            raise ConfigError([f"{what} {p}: more than {MAX_FILE_BYTES} bytes"], str(p))
        return data.decode("utf-8")
    except FileNotFoundError:
        raise ConfigError([f"file not found: {p}"], str(p)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"cannot read {p}: {exc}"], str(p)) from None


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that rejects duplicate keys (safe_load silently keeps the last)."""


def _construct_mapping(
    loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False
) -> dict[Any, Any]:
    loader.flatten_mapping(node)
    out: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if not isinstance(key, typing.Hashable):
            raise yaml.constructor.ConstructorError(
                None, None, f"unhashable key {quote(key)}", key_node.start_mark
            )
        if key in out:
            line = key_node.start_mark.line + 1
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {quote(key)} (line {line})", key_node.start_mark
            )
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


_StrictLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
    _construct_mapping,
)


def parse_yaml(text: str, source: str = "config") -> Any:
    """Parse YAML text strictly; raise ConfigError naming the line on any problem."""
    try:
        return yaml.load(text, Loader=_StrictLoader)
    except yaml.YAMLError as exc:
        text = " ".join(str(exc).split())
        raise ConfigError([f"YAML: {text[:300]}"], source) from None


# --------------------------------------------------------------------------- building


def _describe_type(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin is tuple:
        args = typing.get_args(tp)
        return f"a list of {len(args)} numbers"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(
            "null" if a is type(None) else _describe_type(a) for a in typing.get_args(tp)
        )
    return str(tp)


class _Bad(Exception):
    pass


def _coerce(tp: Any, value: Any, check: Check) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        for arg in typing.get_args(tp):
            if arg is type(None):
                if value is None:
                    return None
                continue
            try:
                return _coerce(arg, value, check)
            except _Bad:
                continue
        raise _Bad
    if origin is Literal:
        if value in typing.get_args(tp):
            return value
        raise _Bad
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)) or len(value) != len(args):
            raise _Bad
        return tuple(_coerce(a, v, check) for a, v in zip(args, value, strict=True))
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _Bad
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int) or not check.ok(value):
            raise _Bad
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _Bad
        x = float(value)
        if not math.isfinite(x) or not check.ok(x):
            raise _Bad
        return x
    if tp is str:
        if isinstance(value, str) and value:
            return value
        raise _Bad
    raise _Bad


def _build(cls: type, data: Any, path: str, problems: list[str]) -> Any:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        problems.append(
            f"{path or '(top level)'}: expected a mapping of settings, got {quote(data)}"
        )
        return cls()
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            shown = key if isinstance(key, str) and len(key) <= QUOTE_CHARS else quote(key)
            where = f"{path}.{shown}" if path else shown
            near = difflib.get_close_matches(str(key)[:QUOTE_CHARS], list(fields), n=1)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            problems.append(f"{where}: unknown key{hint}")
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        if name not in data:
            continue
        where = f"{path}.{name}" if path else name
        value = data[name]
        if f.metadata.get("section"):
            kwargs[name] = _build(hints[name], value, where, problems)
            continue
        check: Check = f.metadata.get("check", Check())
        try:
            kwargs[name] = _coerce(hints[name], value, check)
        except _Bad:
            want = _describe_type(hints[name])
            if typing.get_origin(hints[name]) not in (Literal,) and check.describe():
                want += check.describe()
            problems.append(f"{where}: expected {want}, got {quote(value)}")
    try:
        return cls(**kwargs)
    except ValueError as exc:  # cross-field checks in __post_init__
        problems.append(f"{path or '(top level)'}: {exc}")
        return cls()


def _cross_checks(cfg: Config) -> list[str]:
    """Relations between settings that no single field can check."""
    problems = []
    p, s = cfg.planner, cfg.safety
    if p.r_s_m >= cfg.user.arm_length_m:
        problems.append(
            f"planner.r_s_m: must be below user.arm_length_m ({cfg.user.arm_length_m}), "
            f"got {p.r_s_m}"
        )
    if cfg.user.arm_length_m >= p.r_v_m:
        problems.append(
            f"user.arm_length_m: must be below planner.r_v_m ({p.r_v_m}), "
            f"got {cfg.user.arm_length_m}"
        )
    if p.v_max_mps > s.v_max_mps:
        problems.append(
            f"planner.v_max_mps: must not exceed safety.v_max_mps ({s.v_max_mps}), "
            f"got {p.v_max_mps}"
        )
    if s.drone_stale_land_s <= s.drone_stale_brake_s:
        problems.append(
            "safety.drone_stale_land_s: must exceed safety.drone_stale_brake_s "
            f"({s.drone_stale_brake_s}), got {s.drone_stale_land_s}"
        )
    if s.corridor_speed_mps > s.v_max_mps:
        problems.append(
            f"safety.corridor_speed_mps: must not exceed safety.v_max_mps ({s.v_max_mps}), "
            f"got {s.corridor_speed_mps}"
        )
    if p.a_max_mps2 > s.a_max_mps2:
        problems.append(
            f"planner.a_max_mps2: must not exceed safety.a_max_mps2 ({s.a_max_mps2}), "
            f"got {p.a_max_mps2}"
        )
    problems += _fence_checks(cfg)
    if s.keep_out_radius_m >= cfg.user.arm_length_m:
        problems.append(
            f"safety.keep_out_radius_m: must be below user.arm_length_m "
            f"({cfg.user.arm_length_m}) or the palm is unreachable, got {s.keep_out_radius_m}"
        )
    u = cfg.user
    elbow, eye = u.elbow_height_m, u.eye_height_m
    if elbow is not None and eye is not None and elbow >= eye:
        problems.append(
            f"user.elbow_height_m: must be below user.eye_height_m ({eye}), got {elbow}"
        )
    if math.hypot(*cfg.mocap.chest_forward_axis) < 0.5:
        problems.append(
            "mocap.chest_forward_axis: must be a direction (length ≥ 0.5, e.g. [1, 0, 0]), "
            f"got {list(cfg.mocap.chest_forward_axis)}"
        )
    mode = cfg.daemon.socket_mode
    if mode & 0o002:
        problems.append(
            f"daemon.socket_mode: must not be world-writable (anyone could fly the drone), "
            f"got 0{mode:o}"
        )
    if mode & 0o600 != 0o600:
        problems.append(
            f"daemon.socket_mode: the owner needs read and write (0600 at least), got 0{mode:o}"
        )
    return problems


FENCE_HEADROOM_M = 0.2  # the fence's ceiling at least this far above the take-off height


def _fence_checks(cfg: Config) -> list[str]:
    """The fence is a room: it holds the take-off point (on the floor, under the world origin
    where Motive's ground plane is set), the take-off height and the user's approach area."""
    s = cfg.safety
    lo, hi = s.fence.min_m, s.fence.max_m
    if any(a >= b for a, b in zip(lo, hi, strict=True)):
        return [f"safety.fence: min_m {list(lo)} must be below max_m {list(hi)} on every axis"]
    problems = []
    if not (lo[0] < 0 < hi[0] and lo[1] < 0 < hi[1]):
        problems.append(
            f"safety.fence: must contain the world origin horizontally, got min_m {list(lo)}, "
            f"max_m {list(hi)}"
        )
    if lo[2] > 0:
        problems.append(f"safety.fence.min_m: z must be at or below the floor (0), got {lo[2]}")
    ceiling = cfg.flight.takeoff_height_m + FENCE_HEADROOM_M
    if hi[2] < ceiling:
        problems.append(
            f"safety.fence.max_m: z must be at least flight.takeoff_height_m + "
            f"{FENCE_HEADROOM_M} ({ceiling:g}), got {hi[2]}"
        )
    need = 2 * cfg.planner.r_v_m  # the user with the approach domain around them
    for axis in (0, 1):
        if hi[axis] - lo[axis] < need:
            problems.append(
                f"safety.fence: {'xy'[axis]} extent {hi[axis] - lo[axis]:g} m is smaller than "
                f"the user's approach area (2 × planner.r_v_m = {need:g} m)"
            )
    return problems


def _runtime_checks(cfg: Config) -> list[str]:
    """What `run` would refuse at start-up, checked the same way (the same functions)."""
    from falconryd.mocap.natnet import parse_version
    from falconryd.radio.base import parse_uri

    problems = []
    try:
        parse_uri(cfg.radio.uri)
    except FalconrydError as exc:
        problems.append(_one_line(exc, f"radio.uri {quote(cfg.radio.uri)}"))
    if cfg.mocap.natnet_version != "auto":
        try:
            parse_version(cfg.mocap.natnet_version)
        except FalconrydError as exc:
            problems.append(f"mocap.natnet_version: {_one_line(exc, '')}")
    if cfg.radio.signing_key_file is not None:
        key = cfg.radio.signing_key_file
        try:
            read_text_file(key, "signing key file")  # exists, regular, small: then its content
            from falconryd.radio.mavlink_codec import read_signing_key

            read_signing_key(key)
        except ConfigError as exc:
            problems.append(f"radio.signing_key_file: {exc.problems[0]}")
        except FalconrydError as exc:
            problems.append(_one_line(exc, "radio.signing_key_file"))
    return problems


def _one_line(exc: Exception, fallback: str) -> str:
    text = " ".join(str(exc).split())
    return text[:200] if text else fallback


def config_from_mapping(data: Any, source: str = "config") -> Config:
    """Build and validate a Config from parsed YAML; ConfigError lists every problem."""
    problems: list[str] = []
    cfg: Config = _build(Config, data, "", problems)
    if not problems:
        problems = _cross_checks(cfg)
    if not problems:
        problems = _runtime_checks(cfg)
    if problems:
        raise ConfigError(problems, source)
    return cfg


def load_config(path: str | Path | None) -> Config:
    """Load a config file (None: the defaults); ConfigError on any problem."""
    if path is None:
        return Config()
    p = Path(path)
    text = read_text_file(p, "config file")
    return config_from_mapping(parse_yaml(text, str(p)), str(p))


def replace(cfg: _Settings, **changes: Any) -> _Settings:
    """A copy of settings with dotted-path changes: `replace(cfg, **{"planner.kind": "paper"})`."""
    nested: dict[str, dict[str, Any]] = {}
    flat: dict[str, Any] = {}
    for key, value in changes.items():
        head, _, rest = key.partition(".")
        if rest:
            nested.setdefault(head, {})[rest] = value
        else:
            flat[head] = value
    for head, sub in nested.items():
        flat[head] = replace(getattr(cfg, head), **sub)
    return dataclasses.replace(cfg, **flat)


def to_mapping(cfg: Any) -> dict[str, Any]:
    """Plain dict of a settings dataclass (tuples as lists), for YAML and status output."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cfg):
        v = getattr(cfg, f.name)
        if dataclasses.is_dataclass(v):
            out[f.name] = to_mapping(v)
        elif isinstance(v, tuple):
            out[f.name] = list(v)
        else:
            out[f.name] = v
    return out


# --------------------------------------------------------------------------- rendering


def _field_default(f: dataclasses.Field[Any]) -> Any:
    """A settings field's default value (every field has one, plain or from a factory)."""
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    raise TypeError(f"settings field {f.name} has no default")


def _yaml_scalar(v: Any, name: str) -> str:
    if name == "socket_mode" and isinstance(v, int):
        return f"0{v:o}"  # YAML 1.1 octal, as PyYAML reads it
    text: str = yaml.safe_dump(v, default_flow_style=True, width=1000)
    return text.strip().removesuffix("...").strip()


def render_yaml(cfg: Config | None = None) -> str:
    """The commented YAML of `cfg` (default: the defaults): what etc/falconryd.yaml holds."""
    cfg = cfg or Config()
    lines = [
        "# falconryd configuration. Every key, its unit, default and (where it comes",
        "# from the paper) the section. Generated by `falconryd config defaults`;",
        "# validate edits with `falconryd check-config FILE`. Units: SI (m, s, rad, m/s).",
        "",
    ]

    def walk(obj: Any, indent: int) -> None:
        pad = "  " * indent
        for f in dataclasses.fields(obj):
            v = getattr(obj, f.name)
            if f.metadata.get("section"):
                lines.append(f"{pad}{f.name}:  # {f.metadata['doc']}")
                walk(v, indent + 1)
                continue
            meta = f.metadata
            note = meta.get("doc", "")
            if meta.get("unit"):
                note += f" [{meta['unit']}]"
            default = f.default if f.default is not dataclasses.MISSING else v
            note += f"; default {_yaml_scalar(default, f.name)}"
            if meta.get("paper"):
                note += f"; paper {meta['paper']}"
            lines.append(f"{pad}# {note}")
            lines.append(f"{pad}{f.name}: {_yaml_scalar(v, f.name)}")
        if indent == 0:
            lines.append("")

    walk(cfg, 0)
    return "\n".join(lines).rstrip() + "\n"


def render_markdown() -> str:
    """The configuration reference (docs/configuration.md), from the same metadata."""
    out = [
        "# Configuration reference",
        "",
        "Generated from `falconryd/config.py` by `falconryd config reference`;",
        "do not edit by hand.",
        "The shipped file `etc/falconryd.yaml` holds exactly these defaults. Unknown keys,",
        "duplicate keys, wrong types and out-of-range values are errors that name the key;",
        "`falconryd check-config FILE` reports them all at once. Rules across keys",
        "(corridor speed ≤ v_max, the fence holds the take-off point, height and user area,",
        "elbow below eye, a socket mode that is not world-writable) and what `run` checks at",
        "start-up (radio URI scheme, NatNet version, signing key file) are checked too; both",
        "exit 2 on a bad file.",
        "",
    ]

    def walk(cls: type, prefix: str) -> None:
        hints = typing.get_type_hints(cls)
        rows = []
        subs = []
        for f in dataclasses.fields(cls):
            if f.metadata.get("section"):
                subs.append((f, hints[f.name]))
                continue
            meta = f.metadata
            default = _field_default(f)
            want = _describe_type(hints[f.name]) + meta["check"].describe()
            rows.append(
                f"| `{f.name}` | {_yaml_scalar(default, f.name)} | {meta.get('unit', '')} "
                f"| {want} | {meta['doc']} | {meta.get('paper', '')} |"
            )
        if rows:
            out.extend(
                [
                    f"## `{prefix}`" if prefix else "## top level",
                    "",
                    "| key | default | unit | accepts | meaning | paper |",
                    "|---|---|---|---|---|---|",
                    *rows,
                    "",
                ]
            )
        for f, sub in subs:
            walk(sub, f"{prefix}.{f.name}" if prefix else f.name)

    walk(Config, "")
    return "\n".join(out).rstrip() + "\n"
