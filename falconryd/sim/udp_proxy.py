"""A degraded radio: an asyncio UDP proxy that loses, delays and reorders datagrams.

Put between the daemon and a simulated drone (`falconryd sim --radio-loss 0.3
--radio-delay 0.1 --radio-reorder 0.06`): the daemon's radio URI points at the
proxy, the proxy forwards to the drone endpoint and the replies back to the
daemon. Each direction has its own seeded `Impairment` (sans-IO: a datagram
in, a delivery delay or None out), so a run's drop pattern is reproducible;
the delivery times themselves are on the wall clock.

    python -m falconryd.sim.udp_proxy --target 127.0.0.1:19850 --loss 0.3 --delay 0.1

prints one JSON line `{"ready": true, "listen": [host, port], ...}` and runs
until SIGTERM/SIGINT, after a closing line with its counters. With `--hold` it forwards
untouched until SIGUSR1: `falconryd sim` connects the daemon over a clean link, as at
the bench, and degrades it when the scenario starts (cflib's connect fetches a few hundred
TOC entries with a 0.2 s resend each; a real Crazyradio retries lost packets in the link
layer, which a UDP proxy does not, so a lossy connect here is harsher than the room).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import random
import signal
import sys
from dataclasses import dataclass, field
from typing import Any

Addr = tuple[str, int]


@dataclass
class Impairment:
    """One direction's faults: loss probability, fixed delay, uniform extra delay (reorder)."""

    loss: float = 0.0
    delay_s: float = 0.0
    reorder_s: float = 0.0  # each datagram gets an extra U(0, reorder_s): later ones overtake
    seed: int = 0
    counters: dict[str, int] = field(default_factory=lambda: {"in": 0, "lost": 0, "out": 0})

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss <= 1.0 or self.delay_s < 0 or self.reorder_s < 0:
            raise ValueError("loss in [0, 1], delay and reorder ≥ 0")
        self._rng = random.Random(self.seed)

    def plan(self) -> float | None:
        """The delay (s) before this datagram is delivered, or None: it is lost."""
        self.counters["in"] += 1
        if self.loss > 0 and self._rng.random() < self.loss:
            self.counters["lost"] += 1
            return None
        extra = self._rng.uniform(0.0, self.reorder_s) if self.reorder_s > 0 else 0.0
        return self.delay_s + extra


class UdpProxy:
    """Listen on `listen`, forward to `target`; replies go to the last client heard."""

    def __init__(
        self,
        target: Addr,
        up: Impairment,
        down: Impairment,
        listen: Addr = ("127.0.0.1", 0),
        impairing: bool = True,
    ) -> None:
        self.target = target
        self.listen = listen
        self.up, self.down = up, down
        # False: forward untouched until `impair()` (a link that degrades in flight).
        self.impairing = impairing
        self.client: Addr | None = None
        self._front: asyncio.DatagramTransport | None = None
        self._back: asyncio.DatagramTransport | None = None

    @property
    def address(self) -> Addr:
        assert self._front is not None
        return self._front.get_extra_info("sockname")[:2]

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        proxy = self

        class Front(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: Addr) -> None:
                proxy.client = addr
                proxy._forward(data, proxy.up, lambda d: proxy._back and proxy._back.sendto(d))

        class Back(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: Addr) -> None:
                client = proxy.client
                if client is not None:
                    proxy._forward(
                        data, proxy.down, lambda d: proxy._front and proxy._front.sendto(d, client)
                    )

        self._front, _ = await loop.create_datagram_endpoint(Front, local_addr=self.listen)
        self._back, _ = await loop.create_datagram_endpoint(Back, remote_addr=self.target)

    def impair(self) -> None:
        """From now on, lose, delay and reorder."""
        self.impairing = True

    def _forward(self, data: bytes, imp: Impairment, send: Any) -> None:
        delay = imp.plan() if self.impairing else 0.0
        if delay is None:
            return

        def deliver() -> None:
            imp.counters["out"] += 1
            with contextlib.suppress(OSError):  # the far end gone: UDP would lose it too
                send(data)

        if delay <= 0:
            deliver()
        else:
            asyncio.get_running_loop().call_later(delay, deliver)

    def close(self) -> None:
        for t in (self._front, self._back):
            if t is not None:
                t.close()

    def counters(self) -> dict[str, dict[str, int]]:
        return {"up": dict(self.up.counters), "down": dict(self.down.counters)}


def _addr(text: str) -> Addr:
    host, _, port = text.rpartition(":")
    try:
        return host or "127.0.0.1", int(port)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}") from None


async def _main(args: argparse.Namespace) -> int:
    up = Impairment(args.loss, args.delay, args.reorder, seed=args.seed)
    down = Impairment(args.loss, args.delay, args.reorder, seed=args.seed + 1)
    proxy = UdpProxy(args.target, up, down, listen=(args.host, args.port), impairing=not args.hold)
    await proxy.start()
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    loop.add_signal_handler(signal.SIGUSR1, proxy.impair)
    print(json.dumps({"ready": True, "listen": list(proxy.address)}), flush=True)
    await stop.wait()
    proxy.close()
    print(json.dumps({"done": True, **proxy.counters()}), flush=True)
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m falconryd.sim.udp_proxy", description=__doc__)
    ap.add_argument("--target", type=_addr, required=True, help="the drone endpoint HOST:PORT")
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=0, help="where to listen (0: any free port)")
    ap.add_argument("--loss", type=float, default=0.0, help="loss probability, each way")
    ap.add_argument("--delay", type=float, default=0.0, help="added one-way delay, s")
    ap.add_argument("--reorder", type=float, default=0.0, help="extra U(0, this) delay, s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hold", action="store_true",
                    help="forward untouched until SIGUSR1, then impair (a link that degrades "
                         "after the connect)")  # fmt: skip
    args = ap.parse_args(argv)
    if not 0.0 <= args.loss <= 1.0 or args.delay < 0 or args.reorder < 0:
        ap.error("--loss in [0, 1]; --delay and --reorder ≥ 0")
    return asyncio.run(_main(args))


if __name__ == "__main__":
    sys.exit(main())
