"""Scenarios as data: built-ins load, ranges resolve per seed, bad files name the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from falconryd.config import parse_yaml
from falconryd.sim.scenarios import ScenarioError, build_scenario, list_scenarios, load_scenario

REQUIRED = {
    "palm-landing", "stay-approach", "moving-user", "from-behind", "threshold-chatter",
    "drone-mocap-dropout", "user-occluded", "radio-loss", "sigterm-in-flight", "recorded-walk",
}  # fmt: skip


def test_builtins_exist_and_load() -> None:
    names = set(list_scenarios())
    assert names >= REQUIRED
    for n in names:
        sc = load_scenario(n)
        assert sc.name == n
        assert sc.operator.start_s >= 0 and sc.duration_s > sc.operator.start_s
        assert sc.expect, f"{n} states no expected outcome"


def test_nominal_is_range_midpoint_and_seeds_sample_within_ranges() -> None:
    sc = load_scenario("palm-landing")
    assert sc.human.arm_length_m == pytest.approx(0.65)
    arms = {sc.resolve(s).human.arm_length_m for s in range(50)}
    assert len(arms) == 50 and min(arms) >= 0.55 and max(arms) <= 0.75
    assert sc.resolve(7).human.arm_length_m == sc.resolve(7).human.arm_length_m
    xs = [sc.resolve(s).drone.position[0] for s in range(20)]
    assert all(2.2 <= x <= 2.8 for x in xs)


def test_faults_schedule() -> None:
    sc = load_scenario("user-occluded")
    (f,) = sc.faults
    assert f.kind == "occlusion" and f.body == "palm"
    assert not f.active(10.49) and f.active(10.5) and f.active(11.49) and not f.active(11.5)
    assert sc.faults_at(11.0) == [f]
    sig = load_scenario("sigterm-in-flight").resolve(3)
    assert 10.0 <= sig.faults[0].t <= 12.0 and sig.faults[0].active(1e6)


BASE = {"name": "x", "human": {"script": [{"t": 1, "action": "stretch"}]}}


@pytest.mark.parametrize(
    ("patch", "needle"),
    [
        ({"humn": {}}, "humn: unknown key (did you mean 'human'?)"),
        ({"human": {"arm_length_m": "long"}}, "human.arm_length_m: expected a number"),
        ({"human": {"arm_length_m": 3.0}}, "human.arm_length_m: expected a number in"),
        ({"human": {"script": [{"t": 1, "action": "wave"}]}}, "human.script[0].action"),
        ({"human": {"script": [{"t": 1, "action": "walk"}]}}, "a walk needs"),
        ({"faults": [{"kind": "meteor", "t": 1}]}, "faults[0].kind"),
        ({"faults": [{"kind": "mocap_dropout", "t": 1, "body": "foot"}]}, "faults[0].body"),
        ({"drone": {"position": [1, {"range": [3, 2]}]}}, "lo ≤ hi"),
        ({"operator": {"commands": [{"t": 3, "command": "fly"}]}}, "unknown command"),
        ({"expect": {"landd": True}}, "did you mean 'landed'"),
    ],
)
def test_bad_scenarios_name_the_key(patch: dict, needle: str) -> None:
    raw = {**BASE, **patch}
    with pytest.raises(ScenarioError) as exc:
        build_scenario(raw, "t.yaml")
    assert needle in str(exc.value) and "t.yaml" in str(exc.value)


def test_unknown_scenario_suggests(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="did you mean 'palm-landing'"):
        load_scenario("palm-landin")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: a\nname: b\n")
    with pytest.raises(ScenarioError, match="duplicate key"):
        load_scenario(bad)


def test_scenario_file_by_path(tmp_path: Path) -> None:
    p = tmp_path / "mine.yaml"
    p.write_text(
        "name: mine\nduration_s: 20\noperator: {start_s: 1.5}\n"
        "drone: {position: [1.0, 0.5]}\nhuman: {arm_length_m: {range: [0.6, 0.7]}}\n"
    )
    sc = load_scenario(p)
    assert sc.drone.position == (1.0, 0.5, 0.0) and sc.operator.start_s == 1.5
    assert 0.6 <= sc.resolve(1).human.arm_length_m <= 0.7


def test_documented_schema_example_loads() -> None:
    """The full example in docs/scenarios.md is a valid scenario (docs and parser agree)."""
    text = (Path(__file__).resolve().parents[1] / "docs" / "scenarios.md").read_text()
    block = text.split("```yaml\n")[2].split("```")[0]
    sc = build_scenario(parse_yaml(block), "docs/scenarios.md")
    assert sc.name == "palm-landing" and len(sc.faults) == 11
    assert [s.action for s in sc.human.script] == [
        "stretch", "bend", "reach", "walk", "walk", "turn", "face_drone", "stand",
    ]  # fmt: skip
    assert sc.human.replay is not None and sc.operator.commands == ((30.0, "land"),)


def test_replay_of_a_missing_flight_names_the_key(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("FALCONRYD_DATA", str(tmp_path))
    raw = {"name": "r", "human": {"replay": {"flight": "2025-02-28-13-00-00"}}}  # not shipped
    with pytest.raises(ScenarioError, match=r"human\.replay\.flight: recorded flight .* not found"):
        build_scenario(raw, "r.yaml")


def test_every_builtin_resolves_for_a_50_seed_battery() -> None:
    from falconryd.sim.world import World

    for name in list_scenarios():
        sc = load_scenario(name)
        starts = set()
        for seed in range(50):
            w = World(sc, seed=seed)
            r = w.scenario
            assert 0.4 <= r.human.arm_length_m <= 0.9 and r.duration_s > r.operator.start_s
            assert w.flapper.pz == pytest.approx(r.drone.position[2])
            starts.add((r.drone.position, r.human.arm_length_m, tuple(f.t for f in r.faults)))
        randomized = "range" in str(sc.raw)
        assert (len(starts) > 1) == randomized, name


def test_recorded_walk_comes_with_the_package(tmp_path: Path, monkeypatch) -> None:
    """The walk `recorded-walk` replays is package data: found with nothing else around."""
    from falconryd.sim.recorded import PACKAGE_DATA, flight_path

    monkeypatch.setenv("FALCONRYD_DATA", str(tmp_path))  # searched first, empty
    assert flight_path("2025-02-28-15-28-16").parent == PACKAGE_DATA / "flapper-flights"
    assert load_scenario("recorded-walk").human.replay is not None
    # $FALCONRYD_DATA wins over the package's copy
    (tmp_path / "flapper-flights").mkdir()
    mine = tmp_path / "flapper-flights" / "2025-02-28-15-28-16.poses.csv"
    mine.write_bytes((PACKAGE_DATA / "flapper-flights" / mine.name).read_bytes())
    assert flight_path("2025-02-28-15-28-16") == mine
