"""The full-information ORCA baseline (deploy/orca.py) on the real world core and real RVO2."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyrvo")

from lab import orca
from swarm.config import load_scenario
from world.core import World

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
    roadmap = orca.OrcaDriver(scenario, np.random.default_rng(0)).roadmap
    goal, start = (3.0, 2.0), (1.0, 2.0)
    dist = roadmap.to_goal(goal)
    straight = [math.dist(n, goal) for n in roadmap.nodes]
    assert len(roadmap.nodes) == 4 and all(math.isfinite(d) for d in dist)
    # The two corners on the goal's side see it; the two behind the box go round one of them.
    assert sorted(d - s < 1e-9 for d, s in zip(dist, straight, strict=True)) == [0, 0, 1, 1]
    assert all(d >= s - 1e-9 for d, s in zip(dist, straight, strict=True))
    assert roadmap.waypoint(start, (1.0, 3.0), roadmap.to_goal((1.0, 3.0))) == (1.0, 3.0)
    node = roadmap.waypoint(start, goal, dist)
    assert node in roadmap.nodes and node[0] < 1.5 and abs(node[1] - 2.0) > 0.5


def test_orca_sees_standing_robots_and_where_moving_obstacles_go() -> None:
    scenario = load_scenario(SCENARIOS / "dynamic8.toml")
    world = World(scenario, np.random.default_rng(0))
    for i in range(scenario.n_robots):
        world.join(i)
    world.reset()
    world.fail(1)  # frozen where it is, as an obstacle, from the next episode
    result = world.reset()
    driver = orca.OrcaDriver(scenario, np.random.default_rng(0), sensed=True)
    state = world.state([])
    driver.commands(state, result.obs)
    assert 1 not in result.obs and 1 in state.ids
    at = driver.sim.get_agent_position(1)
    row = state.ids.index(1)
    assert (at.x, at.y) == pytest.approx((state.x[row], state.y[row]))
    mover = driver.sim.get_agent_pref_velocity(scenario.n_robots)  # first tick, moving east
    assert (mover.x, mover.y) == pytest.approx((scenario.moving_obstacles[0].speed, 0.0))
    assert driver.sim.get_agent_neighbor_dist(0) == pytest.approx(scenario.robot.link_range)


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
        (["--margin", "-1"], "--margin: expected metres >= 0, got -1.0"),
        (["--margin", "nan"], "--margin: expected metres >= 0, got nan"),
        (["--episodes", "0"], "--episodes: ORCA needs at least 1"),
        (["--ticks", "9"], "--ticks: ORCA runs whole episodes"),
        (["--seed", "1", "--seeds", "2"], "give --seed or --seeds, not both"),
        (["--clock", "realtime"], "--clock: ORCA drives the world core in process"),
        (["--set", "robot.radius=-1"], "robot.radius"),
    )
    for flags, says in bad:
        with pytest.raises(SystemExit) as exit_:
            orca.main([crossing, *flags])
        assert exit_.value.code == 2
        assert says in capsys.readouterr().err
