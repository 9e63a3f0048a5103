"""Foxglove-native flight logs: a simulated flight's log, read with the standalone `mcap`
reader, holds valid foxglove.* messages (checked against the published JSON schemas,
tests/data/foxglove/) with Unix-epoch log times."""

from __future__ import annotations

import json
import math
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import jsonschema
import pytest
from mcap.reader import make_reader

from falconryd.config import Config
from falconryd.flightlog.foxglove import (
    LOG_TOPIC,
    ROOM_TOPIC,
    SCENE_TOPIC,
    TF_TOPIC,
    FoxgloveScene,
    FoxgloveTap,
)
from falconryd.flightlog.reader import load_log
from falconryd.flightlog.recorder import Recorder
from falconryd.sim.lockstep import run_scenario

SCHEMAS = Path(__file__).parent / "data" / "foxglove"


def _validator(name: str) -> jsonschema.protocols.Validator:
    schema = json.loads((SCHEMAS / f"{name.removeprefix('foxglove.')}.json").read_text())
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    path = tmp_path_factory.mktemp("fox") / "flight.mcap"
    before_ns = time.time_ns()
    result = run_scenario("palm-landing", seed=3, log_path=path)
    after_ns = time.time_ns()
    return {"path": path, "result": result, "before_ns": before_ns, "after_ns": after_ns}


def _messages(path: Path) -> tuple[dict[str, str], dict[str, list[tuple[int, int, dict]]]]:
    """topic → schema name, and topic → [(log_time, publish_time, message)] via `mcap`."""
    names: dict[str, str] = {}
    out: dict[str, list[tuple[int, int, dict]]] = defaultdict(list)
    with open(path, "rb") as f:
        for schema, channel, msg in make_reader(f).iter_messages():
            assert schema is not None and channel.message_encoding == "json"
            names[channel.topic] = schema.name
            out[channel.topic].append((msg.log_time, msg.publish_time, json.loads(msg.data)))
    return names, out


def test_every_foxglove_message_of_a_flight_is_valid_against_the_published_schema(
    flight: dict[str, Any],
) -> None:
    assert flight["result"].passed, flight["result"].checks
    names, msgs = _messages(flight["path"])
    fox = {t: n for t, n in names.items() if n.startswith("foxglove.")}
    assert set(fox.values()) == {
        "foxglove.FrameTransforms",
        "foxglove.PoseInFrame",
        "foxglove.SceneUpdate",
        "foxglove.Log",
    }
    checked = 0
    for topic, name in fox.items():
        validator = _validator(name)
        for _, _, m in msgs[topic]:
            errors = list(validator.iter_errors(m))
            assert not errors, f"{topic}: {errors[0].message} at {list(errors[0].absolute_path)}"
            checked += 1
    assert checked > 500


def test_log_times_are_unix_epoch_and_the_reader_gives_simulated_time_back(
    flight: dict[str, Any],
) -> None:
    _, msgs = _messages(flight["path"])
    sim_s = flight["result"].sim_time_s
    lo, hi = flight["before_ns"], flight["after_ns"] + round(sim_s * 1e9)
    for topic, items in msgs.items():
        for log_ns, pub_ns, m in items:
            assert lo <= log_ns <= hi, topic  # t = 0 is the start of the run, wall clock
            assert pub_ns == log_ns
            ts = m.get("timestamp") or (m.get("transforms") or [{}])[0].get("timestamp")
            if ts is not None:  # the foxglove messages' own stamps are the same epoch time
                assert ts["sec"] * 10**9 + ts["nsec"] == log_ns, topic
    log = load_log(flight["path"])
    t0, t1 = log.t_range
    assert 0.0 <= t0 < 1.0 and t1 == pytest.approx(sim_s, abs=0.5)


