"""A simulated Crazyflie: the CRTP endpoint that drives a `Flapper`, sans-IO, plus a UDP server.

It answers what real cflib 0.1.34 asks while connecting through its
`udp://` driver (one CRTP packet per datagram):

1. link source (15/1) → "Bitcraze Crazyflie"; protocol version (13/1) → 12;
2. log reset (5/1) and log TOC (5/0, V2 commands); memory count (4/0) → 0;
3. param TOC (2/0, V2) and a read of every parameter (2/1);
4. then latency echoes (15/0) at 10 Hz.

After that: param writes (2/2) and set-by-name (2/3), log blocks (5/1) with
data (5/2) at their period, the generic commander (7/0 setpoints, 7/1
notify-setpoint-stop), the legacy commander (3/0, thrust 0 only: cflib's
close_link sends it), extpose (6/1), the high-level commander (8/0) and the
supervisor (9/0 state, 9/1 arm, emergency stop, emergency-stop watchdog:
once fed, a 1 s silence stops the motors, as the firmware does).

Packet formats: crazyflie-firmware `crtp_commander_generic.c`,
`crtp_localization_service.c`, `crtp_commander_high_level.c`, `param_logic.c`,
`log.c`, `supervisor.c`; cflib's `toc.py`, `param.py`, `log.py`, `mem/__init__.py`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import struct
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from falconryd.radio import crtp
from falconryd.radio.crtp import CrtpError
from falconryd.sim.stamped_udp import StampedUdp

log = logging.getLogger(__name__)

PROTOCOL_VERSION = 12
LINK_SOURCE = b"Bitcraze Crazyflie"
EMERGENCY_STOP_WATCHDOG_S = 1.0  # supervisor.c: DEFAULT_EMERGENCY_STOP_WATCHDOG_TIMEOUT

# TOC commands (V2: 16-bit ids), shared by the log and param ports
TOC_ITEM_V2 = 2
TOC_INFO_V2 = 3
# log settings commands
LOG_CREATE_BLOCK = 0
LOG_APPEND_BLOCK = 1
LOG_DELETE_BLOCK = 2
LOG_START = 3
LOG_STOP = 4
LOG_RESET = 5
LOG_CREATE_BLOCK_V2 = 6
LOG_APPEND_BLOCK_V2 = 7
# mem info commands
MEM_INFO_NBR = 1

ENOENT, ENOEXEC, ENOMEM, E2BIG, EEXIST = 2, 8, 12, 7, 17

# log type ids (log.h) → struct format
LOG_TYPES = {1: "B", 2: "H", 3: "L", 4: "b", 5: "h", 6: "i", 7: "f", 8: "e"}
LOG_TYPE_ID = {"uint8_t": 1, "uint16_t": 2, "uint32_t": 3, "float": 7}
PARAM_TYPE_ID = {k: v[0] for k, v in crtp._PARAM_TYPES.items()}
PARAM_FMT = {k: v[1] for k, v in crtp._PARAM_TYPES.items()}


@dataclass
class TocEntry:
    ident: int
    group: str
    name: str
    ctype: str

    @property
    def full(self) -> str:
        return f"{self.group}.{self.name}"


# Parameters: what the backend sets (+ the common firmware ones cflib scripts touch).
PARAM_DEFAULTS: tuple[tuple[str, str, float], ...] = (
    ("stabilizer.estimator", "uint8_t", 1),
    ("stabilizer.controller", "uint8_t", 1),
    ("locSrv.extQuatStdDev", "float", 0.05),
    ("locSrv.extPosStdDev", "float", 0.01),
    ("posCtlPid.xKp", "float", 1.5),
    ("posCtlPid.yKp", "float", 1.5),
    ("posCtlPid.zKp", "float", 5.0),
    ("posCtlPid.xKd", "float", 0.0),
    ("posCtlPid.yKd", "float", 0.0),
    ("pid_attitude.pitch_kp", "float", 13.0),
    ("commander.enHighLevel", "uint8_t", 1),
    ("kalman.resetEstimation", "uint8_t", 0),
)
LOG_VARS: tuple[tuple[str, str], ...] = (
    ("stateEstimate.x", "float"),
    ("stateEstimate.y", "float"),
    ("stateEstimate.z", "float"),
    ("stateEstimate.yaw", "float"),
    ("pm.vbat", "float"),
    ("supervisor.info", "uint16_t"),
)


def _require_finite(floats: bytes) -> None:
    """ValueError if any little-endian float32 in `floats` is NaN or infinite (a bad packet)."""
    n = len(floats) // 4
    if n and not all(map(math.isfinite, struct.unpack_from(f"<{n}f", floats))):
        raise ValueError("non-finite value")


def _toc(entries: list[tuple[str, str]]) -> list[TocEntry]:
    out = []
    for i, (full, ctype) in enumerate(entries):
        group, name = full.split(".")
        out.append(TocEntry(i, group, name, ctype))
    return out


def _toc_crc(toc: list[TocEntry]) -> int:
    # A real firmware hashes its TOC too: same TOC, same CRC, so cflib's cache hits.
    return zlib.crc32("|".join(f"{e.full}:{e.ctype}" for e in toc).encode())


@dataclass
class _LogBlock:
    ident: int
    vars: list[tuple[int, int]]  # (toc id, fetch type id)
    period_s: float = 0.1
    running: bool = False
    next_s: float = 0.0


class CrtpVehicle:
    """Sans-IO Crazyflie endpoint around a Flapper: `receive` a datagram, `poll` periodic data.

    The caller steps the Flapper to `now` before calling in (the World does in
    lockstep; `serve_crtp` does in real time when given `advance`).
    """

    def __init__(self, flapper: Any, *, boot_s: float = 0.0) -> None:
        self.flapper = flapper
        self.param_toc = _toc([(n, c) for n, c, _ in PARAM_DEFAULTS])
        self.log_toc = _toc(list(LOG_VARS))
        self.params: dict[str, float] = {n: v for n, _, v in PARAM_DEFAULTS}
        self._boot_s = boot_s
        self._blocks: dict[int, _LogBlock] = {}
        self._watchdog_last_s: float | None = None
        self._estopped_by_watchdog = False
        self.counters: dict[str, int] = {
            "rx": 0,
            "rx_bad": 0,
            "rx_unknown": 0,
            "setpoints": 0,
            "extpose": 0,
            "hl_commands": 0,
            "param_writes": 0,
            "log_packets": 0,
            "watchdog_estops": 0,
        }
        self.extpose_times: list[float] = []  # arrival times, for rate checks
        self.last_command_s: float | None = None

    # ids by full name, for the lockstep wiring (what a TOC download would give)
    def log_ids(self) -> dict[str, int]:
        return {e.full: e.ident for e in self.log_toc}

    # --- entry points ---------------------------------------------------------------------------

    def receive(self, datagram: bytes, now: float) -> list[bytes]:
        """Handle one datagram from the client; return the replies. Bad packets are counted."""
        self.counters["rx"] += 1
        if datagram == b"\xff":  # cflib's scan probe / null packet
            return [b"\xff"]
        try:
            port, channel, payload = crtp.split(datagram)
            handler = self._handlers.get(port)
            if handler is None:
                self.counters["rx_unknown"] += 1
                return []
            return handler(self, channel, payload, now)
        except (CrtpError, struct.error, IndexError, ValueError, KeyError) as exc:
            self.counters["rx_bad"] += 1
            log.debug("crtp vehicle: bad packet %s: %s", datagram.hex(), exc)
            return []

    def poll(self, now: float) -> list[bytes]:
        """Log data due by `now`; the emergency-stop watchdog."""
        self.supervise(now)
        out: list[bytes] = []
        for b in self._blocks.values():
            if b.running and now >= b.next_s:
                out.append(self._log_data(b, now))
                b.next_s = max(b.next_s + b.period_s, now)
                self.counters["log_packets"] += 1
        return out

    def supervise(self, now: float) -> None:
        """The firmware's own logic due by `now` (the emergency-stop watchdog), no output."""
        if (
            self._watchdog_last_s is not None
            and not self._estopped_by_watchdog
            and now - self._watchdog_last_s > EMERGENCY_STOP_WATCHDOG_S
        ):
            self._estopped_by_watchdog = True
            self.counters["watchdog_estops"] += 1
            log.warning("crtp vehicle: emergency-stop watchdog expired: motors stopped")
            self.flapper.emergency_stop()

    # --- link, platform, memory -------------------------------------------------------------------

    def _linkctrl(self, ch: int, p: bytes, now: float) -> list[bytes]:
        if ch == 0:  # echo (cflib's latency ping)
            return [crtp.packet(crtp.PORT_LINKCTRL, 0, p)]
        if ch == 1:  # link source
            return [crtp.packet(crtp.PORT_LINKCTRL, 1, LINK_SOURCE)]
        return []

    def _platform(self, ch: int, p: bytes, now: float) -> list[bytes]:
        if ch == 1 and p[:1] == b"\x00":  # protocol version
            return [crtp.packet(crtp.PORT_PLATFORM, 1, bytes((0, PROTOCOL_VERSION)))]
        if ch == 1 and p[:1] == b"\x01":  # firmware version string
            return [crtp.packet(crtp.PORT_PLATFORM, 1, b"\x01falconryd-sim")]
        return []

    def _mem(self, ch: int, p: bytes, now: float) -> list[bytes]:
        if ch == 0 and p[:1] == bytes((MEM_INFO_NBR,)):
            return [crtp.packet(crtp.PORT_MEM, 0, bytes((MEM_INFO_NBR, 0)))]
        return []

    # --- TOCs -----------------------------------------------------------------------------------

    def _toc_reply(self, port: int, toc: list[TocEntry], p: bytes, item: Callable) -> list[bytes]:
        cmd = p[0]
        if cmd == TOC_INFO_V2:
            info = struct.pack("<BHI", TOC_INFO_V2, len(toc), _toc_crc(toc))
            info += struct.pack("<HH", 16, 128) if port == crtp.PORT_LOG else b""
            return [crtp.packet(port, 0, info)]
        if cmd == TOC_ITEM_V2:
            ident = struct.unpack_from("<H", p, 1)[0]
            if ident >= len(toc):
                return []
            e = toc[ident]
            name = e.group.encode() + b"\0" + e.name.encode() + b"\0"
            return [crtp.packet(port, 0, struct.pack("<BHB", TOC_ITEM_V2, ident, item(e)) + name)]
        return []

    # --- params ---------------------------------------------------------------------------------

    def _param(self, ch: int, p: bytes, now: float) -> list[bytes]:
        if ch == 0:
            return self._toc_reply(
                crtp.PORT_PARAM, self.param_toc, p, lambda e: PARAM_TYPE_ID[e.ctype]
            )
        if ch == 1:  # read: [id] -> [id, status 0, value]
            ident = struct.unpack_from("<H", p)[0]
            if ident >= len(self.param_toc):
                return [crtp.packet(crtp.PORT_PARAM, 1, struct.pack("<HB", ident, ENOENT))]
            e = self.param_toc[ident]
            value = self._pack_param(e)
            return [crtp.packet(crtp.PORT_PARAM, 1, struct.pack("<HB", ident, 0) + value)]
        if ch == 2:  # write: [id, value] -> echo [id, value as stored]
            ident = struct.unpack_from("<H", p)[0]
            e = self.param_toc[ident]
            (value,) = struct.unpack_from("<" + PARAM_FMT[e.ctype], p, 2)
            self._set_param(e.full, value)
            return [crtp.packet(crtp.PORT_PARAM, 2, struct.pack("<H", ident) + self._pack_param(e))]
        if ch == 3 and p[:1] == bytes((crtp.PARAM_MISC_SETBYNAME,)):
            group, name, rest = p[1:].split(b"\0", 2)
            full = f"{group.decode()}.{name.decode()}"
            entry = next((e for e in self.param_toc if e.full == full), None)
            if entry is None or PARAM_TYPE_ID[entry.ctype] != rest[0]:
                err = ENOENT
            else:
                (value,) = struct.unpack_from("<" + PARAM_FMT[entry.ctype], rest, 1)
                self._set_param(full, value)
                err = 0
            reply = bytes((crtp.PARAM_MISC_SETBYNAME,)) + p[1 : len(group) + len(name) + 3]
            return [crtp.packet(crtp.PORT_PARAM, 3, reply + bytes((err,)))]
        return []

    def _pack_param(self, e: TocEntry) -> bytes:
        fmt = PARAM_FMT[e.ctype]
        v = self.params[e.full]
        return struct.pack("<" + fmt, float(v) if fmt == "f" else int(v))

    def _set_param(self, full: str, value: float) -> None:
        self.params[full] = value
        self.counters["param_writes"] += 1
        setter = getattr(self.flapper, "set_param", None)
        if setter is not None:
            setter(full, value)

    # --- log ------------------------------------------------------------------------------------

    def _log(self, ch: int, p: bytes, now: float) -> list[bytes]:
        if ch == 0:
            return self._toc_reply(crtp.PORT_LOG, self.log_toc, p, lambda e: LOG_TYPE_ID[e.ctype])
        if ch != 1:
            return []
        cmd = p[0]
        if cmd == LOG_RESET:
            self._blocks.clear()
            return [crtp.packet(crtp.PORT_LOG, 1, bytes((LOG_RESET, 0, 0)))]
        bid = p[1]
        err = 0
        if cmd in (LOG_CREATE_BLOCK_V2, LOG_APPEND_BLOCK_V2):
            if cmd == LOG_CREATE_BLOCK_V2 and bid in self._blocks:
                err = EEXIST
            elif cmd == LOG_APPEND_BLOCK_V2 and bid not in self._blocks:
                err = ENOENT
            else:
                block = self._blocks.setdefault(bid, _LogBlock(bid, []))
                for i in range(2, len(p) - 2, 3):
                    ident = struct.unpack_from("<H", p, i + 1)[0]
                    if ident >= len(self.log_toc):
                        err = ENOENT
                        break
                    block.vars.append((ident, p[i] & 0x0F))
                size = sum(struct.calcsize("<" + LOG_TYPES[t]) for _, t in block.vars)
                if size > crtp.MAX_PAYLOAD - 4:
                    err = E2BIG
                    del self._blocks[bid]
        elif cmd in (LOG_CREATE_BLOCK, LOG_APPEND_BLOCK):
            err = ENOEXEC  # V1 ids are not served (protocol ≥ 4 uses V2)
        elif cmd == LOG_START:
            if bid in self._blocks:
                b = self._blocks[bid]
                b.period_s, b.running, b.next_s = max(p[2], 1) * 0.01, True, now
            else:
                err = ENOENT
        elif cmd == LOG_STOP:
            if bid in self._blocks:
                self._blocks[bid].running = False
            else:
                err = ENOENT
        elif cmd == LOG_DELETE_BLOCK:
            err = 0 if self._blocks.pop(bid, None) else ENOENT
        else:
            err = ENOEXEC
        return [crtp.packet(crtp.PORT_LOG, 1, bytes((cmd, bid, err)))]

    def _log_value(self, full: str) -> float:
        f = self.flapper
        est = getattr(f, "estimate_position", None)
        if est is None:
            est = f.position
        if full == "stateEstimate.x":
            return float(est[0])
        if full == "stateEstimate.y":
            return float(est[1])
        if full == "stateEstimate.z":
            return float(est[2])
        if full == "stateEstimate.yaw":
            eyaw = getattr(f, "estimate_yaw", None)
            if eyaw is not None:
                return math.degrees(eyaw)
            q = np.asarray(f.quaternion, dtype=float)
            x, y, z, w = q
            return math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
        if full == "pm.vbat":
            return float(getattr(f, "battery_v", 4.0))
        if full == "supervisor.info":
            return float(self._bitfield())
        return 0.0  # pragma: no cover - every TOC entry is handled above

    def _log_data(self, b: _LogBlock, now: float) -> bytes:
        ms = int((now - self._boot_s) * 1000) & 0xFFFFFF
        out = bytearray((b.ident, ms & 0xFF, (ms >> 8) & 0xFF, (ms >> 16) & 0xFF))
        for ident, t in b.vars:
            fmt = LOG_TYPES[t]
            v = self._log_value(self.log_toc[ident].full)
            out += struct.pack("<" + fmt, v if fmt in "fe" else int(v))
        return crtp.packet(crtp.PORT_LOG, 2, bytes(out))

    # --- flight ---------------------------------------------------------------------------------

    def _commander_generic(self, ch: int, p: bytes, now: float) -> list[bytes]:
        f = self.flapper
        _require_finite(p[1:17] if ch == 0 else b"")
        if ch == 1:
            if p[0] == crtp.META_NOTIFY_SETPOINT_STOP:
                (_, remain) = struct.unpack("<BI", p[:5])
                f.notify_setpoint_stop(remain_valid_ms=remain)
            return []
        kind = p[0]
        if kind == crtp.TYPE_STOP:
            f.setpoint_stop()
        elif kind == crtp.TYPE_POSITION:
            _, x, y, z, yaw = struct.unpack("<Bffff", p[:17])
            f.setpoint_position(x, y, z, yaw)
        elif kind == crtp.TYPE_VELOCITY_WORLD:
            _, vx, vy, vz, rate = struct.unpack("<Bffff", p[:17])
            f.setpoint_velocity_world(vx, vy, vz, rate)
        elif kind == crtp.TYPE_HOVER:
            _, vx, vy, rate, z = struct.unpack("<Bffff", p[:17])
            f.setpoint_hover(vx, vy, rate, z)
        else:
            self.counters["rx_unknown"] += 1
            return []
        self.counters["setpoints"] += 1
        self.last_command_s = now
        return []

    def _commander_legacy(self, ch: int, p: bytes, now: float) -> list[bytes]:
        _, _, _, thrust = struct.unpack("<fffH", p[:14])
        if thrust == 0:  # what cflib's close_link sends: motors idle
            self.flapper.setpoint_stop()
        else:
            self.counters["rx_unknown"] += 1  # attitude/thrust flight is not simulated
        return []

    def _localization(self, ch: int, p: bytes, now: float) -> list[bytes]:
        if ch == 1 and p[0] == crtp.LOC_EXT_POSE:
            vals = struct.unpack("<Bfffffff", p[:29])
            _require_finite(p[1:29])
            self.flapper.external_pose(np.array(vals[1:4]), np.array(vals[4:8]))
            self.counters["extpose"] += 1
            self.extpose_times.append(now)
            if len(self.extpose_times) > 4096:
                del self.extpose_times[:2048]
        elif ch == 1 and p[0] in (crtp.SUP_EMERGENCY_STOP, crtp.SUP_EMERGENCY_STOP_WATCHDOG):
            # legacy (protocol < 12) location of the same two commands
            return self._supervisor(1, p[:1], now)
        else:
            self.counters["rx_unknown"] += 1
        return []

    def _high_level(self, ch: int, p: bytes, now: float) -> list[bytes]:
        f = self.flapper
        cmd = p[0]
        floats = {crtp.HL_GO_TO: p[3:23], crtp.HL_GO_TO_2: p[4:24]}.get(cmd, p[2:10] + p[11:15])
        _require_finite(floats)
        if cmd in (crtp.HL_TAKEOFF_2, crtp.HL_LAND_2):
            _, _, height, yaw, use_current, duration = struct.unpack("<BBff?f", p[:15])
            go = f.hl_takeoff if cmd == crtp.HL_TAKEOFF_2 else f.hl_land
            go(height, duration, yaw_rad=None if use_current else yaw)
        elif cmd == crtp.HL_STOP:
            f.hl_stop()
        elif cmd == crtp.HL_GO_TO_2:
            _, _, rel, _linear, x, y, z, yaw, duration = struct.unpack("<BBBBfffff", p[:24])
            f.hl_goto(x, y, z, yaw, duration, relative=bool(rel))
        elif cmd == crtp.HL_GO_TO:
            _, _, rel, x, y, z, yaw, duration = struct.unpack("<BBBfffff", p[:23])
            f.hl_goto(x, y, z, yaw, duration, relative=bool(rel))
        else:
            self.counters["rx_unknown"] += 1
            return []
        self.counters["hl_commands"] += 1
        self.last_command_s = now
        return []

    def _bitfield(self) -> int:
        f = self.flapper
        locked = bool(getattr(f, "locked", False))
        armed = bool(getattr(f, "armed", False))
        bits = 0 if locked else 1  # can be armed
        bits |= crtp.SUP_BIT_ARMED if armed else 0
        bits |= crtp.SUP_BIT_CAN_FLY if armed and not locked else 0
        bits |= crtp.SUP_BIT_FLYING if getattr(f, "flying", False) else 0
        bits |= crtp.SUP_BIT_LOCKED if locked else 0
        return bits

    def _supervisor(self, ch: int, p: bytes, now: float) -> list[bytes]:
        f = self.flapper
        cmd = p[0]
        if ch == 0 and cmd == crtp.SUP_GET_STATE_BITFIELD:
            reply = bytes((0x80 | cmd,)) + self._bitfield().to_bytes(2, "little")
            return [crtp.packet(crtp.PORT_SUPERVISOR, 0, reply)]
        if ch != 1:
            return []
        if cmd == crtp.SUP_ARM:
            f.arm(bool(p[1]))
            ok = bool(getattr(f, "armed", p[1])) == bool(p[1])
            reply = bytes((0x80 | cmd, int(ok), int(bool(getattr(f, "armed", False)))))
            return [crtp.packet(crtp.PORT_SUPERVISOR, 1, reply)]
        if cmd == crtp.SUP_EMERGENCY_STOP:
            f.emergency_stop()
        elif cmd == crtp.SUP_EMERGENCY_STOP_WATCHDOG:
            self._watchdog_last_s = now
        elif cmd == crtp.SUP_RECOVER:
            return [crtp.packet(crtp.PORT_SUPERVISOR, 1, bytes((0x80 | cmd, 0, 0)))]
        else:
            self.counters["rx_unknown"] += 1
        return []

    _handlers: ClassVar[dict[int, Callable[..., list[bytes]]]] = {
        crtp.PORT_LINKCTRL: _linkctrl,
        crtp.PORT_PLATFORM: _platform,
        crtp.PORT_MEM: _mem,
        crtp.PORT_PARAM: _param,
        crtp.PORT_LOG: _log,
        crtp.PORT_COMMANDER_GENERIC: _commander_generic,
        crtp.PORT_COMMANDER: _commander_legacy,
        crtp.PORT_LOCALIZATION: _localization,
        crtp.PORT_SETPOINT_HL: _high_level,
        crtp.PORT_SUPERVISOR: _supervisor,
    }

    def stats(self) -> dict[str, Any]:
        return dict(self.counters, params=dict(self.params), blocks=len(self._blocks))


