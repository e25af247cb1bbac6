"""The in-process runner reproduces the multi-process lockstep swarm exactly, for the same seed."""

import csv
import dataclasses
import tomllib

import numpy as np
import pytest

from lab.inprocess import run_lockstep
from swarm.config import load_scenario
from tests.helpers import SCENARIOS, free_endpoint, read_json

PAPER = (
    'learning.encoder="paper"',
    "learning.action_ticks=1",
    'learning.free_space="learn"',
    "learning.epsilon_decay_episodes=0",
)


@pytest.mark.integration
@pytest.mark.parametrize(
    "extra",
    [
        (),
        PAPER,
        (*PAPER, "learning.sync_delay_ticks=2"),
        ('learning.encoder="motion_goal"', "learning.action_ticks=3"),
        (
            'learning.merge="td_delta"',
            "learning.sync_delay_ticks=1",
            'learning.alpha_schedule="constant"',
        ),
        ('learning.merge="average"', "learning.average_ticks=40"),
        ("learning.update_loss=0.3",),
        (*PAPER, "learning.sync_delay_ticks=1", "learning.sync_jitter_ticks=3"),
        ('map.memory="kept"', 'map.progress="straight"', 'learning.encoder="kind_ttc"'),
        (
            'map.memory="episode"',
            "map.hit_arc=0.5",
            'learning.actions=["avoid", "ignore", "turn_l", "stop"]',
        ),
        (
            'map.memory="kept"',
            "map.hit_arc=0.5",
            'map.no_way="nearest"',
            'learning.actions=["orca"]',
        ),
        ('map.memory="episode"', 'learning.encoder="tiles"'),
    ],
    ids=[
        "shipped",
        "paper",
        "delay2",
        "motion-encoder",
        "td-delta",
        "average",
        "loss",
        "jitter",
        "kept-map-ttc",
        "avoid-stop",
        "kept-map-orca",
        "map-tiles",
    ],
)
def test_in_process_run_equals_the_multi_process_swarm(procs, tmp_path, extra):
    path = SCENARIOS / "crossing3.toml"
    sets = [arg for setting in extra for arg in ("--set", setting)]
    result = procs.run(
        "up", str(path), "--ticks", "500", "--seed", "3", "--swarm", procs.swarm,
        "--listen", free_endpoint(), "--run-dir", str(tmp_path / "run"), "--quiet", *sets,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    sections: dict[str, dict] = {}
    for setting in extra:
        name, _, value = setting.partition("=")
        section, _, field = name.partition(".")
        sections.setdefault(section, {})[field] = tomllib.loads(f"v = {value}")["v"]
    run = run_lockstep(load_scenario(path).replace(seed=3, **sections), ticks=500)

    with np.load(tmp_path / "run" / "qtable.npz") as z:
        saved = dict(zip(z["ids"].tolist(), z["values"], strict=True))
    assert set(saved) == set(run.service.tables)
    for tid, values in run.service.tables.items():
        assert np.array_equal(saved[tid], values)
    with (tmp_path / "run" / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    expected = [{k: str(v) for k, v in dataclasses.asdict(r).items()} for r in run.records]
    assert rows == expected and rows
    summary = read_json(tmp_path / "run" / "summary.json")
    for learner in run.learners:
        mine = summary["robots"][str(learner.robot)]
        for key in (
            "ticks",
            "episodes",
            "reached",
            "collisions",
            "updates_sent",
            "explored",
            "reward_sum",
        ):
            assert mine[key] == getattr(learner.stats, key), key
    assert summary["qserver"]["updates_applied"] == run.service.totals()["updates_applied"]


@pytest.mark.integration
def test_robots_that_hear_their_neighbours_as_zenoh_clients_equal_the_in_process_run(
    procs, tmp_path
):
    """Every process a client of the router (as in the secure profile): the lockstep broadcasts
    that robots wait for all go through the router, and none may be dropped there (they are
    sent with congestion control BLOCK); a dropped one made a robot wait out its deadline and
    the world act without its command, so the run differed from the in-process one."""
    path = SCENARIOS / "dynamic8.toml"
    sets = {"map": {"memory": "kept", "hit_arc": 0.5}, "learning": {"actions": ["orca", "ignore"]}}
    result = procs.run(
        "up", str(path), "--ticks", "1200", "--seed", "2", "--zenoh-mode", "client",
        "--set", 'map.memory="kept"', "--set", "map.hit_arc=0.5",
        "--set", 'learning.actions=["orca", "ignore"]', *procs.own(tmp_path / "run"), "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    run = run_lockstep(load_scenario(path).replace(seed=2, **sets), ticks=1200)
    assert read_json(tmp_path / "run" / "summary.json")["world"]["late_commands"] == 0
    with (tmp_path / "run" / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows == [{k: str(v) for k, v in dataclasses.asdict(r).items()} for r in run.records]
    with np.load(tmp_path / "run" / "qtable.npz") as z:
        assert np.array_equal(z["values"][0], run.service.tables[-1])


@pytest.mark.integration
def test_swarm_eval_reports_what_the_in_process_evaluation_gives(procs, tmp_path):
    """Every figure of `swarm eval`'s summary, min separation included, is the in-process
    greedy evaluation's for the same seed, table and jitter (what a study row reports)."""
    from qserver import store
    from qserver.merge import QService
    from swarm.evaluation import greedy_scenario, outcome_rates

    path = SCENARIOS / "dynamic8.toml"
    scenario = load_scenario(path).replace(seed=4)
    table = tmp_path / "qtable.npz"
    store.save(run_lockstep(scenario, episodes=15).service, table)
    result = procs.run(
        "eval", str(path), "--table", str(table), "--episodes", "3", "--seed", "4",
        "--jitter", "0.15", "--heading-jitter", "12", "--swarm", procs.swarm,
        "--listen", free_endpoint(), "--run-dir", str(tmp_path / "eval"), "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    greedy = greedy_scenario(scenario, 0.15, 12.0)
    service = QService(greedy)
    store.load(service, table, resume=False)  # as the Q service of `swarm eval` loads it
    run = run_lockstep(greedy, episodes=3, tables=service.tables)
    with (tmp_path / "eval" / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows == [{k: str(v) for k, v in dataclasses.asdict(r).items()} for r in run.records]
    expected = outcome_rates([dataclasses.asdict(r) for r in run.records], greedy)
    assert read_json(tmp_path / "eval" / "summary.json")["eval"] == expected
    assert expected["min_separation"] is not None and expected["robot_episodes"] == 24
