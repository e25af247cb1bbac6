"""Greedy checkpoints: snapshots are the tables of a run stopped there, the curve's figures,
the step-size schedules and the report's statistics."""

import math

import numpy as np
import pytest

from lab import checkpoints, stats
from lab.checkpoints import Checkpoint
from lab.inprocess import run_lockstep
from qserver.merge import QService
from swarm.config import ConfigError, load_scenario
from swarm.evaluation import greedy_scenario
from swarm.protocol import SHARED_TABLE, Update
from swarm.qlearning import StepSize, q_update_rows
from tests.helpers import SCENARIOS


@pytest.mark.parametrize("sharing", ["shared", "independent"])
def test_a_snapshot_is_the_table_of_a_run_stopped_there(sharing):
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(
        seed=5, learning={"sharing": sharing}
    )
    run = run_lockstep(scenario, episodes=5, snapshot_every=2)
    assert [s.episode for s in run.snapshots] == [0, 2, 4, 5]
    assert all(not v.any() for v in run.snapshots[0].tables.values())
    for snap in run.snapshots[1:]:
        stopped = run_lockstep(scenario, episodes=snap.episode)
        assert snap.tables.keys() == stopped.service.tables.keys()
        for t, values in snap.tables.items():
            assert np.array_equal(values, stopped.service.tables[t])
        assert snap.transitions == stopped.service.totals()["updates_applied"]
    assert run.snapshots[-1].transitions == run.service.totals()["updates_applied"]


def test_a_checkpoint_is_a_greedy_evaluation_of_its_snapshot():
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(seed=2)
    run = run_lockstep(scenario, episodes=4, snapshot_every=4)
    greedy = greedy_scenario(scenario, 0.1, 10.0)
    point = checkpoints.evaluate(greedy, run.snapshots[-1], episodes=3)
    frozen = run_lockstep(greedy, episodes=3, tables=dict(run.service.tables))
    outcomes = [r.outcome for r in frozen.records]
    assert point.episode == 4 and point.transitions == run.service.totals()["updates_applied"]
    assert point.success == pytest.approx(outcomes.count("reached") / len(outcomes))
    assert point.success + point.collision + point.timeout == pytest.approx(1.0)


def curve(*success):
    return [Checkpoint(10 * i, 100 * i, s, 1 - s, 0.0) for i, s in enumerate(success)]


@pytest.mark.parametrize(
    ("success", "episodes"),
    [
        ((0.0, 0.9, 0.95, 1.0), 10),
        ((0.0, 0.9, 0.5, 0.9, 0.9, 0.9), 30),  # one good checkpoint is not learning
        ((0.0, 0.5, 0.9, 0.9), None),  # not held for two more before the end
        ((0.95, 0.95, 0.95), 0),
        ((0.1,), None),
    ],
)
def test_episodes_to_target_needs_the_target_held_for_two_more_checkpoints(success, episodes):
    assert checkpoints.episodes_to(curve(*success), 0.9) == episodes


@pytest.mark.parametrize(
    ("success", "bound"),
    [
        ((0.0, 0.9, 0.95, 1.0), 10),  # reached: the value itself
        ((0.0, 0.0, 0.0, 1.0, 1.0), 30),  # could still hold from episode 30 on
        ((0.0, 0.0, 0.0, 0.0, 1.0), 40),
        ((0.0, 0.0, 0.0, 0.0, 0.0), 50),  # one interval past the last
    ],
)
def test_a_run_that_did_not_reach_counts_at_least_as_far_as_it_could_have(success, bound):
    points = curve(*success)
    assert checkpoints.episodes_at_least(points, 0.9) == bound
    last = points[-1].episode
    longer = [*points, *(Checkpoint(last + 10 * k, 0, 1.0, 0.0, 0.0) for k in (1, 2, 3))]
    assert checkpoints.episodes_to(longer, 0.9) >= bound  # a bound, had it gone on at best


def test_area_and_lowest_after():
    assert checkpoints.area(curve(0.0, 1.0, 1.0)) == pytest.approx(0.75)
    assert checkpoints.area(curve(0.5)) is None
    assert checkpoints.lowest_after(curve(0.2, 0.95, 0.6, 1.0), 0.9) == 0.6
    assert checkpoints.lowest_after(curve(0.2, 0.5), 0.9) is None
    assert checkpoints.lowest_after(curve(0.2, 0.95), 0.9) is None