# --- asyncio UDP server ---------------------------------------------------------------------


class CrtpServer:
    """A CrtpVehicle on a UDP socket: replies go to the sender; periodic data to the last client.

    `clock()` gives the vehicle's time; `advance(t)`, when given, steps the
    simulation to `t` before each datagram and poll (standalone real-time use).
    Each datagram reaches the vehicle at the time the kernel received it
    (`sim.stamped_udp`), so a stalled world catching up hears it when it came.
    `silent` (True: neither receive nor answer) stands in for radio silence.
    """

    def __init__(
        self,
        vehicle: CrtpVehicle,
        clock: Callable[[], float] = time.monotonic,
        advance: Callable[[float], None] | None = None,
        poll_period_s: float = 0.005,
    ) -> None:
        self.vehicle = vehicle
        self.clock = clock
        self.advance = advance
        self.poll_period_s = poll_period_s
        self.udp: StampedUdp | None = None
        self.client: tuple[str, int] | None = None
        self.silent = False  # True: neither receive nor answer (radio silence)
        self._task: asyncio.Task[None] | None = None
        self._last_now = -math.inf  # the latest time the vehicle was given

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
        if self.silent:
            return
        now = self.clock() if now is None else now
        self._last_now = now
        if self.advance is not None:
            self.advance(now)
        self.client = addr
        for reply in self.vehicle.receive(data, now):
            self._send(reply, addr)

    def _send(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.udp is not None and not self.silent:
            self.udp.sendto(data, addr)

    async def _poll_loop(self) -> None:
        due = time.monotonic()
        while True:
            due += self.poll_period_s
            await asyncio.sleep(max(0.0, due - time.monotonic()))
            now = self.clock()
            if self.advance is not None:
                self.advance(now)  # delivers what waited, at its arrival times, first
            self._last_now = now
            out = self.vehicle.poll(now)
            if self.client is not None:
                for d in out:
                    self._send(d, self.client)

    async def start(self, host: str = "127.0.0.1", port: int = 0) -> CrtpServer:
        self.udp = StampedUdp(host, port)
        asyncio.get_running_loop().add_reader(self.udp.fileno(), self.receive_pending)
        self._task = asyncio.create_task(self._poll_loop(), name="crtp-vehicle-poll")
        return self

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self.udp is not None:
            asyncio.get_running_loop().remove_reader(self.udp.fileno())
            self.udp.close()
            self.udp = None

    async def __aenter__(self) -> CrtpServer:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()


async def serve_crtp(
    vehicle: CrtpVehicle,
    host: str = "127.0.0.1",
    port: int = 19850,
    clock: Callable[[], float] = time.monotonic,
    advance: Callable[[float], None] | None = None,
) -> CrtpServer:
    """Serve `vehicle` on UDP host:port (0: any free port); `await server.close()` stops it."""
    return await CrtpServer(vehicle, clock, advance).start(host, port)
