"""CrazyradioBackend on real cflib, through its udp:// driver, against the simulated Crazyflie."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from falconryd.config import Config, replace
from falconryd.errors import BackendError
from falconryd.radio.base import open_backend
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, SetpointKind
from falconryd.sim.crtp_vehicle import CrtpVehicle, serve_crtp
from falconryd.sim.flapper import Flapper

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

ROOT = Path(__file__).resolve().parents[1]


class Sim:
    """A Flapper stepped in real time by the CRTP server that serves it."""

    def __init__(self) -> None:
        self.flapper = Flapper(seed=3)
        self.vehicle = CrtpVehicle(self.flapper)
        self.t0 = time.monotonic()
        self.server = None

    def clock(self) -> float:
        return time.monotonic() - self.t0

    async def start(self):
        self.server = await serve_crtp(
            self.vehicle, port=0, clock=self.clock, advance=self.flapper.step_to
        )
        return self

    def settings(self, tmp_path: Path, **over):
        host, port = self.server.address
        keys = {
            "radio.uri": f"udp://{host}:{port}",
            "radio.toc_cache_dir": str(tmp_path / "toc"),
            "radio.connect_timeout_s": 5.0,
        }
        keys.update(over)
        return replace(Config(), **keys).radio


@pytest.fixture
async def sim():
    s = await Sim().start()
    yield s
    await s.server.close()


async def _mocap(backend, flapper: Flapper, rate_hz: float = 120.0) -> None:
    """Stand-in for the mocap loop: the drone's true pose at the mocap rate."""
    period = 1.0 / rate_hz
    due = time.monotonic()
    while True:
        backend.send_pose(flapper.position, flapper.quaternion, time.monotonic())
        due += period
        await asyncio.sleep(max(0.0, due - time.monotonic()))


async def test_connect_configure_and_toc_cache(sim: Sim, tmp_path: Path) -> None:
    settings = sim.settings(tmp_path)
    t0 = time.monotonic()
    async with open_backend(settings.uri, settings) as b:
        assert time.monotonic() - t0 < 8.0  # well inside the 10 s connect timeout
        assert b.telemetry().connected
        for _ in range(50):  # telemetry log block at 10 Hz
            if b.telemetry().battery_v is not None:
                break
            await asyncio.sleep(0.02)
        assert b.telemetry().battery_v == pytest.approx(sim.flapper.battery_v, abs=0.05)
        with pytest.raises(BackendError, match="non-finite"):
            b.send_setpoint(Setpoint(SetpointKind.POSITION, position=np.array([np.nan, 0, 1])))
    with pytest.raises(BackendError, match="not connected"):
        b.send_pose(np.zeros(3), np.array([0.0, 0.0, 0.0, 1.0]), 0.0)
    cf = Config().radio.crazyflie
    assert sim.vehicle.params["stabilizer.estimator"] == cf.estimator
    assert sim.flapper.params_set["posCtlPid.xKp"] == pytest.approx(cf.pos_kp_xy)
    assert sim.vehicle.params["locSrv.extQuatStdDev"] == pytest.approx(cf.ext_quat_std_dev)
    assert len(list((tmp_path / "toc").glob("*.json"))) == 2  # log + param TOCs cached
    toc_reads = sim.vehicle.counters["rx"]
    async with open_backend(settings.uri, settings):
        pass
    # the second connection read the TOCs from the cache: far fewer packets
    assert sim.vehicle.counters["rx"] - toc_reads < toc_reads


