"""Daemon and lockstep drive one Station: the same scenario and seed give the same radio commands.

The loopback run is lockstep's world (scenario, seeded link model, simulated
Motive and MAVLink vehicle) behind one real UDP socket, talking to a real
`Daemon`'s transports — its `MocapTransport` and its `MavlinkBackend` on
loopback — and its `_apply` / `_mocap_in` / `_radio_in` glue, on the
simulated clock (the daemon's clock is injected). Between two events the
driver waits until every datagram sent has arrived, so the run is
deterministic. Every radio datagram the Station sent, with its time, must be
the same as in the plain lockstep run, and so must the flight.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

from falconryd.config import Config, replace
from falconryd.daemon import Daemon
from falconryd.radio.base import parse_uri
from falconryd.radio.mavlink import MavlinkBackend
from falconryd.sim.lockstep import CLIENT_ADDR, FLIGHT_EVENTS, Lockstep
from falconryd.station import Dest, Output, Source

SCENARIO, SEED = "palm-landing", 2
SETTLE_TIMEOUT_S = 10.0  # wall clock, per event: loopback UDP on a loaded 2-core machine


def config(tmp: Path, port: int = 9) -> Config:
    return replace(
        Config(),
        **{
            "mocap.server_address": "127.0.0.1",
            "mocap.local_interface": "127.0.0.1",
            "mocap.command_port": port,
            "mocap.multicast": False,  # unicast: frames come to the command socket
            "radio.uri": f"mavlink+udp://127.0.0.1:{port}",
            "daemon.flightlog_dir": str(tmp / "flights"),
            "daemon.control_socket": str(tmp / "control.sock"),
        },
    )


class Recorded(Lockstep):
    """Plain lockstep, keeping every radio datagram the Station sends, with its time."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.radio_out: list[tuple[float, bytes]] = []

    def _apply(self, out: Output, now: float) -> None:
        self.radio_out += [(now, d.data) for d in out.datagrams if d.dest is Dest.RADIO]
        super()._apply(out, now)


class _World(asyncio.DatagramProtocol):
    def __init__(self, run: Loopback) -> None:
        self.run = run

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self.run._from_daemon(data, addr)


