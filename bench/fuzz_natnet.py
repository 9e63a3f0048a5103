"""Coverage-guided fuzzing of the NatNet decoders with atheris, for long runs.

    bench/.venv/bin/pip install atheris        # not a project dependency
    bench/.venv/bin/python bench/fuzz_natnet.py bench/natnet_corpus -max_total_time=3600

The corpus directory is seeded with the real Motive captures and generated
4.1/4.2 packets on first use. A finding is any exception other than
NatNetError from `decode` or `FastFrameDecoder.decode`, or a decoded message
that `encode` cannot write back.
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path

import atheris

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

with atheris.instrument_imports():
    from falconryd.mocap import natnet as nn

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
        with contextlib.suppress(nn.NatNetError):
            nn.FastFrameDecoder(version).decode(packet)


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


def main() -> None:
    dirs = [a for a in sys.argv[1:] if not a.startswith("-")]
    for d in dirs:
        seed_corpus(Path(d))
    atheris.Setup(sys.argv, one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
