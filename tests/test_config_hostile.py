"""Issue 12's hostile configuration files: each is refused, naming the key, in one short line."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from falconryd.config import QUOTE_CHARS, Config, load_config, quote
from falconryd.errors import ConfigError

KEY = "ab" * 32  # a valid MAVLink signing key, 64 hex digits

HOSTILE = [
    # (file text, a problem must contain this)
    ("safety:\n  corridor_speed_mps: 100\n", "safety.corridor_speed_mps"),
    ("safety:\n  corridor_speed_mps: 0.9\n  v_max_mps: 0.5\n", "must not exceed safety.v_max"),
    ("safety:\n  fence: {min_m: [-1e300, -1e300, -1], max_m: [1e300, 1e300, 3]}\n", "fence.min_m"),
    ("safety:\n  fence: {min_m: [1, 1, -0.1], max_m: [4, 4, 2.5]}\n", "world origin"),
    ("safety:\n  fence: {min_m: [-3, -3, -0.1], max_m: [3, 3, 0.8]}\n", "takeoff_height"),
    ("safety:\n  fence: {min_m: [-3, -3, 0.5], max_m: [3, 3, 2.5]}\n", "below the floor"),
    ("safety:\n  fence: {min_m: [-0.5, -3, -0.1], max_m: [0.5, 3, 2.5]}\n", "approach area"),
    ("radio:\n  crazyflie: {pos_kp_xy: 0}\n", "radio.crazyflie.pos_kp_xy"),
    ("radio:\n  crazyflie: {pos_kp_xy: 1000000}\n", "radio.crazyflie.pos_kp_xy"),
    ("radio:\n  crazyflie: {pitch_kp: 1e30}\n", "radio.crazyflie.pitch_kp"),
    ("tracker:\n  gate_sigma: 1e308\n", "tracker.gate_sigma"),
    ("tracker:\n  reset_after_rejects: 1\n", "tracker.reset_after_rejects"),
    ("tracker:\n  trusted_age_s: 1000000\n", "tracker.trusted_age_s"),
    ("safety:\n  a_max_mps2: 1e300\n", "safety.a_max_mps2"),
    ("safety:\n  reaction_time_s: 0\n", "safety.reaction_time_s"),
    ("user:\n  elbow_height_m: 1.6\n  eye_height_m: 1.5\n", "user.elbow_height_m"),
    ("daemon:\n  socket_mode: 0777\n", "world-writable"),
    ("daemon:\n  socket_mode: 0066\n", "owner needs read and write"),
    ("mocap:\n  natnet_version: '9.9'\n", "mocap.natnet_version"),
    ("mocap:\n  chest_forward_axis: [0, 0, 0]\n", "chest_forward_axis"),
    ("radio:\n  uri: carrierpigeon://coop/1\n", "unknown scheme 'carrierpigeon'"),
    ("radio:\n  uri: radoi://0/80/2M\n", "unknown scheme 'radoi'"),
    ("radio:\n  signing_key_file: /nonexistent/key\n", "radio.signing_key_file"),
    # what was already refused stays refused
    ("planner:\n  v_max_mps: 100\n", "planner.v_max_mps"),
    ("safety:\n  keep_out_radius_m: -1\n", "safety.keep_out_radius_m"),
    ("safety:\n  v_max_mps: .nan\n", "safety.v_max_mps"),
    ("safety:\n  v_max_mps: 1e400\n", "safety.v_max_mps"),
    ("safety:\n  v_max_mps: 1\n  v_max_mps: 2\n", "duplicate key"),
    ("safety: !!python/object:os.system {}\n", "YAML"),
]


@pytest.mark.parametrize(("text", "needle"), HOSTILE)
def test_hostile_file_is_refused(text: str, needle: str, tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_config(f)
    msg = "\n".join(info.value.problems)
    assert needle in msg, msg
    assert all(len(p) < 400 for p in info.value.problems)


def test_signing_key_file_checked_for_content_and_size(tmp_path: Path) -> None:
    good = tmp_path / "key"
    good.write_text(KEY + "\n")
    cfg = tmp_path / "c.yaml"
    cfg.write_text(f"radio:\n  uri: mavlink+udp://127.0.0.1:14550\n  signing_key_file: {good}\n")
    assert load_config(cfg).radio.signing_key_file == str(good)
    short = tmp_path / "short"
    short.write_text("abcd")
    cfg.write_text(f"radio:\n  signing_key_file: {short}\n")
    with pytest.raises(ConfigError, match="expected 32 bytes"):
        load_config(cfg)
    cfg.write_text("radio:\n  signing_key_file: /dev/zero\n")  # would read forever
    with pytest.raises(ConfigError, match="not a regular file"):
        load_config(cfg)


def _alias_bomb(levels: int = 9, width: int = 9) -> str:
    lines = ["a0: &a0 [" + ", ".join(['"lol"'] * width) + "]"]
    for i in range(1, levels):
        lines.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * width) + "]")
    return "\n".join(lines)


@pytest.mark.parametrize("where", ["safety:\n  v_max_mps: *a8\n", "bomb: *a8\n", "safety: *a8\n"])
def test_alias_bomb_is_refused_fast_with_a_short_message(where: str, tmp_path: Path) -> None:
    # 9 levels x 9: the value expands to 9^9 ≈ 387 million strings; the message quotes ~80 chars
    anchors = "\n".join("  " + ln for ln in _alias_bomb().splitlines())
    f = tmp_path / "bomb.yaml"
    f.write_text(f"tracker:\n{anchors}\n{where}")
    t0 = time.monotonic()
    with pytest.raises(ConfigError) as info:
        load_config(f)
    took = time.monotonic() - t0
    assert took < 5.0  # generous for a busy CI box; it takes milliseconds
    assert len(str(info.value)) < 2000


def test_quote_is_bounded() -> None:
    nested: list = ["x" * 10_000]
    for _ in range(50):
        nested = [nested] * 9
    assert len(quote(nested)) <= QUOTE_CHARS
    assert len(quote("y" * 10**6)) <= QUOTE_CHARS
    assert len(quote(10**4000)) <= QUOTE_CHARS
    assert quote("v") == "'v'"


def test_huge_file_is_refused_without_reading_it(tmp_path: Path) -> None:
    f = tmp_path / "big.yaml"
    with f.open("wb") as fh:
        fh.truncate(2 << 20)
    with pytest.raises(ConfigError, match="more than"):
        load_config(f)


def test_long_unknown_key_is_quoted_short(tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("safety:\n  ? " + "k" * 100_000 + "\n  : 1\n")  # explicit: no 1024 limit
    with pytest.raises(ConfigError) as info:
        load_config(f)
    assert "unknown key" in info.value.problems[0] and len(info.value.problems[0]) < 200


@pytest.mark.parametrize("command", ["check-config", "run"])
def test_check_config_and_run_exit_2_on_the_same_bad_file(command: str, tmp_path: Path) -> None:
    f = tmp_path / "c.yaml"
    f.write_text("radio:\n  uri: carrierpigeon://coop/1\nsafety:\n  corridor_speed_mps: 100\n")
    args = [command, str(f)] if command == "check-config" else [command, "--config", str(f)]
    r = subprocess.run(
        [sys.executable, "-m", "falconryd", *args], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 2, r.stderr
    assert "safety.corridor_speed_mps" in r.stderr and "Traceback" not in r.stderr


def test_defaults_pass_every_rule() -> None:
    from falconryd.config import _cross_checks, _runtime_checks

    assert _cross_checks(Config()) == [] and _runtime_checks(Config()) == []


# ---------------------------------------------------------------------- scenarios: same guards


@pytest.mark.parametrize(
    "where",
    [
        "name: bomb\nduration_s: *a8\n",
        "name: bomb\ndescription: *a8\n",
        "name: bomb\nmocap: *a8\n",
        "name: bomb\ndrone: {position: *a8}\n",
    ],
)
def test_scenario_alias_bomb_is_refused_fast(where: str, tmp_path: Path) -> None:
    from falconryd.errors import FalconrydError
    from falconryd.sim.scenarios import load_scenario

    f = tmp_path / "bomb.yaml"
    f.write_text("expect:\n  notes:\n" + "\n".join(
        "    " + ln for ln in _alias_bomb().splitlines()
    ) + "\n" + where)  # fmt: skip
    t0 = time.monotonic()
    with pytest.raises(FalconrydError) as info:
        load_scenario(f)
    assert time.monotonic() - t0 < 5.0  # generous: it takes milliseconds
    assert len(str(info.value)) < 600, str(info.value)[:300]


def test_huge_scenario_file_is_refused(tmp_path: Path) -> None:
    from falconryd.errors import FalconrydError
    from falconryd.sim.scenarios import load_scenario

    f = tmp_path / "big.yaml"
    with f.open("wb") as fh:
        fh.truncate(2 << 20)
    with pytest.raises(FalconrydError, match="more than"):
        load_scenario(f)
