"""The PettingZoo and Gymnasium environments (lab/envs.py): the libraries' own API and seed tests,
and that an agent's commands and rewards are the robot's own."""

import csv
import json
import math
import subprocess

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

from lab.envs import SwarmEnv, parallel_env
from robots.learner import Learner
from robots.policy import load_policy
from swarm.config import ConfigError, load_scenario
from tests.helpers import ROOT, SCENARIOS, swarm_cmd
from tests.policies import linear_onnx, veer


@pytest.mark.parametrize("name", ["crossing3", "dynamic8", "random"])
def test_the_parallel_env_passes_pettingzoo_s_api_and_seed_tests(name):
    parallel_api_test(parallel_env(name), num_cycles=200)
    parallel_seed_test(lambda: parallel_env(name), num_cycles=100)


def test_the_narrow_passage_is_a_registered_gymnasium_env_that_passes_check_env():
    env = gymnasium.make("swarm/NarrowPassage-v0")
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    with pytest.raises(ValueError, match=r"one-robot scenario.*has 3"):
        SwarmEnv("crossing3")


def test_a_reset_with_a_seed_draws_that_seed_s_starts_and_goals():
    env = parallel_env("crossing3")
    first, _ = env.reset(seed=5)
    other, _ = env.reset(seed=6)
    again, _ = env.reset(seed=5)
    assert all(np.array_equal(first[a], again[a]) for a in first)
    assert any(not np.array_equal(first[a], other[a]) for a in first)


def test_a_step_is_a_decision_held_for_the_scenario_s_action_ticks():
    env = parallel_env("crossing3")  # decisions held for 6 ticks
    env.reset(seed=1)
    tick = env._world.tick
    env.step({a: 0 for a in env.agents})
    assert env._world.tick == tick + env.scenario.learning.action_ticks == tick + 6


def test_an_agent_s_command_and_rewards_are_the_robot_s_own():
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(learning={"action_ticks": 1})
    env = parallel_env(scenario)
    env.reset(seed=1)
    # The command of each action is Learner.motion's for the same observation.
    robot = Learner.for_robot(scenario, 0)
    o = env._obs[0]
    for column in range(scenario.learning.n_actions):
        speed, turn = robot.motion(o, o, column, {})
        env.reset(seed=1)
        env.step({a: column for a in env.agents})
        moved = env._obs[0]
        # One tick of the unicycle at that command: the heading turned by turn * dt.
        dt = scenario.clock.tick_s
        assert moved.heading == pytest.approx(
            math.remainder(o.heading + turn * dt, math.tau), abs=1e-6
        )
        assert math.hypot(moved.x - o.x, moved.y - o.y) == pytest.approx(speed * dt, abs=1e-3)
    # Random play to the episode's end: +2 on arriving and -5 on colliding, each ending the
    # agent; otherwise -0.1 for a step away from the goal, or 0.
    lrn = scenario.learning
    env.reset(seed=2)
    for a in env.possible_agents:
        env.action_space(a).seed(2)
    ended = 0
    while env.agents:
        _, rewards, terminated, truncated, infos = env.step(
            {a: env.action_space(a).sample() for a in env.agents}
        )
        for a, r in rewards.items():
            status = infos[a]["status"]
            if status == "reached":
                assert r == lrn.reward_reached and terminated[a]
            elif status == "collision":
                assert r == lrn.reward_collision and terminated[a]
            else:
                assert r in (0.0, lrn.reward_away) and not terminated[a]
                assert truncated[a] == (status == "timeout")
            ended += terminated[a] or truncated[a]
    assert ended == scenario.n_robots


def test_a_continuous_action_is_the_command_itself():
    env = parallel_env("crossing3", continuous=True)
    env.reset(seed=0)
    still = {a: np.zeros(2, dtype=np.float32) for a in env.agents}
    before = dict(env._obs)
    env.step(still)
    assert all((env._obs[i].x, env._obs[i].y) == (before[i].x, before[i].y) for i in before)
    speed_index = 10  # after five kinds and five distances
    assert all(o[speed_index] == 0.0 for o in env.step(still)[0].values())


