"""A new participant without a restart: `user set` (arm length = r_p, height = altitude band)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from falconryd.config import Config
from falconryd.core import Core
from falconryd.errors import ConfigError
from falconryd.events import UserChanged
from falconryd.flightlog.reader import load_log
from falconryd.flightlog.recorder import Recorder
from falconryd.flightlog.records import RecordWriter
from falconryd.user import user_config


def test_user_config_sets_r_p_and_the_altitude_band() -> None:
    cfg = user_config(Config(), arm_length_m=0.68, height_m=1.75)
    assert cfg.user.arm_length_m == 0.68
    assert cfg.user.elbow_height_m == pytest.approx(0.63 * 1.75)
    assert cfg.user.eye_height_m == pytest.approx(0.936 * 1.75)
    only_arm = user_config(Config(), arm_length_m=0.6)
    assert only_arm.user.eye_height_m is None  # height not given: the band from the chest


@pytest.mark.parametrize(
    ("arm", "height", "words"),
    [
        (1.3, None, "user.arm_length_m"),  # beyond the config range
        (0.40, None, "keep_out"),  # the palm would be inside the keep-out sphere
        (None, 3.5, "height_m"),
        (math.nan, None, "arm_length_m"),
        ("long", None, "arm_length_m"),
    ],
)
def test_bad_user_values_are_refused_by_name(arm, height, words) -> None:
    with pytest.raises(ConfigError, match=words):
        user_config(Config(), arm_length_m=arm, height_m=height)


def test_core_changes_the_user_while_idle_and_refuses_in_flight(tmp_path: Path) -> None:
    rec = Recorder(tmp_path / "u.mcap")
    log = RecordWriter(rec)  # the drivers record what the Core returns
    core = Core(Config())
    assert core.status(0.0)["user"]["source"] == "config"
    changed = core.set_user(1.0, arm_length_m=0.68, height_m=1.75)
    assert isinstance(changed, UserChanged), changed
    log.write([changed])
    assert core.pilot.geo.r_p == 0.68 and core.pilot.planner.geo.r_p == 0.68
    assert core.pilot.safety.eye_height == pytest.approx(0.936 * 1.75)
    st = core.status(1.0)["user"]
    assert st == changed.user == {
        "arm_length_m": 0.68, "height_m": 1.75, "elbow_height_m": pytest.approx(1.1025),
        "eye_height_m": pytest.approx(1.638), "source": "user set",
    }  # fmt: skip
    bad = core.set_user(1.5, arm_length_m=2.0)
    assert isinstance(bad, str) and "arm_length_m" in bad
    assert core.pilot.geo.r_p == 0.68  # nothing changed
    assert core.command("start", 2.0).ok
    refused = core.set_user(2.1, arm_length_m=0.6)
    assert isinstance(refused, str) and "takeoff" in refused
    assert core.pilot.geo.r_p == 0.68 and core.pilot.state.value == "takeoff"
    rec.close()
    users = load_log(tmp_path / "u.mcap").channel("/user")
    assert len(users) == 1 and users.scalar("arm_length_m")[0] == 0.68
