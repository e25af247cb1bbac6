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

from lab.envs import REGISTERED, SwarmEnv, parallel_env
from lab.inprocess import run_lockstep
from lab.tabular import train
from robots.learner import Learner
from robots.policy import load_policy, observation, observation_bounds
from swarm.config import ConfigError, load_scenario
from swarm.protocol import Motion, Obs
from tests.helpers import ROOT, SCENARIOS, swarm_cmd
from tests.policies import linear_onnx, shy, veer


@pytest.mark.parametrize(
    "name, neighbours", [("crossing3", 0), ("dynamic8", 0), ("random", 0), ("dynamic8", 3)]
)
def test_the_parallel_env_passes_pettingzoo_s_api_and_seed_tests(name, neighbours):
    parallel_api_test(parallel_env(name, neighbours=neighbours), num_cycles=200)
    parallel_seed_test(lambda: parallel_env(name, neighbours=neighbours), num_cycles=100)


def test_the_observation_holds_the_nearest_heard_robots_in_the_robot_s_frame():
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(
        learning={"policy_neighbours": 3}
    )
    me = Obs(10, 4, 0, 1.0, 1.0, math.pi / 2, 0.1, 2.0, 1.0, (0,) * 5, (0.8,) * 5, (3, 7))
    heard = {
        7: Motion(7, 10, 1.0, 2.5, 0.0, 0.2),  # 1.5 m straight ahead, heading to its right
        3: Motion(3, 9, 0.5, 1.0, math.pi, 0.1),  # broadcast a tick ago: now 0.505 m to its left
    }
    obs = observation(me, observation_bounds(scenario), heard, scenario)
    assert obs.shape == (13 + 3 * 5,)
    tick_s = scenario.clock.tick_s
    near, far, none = obs[13:18], obs[18:23], obs[23:28]
    expected_near = [1.0, 0.5 + 0.1 * tick_s, math.pi / 2, math.pi / 2, 0.1]
    assert near == pytest.approx(expected_near, abs=1e-6)
    assert far == pytest.approx([1.0, 1.5, 0.0, -math.pi / 2, 0.2], abs=1e-6)
    assert not none.any()
    with pytest.raises(ConfigError, match=r"learning\.policy_neighbours"):
        scenario.replace(learning={"policy_neighbours": -1})


