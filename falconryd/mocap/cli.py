"""`falconryd mocap listen` (what Motive streams, live) and `falconryd mocap decode FILE`."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Any

from falconryd.aio import wait_event
from falconryd.config import MocapSettings, load_config
from falconryd.errors import FalconrydError
from falconryd.mocap import natnet
from falconryd.mocap.pcap import read_udp
from falconryd.scene import MocapFrame

# 3.0, 3.1 and 4.0 frames share one layout; 4.0 model definitions add marker names.
AUTO_ORDER: tuple[natnet.Version, ...] = ((4, 1), (4, 2), (3, 0), (4, 0))


# --------------------------------------------------------------------------- decode


def _decode_file(args: argparse.Namespace) -> int:
    try:
        return _decode_path(args)
    except BrokenPipeError:  # `| head`: stop quietly
        sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - Python flushes stdout at exit
        return 0


def _decode_path(args: argparse.Namespace) -> int:
    path = Path(args.file)
    try:
        head = path.read_bytes()[:4]
    except OSError as exc:
        raise FalconrydError(f"cannot read {path}: {exc.strerror}") from None
    fixed = natnet.parse_version(args.version) if args.version != "auto" else None
    if head in (b"\x0a\x0d\x0d\x0a", b"\xd4\xc3\xb2\xa1", b"\xa1\xb2\xc3\xd4", b"\x4d\x3c\xb2\xa1"):
        return _decode_capture(path, fixed, args)
    data = path.read_bytes()
    msg, version, err = _decode_one(data, fixed)
    _print(msg, version, err, args.json, {"file": str(path)})
    return 0 if err is None else 1


def _decode_one(
    data: bytes, fixed: natnet.Version | None, hint: natnet.Version | None = None
) -> tuple[natnet.Message | None, natnet.Version | None, str | None]:
    """Decode with the fixed version, the hinted one, or the first that fits."""
    tries = [fixed] if fixed else ([hint] if hint else []) + [v for v in AUTO_ORDER if v != hint]
    first_err = None
    for v in tries:
        try:
            return natnet.decode(data, v), v, None
        except natnet.NatNetError as exc:
            first_err = first_err or str(exc)
    return None, None, first_err


def _decode_capture(path: Path, fixed: natnet.Version | None, args: argparse.Namespace) -> int:
    ports = set(args.port or [1510, 1511])
    hint: natnet.Version | None = None
    bad = total = 0
    for d in read_udp(path):
        if d.sport not in ports and d.dport not in ports:
            continue
        total += 1
        msg, version, err = _decode_one(d.payload, fixed, hint)
        if isinstance(msg, natnet.ServerInfo) and fixed is None:
            hint = (msg.natnet_version[0], msg.natnet_version[1])  # the session's bitstream
        bad += err is not None
        where = {
            "time": round(d.time_s, 6),
            "src": f"{d.src}:{d.sport}",
            "dst": f"{d.dst}:{d.dport}",
        }
        _print(msg, version, err, args.json, where)
    if not args.json:
        print(f"# {total} NatNet datagrams, {bad} could not be decoded", file=sys.stderr)
    return 0 if bad == 0 else 1


def _print(
    msg: natnet.Message | None,
    version: natnet.Version | None,
    err: str | None,
    as_json: bool,
    where: dict[str, Any],
) -> None:
    decoded = None if err is not None or msg is None or version is None else (msg, version)
    if as_json:
        out: dict[str, Any] = dict(where)
        if decoded is None:
            out["error"] = err
        else:
            out["version"] = f"{decoded[1][0]}.{decoded[1][1]}"
            out["message"] = to_jsonable(decoded[0])
        print(json.dumps(out))
        return
    prefix = " ".join(str(v) for v in where.values())
    if decoded is None:
        print(f"{prefix} ERROR {err}")
    else:
        (major, minor) = decoded[1]
        print(f"{prefix} [{major}.{minor}] {summary(decoded[0])}")


def to_jsonable(obj: object) -> object:
    """A message as plain JSON-able data (`falconryd mocap decode --json`)."""
    if isinstance(obj, tuple) and hasattr(obj, "_asdict"):
        d: dict[str, object] = (
            {"type": type(obj).__name__} if isinstance(obj, natnet.MESSAGE_TYPES) else {}
        )
        d.update({k: to_jsonable(v) for k, v in obj._asdict().items()})
        for prop in ("tracking_valid", "model_id", "marker_id"):
            if hasattr(obj, prop):
                d[prop] = getattr(obj, prop)
        return d
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        d = {"type": type(obj).__name__} if isinstance(obj, natnet.MESSAGE_TYPES) else {}
        for f in dataclasses.fields(obj):
            d[f.name] = to_jsonable(getattr(obj, f.name))
        return d
    if isinstance(obj, tuple | list):
        return [to_jsonable(x) for x in obj]
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def summary(msg: natnet.Message) -> str:
    """One human line per message."""
    if isinstance(msg, natnet.FrameOfData):
        bodies = " ".join(
            f"{rb.id}:({rb.x:.3f},{rb.y:.3f},{rb.z:.3f}){'' if rb.tracking_valid else '!'}"
            for rb in msg.rigid_bodies
        )
        return (
            f"FRAME #{msg.frame_number} t={msg.timestamp:.3f}s rb={len(msg.rigid_bodies)} "
            f"markers={len(msg.labeled_markers)} {bodies}"
        )
    if isinstance(msg, natnet.ServerInfo):
        return (
            f"SERVERINFO {msg.app_name} {'.'.join(map(str, msg.app_version))} NatNet "
            f"{'.'.join(map(str, msg.natnet_version))} "
            f"{'multicast ' + msg.multicast_group if msg.multicast else 'unicast'}:{msg.data_port}"
        )
    if isinstance(msg, natnet.ModelDef):
        names = [getattr(d, "name", "?") for d in msg.descriptions]
        return f"MODELDEF {len(names)} descriptions; rigid bodies {msg.rigid_bodies()}"
    if isinstance(msg, natnet.Request):
        return f"REQUEST {msg.command!r}"
    if isinstance(msg, natnet.Response):
        return f"RESPONSE {msg.payload.hex()} text={msg.text!r}"
    return type(msg).__name__.upper()


# --------------------------------------------------------------------------- listen


def _listen(args: argparse.Namespace) -> int:
    s = load_config(args.config).mocap if args.config else MocapSettings()
    changes: dict[str, Any] = {}
    if args.server:
        changes["server_address"] = args.server
    if args.multicast is not None:
        changes["multicast"] = args.multicast
    if args.interface:
        changes["local_interface"] = args.interface
    if args.command_port:
        changes["command_port"] = args.command_port
    if args.data_port is not None:
        changes["data_port"] = args.data_port
    if args.up_axis:
        changes["up_axis"] = args.up_axis
    s = dataclasses.replace(s, **changes)
    try:
        return asyncio.run(_listen_async(s, args))
    except KeyboardInterrupt:
        return 0


async def _listen_async(s: MocapSettings, args: argparse.Namespace) -> int:
    from falconryd.mocap.receiver import MocapReceiver

    count = named = 0
    done = asyncio.Event()
    latest: list[MocapFrame] = []

    def on_frame(f: MocapFrame) -> None:
        nonlocal count, named
        count += 1
        if rx.ready.is_set():  # --frames counts frames whose bodies have names
            named += 1
        if args.json:
            print(json.dumps(frame_json(f, rx.body_ids)), flush=True)
        else:
            latest[:] = [f]
        if args.frames and named >= args.frames:
            done.set()

    rx = MocapReceiver(s, on_frame)
    task = asyncio.create_task(rx.run())
    start = time.monotonic()
    mode = f"multicast {s.multicast_group}:{s.data_port}" if s.multicast else "unicast"
    print(f"# listening to Motive at {s.server_address}:{s.command_port} ({mode})", file=sys.stderr)
    print(f"# positions: {axes_note(s.up_axis)}", file=sys.stderr)
    try:
        while not done.is_set():
            await wait_event(done, 1.0)
            now = time.monotonic()
            if not args.json:
                print_status(rx.stats(now), latest[0] if latest else None, rx.body_ids)
            if args.duration and now - start >= args.duration:
                break
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await task
    if count == 0:
        print(
            f"# no frames received from {s.server_address} (state {rx.state}); is Motive "
            "streaming, and are mocap.server_address / local_interface / multicast right?",
            file=sys.stderr,
        )
        return 1
    return 0


def frame_json(f: MocapFrame, names: dict[str, int]) -> dict[str, Any]:
    by_id = {i: n for n, i in names.items()}
    return {
        "frame": f.frame_number,
        "t": f.timestamp_s,
        "received_s": round(f.received_s, 6),
        "latency_s": f.latency_s,
        "bodies": [
            {
                "id": b.body_id,
                "name": by_id.get(b.body_id),
                "x": _r(b.position[0]),
                "y": _r(b.position[1]),
                "z": _r(b.position[2]),
                "qx": _r(b.quaternion[0]),
                "qy": _r(b.quaternion[1]),
                "qz": _r(b.quaternion[2]),
                "qw": _r(b.quaternion[3]),
                "mean_error_m": b.mean_error_m,
                "valid": b.tracking_valid,
            }
            for b in f.bodies
        ],
    }


def _r(x: float) -> float | None:
    return round(float(x), 6) if math.isfinite(x) else None


def axes_note(up_axis: str) -> str:
    """How the printed positions are meant: always falconryd's Z-up frame, said with its source."""
    if up_axis == "y":
        return "x, y, z in m, Z up (converted from Motive's Y-up: mocap.up_axis y)"
    return (
        "x, y, z in m, Z up (as Motive streams them: mocap.up_axis z; "
        "--up-axis y if Motive streams Y-up)"
    )


