"""`falconryd console`: the operator's full-screen view, with single-key commands.

    space  EMERGENCY STOP (at once, no confirmation)
    l      land where it is
    s      start — asks to confirm with y (any other key cancels)
    q      quit the console (the daemon goes on)

The screen shows what `falconryd status` returns (state, gesture, distances,
link, battery, bodies, pre-flight checklist when the daemon reports one, last
fault, interventions, recent events) plus speeds estimated from successive
drone positions, refreshed every REFRESH_S. Status is polled on a thread of
its own, so a slow reply never delays a key: the e-stop request goes out the
moment the key is read (bench/console_estop.py measures key → daemon).

`render()` is pure (status in, lines out); `Console` holds the key logic and
takes the request function, so both are tested without a terminal.
"""

from __future__ import annotations

import argparse
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from falconryd.control import ControlError, request
from falconryd.errors import FalconrydError

REFRESH_S = 0.1  # 10 Hz (the issue asks ≥ 5 Hz)
CONFIRM_S = 5.0  # a start not confirmed within this is cancelled
ESTOP_TIMEOUT_S = 1.0
KEY_HELP = "[space] E-STOP   [l] land   [s] start (confirm y)   [q] quit console"

Requester = Callable[..., dict[str, Any]]


@dataclass
class Motion:
    """Drone speed and closing speed from successive statuses (the daemon's clock)."""

    last: tuple[float, list[float], float | None] | None = None
    speed: float | None = None
    closing: float | None = None

    def update(self, st: dict[str, Any]) -> None:
        up = (st.get("daemon") or {}).get("uptime_s")
        pos = ((st.get("bodies") or {}).get("drone") or {}).get("position")
        r = (st.get("distances") or {}).get("r_drone_chest_m")
        if not isinstance(up, (int, float)) or not isinstance(pos, list) or len(pos) != 3:
            self.last = None
            self.speed = self.closing = None
            return
        if self.last is not None and up - self.last[0] > 0.02:
            dt = up - self.last[0]
            self.speed = math.dist(pos, self.last[1]) / dt
            self.closing = None if r is None or self.last[2] is None else (self.last[2] - r) / dt
            self.last = (up, pos, r)
        elif self.last is None:
            self.last = (up, pos, r)


@dataclass
class UiState:
    """What the console itself shows beside the status: replies, the confirm prompt."""

    message: str = ""
    alert: bool = False
    confirm_until: float | None = None
    estops: list[float] = field(default_factory=list)  # round trips (s) of the e-stops sent


def _num(v: Any, unit: str, fmt: str = ".2f") -> str:
    return f"{v:{fmt}} {unit}" if isinstance(v, (int, float)) and math.isfinite(v) else "—"


def _checklist(st: dict[str, Any]) -> list[str]:
    items = st.get("preflight") or st.get("checklist")
    if not items:
        return ["PRE-FLIGHT  (the daemon reports no checklist)"]
    if isinstance(items, dict):
        items = [{"name": k, **(v if isinstance(v, dict) else {"ok": v})} for k, v in items.items()]
    out = ["PRE-FLIGHT"]
    for it in items:
        if isinstance(it, dict):
            mark = "ok " if it.get("ok") else "NO "
            detail = f" — {it['detail']}" if it.get("detail") else ""
            out.append(f"  [{mark}] {it.get('name', '?')}{detail}")
        else:
            out.append(f"  {it}")
    return out


