"""µs per decoded NatNet 4.1 frame: falconryd's full and fast decoders vs the PyPI clients.

    python3 bench/natnet_decode.py [--quick]

Two frames, built with falconryd's encoder (and checked to decode in every
client): the daemon's case (3 rigid bodies + 12 labeled markers) and a busy
room (50 rigid bodies + 500 labeled markers). The PyPI clients `natnet`
0.3.0, `new-natnet-client` and `natnetsdk` are installed into a venv this
script makes (`bench/.venv`, gitignored, never project dependencies); all
decoders run in that one interpreter, in the same run, on the same bytes.
Also reports the tracker's cost per update (project interpreter).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
import venv
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
VENV = HERE / ".venv"
PYPI = ["natnet==0.3.0", "new-natnet-client", "natnetsdk"]

WORKER = HERE / "natnet_decode_worker.py"


def ensure_venv() -> Path:
    py = VENV / "bin" / "python"
    if not py.exists():
        venv.EnvBuilder(with_pip=True).create(VENV)
    missing = subprocess.run(
        [str(py), "-c", "import natnet, new_natnet_client, natnetsdk"], capture_output=True
    ).returncode
    if missing:
        r = subprocess.run(
            [str(py), "-m", "pip", "install", "-q", *PYPI], capture_output=True, text=True
        )
        if r.returncode:
            print(f"# pip could not install every client: {r.stderr.strip()[-400:]}")
    return py


def tracker_cost(n: int = 3000) -> dict[str, float]:
    sys.path.insert(0, str(ROOT))
    import numpy as np

    from falconryd.config import MocapSettings, TrackerSettings
    from falconryd.mocap.tracker import Tracker
    from falconryd.scene import MocapFrame, RigidBodySample

    out = {}
    for model in ("ca", "cv"):
        import dataclasses

        trk = Tracker(MocapSettings(), dataclasses.replace(TrackerSettings(), model=model))
        trk.set_body_ids({"drone": 1, "palm": 2, "chest": 3})
        q = np.array([0.0, 0.0, 0.0, 1.0])
        rng = np.random.default_rng(0)
        frames = [
            MocapFrame(
                k,
                k / 120,
                k / 120,
                tuple(
                    RigidBodySample(i, np.array([0.01 * k, i, 1.0]) + rng.normal(0, 5e-4, 3), q)
                    for i in (1, 2, 3)
                ),
            )
            for k in range(n)
        ]
        t0 = time.perf_counter()
        for f in frames:
            trk.ingest(f)
        dt = time.perf_counter() - t0
        t1 = time.perf_counter()
        for k in range(n):
            trk.scene(k / 120)
        ds = time.perf_counter() - t1
        out[model] = {"us_per_body_update": dt / n / 3 * 1e6, "us_per_scene": ds / n * 1e6}
    return out


def main() -> int:
    quick = "--quick" in sys.argv
    py = ensure_venv()
    r = subprocess.run(
        [str(py), str(WORKER), str(ROOT), "1" if quick else "0"],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"},
    )
    if r.returncode:
        print(r.stderr)
        return 1
    res = json.loads(r.stdout.strip().splitlines()[-1])
    names = list(res)
    cols = ["3 rb + 12 markers", "50 rb + 500 markers"]
    print(f"NatNet 4.1 FRAMEOFDATA decode, µs per frame (best round), {sys.version.split()[0]}")
    print(f"| decoder | {' | '.join(cols)} |")
    print("|---|" + "---:|" * len(cols))
    for n in names:
        cells = []
        for c in cols:
            v = res[n][c]
            cells.append(f"{v['us']:.1f}" if "us" in v else f"fails: {v['error']}")
        print(f"| {n} | {' | '.join(cells)} |")
    others = [n for n in names if not n.startswith("falconryd")]
    for c in cols:
        full = res["falconryd full decode"][c]["us"]
        ok = [res[n][c]["us"] for n in others if "us" in res[n][c]]
        if ok:
            print(f"{c}: full decode {min(ok) / full:.1f}× faster than the fastest PyPI client")
    fast3 = res["falconryd fast path"][cols[0]]["us"]
    print(f"fast path, 3-body frame: {fast3:.2f} µs (goal < 5 µs)")
    print(
        "tracker:",
        json.dumps({k: {a: round(b, 1) for a, b in v.items()} for k, v in tracker_cost().items()}),
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
