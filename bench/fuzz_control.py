"""Fuzz the control socket: a million mutated request lines, then a live socket phase.

    python bench/fuzz_control.py --cases 1000000 --live 20000

Phase 1 (pure, `--cases`): seeded mutations of valid and hostile request lines
(bit flips, splices, truncations, deep nesting, huge numbers, NaN, unicode)
through exactly what the server runs per line — `parse_request`, the command
check, a handler result, `encode_response`. A finding is any exception
escaping, a reply that is not strict JSON, a reply longer than 64 KiB, or a
case taking more than 50 ms of CPU.

Phase 2 (`--live`): the same generator against a real `ControlServer` on a unix
socket, several clients pipelining, while a probe client asks `estop` every
100 ms; every line must get exactly one reply and the probe's worst latency is
reported.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import random
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from falconryd.control import (  # noqa: E402
    ControlServer,
    _BadRequest,
    encode_response,
    parse_request,
)

SEEDS = [
    b'{"cmd": "status"}',
    b'{"cmd": "estop", "id": 1}',
    b'{"cmd": "land", "id": "x"}',
    b'{"cmd": "start", "id": [1, 2, {"a": null}]}',
    b'{"cmd": "_stall", "seconds": 1e3}',
    b'{"cmd": "status", "id": NaN}',
    b'{"cmd": "status", "x": ' + b"[" * 100 + b"]" * 100 + b"}",
    b'{"cmd": "status", "id": ' + b"9" * 5000 + b"}",
    b'{"cmd": "\\ud800", "id": "\\u0000"}',
    b'[{"cmd": "status"}]',
    b"\xff\xfe\x00",
]
COMMANDS = ("status", "start", "stop", "land", "estop", "reset")


def mutate(rng: random.Random) -> bytes:
    b = bytearray(rng.choice(SEEDS))
    for _ in range(rng.randint(0, 6)):
        op = rng.randrange(7)
        if op == 0 and b:
            i = rng.randrange(len(b))
            b[i] ^= 1 << rng.randrange(8)
        elif op == 1:
            b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
        elif op == 2 and b:
            del b[rng.randrange(len(b))]
        elif op == 3:
            other = rng.choice(SEEDS)
            i, j = rng.randrange(len(b) + 1), rng.randrange(len(other) + 1)
            b = b[:i] + other[j:]
        elif op == 4:
            b[rng.randrange(len(b) + 1) : 0] = rng.choice(
                [b"[" * rng.randint(1, 3000), b"1" * rng.randint(1, 6000), b"NaN", b"-Infinity",
                 b'"' + "é".encode() * 50 + b'"', b"1e999", b"{", b"}", b",", b":"]
            )  # fmt: skip
        elif op == 5:
            b = b[: rng.randrange(len(b) + 1)]
        else:
            b = bytearray(json.dumps({"cmd": rng.choice(COMMANDS), "id": rng.random()}).encode())
    return bytes(b).replace(b"\n", b" ")


def strict(text: bytes) -> object:
    def bad(c: str) -> object:
        raise ValueError(f"{c} in a reply")

    return json.loads(text, parse_constant=bad)


def pure(cases: int, seed: int) -> dict:
    rng = random.Random(seed)
    server = ControlServer("/nonexistent", {c: (lambda r: {"x": float("nan")}) for c in COMMANDS})
    findings, refused, worst = [], 0, 0.0
    t_all = time.perf_counter()
    for k in range(cases):
        line = mutate(rng)
        t0 = time.thread_time()  # CPU time: a busy machine's preemption is not the parser's
        try:
            req, err = server._check(line)
            resp = err if err is not None else {"ok": True, "result": {"x": float("nan")}}
            if req is not None and "id" in req:
                resp["id"] = req["id"]
            out = encode_response(resp)
            strict(out)
            if len(out) > 65536:
                raise ValueError(f"reply of {len(out)} bytes")
            refused += err is not None
        except Exception as exc:  # a finding
            findings.append((k, repr(line[:120]), repr(exc)[:200]))
        dt = time.thread_time() - t0
        worst = max(worst, dt)
        if dt > 0.05:
            findings.append((k, repr(line[:120]), f"slow: {dt * 1e3:.1f} ms"))
    # parse_request's own contract, spot-checked: only _BadRequest ever escapes
    for line in SEEDS:
        with contextlib.suppress(_BadRequest):
            parse_request(line)
    return {
        "cases": cases,
        "refused": refused,
        "findings": findings[:20],
        "n_findings": len(findings),
        "worst_case_cpu_ms": round(worst * 1e3, 3),
        "wall_s": round(time.perf_counter() - t_all, 1),
    }


async def live(lines: int, clients: int, seed: int) -> dict:
    rng = random.Random(seed)
    path = Path(tempfile.mkdtemp()) / "c.sock"
    server = ControlServer(path, {c: (lambda r: {"state": "idle"}) for c in COMMANDS})
    await server.start()
    probe_lat: list[float] = []
    stop = asyncio.Event()

    async def probe() -> None:
        r, w = await asyncio.open_unix_connection(str(path))
        while not stop.is_set():
            t0 = time.perf_counter()
            w.write(b'{"cmd": "estop"}\n')
            await w.drain()
            await r.readline()
            probe_lat.append(time.perf_counter() - t0)
            await asyncio.sleep(0.1)
        w.close()

    async def client(n: int) -> tuple[int, int]:
        r, w = await asyncio.open_unix_connection(str(path), limit=1 << 20)
        sent = got = 0
        # Blank lines get no reply (the protocol skips them): not sent here.
        batch = [b + b"\n" for b in (mutate(rng) for _ in range(n)) if b.strip()]
        n = len(batch)

        async def read() -> None:
            nonlocal got
            while got < sent or sent < n:
                line = await r.readline()
                if not line:
                    return
                strict(line)
                got += 1

        reader = asyncio.create_task(read())
        for b in batch:
            w.write(b)
            sent += 1
            if sent % 64 == 0:
                await w.drain()
        await w.drain()
        await asyncio.wait_for(reader, 120)
        w.close()
        return sent, got

    p = asyncio.create_task(probe())
    t0 = time.perf_counter()
    results = await asyncio.gather(*(client(lines // clients) for _ in range(clients)))
    wall = time.perf_counter() - t0
    stop.set()
    await p
    await server.close()
    sent = sum(s for s, _ in results)
    got = sum(g for _, g in results)
    lat = sorted(probe_lat)
    return {
        "lines": sent,
        "replies": got,
        "clients": clients,
        "dropped_clients": server.dropped,
        "rate_limited": server.rate_limited,
        "wall_s": round(wall, 1),
        "estop_probe_ms": {
            "n": len(lat),
            "p50": round(lat[len(lat) // 2] * 1e3, 2) if lat else None,
            "max": round(lat[-1] * 1e3, 2) if lat else None,
        },
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=1_000_000)
    ap.add_argument("--live", type=int, default=20_000, help="lines over the real socket")
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    out = {"pure": pure(a.cases, a.seed)}
    if a.live:
        out["live"] = asyncio.run(live(a.live, a.clients, a.seed))
    print(json.dumps(out, indent=2))
    bad = out["pure"]["n_findings"] or (a.live and out["live"]["replies"] != out["live"]["lines"])
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
