"""The PettingZoo and Gymnasium environments (lab/envs.py): the libraries' own API and seed tests,
and that an agent's commands and rewards are the robot's own."""

import math

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import parallel_api_test, parallel_seed_test

from lab.envs import SwarmEnv, parallel_env
from robots.learner import Learner
from swarm.config import load_scenario
from tests.helpers import SCENARIOS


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


def test_an_agent_s_command_and_rewards_are_the_robot_s_own():
    scenario = load_scenario(SCENARIOS / "crossing3.toml")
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