def test_visit_step_size_decays_per_state_action_to_its_floor():
    step = StepSize(0.4, visits=True, decay=0.6, floor=0.05)
    assert step(0) == 0.4
    assert step(1) == pytest.approx(0.4 * 2**-0.6)
    assert step(10**6) == 0.05
    assert StepSize(0.4)(10**6) == 0.4
    rows = [[0.0] * 4 for _ in range(3)]
    visits = np.zeros((3, 4), dtype=np.int64)
    batch = [(0, 1, 2.0, 1, True)] * 3 + [(2, 0, -5.0, 1, True)]
    q_update_rows(rows, batch, step, 0.9, visits)
    expected = 0.0
    for n in range(3):
        expected += step(n) * (2.0 - expected)
    assert rows[0][1] == pytest.approx(expected) and rows[2][0] == pytest.approx(-2.0)
    assert visits[0, 1] == 3 and visits[2, 0] == 1 and visits.sum() == 4


def test_the_q_service_counts_every_robots_visits_of_the_shared_table():
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(
        learning={"alpha_schedule": "visits", "alpha_decay": 1.0, "alpha_min": 0.0, "alpha": 1.0}
    )
    service = QService(scenario)
    for robot in range(3):  # three robots, one visit each: the values average their returns
        reward = (2.0, -5.0, 2.0)[robot]
        assert service.apply(Update.of(robot, 1, 0, 0, ((7, 2, reward, 0, True),))) is None
    assert service.tables[SHARED_TABLE][7, 2] == pytest.approx((2.0 - 5.0 + 2.0) / 3)
    assert service.visits[SHARED_TABLE][7, 2] == 3


@pytest.mark.parametrize(
    ("sharing", "merge", "floors"),
    [
        ("shared", "q_learning", {SHARED_TABLE: 0.1 / 3}),
        ("independent", "q_learning", dict.fromkeys(range(3), 0.1)),
        ("shared", "average", {SHARED_TABLE: 0.1, **dict.fromkeys(range(3), 0.1)}),
    ],
)
def test_a_floor_per_robot_divides_by_the_robots_writing_each_table(sharing, merge, floors):
    """learning.alpha_floor = "robot": a table three robots update floors at a third of
    alpha_min; a table one robot updates (independent, or its own under averaging) at it."""
    learning = {"alpha_schedule": "visits", "alpha_min": 0.1, "alpha_floor": "robot"}
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(
        learning={**learning, "sharing": sharing, "merge": merge}
    )
    service = QService(scenario)
    assert {t: step.floor for t, step in service.steps.items()} == pytest.approx(floors)
    assert service.steps[service.table_of(0)](10**6) == pytest.approx(floors[service.table_of(0)])
    table = QService(scenario.replace(learning={"alpha_floor": "table"}))
    assert {step.floor for step in table.steps.values()} == {0.1}


@pytest.mark.parametrize(
    ("learning", "reason"),
    [
        ({"alpha_schedule": "harmonic"}, "alpha_schedule"),
        ({"alpha_decay": 1.5}, "alpha_decay"),
        ({"alpha_schedule": "visits", "alpha_min": 0.5}, "alpha_min"),
        ({"alpha_schedule": "visits", "merge": "td_delta"}, "alpha_schedule"),
        ({"alpha_schedule": "visits", "alpha_floor": "robots"}, "alpha_floor"),
    ],
)
def test_bad_step_size_options_are_refused(learning, reason):
    with pytest.raises(ConfigError, match=reason):
        load_scenario(SCENARIOS / "crossing3.toml").replace(learning=learning)


def test_a_constant_step_size_takes_any_alpha():
    """The floor of the visits schedule does not bound the paper's constant step."""
    crossing = load_scenario(SCENARIOS / "crossing3.toml")
    lrn = crossing.replace(learning={"alpha": 0.01, "alpha_schedule": "constant"}).learning
    assert StepSize.of(lrn)(100) == 0.01


def test_the_paper_reference_keeps_a_constant_step_size():
    lrn = load_scenario(SCENARIOS / "crossing3.toml").learning
    assert (lrn.alpha, lrn.gamma, lrn.epsilon) == (0.4, 0.9, 0.125)
    assert StepSize.of(lrn.__class__()) == StepSize(0.4, False, 0.6, 0.02)