@pytest.mark.realtime
async def test_fly_takeoff_setpoints_land(sim: Sim, tmp_path: Path) -> None:
    settings = sim.settings(tmp_path, **{"radio.pose_rate_hz": 50.0})
    f = sim.flapper
    async with open_backend(settings.uri, settings) as b:
        mocap = asyncio.create_task(_mocap(b, f))
        await b.perform(RadioAction(ActionKind.ARM))
        await asyncio.sleep(0.1)
        assert f.armed
        n0, t0 = sim.vehicle.counters["extpose"], time.monotonic()
        await b.perform(RadioAction(ActionKind.TAKEOFF, height_m=0.6, duration_s=1.5))
        await asyncio.sleep(1.8)
        rate = (sim.vehicle.counters["extpose"] - n0) / (time.monotonic() - t0)
        assert f.flying and f.position[2] == pytest.approx(0.6, abs=0.1)
        target = np.array([0.3, 0.0, 0.6])
        for _ in range(100):  # 2 s of position setpoints at 50 Hz
            b.send_setpoint(Setpoint(SetpointKind.POSITION, position=target))
            await asyncio.sleep(0.02)
        assert f.position[0] > 0.15  # on its way (position mode lags ~1/Kp)
        assert f.setpoint_source == "crtp"
        await b.perform(RadioAction(ActionKind.LAND, height_m=0.0, duration_s=1.5))
        await asyncio.sleep(2.2)
        assert not f.flying and f.position[2] < 0.05 and not f.locked
        tel = b.telemetry()
        assert tel.connected and tel.state == "armed"
        assert np.allclose(tel.position, f.estimate_position, atol=0.05)
        mocap.cancel()
        await asyncio.sleep(0.05)
        sent = b.telemetry().counters["poses_sent"]
    # mocap at 120 Hz, forwarded at pose_rate_hz, reaching the estimator (the sender keeps
    # only the newest pose, so a busy moment may replace one or two)
    # (the exact decimation is checked on simulated time in test_crtp_golden; here a loaded
    # machine may starve the 120 Hz feeder: only "never above the rate" is a wall-clock fact)
    assert 5 <= rate <= 51
    assert 0.9 * sent <= sim.vehicle.counters["extpose"] <= sent
    assert sim.clock() - f.last_pose_t < 3.0
    assert sim.vehicle.counters["rx_bad"] == 0


async def test_emergency_stop_goes_first(sim: Sim, tmp_path: Path) -> None:
    settings = sim.settings(tmp_path)
    f = sim.flapper
    async with open_backend(settings.uri, settings) as b:
        mocap = asyncio.create_task(_mocap(b, f))
        await b.perform(RadioAction(ActionKind.ARM))
        await b.perform(RadioAction(ActionKind.TAKEOFF, height_m=0.5, duration_s=1.0))
        await asyncio.sleep(0.6)
        assert f.flying and not f.locked
        for _ in range(20):  # a burst of setpoints queued behind it must not delay it
            b.send_setpoint(Setpoint(SetpointKind.POSITION, position=np.array([0, 0, 0.5])))
        b.emergency_stop()
        await asyncio.sleep(0.1)
        assert f.locked and not f.armed
        for _ in range(100):
            if b.telemetry().state == "locked":
                break
            await asyncio.sleep(0.02)
        assert b.telemetry().state == "locked"
        mocap.cancel()


async def test_closing_the_link_never_stops_a_flying_drone(sim: Sim, tmp_path: Path) -> None:
    """cflib's close_link sends a zero-thrust setpoint first (motors off, in the air). The
    backend closes links while the drone flies (a reconnect, an exit after an on-board land
    in place): the drone must go on flying, its firmware's watchdog being the dead-man."""
    settings = sim.settings(tmp_path)
    f = sim.flapper
    async with open_backend(settings.uri, settings) as b:
        mocap = asyncio.create_task(_mocap(b, f))
        await asyncio.sleep(0.3)
        await b.perform(RadioAction(ActionKind.ARM))
        await b.perform(RadioAction(ActionKind.TAKEOFF, height_m=0.8, duration_s=1.0))
        end = time.monotonic() + 10.0
        while f.position[2] < 0.5 and time.monotonic() < end:
            await asyncio.sleep(0.05)
        assert f.position[2] >= 0.5, "the streamed take-off never climbed"
        mocap.cancel()
    await asyncio.sleep(0.3)  # under the firmware's 0.5 s level-out
    assert f.motors_on and f.position[2] > 0.4, (f.motors_on, f.position)


async def test_lost_link_noticed_within_1_s(sim: Sim, tmp_path: Path) -> None:
    settings = sim.settings(tmp_path)
    async with open_backend(settings.uri, settings) as b:
        await asyncio.sleep(0.3)
        assert b.telemetry().connected
        sim.server.silent = True  # radio silence
        t0 = time.monotonic()
        while b.telemetry().connected and time.monotonic() - t0 < 2.0:
            await asyncio.sleep(0.01)
        noticed = time.monotonic() - t0
        assert noticed <= 1.0
        tel = b.telemetry()
        assert tel.state == "link lost" and "link lost" in (tel.last_error or "")
        with pytest.raises(BackendError, match="down"):
            await b.perform(RadioAction(ActionKind.TAKEOFF, height_m=1.0, duration_s=3.0))
        sim.server.silent = False  # the link comes back
        await asyncio.sleep(0.5)
        assert b.telemetry().connected


