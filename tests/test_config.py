"""Configuration: strict YAML, typed validation, named errors, and the CLI check."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from falconryd.config import Config, config_from_mapping, load_config, render_yaml, replace
from falconryd.errors import ConfigError

ROOT = Path(__file__).resolve().parents[1]


def problems_of(text: str, tmp_path: Path) -> list[str]:
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(f)
    return info.value.problems


def test_shipped_file_is_the_defaults() -> None:
    assert load_config(ROOT / "etc" / "falconryd.yaml") == Config()
    assert (ROOT / "etc" / "falconryd.yaml").read_text() == render_yaml()


def test_paper_defaults() -> None:
    c = Config()
    assert c.gesture.d_th_m == 0.30
    assert c.planner.r_v_m == 1.25 and c.planner.r_s_m == 0.30
    assert c.planner.k_prime == 0.2 and c.planner.k_prime_near == 0.5
    assert c.planner.dt_s == 0.1 and c.planner.v_max_mps == 1.0


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        (
            "planner:\n  k_prime: fast\n",
            "planner.k_prime: expected a number in (0, 0.33], got 'fast'",
        ),
        ("planner:\n  k_prime: 0.5\n", "planner.k_prime: expected a number in (0, 0.33], got 0.5"),
        ("planner:\n  kindd: paper\n", "planner.kindd: unknown key (did you mean 'kind'?)"),
        (
            "mocap:\n  data_port: 70000\n",
            "mocap.data_port: expected an integer in [0, 65535], got 70000",
        ),
        ("mocap:\n  multicast: 1\n", "mocap.multicast: expected true or false, got 1"),
        ("mocap:\n  up_axis: x\n", "mocap.up_axis: expected one of 'z', 'y', got 'x'"),
        ("a: 1\na: 2\n", "duplicate key 'a'"),
        ("planner: [1, 2\n", "YAML:"),
        ("planner: 3\n", "planner: expected a mapping of settings, got 3"),
        ("x: !!python/object/apply:os.system [ls]\n", "could not determine a constructor"),
        ("user:\n  arm_length_m: 0.3\n", "planner.r_s_m: must be below user.arm_length_m"),
    ],
)
def test_each_bad_config_is_named(text: str, expected: str, tmp_path: Path) -> None:
    found = problems_of(text, tmp_path)
    assert any(expected in p for p in found), found


def test_all_problems_reported_at_once(tmp_path: Path) -> None:
    found = problems_of("planner:\n  k_prime: fast\n  dt_s: -1\nmocap:\n  colour: red\n", tmp_path)
    assert len(found) == 3


def test_missing_file(tmp_path: Path) -> None:
    assert any("file not found" in p for p in problems_of_missing(tmp_path))


def problems_of_missing(tmp_path: Path) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_config(tmp_path / "absent.yaml")
    return info.value.problems


def test_partial_file_keeps_other_defaults() -> None:
    c = config_from_mapping({"planner": {"kind": "paper"}, "daemon": {"socket_mode": 0o600}})
    assert c.planner.kind == "paper" and c.planner.k_prime == 0.2 and c.daemon.socket_mode == 0o600


def test_replace_dotted() -> None:
    c = replace(Config(), **{"planner.kind": "paper", "safety.fence.max_m": (1.0, 1.0, 1.0)})
    assert c.planner.kind == "paper" and c.safety.fence.max_m == (1.0, 1.0, 1.0)


@pytest.mark.parametrize(
    ("text", "code", "needle"),
    [("", 0, "OK"), ("planner:\n  k_prime: fast\n", 2, "planner.k_prime")],
)
def test_check_config_cli(text: str, code: int, needle: str, tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(text)
    r = subprocess.run(
        [sys.executable, "-m", "falconryd", "check-config", str(f)], capture_output=True, text=True
    )
    assert r.returncode == code
    assert needle in r.stdout + r.stderr
    assert "Traceback" not in r.stderr


def test_check_config_missing_file_cli(tmp_path: Path) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "falconryd", "check-config", str(tmp_path / "nope.yaml")],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 2 and "file not found" in r.stderr


def test_configuration_reference_is_current() -> None:
    """docs/configuration.md is generated from the same metadata; regenerate it when keys change:
    `falconryd config reference > docs/configuration.md`."""
    from falconryd.config import render_markdown

    assert (ROOT / "docs" / "configuration.md").read_text() == render_markdown()
