"""`falconryd mocap decode` and `falconryd mocap listen` as a user runs them."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.test_receiver import start_motive

pytestmark = pytest.mark.wallclock  # at SCHED_FIFO where allowed (conftest.py)

CMD = [sys.executable, "-m", "falconryd", "mocap"]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*CMD, *args], capture_output=True, text=True, timeout=60)


def test_decode_capture_json(test_data: Path) -> None:
    r = _run("decode", str(test_data / "natnet" / "traffic.pcapng"), "--json")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 550
    frames = [x for x in lines if x["message"]["type"] == "FrameOfData"]
    assert len(frames) == 518
    assert frames[0]["version"] == "3.0"  # taken from the session's SERVERINFO
    assert frames[0]["message"]["frame_number"] == 162734
    assert frames[0]["message"]["rigid_bodies"][0]["id"] == 2


def test_decode_single_datagram_and_errors(test_data: Path, tmp_path: Path) -> None:
    r = _run("decode", str(test_data / "natnet" / "mocapframe_packet_v3.bin"))
    assert r.returncode == 0 and "FRAME #162734" in r.stdout
    bad = tmp_path / "bad.bin"
    bad.write_bytes(b"\x07\x00\x05\x00abc")
    r = _run("decode", str(bad))
    assert r.returncode == 1 and "header says 5 payload bytes" in r.stdout
    r = _run("decode", str(tmp_path / "missing.bin"))
    assert r.returncode == 2 and "cannot read" in r.stderr and "Traceback" not in r.stderr
    r = _run("decode", str(bad), "--version", "7.7")
    assert r.returncode == 2 and "not supported" in r.stderr


async def test_listen_json_against_a_server() -> None:
    motive, port = await start_motive(multicast=False)

    async def stream() -> None:
        while True:
            if motive.client is not None:
                motive.send_frame()
            await asyncio.sleep(1 / 120)

    streamer = asyncio.create_task(stream())
    proc = await asyncio.create_subprocess_exec(
        *CMD, "listen", "--server", "127.0.0.1", "--unicast", "--interface", "127.0.0.1",
        "--command-port", str(port), "--up-axis", "z", "--json", "--frames", "3",
        "--duration", "20",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 30)
    streamer.cancel()
    motive.transport.close()
    assert proc.returncode == 0, err.decode()
    objs = [json.loads(x) for x in out.decode().splitlines()]
    assert len(objs) >= 3
    names = {b["id"]: b["name"] for b in objs[-1]["bodies"]}
    assert names == {1: "flapper", 2: "hand", 3: "chest"}
    assert objs[-1]["bodies"][1]["z"] == -0.2  # Z-up as configured: no conversion


async def test_listen_shows_the_rate_motive_streams_and_says_which_axes(capsys) -> None:
    """120 Hz arriving in bunches (pairs 0.5 ms apart, as a busy network delivers them) reads
    120 Hz, not the mean of 1/Δt; the positions say they are Z-up. Injected clock."""
    from falconryd.mocap.cli import axes_note, print_status
    from falconryd.mocap.receiver import MocapReceiver
    from tests.test_receiver import running, settings

    motive, port = await start_motive(multicast=False)
    now = [100.0]
    motive.clock = lambda: now[0]  # Motive stamps its frames on the same (injected) clock
    got: list = []
    rx = MocapReceiver(settings(port), got.append, clock=lambda: now[0])
    async with running(rx):
        await asyncio.wait_for(rx.ready.wait(), 10.0)
        for k in range(1200):  # 10 s of frames at 120 Hz
            now[0] = 100.0 + (k // 2) * 2 / 120 + (k % 2) * 0.0005
            rx._datagram(motive.frame(), ("127.0.0.1", port), "command")
        st = rx.stats(now[0])
        print_status(st, rx._latest or got[-1], rx.body_ids)
    motive.transport.close()
    for body in ("1", "2", "3"):
        assert st["bodies"][body]["rate_hz"] == pytest.approx(120.0, rel=0.01)
    lines = capsys.readouterr().out.splitlines()
    hand = next(ln for ln in lines if " hand " in ln)
    assert "  120.0 Hz" in hand and "m Z-up" in hand, hand
    assert "converted from Motive's Y-up" in axes_note("y")
    assert "as Motive streams them" in axes_note("z") and "--up-axis y" in axes_note("z")
