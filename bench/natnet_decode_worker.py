"""Runs inside bench/.venv (with the PyPI clients): times every decoder on the same bytes.

argv: repo root, "1" for a quick run. Prints one JSON object: decoder → frame → µs or error.
"""

import contextlib
import io
import json
import sys
import timeit

sys.path.insert(0, sys.argv[1])
from falconryd.mocap import natnet as nn


def build(n_rb, n_lm):
    rbs = tuple(
        nn.RigidBody(i + 1, 0.1 * i, 1.0, -0.5, 0.0, 0.0, 0.0, 1.0, 0.0004, 1) for i in range(n_rb)
    )
    lms = tuple(
        nn.LabeledMarker(
            ((i % max(n_rb, 1) + 1) << 16) | (i + 1), 0.01 * i, 1.0, 0.2, 0.014, 2, 0.0002
        )
        for i in range(n_lm)
    )
    return nn.encode(
        nn.FrameOfData(
            1234,
            rigid_bodies=rbs,
            labeled_markers=lms,
            timestamp=12.5,
            stamp_mid_exposure=100,
            stamp_data_received=200,
            stamp_transmit=300,
        ),
        (4, 1),
    )


def clients():
    out = {}
    fast = nn.FastFrameDecoder((4, 1))
    out["falconryd full decode"] = (
        lambda d: nn.decode(d, (4, 1)),
        lambda r: [b.id for b in r.rigid_bodies],
    )
    out["falconryd fast path"] = (fast.decode, lambda r: [b.id for b in r.bodies])
    try:
        from natnet.data_frame import DataFrame
        from natnet.packet_buffer import PacketBuffer
        from natnet.version import Version

        v = Version(4, 1, 0, 0)

        def nat(d):
            b = PacketBuffer(d)
            b.read_uint16()
            b.read_uint16()
            return DataFrame.read_from_buffer(b, v)

        out["natnet 0.3.0"] = (nat, lambda r: [x.id_num for x in r.rigid_bodies])
    except Exception as e:
        out["natnet 0.3.0"] = repr(e)
    try:
        import importlib.metadata as md

        from new_natnet_client.Unpackers import DataUnpackerV4_1

        name = "new-natnet-client " + md.version("new-natnet-client")
        out[name] = (
            lambda d: DataUnpackerV4_1.unpack_mocap_data(d[4:]),
            lambda r: [x.id for x in r.rigid_body_data.rigid_bodies],
        )
    except Exception as e:
        out["new-natnet-client"] = repr(e)
    try:
        import importlib.metadata as md

        from natnetsdk.NatNetClient import NatNetClient

        c = NatNetClient()
        un = c._NatNetClient__unpack_mocap_data

        def sdk(d):
            with contextlib.redirect_stdout(io.StringIO()):
                return un(d[4:], len(d) - 4, 4, 1)

        out["natnetsdk " + md.version("natnetsdk")] = (
            sdk,
            lambda r: [x.id_num for x in r[1].rigid_body_data.rigid_body_list],
        )
    except Exception as e:
        out["natnetsdk"] = repr(e)
    return out


quick = sys.argv[2] == "1"
frames = {"3 rb + 12 markers": build(3, 12), "50 rb + 500 markers": build(50, 500)}
res, timers = {}, []
for label, fn in clients().items():
    res[label] = {}
    for fname, data in frames.items():
        if isinstance(fn, str):
            res[label][fname] = {"error": fn}
            continue
        dec, ids = fn
        try:
            got = ids(dec(data))
            want = list(range(1, len(got) + 1))
            if got != want or len(got) != int(fname.split()[0]):
                res[label][fname] = {"error": f"decoded wrong rigid bodies {got[:5]}"}
                continue
        except Exception as e:
            res[label][fname] = {"error": f"{type(e).__name__}: {e}"[:120]}
            continue
        t = timeit.Timer(lambda dec=dec, data=data: dec(data))
        n, _ = t.autorange()
        timers.append((label, fname, t, max(1, n // 4)))
        res[label][fname] = {"us": float("inf")}
# Interleaved rounds: every decoder is timed in every round, so a load spike on this
# shared machine hits all of them alike; the best round of each is reported.
for _ in range(5 if quick else 15):
    for label, fname, t, n in timers:
        res[label][fname]["us"] = min(res[label][fname]["us"], t.timeit(n) / n * 1e6)
print(json.dumps(res))
