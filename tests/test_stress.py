"""The stress mechanisms, each alone and short: the degraded-radio UDP proxy (loss, delay,
reordering over real sockets), a stalled process, CPU burners (bench/stress.py runs them
long, on both backends)."""

from __future__ import annotations

import asyncio
import dataclasses
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from falconryd.flightlog.reader import load_log
from falconryd.sim.runner import LANDED_HOLD_S, REFUSED_END_S, FlightEnd, stall_process
from falconryd.sim.scenarios import Fault, OperatorSpec, Scenario, load_scenario
from falconryd.sim.udp_proxy import Impairment, UdpProxy

ROOT = Path(__file__).resolve().parents[1]


def test_impairment_is_seeded_and_counts() -> None:
    a, b = Impairment(0.3, 0.1, 0.06, seed=5), Impairment(0.3, 0.1, 0.06, seed=5)
    plans = [a.plan() for _ in range(2000)]
    assert plans == [b.plan() for _ in range(2000)]  # reproducible for a seed
    lost = sum(p is None for p in plans)
    assert 500 < lost < 700 and a.counters["lost"] == lost  # ≈ 30 % of 2000
    kept = [p for p in plans if p is not None]
    assert min(kept) >= 0.1 and max(kept) <= 0.16 + 1e-12
    with pytest.raises(ValueError):
        Impairment(loss=1.5)


class _Echo(asyncio.DatagramProtocol):
    def connection_made(self, transport):  # type: ignore[no-untyped-def]
        self.t = transport

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[no-untyped-def]
        self.t.sendto(data, addr)