def render(
    st: dict[str, Any] | None, ui: UiState, motion: Motion, *, socket: str, error: str = ""
) -> list[str]:
    """The screen's lines for status `st` (None: no daemon reached yet)."""
    head = f"falconryd console — {socket}   {time.strftime('%H:%M:%S')}"
    lines = [head, ""]
    if st is None:
        lines += [f"DAEMON NOT REACHABLE: {error or 'waiting for the first status'}", ""]
    else:
        d = st.get("daemon") or {}
        ready = (
            "ready"
            if d.get("ready")
            else "NOT READY: waiting for " + " and ".join(d.get("waiting_for") or ["?"])
        )
        if d.get("stopping"):
            ready = f"STOPPING ({d['stopping']})"
        lines.append(
            f"STATE  {str(st.get('state', '?')).upper():<16} gesture {st.get('gesture') or '—':<10}"
            f" domain {st.get('domain') or '—':<8} planner {st.get('planner') or '—':<7}"
            f" failsafe {st.get('failsafe') or '—'}"
        )
        lines.append(f"DAEMON {ready}")
        dist = st.get("distances") or {}
        lines.append(
            f"DISTANCES  chest–palm d {_num(dist.get('d_hand_m'), 'm')}   "
            f"drone–chest r {_num(dist.get('r_drone_chest_m'), 'm')}   "
            f"drone–palm {_num(dist.get('drone_palm_m'), 'm')}"
        )
        lines.append(
            f"SPEEDS     drone {_num(motion.speed, 'm/s')}   "
            f"closing on the chest {_num(motion.closing, 'm/s')}   (from positions)"
        )
        link = st.get("link") or {}
        health = "healthy" if link.get("healthy") else "LOST" if link.get("connected") else "DOWN"
        q = link.get("quality")
        rtt = link.get("rtt_s")
        lines.append(
            f"LINK       {health:<8} quality {_num(q, '', '.0f') if q is not None else '—'}   "
            f"age {_num(link.get('age_s'), 's')}   "
            f"round trip {_num(rtt * 1000 if rtt is not None else None, 'ms', '.0f')}   "
            f"battery {_num(link.get('battery_v'), 'V')}"
        )
        bodies = st.get("bodies") or {}
        parts = []
        for role in ("drone", "palm", "chest"):
            b = bodies.get(role) or {}
            ok = "ok" if b.get("trusted") else "LOST"
            parts.append(f"{role} {ok} {_num(b.get('rate_hz'), 'Hz', '.0f')}")
        lines.append("MOCAP      " + "   ".join(parts))
        lines += _checklist(st)
        fault = st.get("last_fault")
        lines.append(f"LAST FAULT {fault if fault else 'none'}")
        iv = st.get("interventions") or {}
        iv_text = ", ".join(f"{k} {v}" for k, v in iv.items()) if isinstance(iv, dict) else iv
        lines.append(f"INTERVENTIONS {iv_text or 'none'}")
        lines.append("RECENT EVENTS")
        for ev in (st.get("recent_events") or [])[-5:]:
            bits = [f"{k}={v}" for k, v in ev.items() if k not in ("t", "kind")]
            lines.append(f"  {ev.get('kind', '?')}: " + ", ".join(bits))
        if st is not None and error:
            lines.append(f"(status: {error})")
    lines.append("")
    if ui.confirm_until is not None:
        lines.append(">>> START: take off now? press y to confirm, any other key cancels <<<")
    else:
        lines.append(KEY_HELP)
    lines.append(("!! " if ui.alert else "") + ui.message)
    return lines