class Loopback(Lockstep):
    """Lockstep whose Station is a real Daemon's, reached through the daemon's transports."""

    def __init__(self, cfg: Config, tmp: Path, *a: Any, **kw: Any) -> None:
        super().__init__(*a, cfg=cfg, **kw)
        self.tmp = tmp
        self.vnow = 0.0
        self.radio_out: list[tuple[float, bytes]] = []
        self.sent = self.arrived = 0  # daemon → world
        self.pushed = self.delivered = 0  # world → daemon
        self.handshaking = False

    async def open(self) -> None:
        loop = asyncio.get_running_loop()
        self.world_sock, _ = await loop.create_datagram_endpoint(
            lambda: _World(self), local_addr=("127.0.0.1", 0)
        )
        port = self.world_sock.get_extra_info("sockname")[1]
        cfg = replace(
            self.cfg, **{"mocap.command_port": port, "radio.uri": f"mavlink+udp://127.0.0.1:{port}"}
        )
        self.daemon = d = Daemon(cfg, clock=lambda: self.vnow)
        # The lockstep side now drives the daemon's Station.
        self.station, self.core, self.protocol = d.station, d.station.core, d.station.protocol
        original_apply = d._apply

        def apply(out: Output) -> None:
            self.sent += len(out.datagrams)
            for r in out.records:
                if isinstance(r, FLIGHT_EVENTS):
                    self.events.append(r.as_dict())
            original_apply(out)

        d._apply = apply  # type: ignore[method-assign]
        d.log = self.log  # the daemon's records go to this run's recorder
        received = d.station.datagram_received

        def counted(source: Source, data: bytes, now: float) -> Output:
            self.delivered += 1
            return received(source, data, now)

        d.station.datagram_received = counted  # type: ignore[method-assign]
        self.mocap_task = loop.create_task(d.mocap.run(lambda now: None))
        await d.mocap.opened.wait()
        self.link = MavlinkBackend(
            parse_uri(cfg.radio.uri), cfg.radio, protocol=d.station.protocol,
            on_datagram=d._radio_in, clock=lambda: self.vnow,
        )  # fmt: skip
        d.backend = self.link
        self.connect_task = loop.create_task(self.link.connect())
        while self.link._transport is None:
            await asyncio.sleep(0.001)
        self.mocap_addr = d.mocap._cmd.get_extra_info("sockname")
        self.radio_addr = self.link._transport.get_extra_info("sockname")

    async def close(self) -> None:
        self.connect_task.cancel()
        await self.link.close()
        self.mocap_task.cancel()
        self.world_sock.close()
        if self.daemon.recorder is not None:
            self.daemon.recorder.close()

    # The world side of the sockets ------------------------------------------------------

    def _from_daemon(self, data: bytes, addr: tuple[str, int]) -> None:
        self.arrived += 1
        now = self.now
        if addr == self.radio_addr:
            self.radio_out.append((now, data))
            for t, d in self._up.carry(data, now):
                self._at(t, lambda t, d=d: self._vehicle_rx(d, t))
        elif self.handshaking:
            for reply, _ in self.motive.handle(data, CLIENT_ADDR, now):
                self._push(reply, self.mocap_addr, now)
        else:
            for t, d in self._mocap_link.carry(data, now):
                self._at(t, lambda t, d=d: self._motive_rx(d, t))

    def _push(self, data: bytes, addr: tuple[str, int], now: float) -> None:
        self.vnow = now
        self.pushed += 1
        self.world_sock.sendto(data, addr)

    # Lockstep's hooks, through the sockets -----------------------------------------------

    def _apply(self, out: Output, now: float) -> None:
        self.vnow = now
        self.daemon._apply(out)  # → the daemon's sockets → _from_daemon (while settling)
        self._arm(now)  # where lockstep arms the Station's timer: same order of events

    def _received(self, source: Source, data: bytes, now: float) -> None:
        self._push(data, self.radio_addr if source is Source.RADIO else self.mocap_addr, now)

    def _handshake(self) -> None:
        self.handshaking = True
        self.vnow = 0.0
        self.daemon._apply(self.station.start(0.0))

    async def settle(self) -> None:
        loop = asyncio.get_running_loop()
        end = loop.time() + SETTLE_TIMEOUT_S
        while self.arrived < self.sent or self.delivered < self.pushed:
            if loop.time() > end:
                raise AssertionError(
                    f"loopback lost datagrams at t={self.now:.3f}: "
                    f"{self.arrived}/{self.sent} to the world, {self.delivered}/{self.pushed} back"
                )
            await asyncio.sleep(0)
        self._arm(self.now)

    async def fly(self) -> Any:
        await self.open()
        try:
            self.begin()  # the handshake's replies and the configuration go out here
            await self.settle()
            assert self.station.mocap_ready, self.station.natnet.state
            self.handshaking = False
            while self.step():
                await self.settle()
            return self.finish()
        finally:
            await self.close()


def test_daemon_transports_and_lockstep_send_the_same_commands(tmp_path: Path) -> None:
    cfg = config(tmp_path)
    plain = Recorded(SCENARIO, seed=SEED, cfg=cfg, backend="mavlink", log_path=tmp_path / "a.mcap")
    a = plain.run()
    loop_run = Loopback(
        cfg, tmp_path, SCENARIO, seed=SEED, backend="mavlink", log_path=tmp_path / "b.mcap"
    )
    b = asyncio.run(loop_run.fly())

    assert a.passed and a.final_state == "landed_on_palm", a.checks
    a_out, b_out = plain.radio_out, loop_run.radio_out
    assert len(a_out) > 1000
    first = next((i for i, (x, y) in enumerate(zip(a_out, b_out, strict=False)) if x != y), None)
    assert first is None and len(a_out) == len(b_out), (
        f"command streams differ at #{first}: lockstep {a_out[first or 0][0]:.4f} s, "
        f"loopback {b_out[first or 0][0]:.4f} s ({len(a_out)} vs {len(b_out)} datagrams)"
    )
    assert b.final_state == a.final_state and b.checks == a.checks
    keys = ("landed", "landing_error_m", "time_to_land_s", "rmse_m", "lag_s", "violations")
    assert {k: b.metrics[k] for k in keys} == {k: a.metrics[k] for k in keys}
    assert [e["kind"] for e in b.events] == [e["kind"] for e in a.events]
