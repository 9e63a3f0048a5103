"""Fuzzing of the NatNet decoders and the mocap guards behind them, for long runs.

    bench/.venv/bin/pip install atheris        # not a project dependency
    bench/.venv/bin/python bench/fuzz_natnet.py bench/natnet_corpus -max_total_time=3600
    python bench/fuzz_natnet.py --cases 1000000  # no atheris: seeded random mutations

The corpus directory is seeded with the real Motive captures and generated
4.1/4.2 packets on first use. A finding is any exception other than
NatNetError from `decode` or `FastFrameDecoder.decode`, a decoded message
that `encode` cannot write back, or any exception from what a decoded frame
goes through next: `to_mocap_frame`, `StreamGuard.frame_ok` and the
`PoseGate` (a hostile but well-formed frame must be judged, never crash).
"""

from __future__ import annotations

import random
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

try:
    import atheris
except ImportError:  # the --cases mode needs no atheris
    atheris = None

if atheris is not None:
    with atheris.instrument_imports():
        from falconryd.mocap import natnet as nn
else:
    from falconryd.mocap import natnet as nn
from falconryd.config import Config  # noqa: E402
from falconryd.mocap.frames import to_mocap_frame  # noqa: E402
from falconryd.mocap.stream_guard import StreamGuard  # noqa: E402
from falconryd.safety.pose_gate import GateLimits, PoseGate  # noqa: E402

GUARD = StreamGuard()
GATE = PoseGate(GateLimits.from_config(Config()))
_clock = [0.0]

VERSIONS = nn.SUPPORTED_VERSIONS
CAPTURES = ROOT / "tests" / "data" / "natnet"


def one_input(data: bytes) -> None:
    if not data:
        return
    version = VERSIONS[data[0] % len(VERSIONS)]
    packet = data[1:]
    try:
        msg = nn.decode(packet, version)
    except nn.NatNetError:
        pass
    else:
        nn.encode(msg, version)
    if nn.message_id(packet) == nn.MessageId.FRAMEOFDATA:
        try:
            fast = nn.FastFrameDecoder(version).decode(packet)
        except nn.NatNetError:
            return
        _guards(fast)


def _guards(fast: object) -> None:
    """What a decoded frame meets next in the daemon: conversion, sequence, pose gate."""
    _clock[0] += 1 / 120
    now = _clock[0]
    GUARD.frame_ok(fast.frame_number, now)  # type: ignore[attr-defined]
    for axis in ("y", "z"):
        frame = to_mocap_frame(fast, axis, now, None)  # type: ignore[arg-type]
        for b in frame.bodies:
            GATE.check(b.position, t=now, tracking_valid=b.tracking_valid, latency_s=None)


def seed_corpus(directory: Path) -> None:
    directory.mkdir(parents=True, exist_ok=True)
    if any(directory.iterdir()):
        return
    for i, p in enumerate(sorted(CAPTURES.glob("*.bin"))):
        (directory / f"capture{i}").write_bytes(bytes([VERSIONS.index((3, 0))]) + p.read_bytes())
    rb = nn.RigidBody(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 0.001, 1)
    frame = nn.FrameOfData(
        7,
        marker_sets=(nn.MarkerSet("set", ((1.0, 2.0, 3.0),)),),
        rigid_bodies=(rb, rb._replace(id=2)),
        assets=(nn.Asset(5, (rb,), ()),),
        labeled_markers=(nn.LabeledMarker(65537, 1.0, 2.0, 3.0, 0.01, 2, 0.0),),
        force_plates=(nn.AnalogDevice(1, ((1.0,),)),),
    )
    model = nn.ModelDef(
        (nn.RigidBodyDescription("flapper", 1), nn.CameraDescription("c", (0, 0, 0), (0, 0, 0, 1)))
    )
    for v in ((4, 1), (4, 2)):
        tag = bytes([VERSIONS.index(v)])
        (directory / f"frame{v[0]}{v[1]}").write_bytes(tag + nn.encode(frame, v))
        (directory / f"model{v[0]}{v[1]}").write_bytes(tag + nn.encode(model, v))


def mutate(rng: random.Random, seeds: list[bytes]) -> bytes:
    b = bytearray(rng.choice(seeds))
    for _ in range(rng.randint(1, 8)):
        op = rng.randrange(5)
        if op == 0 and b:
            b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
        elif op == 1 and b:  # a plausible-looking field: random 4 bytes (floats, counts)
            i = rng.randrange(len(b))
            b[i : i + 4] = rng.randbytes(4)
        elif op == 2:
            b = b[: rng.randrange(len(b) + 1)]
        elif op == 3 and len(b) > 1:
            i = rng.randrange(1, len(b))
            b = b[:i] + b[i:][: rng.randrange(len(b) - i + 1)] * rng.randint(1, 3)
        else:
            b.insert(rng.randrange(len(b) + 1), rng.randrange(256))
    return bytes(b)


def random_cases(cases: int, seed: int) -> int:
    """Seeded mutation fuzzing without atheris; prints counts, returns the exit code."""
    import tempfile
    import time

    corpus = Path(tempfile.mkdtemp()) / "corpus"
    seed_corpus(corpus)
    seeds = [p.read_bytes() for p in sorted(corpus.iterdir())]
    rng = random.Random(seed)
    findings = 0
    t0 = time.perf_counter()
    for k in range(cases):
        data = mutate(rng, seeds)
        try:
            one_input(data)
        except Exception as exc:
            findings += 1
            if findings <= 10:
                print(f"case {k}: {type(exc).__name__}: {exc} ({data[:40].hex()}...)")
    wall = time.perf_counter() - t0
    print(
        f"{cases} cases in {wall:.0f} s, {findings} findings; pose gate "
        f"{GATE.accepted} accepted / {GATE.rejected} rejected; stream guard {GUARD.counters}"
    )
    return 1 if findings else 0


def main() -> int:
    if "--cases" in sys.argv:
        i = sys.argv.index("--cases")
        return random_cases(int(sys.argv[i + 1]), seed=0)
    if atheris is None:
        print("atheris is not installed: pip install atheris, or use --cases N")
        return 2
    dirs = [a for a in sys.argv[1:] if not a.startswith("-")]
    for d in dirs:
        seed_corpus(Path(d))
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
