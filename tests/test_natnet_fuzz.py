"""The decoder is total: random bytes, truncations, bit flips and forged counts give a message
or a NatNetError — never another exception, a hang or a huge allocation.

Cases: 3000 random datagrams + 1500 random payloads behind a valid header + 1500
truncations + 2400 bit-flipped and 2000 count-forged real or generated packets = 10 400.
"""

from __future__ import annotations

import random
import struct

from _data import NATNET
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from falconryd.mocap import natnet as nn

CAPTURES = NATNET
V3, V41, V42 = (3, 0), (4, 1), (4, 2)


def _seeds() -> list[tuple[bytes, nn.Version]]:
    out = [(p.read_bytes(), V3) for p in sorted(CAPTURES.glob("*.bin"))]
    rb = nn.RigidBody(1, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0, 0.001, 1)
    lm = nn.LabeledMarker(65537, 1.0, 2.0, 3.0, 0.01, 2, 0.0001)
    frame = nn.FrameOfData(
        7,
        marker_sets=(nn.MarkerSet("set", ((1.0, 2.0, 3.0),)),),
        legacy_markers=((0.0, 1.0, 2.0),),
        rigid_bodies=(rb, rb._replace(id=2), rb._replace(id=3)),
        skeletons=(nn.Skeleton(4, (rb,)),),
        assets=(nn.Asset(5, (rb,), (lm,)),),
        labeled_markers=(lm,) * 4,
        force_plates=(nn.AnalogDevice(1, ((1.0, 2.0),)),),
        devices=(nn.AnalogDevice(2, ((3.0,),)),),
        timestamp=12.5,
        precision_timestamp_s=3,
    )
    rbd = nn.RigidBodyDescription(
        "flapper", 1, -1, (0, 0, 0), (nn.RigidBodyMarker((1, 2, 3), 1, "m"),)
    )
    model = nn.ModelDef(
        (
            rbd,
            nn.MarkerSetDescription("set", ("a", "b")),
            nn.SkeletonDescription("sk", 3, (rbd,)),
            nn.DeviceDescription(1, "dev", "sn", 0, 0, ("c1",)),
            nn.CameraDescription("cam", (1, 2, 3), (0, 0, 0, 1)),
            nn.AssetDescription(
                "as", 1, 2, (rbd,), (nn.MarkerDescription("mk", 1, (0, 0, 0), 1, 0),)
            ),
            nn.ForcePlateDescription(
                1, "fp", 1, 1, (0, 0, 0), (0.0,) * 144, (0.0,) * 12, 1, 1, ("x",)
            ),
        )
    )
    for v in (V41, V42):
        out += [(nn.encode(frame, v), v), (nn.encode(model, v), v)]
    out.append((nn.encode(nn.FrameOfData(9, rigid_bodies=(rb,)), V3), V3))
    return out


SEEDS = _seeds()
ALL_VERSIONS = nn.SUPPORTED_VERSIONS
CFG = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow], database=None)


def _total(data: bytes, version: nn.Version) -> None:
    """Decode with the full and the fast decoder; only NatNetError may escape."""
    try:
        msg = nn.decode(data, version)
    except nn.NatNetError as exc:
        assert str(exc)
    else:
        nn.encode(msg, version)  # whatever decodes can be encoded again
    if nn.message_id(data) == nn.MessageId.FRAMEOFDATA:
        try:
            nn.FastFrameDecoder(version).decode(data)
        except nn.NatNetError as exc:
            assert str(exc)


@settings(max_examples=3000, **CFG)
@given(data=st.binary(max_size=400), version=st.sampled_from(ALL_VERSIONS))
def test_random_bytes(data: bytes, version: nn.Version) -> None:
    _total(data, version)


@settings(max_examples=1500, **CFG)
@given(
    msg_id=st.sampled_from([int(m) for m in nn.MessageId]),
    body=st.binary(max_size=300),
    version=st.sampled_from(ALL_VERSIONS),
)
def test_random_payload_with_valid_header(msg_id: int, body: bytes, version: nn.Version) -> None:
    _total(struct.pack("<HH", msg_id, len(body)) + body, version)


@settings(max_examples=1500, **CFG)
@given(seed=st.sampled_from(SEEDS), cut=st.integers(0, 2000), fix_header=st.booleans())
def test_truncations(seed: tuple[bytes, nn.Version], cut: int, fix_header: bool) -> None:
    data, version = seed
    short = data[: cut % (len(data) + 1)]
    if fix_header and len(short) >= 4:  # a consistent header makes the body the thing to check
        short = short[:2] + struct.pack("<H", len(short) - 4) + short[4:]
    _total(short, version)


# Flips and forged counts: each hypothesis example drives BATCH mutations of its seed from one
# drawn integer (decoding is ~70 µs, hypothesis' own cost per example ~1 ms): 600 × 4 + 500 × 4.
BATCH = 4


@settings(max_examples=600, **CFG)
@given(seed=st.sampled_from(SEEDS), bits=st.integers(0, 2**64 - 1))
def test_bit_flips(seed: tuple[bytes, nn.Version], bits: int) -> None:
    data, version = seed
    body = len(data) - 4
    rng = random.Random(bits)
    for _ in range(BATCH):
        b = bytearray(data)
        for _ in range(rng.randint(1, 4)):
            if body > 0:
                f = rng.getrandbits(32)
                b[4 + (f >> 3) % body] ^= 1 << (f & 7)
        _total(bytes(b), version)


FORGED = [-1, -(2**31), 2**31 - 1, 2**24, 10**6, 65535, 0, 1, 2, 38, 26]


@settings(max_examples=500, **CFG)
@given(seed=st.sampled_from(SEEDS), bits=st.integers(0, 2**64 - 1))
def test_forged_counts(seed: tuple[bytes, nn.Version], bits: int) -> None:
    data, version = seed
    if len(data) < 8:
        return
    rng = random.Random(bits)
    for _ in range(BATCH):
        b = bytearray(data)
        i = 4 + rng.randrange(len(b) - 7)  # any offset: counts sit at unaligned places too
        value = rng.choice(FORGED) if rng.random() < 0.6 else rng.randint(-(2**31), 2**31 - 1)
        b[i : i + 4] = struct.pack("<i", value)
        _total(bytes(b), version)


def test_seeds_are_valid() -> None:
    for data, version in SEEDS:
        assert nn.encode(nn.decode(data, version), version) == data
