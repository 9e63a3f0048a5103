"""A clone stands on its own: its data-dependent tests pass with nothing beside it.

`git clone` of HEAD into an empty temporary directory, then a subset of the data-dependent
tests that opens every bundled data file, run from the clone (its own `falconryd`, no
$FALCONRYD_DATA). An audit hook in the child records which data files were opened, so a
data file no test reads (or a test that reads data from elsewhere) shows up here.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# the real recordings this subset covers (other helpers' fixtures under tests/data have theirs)
DATA_DIRS = ("tests/data/natnet", "tests/data/flapper-flights", "falconryd/data")
DOCS = {".md", ""}  # provenance files and LICENSE-*: read by people, not tests

# One test per data file at least (the hook below checks that they are all opened).
SUBSET = (
    "tests/test_natnet_captures.py",
    "tests/test_natnet_traffic.py",
    "tests/test_tracker_flights.py",
    "tests/test_calibration.py::test_b_takeoff_follows_the_recorded_flight",
    "tests/test_scenarios.py::test_recorded_walk_comes_with_the_package",
    "tests/test_human.py::test_replay_follows_the_recorded_chest",
    "tests/test_foxglove.py::test_the_vendored_schemas_are_the_published_definitions",
)

PLUGIN = textwrap.dedent(
    """
    import os, sys

    _opened = set()

    def _hook(event, args):
        if event == "open" and isinstance(args[0], (str, bytes, os.PathLike)):
            _opened.add(os.path.realpath(os.fsdecode(args[0])))

    sys.addaudithook(_hook)

    def pytest_sessionfinish(session, exitstatus):
        with open(os.environ["OPENED_LIST"], "w") as f:
            f.write("\\n".join(sorted(_opened)))
    """
)


def _git(*args: str, cwd: Path) -> str:
    r = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, f"git {' '.join(args)}: {r.stderr.strip()}"
    return r.stdout


def test_a_clone_alone_passes_its_data_dependent_tests(tmp_path: Path) -> None:
    alone = tmp_path / "alone"
    alone.mkdir()
    clone = alone / "falconryd"
    _git("clone", "--quiet", "--no-hardlinks", str(ROOT), str(clone), cwd=alone)
    assert sorted(p.name for p in alone.iterdir()) == ["falconryd"]  # nothing beside it

    # No tracked file reaches outside the repository for data.
    hits = subprocess.run(
        ["git", "grep", "-n", "-I", "-e", "../shared", "-e", '"shared" / "data"', "--",
         ".", ":!tests/test_standalone_clone.py"],
        cwd=clone, capture_output=True, text=True,
    )  # fmt: skip
    assert hits.returncode == 1, f"files still point at ../shared:\n{hits.stdout}"

    plugin_dir = tmp_path / "plugin"
    plugin_dir.mkdir()
    (plugin_dir / "opened_files.py").write_text(PLUGIN)
    opened_list = tmp_path / "opened.txt"
    env = {k: v for k, v in os.environ.items() if k != "FALCONRYD_DATA"}
    env["PYTHONPATH"] = str(plugin_dir)
    env["OPENED_LIST"] = str(opened_list)

    where = subprocess.run(
        [sys.executable, "-c", "import falconryd; print(falconryd.__file__)"],
        cwd=clone, env=env, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert Path(where.stdout.strip()).is_relative_to(clone), where.stdout + where.stderr

    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "opened_files", "-p", "no:cacheprovider",
         *SUBSET],
        cwd=clone, env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    assert " passed" in r.stdout and "error" not in r.stdout.splitlines()[-1], r.stdout[-500:]

    opened = set(opened_list.read_text().splitlines())
    data = {
        os.path.realpath(p)
        for d in DATA_DIRS
        for p in (clone / d).rglob("*")
        if p.is_file() and p.suffix not in DOCS
    }
    assert len(data) >= 20  # the captures, the flight slices and the walk
    assert data <= opened, f"bundled but never read by the subset: {sorted(data - opened)}"
    outside = {p for p in opened if "/shared/" in p}
    assert not outside, f"read from outside the clone: {sorted(outside)}"