@pytest.mark.parametrize("name", sorted(REGISTERED))
def test_the_narrow_passage_is_a_registered_gymnasium_env_that_passes_check_env(name):
    env = gymnasium.make(name)
    # Its render check would make the env with render_mode="rerun" and no recording, which
    # spawns the native viewer; the render test below draws into a file instead.
    check_env(env.unwrapped, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert env.observation_space.contains(obs)
    with pytest.raises(ValueError, match=r"one-robot scenario.*has 3"):
        SwarmEnv("crossing3")


def test_render_draws_every_tick_with_the_swarm_viewer_s_view(tmp_path):
    import rerun as rr

    from tests.helpers import by_tick, read_rrd

    rec = rr.RecordingStream("test", recording_id="env")
    rec.set_sinks(rr.FileSink(str(tmp_path / "env.rrd")))
    env = parallel_env("crossing3", render_mode="rerun", recording=rec)
    env.reset(seed=2)
    positions = {env._world.tick: [(o.x, o.y) for _, o in sorted(env._obs.items())]}
    for _ in range(3):
        env.step({a: 0 for a in env.agents})
        env.render()
        positions[env._world.tick] = [(o.x, o.y) for _, o in sorted(env._obs.items())]
    env.close()
    rec.disconnect()
    drawn = by_tick(read_rrd(tmp_path / "env.rrd")["/swarm/robots"], "Points2D:positions")
    assert sorted(drawn) == list(range(min(positions), max(positions) + 1)) == list(range(19))
    for tick, expected in positions.items():
        assert np.allclose(drawn[tick], expected, atol=1e-6)
    with pytest.raises(ValueError, match="render_mode 'human'"):
        parallel_env("crossing3", render_mode="human")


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
@pytest.mark.parametrize(
    "scene, policy, neighbours", [("crossing3", veer, 0), ("dynamic8", shy, 2)], ids=["veer", "shy"]
)
def test_a_policy_drives_the_swarm_as_it_drives_the_environment(
    procs, tmp_path, scene, policy, neighbours
):
    """`swarm up --policy tests.policies:NAME` and the ParallelEnv with the same policy and seed
    give the same episodes, robot by robot; the robots learn nothing. `shy` reads the heard
    robots of its observation (`learning.policy_neighbours`)."""
    path = SCENARIOS / f"{scene}.toml"
    args = ("up", str(path), "--episodes", "2", "--seed", "4", *procs.own(tmp_path), "--quiet")
    sets = ("--set", f"learning.policy_neighbours={neighbours}")
    out = procs.run(*args, *sets, "--policy", f"tests.policies:{policy.__name__}")
    assert out.returncode == 0, out.stderr
    with (tmp_path / "episodes.csv").open() as f:
        swarm = [
            (int(r["episode"]), int(r["robot"]), r["outcome"], int(r["ticks"]), r["path_length"])
            for r in csv.DictReader(f)
        ]
    env = parallel_env(path, neighbours=neighbours)
    obs, _ = env.reset(seed=4)
    heard = 0
    for episode in range(2):
        if episode:
            obs, _ = env.reset()
        while env.agents:
            heard += sum(bool(o[13]) for o in obs.values() if o.size > 13)
            obs, *_ = env.step({a: policy(obs[a]) for a in env.agents})
    mine = [
        (r.episode, r.robot, str(r.outcome), r.ticks, repr(r.path_length))
        for r in env._world.records
    ]
    assert swarm == mine and len(mine) == 2 * env.scenario.n_robots
    assert heard > 0 or not neighbours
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
    wider = scenario.replace(learning={"policy_neighbours": 1})
    with pytest.raises(ConfigError, match="takes 13 values, the observation has 18"):
        load_policy(str(tmp_path / "linear.onnx"), wider)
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


@pytest.mark.integration
def test_the_tabular_learner_through_the_env_gives_swarm_up_s_table_and_episodes(procs, tmp_path):
    """The project's Q-learning trained through the ParallelEnv (lab/tabular.py) and `swarm up`
    in lockstep with the same seed leave the same table, to the last bit, and the same
    episodes."""
    path = SCENARIOS / "crossing3.toml"
    args = ("up", str(path), "--episodes", "8", "--seed", "3", *procs.own(tmp_path), "--quiet")
    out = procs.run(*args)
    assert out.returncode == 0, out.stderr
    env = parallel_env(path)
    service = train(env, seed=3, episodes=8)
    with np.load(tmp_path / "qtable.npz") as z:
        saved = dict(zip(z["ids"].tolist(), z["values"], strict=True))
    assert saved.keys() == service.tables.keys()
    assert all(np.array_equal(saved[t], v) for t, v in service.tables.items())
    assert np.count_nonzero(service.tables[-1]) > 0
    with (tmp_path / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows == [{k: str(v) for k, v in vars(r).items()} for r in env._world.records]
    assert len(rows) == 8 * 3


@pytest.mark.parametrize(
    "scene, sets",
    [
        ("dynamic8", {}),
        ("crossing3", {"learning": {"encoder": "paper", "action_ticks": 1, "free_space": "learn"}}),
        (
            "dynamic8",
            {
                "map": {"memory": "kept", "hit_arc": 0.5, "no_way": "nearest"},
                "learning": {"actions": ["orca", "ignore"]},
            },
        ),
        ("crossing3", {"learning": {"merge": "td_delta", "alpha_schedule": "constant"}}),
        ("crossing3", {"learning": {"sharing": "independent", "update_loss": 0.3}}),
        ("narrow_passage", {}),
    ],
    ids=["dynamic8", "paper", "kept-map-orca", "td-delta", "independent-loss", "narrow"],
)
def test_the_tabular_learner_through_the_env_equals_the_in_process_swarm(scene, sets):
    """More settings, against the in-process runner (which tests/test_inprocess.py holds equal to
    `swarm up`): the env's decisions, episode ends and merge order are the swarm's."""
    scenario = load_scenario(SCENARIOS / f"{scene}.toml").replace(**sets)
    env = parallel_env(scenario)
    service = train(env, seed=5, episodes=5)
    run = run_lockstep(scenario.replace(seed=5), episodes=5)
    assert service.tables.keys() == run.service.tables.keys()
    assert all(np.array_equal(v, run.service.tables[t]) for t, v in service.tables.items())
    assert env._world.records == run.records
    assert service.totals() == run.service.totals() and service.totals()["updates_applied"]


def test_the_tabular_learner_over_the_env_refuses_staleness_it_does_not_model():
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(learning={"sync_delay_ticks": 2})
    with pytest.raises(ConfigError, match=r"learning\.sync_delay_ticks"):
        train(parallel_env(scenario), seed=0, episodes=1)