async def _through_proxy(
    up: Impairment, down: Impairment, n: int, impair_at: int | None = None
) -> list[tuple[int, float]]:
    """Send n numbered datagrams through the proxy to an echo server; (number, round trip).
    With `impair_at`, the proxy forwards untouched until that many were sent."""
    loop = asyncio.get_running_loop()
    echo, _ = await loop.create_datagram_endpoint(_Echo, local_addr=("127.0.0.1", 0))
    target = echo.get_extra_info("sockname")[:2]
    proxy = UdpProxy(target, up, down, impairing=impair_at is None)
    await proxy.start()
    got: list[tuple[int, float]] = []
    sent: dict[int, float] = {}

    class Client(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[no-untyped-def]
            k = int(data)
            got.append((k, time.monotonic() - sent[k]))

    client, _ = await loop.create_datagram_endpoint(Client, remote_addr=proxy.address)
    for k in range(n):
        if k == impair_at:
            proxy.impair()
        sent[k] = time.monotonic()
        client.sendto(str(k).encode())
        await asyncio.sleep(0.002)
    await asyncio.sleep(0.6)  # generous: the last delayed datagrams still in flight
    for t in (client, echo):
        t.close()
    proxy.close()
    return got


def test_proxy_loses_delays_and_reorders_real_datagrams() -> None:
    got = asyncio.run(_through_proxy(Impairment(0.0, 0.05, 0.0), Impairment(0.0, 0.0, 0.0), 50))
    assert len(got) == 50
    # A lower bound only: a busy host can add delay, never take it away.
    assert min(rt for _, rt in got) >= 0.05
    up = Impairment(0.3, 0.0, 0.0, seed=2)
    got = asyncio.run(_through_proxy(up, Impairment(0.0, 0.0, 0.0), 200))
    assert len(got) == 200 - up.counters["lost"] and 30 < up.counters["lost"] < 90
    got = asyncio.run(_through_proxy(Impairment(0.0, 0.0, 0.06, seed=3), Impairment(), 100))
    order = [k for k, _ in got]
    assert sorted(order) == list(range(100)) and order != sorted(order)  # overtaken, none lost


def test_a_held_proxy_forwards_untouched_until_told_to_impair() -> None:
    """`falconryd sim` connects through a clean link, then degrades it (udp_proxy --hold)."""
    got = asyncio.run(_through_proxy(Impairment(1.0), Impairment(), 60, impair_at=40))
    assert sorted(k for k, _ in got) == list(range(40))  # all before, none after


def test_stall_process_stops_and_resumes() -> None:
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        t0 = time.monotonic()
        import threading

        states: list[str] = []

        def peek() -> None:
            time.sleep(0.15)
            states.append(Path(f"/proc/{proc.pid}/stat").read_text().split()[2])

        th = threading.Thread(target=peek)
        th.start()
        stall_process(proc, 0.4)
        th.join()
        assert time.monotonic() - t0 >= 0.4
        assert states == ["T"]  # stopped while the stall lasted
        time.sleep(0.05)
        assert Path(f"/proc/{proc.pid}/stat").read_text().split()[2] in ("S", "R")
    finally:
        proc.kill()
        proc.wait()


def test_bench_burners_start_and_stop() -> None:
    sys.path.insert(0, str(ROOT / "bench"))
    from stress import burners

    with burners(2) as pids:
        assert len(pids) == 2
        time.sleep(0.2)
        assert all(Path(f"/proc/{p}").exists() for p in pids)
    time.sleep(0.1)
    for p in pids:
        st = Path(f"/proc/{p}/stat")
        assert not st.exists() or st.read_text().split()[2] == "Z" or _reaped(p)
    assert os.getpid() not in pids


def _reaped(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def _scenario(commands: tuple[tuple[float, str], ...] = (), faults: tuple = ()) -> Scenario:
    sc = load_scenario("palm-landing")
    return dataclasses.replace(sc, operator=OperatorSpec(2.0, commands), faults=list(faults))


def test_a_run_on_the_palm_ends_after_the_hold() -> None:
    end = FlightEnd(_scenario())
    assert not end.update(5.0, "approach", refused=False)
    assert not end.update(12.0, "landed_on_palm", refused=False)
    assert not end.update(12.0 + LANDED_HOLD_S - 0.1, "landed_on_palm", refused=False)
    assert end.update(12.0 + LANDED_HOLD_S, "landed_on_palm", refused=False)
    assert end.reason == "on the palm"


def test_a_flight_down_in_a_state_only_the_operator_leaves_ends_the_run() -> None:
    for state in ("halted", "idle", "estop"):
        end = FlightEnd(_scenario())
        assert not end.update(1.0, "idle", refused=False)  # before the flight: not over
        assert not end.update(3.0 + LANDED_HOLD_S + 1, "idle", refused=False)
        assert not end.update(10.0, "failsafe", refused=False)
        assert not end.update(11.0, state, refused=False)
        assert not end.update(11.5, "landing", refused=False)  # left it: the hold restarts
        assert not end.update(12.0, state, refused=False)
        assert end.update(12.0 + LANDED_HOLD_S, state, refused=False), state


def test_nothing_ends_the_run_while_the_schedule_has_more_to_come() -> None:
    # An operator `start` at 30 s, or a fault until 25 s, may still make it fly.
    for sc in (_scenario(((30.0, "start"),)),
               _scenario(faults=(Fault("mocap_dropout", 5.0, 20.0, body="palm"),))):  # fmt: skip
        end = FlightEnd(sc)
        end.update(10.0, "landing", refused=False)
        assert not any(end.update(t, "idle", refused=False) for t in (12.0, 20.0, 24.9))
        late = sc.operator.commands[0][0] if sc.operator.commands else 25.0
        assert not end.update(late, "idle", refused=False)
        assert end.update(late + LANDED_HOLD_S, "idle", refused=False)


def test_a_start_refused_for_long_ends_the_run_one_that_flew_does_not_by_refusal() -> None:
    end = FlightEnd(_scenario())
    assert not end.update(2.0, "idle", refused=True)
    assert not end.update(2.0 + REFUSED_END_S - 0.1, "idle", refused=True)
    assert not end.update(2.0 + REFUSED_END_S, "idle", refused=False)  # accepted: not refused
    assert not end.update(14.0, "idle", refused=True)
    assert end.update(14.0 + REFUSED_END_S, "idle", refused=True)
    assert end.reason == "start refused"


@pytest.mark.realtime
@pytest.mark.wallclock
def test_sim_sends_the_scenarios_operator_commands_and_ends_once_down(tmp_path: Path) -> None:
    """A scenario's operator `land` mid-approach reaches the daemon in real time (as lockstep
    sends it); the drone lands in place, and the run ends there, not at its 45 s."""
    raw = yaml.safe_load((ROOT / "falconryd/sim/scenarios/palm-landing.yaml").read_text())
    raw["operator"]["commands"] = [{"t": 10.0, "command": "land"}]
    raw["expect"] = {"stays_in_fence": True, "no_violations": True, "final_states": ["idle"]}
    path = tmp_path / "land-in-flight.yaml"
    path.write_text(yaml.safe_dump(raw))
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "falconryd", "sim", "--scenario-file", str(path), "--seed", "1",
         "--out", str(out), "--json", "--no-plots", "--quiet"],
        capture_output=True, text=True, timeout=150, cwd=ROOT,
    )  # fmt: skip
    why = r.stdout[-2000:] + r.stderr[-3000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["operator_commands"] == [{"t": m["operator_commands"][0]["t"], "command": "land",
                                       "ok": True, "error": None}], why  # fmt: skip
    assert 10.0 <= m["operator_commands"][0]["t"] < 11.0
    assert m["final_state"] == "idle" and m["passed"] is True and r.returncode == 0, why
    assert m["touchdown_s"] is None  # not on the palm: the land was the operator's
    truth = load_log(out / "truth.mcap").channel("/truth")
    assert truth.t[-1] - truth.t[0] < 40.0  # over once down, not at the scenario's 45 s


@pytest.mark.realtime
@pytest.mark.wallclock
def test_a_radio_going_slow_in_flight_lands_in_place_and_is_not_passed(tmp_path: Path) -> None:
    """`--radio-degrade-at approach`: the proxy adds 100 ms each way 1 s into the approach (from
    the start, the take-off is refused). The daemon names the slow link and lands in place; the
    run is FAILED (not on the palm), never passed, and the true drone breaks no limit."""
    out = tmp_path / "run"
    r = subprocess.run(
        [sys.executable, "-m", "falconryd", "sim", "--backend", "crazyradio", "--seed", "3",
         "--radio-delay", "0.1", "--radio-degrade-at", "approach",
         "--out", str(out), "--json", "--no-plots", "--quiet"],
        capture_output=True, text=True, timeout=150, cwd=ROOT,
    )  # fmt: skip
    why = r.stdout[-2000:] + r.stderr[-3000:]
    m = json.loads(r.stdout.strip().splitlines()[-1])
    assert m["start_refused"] is None and m["radio_degraded_t"] is not None, why
    assert m["valid"] and m["passed"] is False and r.returncode != 0, why
    assert m["final_state"] in ("halted", "idle") and not m["landed"], why
    assert m["violations"] == [], why
    assert all(drop <= 0.05 for _t, _z, drop in m["motor_cuts_in_air"] or []), why  # on the floor
    events = load_log(m["log"]).channel("/events").messages
    assert [e for e in events if e.get("intervention") == "link_slow"], why
