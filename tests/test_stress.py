"""The stress mechanisms, each alone and short: the degraded-radio UDP proxy (loss, delay,
reordering over real sockets), a stalled process, CPU burners (bench/stress.py runs them
long, on both backends)."""

from __future__ import annotations

import asyncio
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from falconryd.sim.runner import stall_process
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
