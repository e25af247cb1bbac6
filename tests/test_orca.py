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


def test_the_cli_prints_the_rates_and_refuses_bad_flags(capsys: pytest.CaptureFixture) -> None:
    assert orca.main([str(SCENARIOS / "crossing3.toml"), "--episodes", "2", "--seed", "5"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert (out["seed"], out["episodes"], out["success_rate"]) == (5, 2, 1.0)
    for flags, says in ((["--margin", "-1"], "--margin"), (["--ticks", "9"], "--ticks")):
        with pytest.raises(SystemExit) as exit_:
            orca.main([str(SCENARIOS / "crossing3.toml"), *flags])
        assert exit_.value.code == 2
        assert says in capsys.readouterr().err