def test_the_scene_shows_bodies_domains_keep_out_fence_and_the_reference_path(
    flight: dict[str, Any],
) -> None:
    _, msgs = _messages(flight["path"])
    updates = [m for _, _, m in msgs[SCENE_TOPIC]]
    span_s = (msgs[SCENE_TOPIC][-1][0] - msgs[SCENE_TOPIC][0][0]) / 1e9
    assert len(updates) / span_s >= 19.0  # 20 Hz in flight time
    ids = {e["id"] for u in updates for e in u["entities"]}
    assert ids == {"drone", "chest", "palm", "reference"}
    rooms = [m for _, _, m in msgs[ROOM_TOPIC]]
    assert len(rooms) >= 2 * span_s - 1  # 2 Hz
    by_id = {e["id"]: e for e in rooms[len(rooms) // 2]["entities"]}
    assert set(by_id) == {"domains", "keep_out", "fence"}
    # keep-out and circles ride on the chest's transform; the fence stands in the world
    assert by_id["domains"]["frame_id"] == "chest" and by_id["domains"]["frame_locked"]
    assert by_id["fence"]["frame_id"] == "world"
    cfg = Config()
    keep = by_id["keep_out"]["spheres"][0]["size"]["x"]
    assert keep == pytest.approx(2 * cfg.safety.keep_out_radius_m)
    radii = sorted(
        math.hypot(line["points"][0]["x"], line["points"][0]["y"])
        for line in by_id["domains"]["lines"]
    )
    assert radii[0] == pytest.approx(cfg.planner.r_s_m) and radii[2] == pytest.approx(
        cfg.planner.r_v_m
    )
    fence = by_id["fence"]["lines"][0]
    assert fence["type"] == 2 and len(fence["points"]) == 24  # 12 edges
    paths = [
        e["lines"][0]["points"] for u in updates for e in u["entities"]
        if e["id"] == "reference" and e["lines"]
    ]  # fmt: skip
    assert paths and max(len(p) for p in paths) >= 20  # the planned path of an approach
    tf = msgs[TF_TOPIC][len(msgs[TF_TOPIC]) // 2][2]
    assert {x["child_frame_id"] for x in tf["transforms"]} == {"drone", "chest", "palm"}
    lines = [m["message"] for _, _, m in msgs[LOG_TOPIC]]
    assert any("operator: start" in s for s in lines)
    assert any("→ approach" in s for s in lines) and any("landed_on_palm" in s for s in lines)


def test_scene_geometry_follows_the_runs_config() -> None:
    scene = FoxgloveScene(Config(), epoch_offset_ns=10**18)
    cfg = {"safety": {"keep_out_radius_m": 0.6}, "user": {"arm_length_m": 0.7}}
    scene.feed("/run", 0.0, {"config": cfg})
    out = scene.feed("/scene", 1.0, {"chest": [0, 0, 1.3], "palm": [0.7, 0, 1.2], "drone": None})
    upd = next(m for topic, m in out if topic == SCENE_TOPIC)
    assert "drone" not in {e["id"] for e in upd["entities"]}  # not seen: not drawn
    room = next(m for topic, m in out if topic == ROOM_TOPIC)
    by_id = {e["id"]: e for e in room["entities"]}
    assert by_id["keep_out"]["spheres"][0]["size"]["z"] == pytest.approx(1.2)
    r_p = by_id["domains"]["lines"][1]["points"][0]["x"]
    assert r_p == pytest.approx(0.7)
    assert upd["entities"][0]["timestamp"] == {"sec": 10**9 + 1, "nsec": 0}


class _BrokenLive:
    def __init__(self) -> None:
        self.calls = 0

    def declare(self, channel: str, schema: Any) -> None:
        pass

    def write(self, channel: str, t: float, msg: Any) -> None:
        self.calls += 1
        raise OSError("viewer socket gone")


def test_a_failing_live_sink_is_dropped_and_the_recording_goes_on(tmp_path: Path) -> None:
    live = _BrokenLive()
    tap = FoxgloveTap(Recorder(tmp_path / "a.mcap", keep=True), Config(), live=[live])
    for i in range(5):
        tap.write("/scene", i * 0.1, {"chest": [0, 0, 1.3], "palm": None, "drone": [1, 0, 1]})
    tap.close()
    assert live.calls == 1 and tap.live == []
    log = load_log(tmp_path / "a.mcap")
    assert len(log.channel("/scene")) == 5 and len(log.channel(SCENE_TOPIC)) == 5


def test_the_shipped_layout_shows_only_channels_a_flight_log_has(flight: dict[str, Any]) -> None:
    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove-layout.json").read_text())
    names, _ = _messages(flight["path"])
    used = set()
    for panel in layout["configById"].values():
        used |= set(panel.get("topics", {}))
        used |= {p["value"].split(".")[0] for p in panel.get("paths", [])}
        if "topicToRender" in panel:
            used.add(panel["topicToRender"])
    assert used and used <= set(names), used - set(names)
    scene_fields = {p["value"] for c in layout["configById"].values() for p in c.get("paths", [])}
    assert "/scene.d" in scene_fields and "/flight/state.state" in scene_fields