async def test_connect_timeout_on_a_silent_peer(tmp_path: Path) -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        port = silent.getsockname()[1]
        settings = replace(
            Config(),
            **{
                "radio.uri": f"udp://127.0.0.1:{port}",
                "radio.connect_timeout_s": 0.5,
                "radio.toc_cache_dir": None,
            },
        ).radio
        t0 = time.monotonic()
        with pytest.raises(BackendError, match=r"no Crazyflie answered within 0.5 s"):
            async with open_backend(settings.uri, settings):
                pass
        # 0.5 s timeout + closing cflib's link (its udp receive thread polls at 1 s); well
        # under the 10 s default, with room for a loaded machine
        assert time.monotonic() - t0 < 8.0


def test_missing_cflib_is_a_clear_error() -> None:
    code = (
        "import sys; sys.modules['cflib'] = None\n"
        "from falconryd.radio.base import backend_class\n"
        "from falconryd.errors import BackendError\n"
        "try:\n"
        "    backend_class('radio://0/80/2M/E7E7E7E7E7')\n"
        "except BackendError as e:\n"
        "    print(e)\n"
    )
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60
    )
    assert out.returncode == 0, out.stderr
    assert "needs cflib" in out.stdout and "falconryd[crazyradio]" in out.stdout


NO_DONGLE = """
import sys
import cflib.drivers.crazyradio as cr
cr._find_devices = lambda *a, **k: []  # the USB bus, made certain: no Crazyradio on it
from falconryd.cli import main
sys.exit(main(sys.argv[1:]))
"""


def test_no_dongle_is_one_line_no_crazyflie_answered(tmp_path: Path) -> None:
    """`falconryd run` with radio:// and no Crazyradio: one line that says so, no tracebacks."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as nowhere:
        nowhere.bind(("127.0.0.1", 0))
        cfg = tmp_path / "falconryd.yaml"
        cfg.write_text(
            f"""
mocap: {{server_address: 127.0.0.1, command_port: {nowhere.getsockname()[1]}, multicast: false}}
radio: {{uri: "radio://0/80/2M/E7E7E7E7E7", connect_timeout_s: 5.0, toc_cache_dir: null}}
daemon: {{control_socket: {tmp_path / "control.sock"}, flightlog_dir: {tmp_path / "flights"}}}
"""
        )
        env = {k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "JOURNAL_STREAM")}
        r = subprocess.run(
            [sys.executable, "-c", NO_DONGLE, "run", "--config", str(cfg)],
            capture_output=True, text=True, timeout=120, env={**env, "HOME": str(tmp_path)},
        )  # fmt: skip
    out = r.stdout + r.stderr
    assert r.returncode == 1, out[-3000:]
    assert "Traceback" not in out and "Cannot find a Crazyradio Dongle\n" not in out, out[-3000:]
    failed = [ln for ln in out.splitlines() if "no Crazyflie answered" in ln]
    assert len(failed) == 1, out[-3000:]
    assert failed[0].endswith(
        "radio.uri 'radio://0/80/2M/E7E7E7E7E7': no Crazyflie answered: "
        "no Crazyradio dongle found (is it plugged in, and may this user open it?)"
    ), failed[0]


def test_an_action_supersedes_the_setpoint_still_queued_before_it() -> None:
    # The sender sends actions before streams: a setpoint computed before a stop, still
    # queued, would otherwise go out after it and start the motors again on the palm.
    from falconryd.radio.base import Lane
    from falconryd.radio.crazyradio import CrazyradioBackend, _Sender
    from falconryd.radio.crtp import stop_setpoint

    sent: list[bytes] = []
    sender = _Sender(sent.append)
    backend = CrazyradioBackend.__new__(CrazyradioBackend)  # only its transmit() lane rule
    backend._sender, backend._closed, backend.trace = sender, False, None
    backend.transmit(b"\x30setpoint", Lane.SETPOINT)
    backend.transmit(b"\x20poll", Lane.ORDERED)  # a poll leaves the stream alone
    backend.transmit(stop_setpoint(), Lane.ACTION)
    sender.start()
    deadline = time.monotonic() + 5.0
    while len(sent) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    sender.stop()
    sender.join(2.0)
    assert sent == [b"\x20poll", stop_setpoint()]
    # a setpoint queued after the action goes out (flight resumes only by a new command)
    sent.clear()
    again = _Sender(sent.append)
    backend._sender = again
    backend.transmit(stop_setpoint(), Lane.ACTION)
    backend.transmit(b"\x30next", Lane.SETPOINT)
    again.start()
    deadline = time.monotonic() + 5.0
    while len(sent) < 2 and time.monotonic() < deadline:
        time.sleep(0.01)
    again.stop()
    again.join(2.0)
    assert sent == [stop_setpoint(), b"\x30next"]