def print_status(st: dict[str, Any], f: MocapFrame | None, names: dict[str, int]) -> None:
    lat = st["latency_s"]
    print(
        f"{st['state']:<10} frames={st['frames']} malformed={st['malformed']} "
        f"foreign={st['foreign']} reconnects={st['reconnects']} "
        f"latency={'-' if lat is None else f'{lat * 1000:.1f} ms'}"
    )
    if f is None:
        return
    by_id = {i: n for n, i in names.items()}
    for b in f.bodies:
        bs = st["bodies"].get(str(b.body_id), {})
        p = b.position
        age = bs.get("age_s")
        print(
            f"  {b.body_id:>3} {by_id.get(b.body_id, '?'):<12} "
            f"xyz ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f}) m Z-up  {bs.get('rate_hz', 0):6.1f} Hz  "
            f"age {'-' if age is None else f'{age * 1000:.0f} ms'}"
            f"{'' if b.tracking_valid else '  NOT TRACKED'}"
        )


# --------------------------------------------------------------------------- parsers


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    m = sub.add_parser("mocap", help="motion-capture tools (NatNet)")
    msub = m.add_subparsers(dest="mocap_command", metavar="ACTION")
    msub.required = True

    ls = msub.add_parser("listen", help="show what Motive streams: bodies, rates, ages, latency")
    ls.add_argument("--config", help="read mocap settings from this YAML file")
    ls.add_argument("--server", metavar="ADDR", help="Motive's address (mocap.server_address)")
    g = ls.add_mutually_exclusive_group()
    g.add_argument("--multicast", dest="multicast", action="store_true", default=None)
    g.add_argument("--unicast", dest="multicast", action="store_false")
    ls.add_argument("--interface", metavar="ADDR", help="local NIC address (mocap.local_interface)")
    ls.add_argument("--command-port", type=int, help="Motive's command port (1510)")
    ls.add_argument("--data-port", type=int, help="data port (1511)")
    ls.add_argument("--up-axis", choices=("y", "z"), help="Motive's up axis")
    ls.add_argument("--json", action="store_true", help="one JSON object per frame")
    ls.add_argument("--frames", type=int, default=0, help="stop after N frames")
    ls.add_argument("--duration", type=float, default=0.0, help="stop after S seconds")
    ls.set_defaults(func=_listen)

    dc = msub.add_parser("decode", help="decode a NatNet datagram file or a .pcap/.pcapng capture")
    dc.add_argument("file")
    dc.add_argument("--version", default="auto", help="bitstream version M.m (default: auto)")
    dc.add_argument("--json", action="store_true", help="one JSON object per message")
    dc.add_argument(
        "--port", type=int, action="append", help="NatNet UDP port(s) in a capture (1510, 1511)"
    )
    dc.set_defaults(func=_decode_file)