@pytest.mark.integration
def test_a_policy_drives_the_swarm_as_it_drives_the_environment(procs, tmp_path):
    """`swarm up --policy tests.policies:veer` and the ParallelEnv with the same policy and seed
    give the same episodes, robot by robot; the robots learn nothing."""
    path = SCENARIOS / "crossing3.toml"
    args = ("up", str(path), "--episodes", "2", "--seed", "4", *procs.own(tmp_path), "--quiet")
    out = procs.run(*args, "--policy", "tests.policies:veer")
    assert out.returncode == 0, out.stderr
    with (tmp_path / "episodes.csv").open() as f:
        swarm = [
            (int(r["episode"]), int(r["robot"]), r["outcome"], int(r["ticks"]), r["path_length"])
            for r in csv.DictReader(f)
        ]
    env = parallel_env(path)
    obs, _ = env.reset(seed=4)
    for episode in range(2):
        if episode:
            obs, _ = env.reset()
        while env.agents:
            obs, *_ = env.step({a: veer(obs[a]) for a in env.agents})
    mine = [
        (r.episode, r.robot, str(r.outcome), r.ticks, repr(r.path_length))
        for r in env._world.records
    ]
    assert swarm == mine and len(mine) == 2 * 3
    with np.load(tmp_path / "qtable.npz") as table:
        assert not np.count_nonzero(table["values"])


def test_a_bad_policy_is_refused_by_name_before_anything_starts(tmp_path):
    out = subprocess.run(
        [*swarm_cmd("up", str(SCENARIOS / "crossing3.toml"), "--ticks", "10"), "--policy",
         "tests.policies:nope", "--run-dir", str(tmp_path / "run")],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode != 0
    assert "--policy tests.policies:nope: module 'tests.policies' has no 'nope'" in out.stderr
    assert not (tmp_path / "run" / "world.log").exists()


def test_an_onnx_policy_gives_the_column_of_its_highest_score(tmp_path):
    scenario = load_scenario(SCENARIOS / "crossing3.toml")
    rng = np.random.default_rng(0)
    weights, bias = rng.normal(size=(13, 4)), rng.normal(size=4)
    linear_onnx(tmp_path / "linear.onnx", weights, bias)
    policy = load_policy(str(tmp_path / "linear.onnx"), scenario)
    env = parallel_env(scenario)
    obs, _ = env.reset(seed=0)
    for o in obs.values():
        expected = int(np.argmax(o.astype(np.float32) @ weights.astype(np.float32) + bias))
        assert policy(o) == expected
    (tmp_path / "junk.onnx").write_bytes(b"not a model")
    with pytest.raises(ConfigError, match="not an ONNX model onnxruntime runs"):
        load_policy(str(tmp_path / "junk.onnx"), scenario)


@pytest.mark.integration
def test_an_onnx_policy_drives_the_swarm_as_it_drives_the_environment(procs, tmp_path):
    rng = np.random.default_rng(1)
    linear_onnx(tmp_path / "p.onnx", rng.normal(size=(13, 4)), rng.normal(size=4))
    path = SCENARIOS / "crossing3.toml"
    args = ("up", str(path), "--episodes", "1", "--seed", "2", *procs.own(tmp_path), "--quiet")
    out = procs.run(*args, "--policy", str(tmp_path / "p.onnx"))
    assert out.returncode == 0, out.stderr
    with (tmp_path / "episodes.csv").open() as f:
        swarm = [(int(r["robot"]), r["outcome"], int(r["ticks"])) for r in csv.DictReader(f)]
    policy = load_policy(str(tmp_path / "p.onnx"), load_scenario(path))
    env = parallel_env(path)
    obs, _ = env.reset(seed=2)
    while env.agents:
        obs, *_ = env.step({a: policy(obs[a]) for a in env.agents})
    assert swarm == [(r.robot, str(r.outcome), r.ticks) for r in env._world.records]


@pytest.mark.integration
def test_swarm_eval_takes_a_policy_in_place_of_a_table(procs, tmp_path):
    path = str(SCENARIOS / "crossing3.toml")
    out = procs.run(
        "eval", path, "--policy", "tests.policies:veer", "--episodes", "2",
        *procs.own(tmp_path), "--quiet",
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["eval"]["episodes"] == 2
    assert sum(r["updates_sent"] for r in summary["robots"].values()) == 0
    neither = procs.run("eval", path, "--episodes", "2", "--run-dir", str(tmp_path / "none"))
    assert neither.returncode != 0 and "give --table" in neither.stderr
