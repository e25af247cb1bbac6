"""The full-information ORCA baseline (deploy/orca.py) on the real world core and real RVO2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from deploy import orca
from swarm.config import load_scenario

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"


def outcomes(records) -> list[str]:
    return [r.outcome for r in records]


def test_orca_crosses_three_robots_without_a_collision() -> None:
    records = orca.run(load_scenario(SCENARIOS / "crossing3.toml"), episodes=4)
    assert outcomes(records) == ["reached"] * 12


def test_the_roadmap_takes_a_robot_round_the_obstacles_orca_alone_stops_at() -> None:
    scenario = load_scenario(SCENARIOS / "narrow_passage.toml").replace(episode={"max_ticks": 200})
    assert outcomes(orca.run(scenario, episodes=2)) == ["reached"] * 2
    assert outcomes(orca.run(scenario, episodes=2, roadmap=False)) == ["timeout"] * 2


def test_a_seed_gives_the_same_episodes() -> None:
    scenario = load_scenario(SCENARIOS / "dynamic8.toml").replace(seed=3, episode={"max_ticks": 60})
    assert orca.run(scenario, episodes=2) == orca.run(scenario, episodes=2)


def test_roadmap_distances_go_round_a_box() -> None:
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(
        obstacles=[{"kind": "box", "center": [2.0, 2.0], "size": [1.0, 1.0]}]
    )
    driver = orca.OrcaDriver(scenario, orca.np.random.default_rng(0))
    roadmap = driver.roadmap
    goal, start = (3.0, 2.0), (1.0, 2.0)
    assert roadmap.waypoint(start, (1.0, 3.0), roadmap.to_goal((1.0, 3.0))) == (1.0, 3.0)
    node = roadmap.waypoint(start, goal, roadmap.to_goal(goal))
    assert node in roadmap.nodes and node[0] < 1.5 and abs(node[1] - 2.0) > 0.5


def test_the_cli_prints_the_rates_and_refuses_bad_flags(
    capsys: pytest.CaptureFixture, tmp_path: Path
) -> None:
    crossing = str(SCENARIOS / "crossing3.toml")
    assert orca.main([crossing, "--episodes", "2", "--seed", "5", "--run-dir", str(tmp_path)]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["seed"], out["episodes"], out["success_rate"]) == (5, 2, 1.0)
    assert json.loads((tmp_path / "orca.json").read_text()) == out
    assert orca.main([crossing, "--episodes", "1", "--seeds", "4", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["seed"] for r in out["runs"]] == [4, 5]
    assert out["spread"]["success_rate"] == {"median": 1.0, "min": 1.0, "max": 1.0, "n": 2}
    bad = (
        (["--margin", "-1"], "--margin"),
        (["--ticks", "9"], "--ticks"),
        (["--seed", "1", "--seeds", "2"], "--seeds"),
        (["--set", "robot.radius=-1"], "robot.radius"),
    )
    for flags, says in bad:
        with pytest.raises(SystemExit) as exit_:
            orca.main([crossing, *flags])
        assert exit_.value.code == 2
        assert says in capsys.readouterr().err