@pytest.mark.parametrize("name", ["crossing3", "narrow_passage", "lanes"])
def test_the_scenes_step_size_studied_ships_the_visit_count_schedule_floored_per_robot(name):
    """What deploy/studies/step_size.toml measured better than the constant step and than a
    floor per update (RESULTS.md): 0.1 for one robot's table, 0.1 / N for N robots' one."""
    lrn = load_scenario(SCENARIOS / f"{name}.toml").learning
    assert StepSize.of(lrn) == StepSize(0.4, True, 0.6, 0.1)
    assert StepSize.of(lrn, writers=4) == StepSize(0.4, True, 0.6, 0.025)


def test_bootstrap_intervals_hold_the_statistic_and_say_when_resolved():
    up = stats.ratio_of_medians([100, 200, 150, 300, 250, 200, 100, 400], [50] * 4 + [60] * 4, True)
    assert up.lo < up.value < up.hi and up.excludes(1.0)
    assert "resolved (the 95% interval excludes 1)" in stats.verdict(up, 1.0, "speed-up")
    same = stats.mean_difference([0.5, 0.6, 0.4, 0.7], [0.6, 0.5, 0.5, 0.6], True)
    assert not same.excludes(0.0) and "not resolved" in stats.verdict(same, 0.0, "area")
    flat = stats.median([3.0, 3.0, 3.0])  # every seed the same: so is every resample
    assert (flat.lo, flat.hi) == (3.0, 3.0) and flat.excludes(1.0)
    one = stats.median([3.0])
    assert one.lo is None and "no interval" in stats.verdict(one, 1.0, "x")
    assert math.isnan(stats.ratio_of_medians([0.0, 0.0], [0.0, 0.0], True).value)
    assert stats.median([1.0, 2.0, 3.0, 4.0]).fmt(".1f").startswith("2.5 [")
    assert math.isinf(stats.ratio_of_medians([1.0, 2.0], [0.0, 0.0], True).value)


def test_effects_compare_each_cell_with_its_axis_first_value_paired_by_seed():
    """A delay that halves every seed's final success and area is resolved worse than none,
    at each jitter; jitter that changes nothing is not resolved; scenarios are not compared."""
    from lab.report import greedy_effects
    from lab.study import Axis, Study

    axes = (
        Axis("scenario", ("a.toml", "b.toml")),
        Axis("learning.sync_delay_ticks", (0, 20)),
        Axis("learning.sync_jitter_ticks", (0, 5)),
    )
    rows = []
    for scene in ("a", "b"):
        for delay in (0, 20):
            for jitter in (0, 5):
                for seed in range(8):
                    good = (0.9 + 0.01 * seed) / (2 if delay else 1)
                    rows.append(
                        {
                            "label": f"{scene}, d={delay}, j={jitter}",
                            "seed": seed,
                            "scenario": scene,
                            "learning.sync_delay_ticks": delay,
                            "learning.sync_jitter_ticks": jitter,
                            "greedy_success": good,
                            "greedy_auc": good,
                            "greedy_episodes_at_least": 100 + 10 * seed + 100 * (delay > 0),
                            "greedy_curve": [{"episode": 0, "greedy_success": good}],
                        }
                    )
    lines = greedy_effects(Study("s", "a.toml"), axes, rows)
    rows_of_table = [ln for ln in lines if ln.startswith("| ")][1:]  # less the header
    table = {tuple(c.strip() for c in ln.split("|")[1:3]): ln for ln in rows_of_table}
    assert set(table) == {
        (f"{s}, d={d}, j={j}", f"{s}, d={rd}, j={rj}")
        for s in "ab"
        for (d, j, rd, rj) in ((20, 0, 0, 0), (20, 5, 0, 5), (0, 5, 0, 0), (20, 5, 20, 0))
    }
    delayed = table[("a, d=20, j=5", "a, d=0, j=5")]
    assert delayed.count("success: resolved") == 1 and delayed.count("area: resolved") == 1
    assert "ratio: resolved" in delayed
    jittered = table[("b, d=20, j=5", "b, d=20, j=0")]
    assert "success: not resolved" in jittered and "area: not resolved" in jittered
