"""The backend registry and the one RadioProtocol shape both protocols share."""

from __future__ import annotations

import inspect

import numpy as np
import pytest

from falconryd.config import Config, replace
from falconryd.errors import BackendError
from falconryd.radio.base import BACKEND_ROWS, BACKENDS, RadioProtocol, backend_row
from falconryd.setpoint import Setpoint, SetpointKind

METHODS = [
    name
    for name, member in inspect.getmembers(RadioProtocol)
    if callable(member) and not name.startswith("_")
]


@pytest.mark.parametrize("row", BACKEND_ROWS, ids=lambda r: r.name)
def test_each_protocol_has_the_one_shape(row) -> None:
    cls = row.protocol_class()
    assert {"setpoint", "pose", "action", "poll", "next_deadline", "telemetry"} <= set(METHODS)
    for name in METHODS:
        want = list(inspect.signature(getattr(RadioProtocol, name)).parameters)
        got = list(inspect.signature(getattr(cls, name)).parameters)
        assert got[: len(want)] == want, (row.name, name)
    proto = cls.from_settings(Config().radio)
    assert callable(proto.telemetry) and proto.telemetry().connected is False


def test_schemes_pick_rows_and_unknown_ones_are_named() -> None:
    assert backend_row("radio://0/80/2M/E7E7E7E7E7").name == "crazyradio"
    assert backend_row("udp://127.0.0.1:19850").name == "crazyradio"
    assert backend_row("mavlink+udp://127.0.0.1:14540").name == "mavlink"
    assert set(BACKENDS) == {s for r in BACKEND_ROWS for s in r.schemes}
    with pytest.raises(BackendError, match="unknown scheme 'tcp'"):
        backend_row("tcp://x:1")


def test_pose_rate_and_gate_gain_come_from_the_row_and_the_protocol() -> None:
    cfg = replace(Config(), **{"radio.crazyflie.pos_kp_xy": 1.7, "radio.mavlink_pose_rate_hz": 40})
    crtp, mav = (BACKENDS[s] for s in ("udp", "mavlink+udp"))
    assert crtp.pose_rate_hz(cfg.radio) == cfg.radio.pose_rate_hz
    assert mav.pose_rate_hz(cfg.radio) == 40
    assert crtp.protocol_class().from_settings(cfg.radio).position_gain_per_s == 1.7
    # The Crazyflie's posCtlPid gain is no business of a MAVLink vehicle's gate.
    assert mav.protocol_class().from_settings(cfg.radio).position_gain_per_s == 1.0
    assert "posCtlPid.xKp" in crtp.params(cfg.radio) and "EKF2_EVP_NOISE" in mav.params(cfg.radio)


@pytest.mark.parametrize("row", BACKEND_ROWS, ids=lambda r: r.name)
def test_next_deadline_moves_on_after_each_poll(row) -> None:
    # The drivers poll exactly when the protocol asks: that must never be a busy loop.
    proto = row.protocol_class().from_settings(Config().radio)
    proto.setpoint(Setpoint(SetpointKind.POSITION, position=np.array([0.0, 0.0, 1.0])), 0.0)
    now, polls = 0.0, 0
    while now < 5.0:
        proto.poll(now)
        polls += 1
        nxt = proto.next_deadline()
        assert nxt > now, (row.name, now, nxt)
        now = nxt
    # a keep-alive, uplink-probe (CRTP 20 Hz) or heartbeat rate, not a spin
    assert polls < 5.0 * 25
