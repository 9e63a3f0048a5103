"""The simulated Crazyflie endpoint, driven by the sans-IO CrtpProtocol on simulated time."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from cflib.crazyflie.log import LogTocElement
from cflib.crazyflie.param import ParamTocElement
from hypothesis import given, settings
from hypothesis import strategies as st

from falconryd.config import Config
from falconryd.radio import crtp
from falconryd.radio.crtp import CrtpProtocol, crazyflie_params
from falconryd.setpoint import ActionKind, RadioAction, Setpoint, SetpointKind
from falconryd.sim.crtp_vehicle import CrtpVehicle
from falconryd.sim.flapper import Flapper


class Link:
    """Protocol ↔ vehicle in lockstep: every packet really encoded and decoded, no sockets."""

    def __init__(self, seed: int = 1) -> None:
        self.flapper = Flapper(seed=seed)
        self.vehicle = CrtpVehicle(self.flapper)
        self.proto = CrtpProtocol(pose_rate_hz=100.0)
        self.t = 0.0
        self.polling = True  # False: the PC goes quiet (nothing from `poll`)
        self.keepalive = False  # True: feed the supervisor's emergency-stop watchdog

    def send(self, packets: list[bytes]) -> None:
        for d in packets:
            for r in self.vehicle.receive(d, self.t):
                self.proto.receive(r, self.t)

    def run(self, until: float, each=None, dt: float = 0.01) -> None:
        while self.t < until - 1e-9:
            self.t = round(self.t + dt, 6)
            self.flapper.step_to(self.t)
            f = self.flapper
            self.send(self.proto.pose(f.position, f.quaternion, self.t, self.t))
            if each is not None:
                each(self)
            if self.polling:
                self.send(self.proto.poll(self.t))
                if self.keepalive:
                    self.send([crtp.supervisor_watchdog()])
            for r in self.vehicle.poll(self.t):
                self.proto.receive(r, self.t)

    def act(self, kind: ActionKind, **kw) -> None:
        self.send(self.proto.action(RadioAction(kind, **kw), self.t))


@pytest.fixture
def link() -> Link:
    lk = Link()
    lk.send(
        lk.proto.configure(
            {p.name: p.value for p in crazyflie_params(Config().radio.crazyflie)}, 0.0
        )
    )
    lk.send(lk.proto.start_telemetry(lk.vehicle.log_ids(), 0.0, period_ms=100))
    lk.send(lk.proto.pose(lk.flapper.position, lk.flapper.quaternion, 0.0, 0.0))
    lk.act(ActionKind.ARM)
    return lk


def test_configure_sets_the_flapper_parameters(link: Link) -> None:
    cf = Config().radio.crazyflie
    assert link.vehicle.params["stabilizer.estimator"] == cf.estimator
    assert link.vehicle.params["posCtlPid.xKp"] == pytest.approx(cf.pos_kp_xy)
    assert link.flapper.params_set["pid_attitude.pitch_kp"] == pytest.approx(cf.pitch_kp)
    assert link.flapper.armed


def test_takeoff_setpoints_land(link: Link) -> None:
    link.run(0.1)
    link.act(ActionKind.TAKEOFF, height_m=1.0, duration_s=3.0)
    link.run(4.0)
    f = link.flapper
    assert f.flying and f.position[2] == pytest.approx(1.0, abs=0.1)

    def goal(lk: Link) -> None:
        target = np.array([0.5, 0.0, 1.0])
        lk.send(lk.proto.setpoint(Setpoint(SetpointKind.POSITION, position=target), lk.t))

    link.run(8.0, goal)
    assert f.position[0] == pytest.approx(0.5, abs=0.1)

    def vel(lk: Link) -> None:
        v = np.array([-0.25, 0.0, 0.0])
        lk.send(lk.proto.setpoint(Setpoint(SetpointKind.VELOCITY, velocity=v), lk.t))

    link.run(10.0, vel)
    assert f.velocity[0] < -0.1
    began = f.position.copy()

    def hover(lk: Link) -> None:  # a bare HOVER, as the core sends it
        lk.send(lk.proto.setpoint(Setpoint(SetpointKind.HOVER), lk.t))

    link.run(13.0, hover)
    assert np.linalg.norm(f.velocity) < 0.1  # stopped, close to where the hover began
    assert np.linalg.norm(f.position - began) < 0.25 and f.position[2] > 0.8
    link.act(ActionKind.LAND, height_m=0.0, duration_s=3.0)
    link.run(17.0)
    assert not f.flying and f.position[2] < 0.05 and not f.locked
    # telemetry came back through the log block and the supervisor bitfield
    tel = link.proto.tel
    assert tel.position is not None and np.allclose(tel.position, f.estimate_position, atol=0.05)
    assert tel.battery_v == pytest.approx(f.battery_v, abs=0.1)
    assert tel.state == "armed" and tel.connected
    assert link.vehicle.counters["rx_bad"] == 0


def test_emergency_stop_watchdog_fires_without_keepalive(link: Link) -> None:
    """The simulated firmware: once fed, the supervisor's watchdog cuts 1 s after the last
    keep-alive (falconryd never feeds it; cflib's `send_emergency_stop_watchdog` would)."""
    link.keepalive = True
    link.act(ActionKind.TAKEOFF, height_m=1.0, duration_s=2.0)
    link.run(3.0)  # keep-alives flowing: still flying
    assert link.flapper.flying and not link.flapper.locked
    link.keepalive = False
    link.run(3.9)
    assert not link.flapper.locked
    link.run(4.2)
    assert link.flapper.locked and link.vehicle.counters["watchdog_estops"] == 1


def test_a_pc_silent_in_the_climb_is_ridden_out_then_stopped_at_2_s(link: Link) -> None:
    """The streamed take-off leaves the drone under the commander's watchdog: 1.5 s of
    silence mid-climb is ridden out level (no lock), the climb then goes on; a PC that
    stays silent stops the motors 2 s after its last setpoint, never a hover forever."""
    link.act(ActionKind.TAKEOFF, height_m=1.0, duration_s=2.0)
    link.run(1.0)
    link.polling = False  # frozen mid-climb
    link.run(2.5)
    assert link.flapper.flying and not link.flapper.locked
    link.polling = True
    link.run(5.0)
    assert link.flapper.position[2] == pytest.approx(1.0, abs=0.1) and not link.flapper.locked
    link.polling = False  # the PC dies at the top
    link.run(6.9)
    assert link.flapper.flying and not link.flapper.locked
    link.run(7.2)
    assert link.flapper.locked and link.vehicle.counters["watchdog_estops"] == 0


def test_setpoint_watchdog_locks_after_2_s(link: Link) -> None:
    link.act(ActionKind.TAKEOFF, height_m=1.0, duration_s=2.0)
    link.run(2.5)

    def hold(lk: Link) -> None:
        sp = Setpoint(SetpointKind.POSITION, position=np.array([0.0, 0.0, 1.0]))
        lk.send(lk.proto.setpoint(sp, lk.t))

    link.run(3.0, hold)
    link.run(4.9)  # stream stopped at 3.0 (no notify): level-out, not yet locked
    assert not link.flapper.locked
    link.run(5.2)
    assert link.flapper.locked


def test_emergency_stop_and_supervisor_state(link: Link) -> None:
    link.act(ActionKind.TAKEOFF, height_m=1.0, duration_s=2.0)
    link.run(2.0)
    assert link.proto.tel.state == "flying"
    link.send([crtp.supervisor_emergency_stop()])
    link.run(2.5)
    assert link.flapper.locked and link.proto.tel.state == "locked"


def test_arm_reply() -> None:
    veh = CrtpVehicle(Flapper())
    (reply,) = veh.receive(crtp.supervisor_arm(True), 0.0)
    assert reply == crtp.packet(crtp.PORT_SUPERVISOR, 1, bytes((0x81, 1, 1)))


def test_tocs_decode_with_cflib_elements() -> None:
    veh = CrtpVehicle(Flapper())
    for port, toc, cls in (
        (crtp.PORT_PARAM, veh.param_toc, ParamTocElement),
        (crtp.PORT_LOG, veh.log_toc, LogTocElement),
    ):
        (info,) = veh.receive(crtp.packet(port, 0, bytes((3,))), 0.0)
        n, crc = struct.unpack_from("<HI", info, 2)
        assert n == len(toc) and crc != 0
        for i in range(n):
            (item,) = veh.receive(crtp.packet(port, 0, bytes((2, i, 0))), 0.0)
            el = cls(struct.unpack_from("<H", item, 2)[0], item[4:])
            assert f"{el.group}.{el.name}" == toc[i].full and el.ident == i
    assert "locSrv.extQuatStdDev" in [e.full for e in veh.param_toc]


@settings(max_examples=300, deadline=None)
@given(st.binary(min_size=0, max_size=40))
def test_garbage_is_survived(data: bytes) -> None:
    veh = CrtpVehicle(Flapper())
    replies = veh.receive(data, 0.0)
    assert all(1 <= len(r) <= 31 for r in replies)
    veh.poll(0.1)


def test_probe_and_unknown_port_are_counted() -> None:
    veh = CrtpVehicle(Flapper())
    assert veh.receive(b"\xff", 0.0) == [b"\xff"]
    assert veh.receive(crtp.packet(0xA, 0, b"\x01"), 0.0) == []
    assert veh.receive(crtp.packet(crtp.PORT_COMMANDER_GENERIC, 0, b"\x07\x00"), 0.0) == []
    assert veh.counters["rx_unknown"] == 1 and veh.counters["rx_bad"] == 1
