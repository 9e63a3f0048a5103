"""The top-level CLI: bad arguments, unknown commands and a closed pipe end cleanly."""

from __future__ import annotations

import subprocess
import sys


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "falconryd", *args], capture_output=True, text=True, timeout=60
    )


def test_unknown_command_and_bad_argument() -> None:
    r = run("fly")
    assert r.returncode == 2 and "invalid choice: 'fly'" in r.stderr and "Traceback" not in r.stderr
    r = run("world", "--natnet-port", "99999")
    assert r.returncode == 2 and "port 99999 is outside 0..65535" in r.stderr
    r = run("sim", "--scenario", "no-such-scenario", "--lockstep")
    assert r.returncode == 2 and "no-such-scenario" in r.stderr and "Traceback" not in r.stderr


def test_closed_pipe_ends_quietly() -> None:
    p = subprocess.Popen(
        [sys.executable, "-c", "import sys, falconryd.cli as c; sys.exit(c.main(['scenarios']))"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    assert p.stdout is not None
    p.stdout.close()  # the reader leaves before the first line
    _, err = p.communicate(timeout=60)
    assert b"Traceback" not in err


def test_scenarios_are_listed_whole_wrapped_to_the_terminal() -> None:
    import json
    import os

    env = {**os.environ, "COLUMNS": "80"}
    r = subprocess.run(
        [sys.executable, "-m", "falconryd", "scenarios"],
        capture_output=True, text=True, timeout=60, env=env,
    )  # fmt: skip
    assert r.returncode == 0 and r.stderr == ""
    lines = r.stdout.splitlines()
    assert all(len(ln) <= 80 for ln in lines), max(lines, key=len)
    rows = json.loads(run("scenarios", "--json").stdout)
    words = r.stdout.split()
    for row in rows:  # every description word by word, in order, nothing cut
        desc = row["description"].split()
        start = words.index(row["name"]) + 1
        assert words[start : start + len(desc)] == desc, row["name"]