class Console:
    """Key handling and status polling, independent of the terminal."""

    def __init__(
        self,
        socket: str,
        *,
        send: Requester = request,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.socket = socket
        self.send = send
        self.clock = clock
        self.ui = UiState()
        self.motion = Motion()
        self.status: dict[str, Any] | None = None
        self.error = ""
        self._lock = threading.Lock()

    # -- status (the poller thread)

    def poll(self) -> None:
        try:
            resp = self.send(self.socket, "status", timeout_s=2.0)
        except ControlError as exc:
            with self._lock:
                self.error = str(exc)
                self.status = None
            return
        with self._lock:
            if resp.get("ok"):
                self.status = resp.get("result")
                self.error = ""
                self.motion.update(self.status or {})
            else:
                self.error = str(resp.get("error"))

    def lines(self) -> list[str]:
        with self._lock:
            return render(self.status, self.ui, self.motion, socket=self.socket, error=self.error)

    # -- keys (the terminal's thread)

    def _command(self, cmd: str, timeout_s: float = 5.0) -> None:
        t0 = self.clock()
        try:
            resp = self.send(self.socket, cmd, timeout_s=timeout_s)
        except ControlError as exc:
            self.ui.message, self.ui.alert = f"{cmd} FAILED: {exc}", True
            return
        ms = (self.clock() - t0) * 1e3
        if resp.get("ok"):
            res = resp.get("result") or {}
            if cmd == "estop":
                self.ui.estops.append(ms / 1e3)
                sent = "motors cut" if res.get("sent") else "NOT sent to the drone (no radio)"
                self.ui.message = f"E-STOP: {sent}; daemon answered in {ms:.1f} ms"
                self.ui.alert = not res.get("sent")
            else:
                self.ui.message = f"{cmd}: {res.get('prev')} → {res.get('state')} ({ms:.0f} ms)"
                self.ui.alert = False
        else:
            self.ui.message, self.ui.alert = f"{cmd} refused: {resp.get('error')}", True

    def on_key(self, key: str) -> bool:
        """Handle one key; False when the console should quit."""
        if key == " ":  # first, always: nothing may stand before an e-stop
            self.ui.confirm_until = None
            self._command("estop", ESTOP_TIMEOUT_S)
            return True
        if self.ui.confirm_until is not None:
            pending, self.ui.confirm_until = self.ui.confirm_until, None
            if key in ("y", "Y") and self.clock() <= pending:
                self._command("start")
            else:
                self.ui.message, self.ui.alert = "start cancelled", False
            return True
        if key in ("q", "Q"):
            return False
        if key in ("l", "L"):
            self._command("land")
        elif key in ("s", "S"):
            self.ui.confirm_until = self.clock() + CONFIRM_S
        return True

    def tick(self) -> None:
        """Expire an unanswered start prompt."""
        if self.ui.confirm_until is not None and self.clock() > self.ui.confirm_until:
            self.ui.confirm_until = None
            self.ui.message, self.ui.alert = "start cancelled (not confirmed)", False


def _poller(console: Console, stop: threading.Event) -> None:
    while not stop.is_set():
        t0 = time.monotonic()
        console.poll()
        stop.wait(max(0.0, REFRESH_S - (time.monotonic() - t0)))


def _draw(scr: Any, lines: list[str], alert: bool) -> None:
    import curses

    h, w = scr.getmaxyx()
    scr.erase()
    for y, text in enumerate(lines[: h - 1]):
        attr = 0
        if text.startswith(("!!", "DAEMON NOT", ">>>")) or (y == len(lines) - 1 and alert):
            attr = curses.A_BOLD | curses.A_REVERSE
        elif text.startswith("STATE"):
            attr = curses.A_BOLD
        scr.addnstr(y, 0, text, max(0, w - 1), attr)
    scr.refresh()


def run_console(socket: str) -> int:
    """The full-screen console until `q` (or Ctrl-C)."""
    import curses

    console = Console(socket)
    stop = threading.Event()
    poller = threading.Thread(target=_poller, args=(console, stop), name="status", daemon=True)
    poller.start()

    def main(scr: Any) -> None:
        curses.curs_set(0)
        scr.timeout(round(REFRESH_S * 1000 / 2))  # getch returns at once on a key
        while True:
            _draw(scr, console.lines(), console.ui.alert)
            ch = scr.getch()
            if ch == -1:
                console.tick()
                continue
            if ch == curses.KEY_RESIZE:
                continue
            if not console.on_key(chr(ch) if 0 <= ch < 256 else ""):
                return

    try:
        curses.wrapper(main)
    except KeyboardInterrupt:
        pass
    except curses.error as exc:
        raise FalconrydError(f"the console needs a terminal ({exc})") from None
    finally:
        stop.set()
    return 0


def _console(args: argparse.Namespace) -> int:
    from falconryd.commands.service_cmd import _socket

    return run_console(_socket(args))


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "console", help="full-screen operator console: status, space = e-stop, l, s, q"
    )
    p.add_argument("--socket", metavar="PATH", help="control socket (default from the config)")
    p.add_argument("--config", metavar="FILE", help="read daemon.control_socket from this file")
    p.set_defaults(func=_console)
