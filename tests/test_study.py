"""Study metrics against hand-computed logs, and a tiny sweep end to end with both runners."""

import contextlib
import csv
import json
import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from swarm import metrics
from swarm.config import load_scenario
from tests.helpers import ROOT, SCENARIOS


def test_episode_rates_and_windows_from_a_scripted_log():
    log = [
        (0, "reached"),
        (0, "collision"),
        (1, "reached"),
        (1, "reached"),
        (2, "timeout"),
        (2, "reached"),
    ]
    rates = metrics.episode_rates(log)
    assert [r["reached"] for r in rates] == [0.5, 1.0, 0.5]
    assert [r["collision"] for r in rates] == [0.5, 0.0, 0.0]
    assert [r["timeout"] for r in rates] == [0.0, 0.0, 0.5]
    assert metrics.moving_mean([0, 1, 1, 0, 1], 2) == [0, 0.5, 1, 0.5, 0.5]
    assert metrics.episodes_to([0, 1, 1, 1, 1], 0.9, 3) == 4  # the first full window at 1.0
    assert metrics.episodes_to([1, 1, 0, 1], 0.9, 2) == 2
    assert metrics.episodes_to([0.5] * 10, 0.9, 3) is None


def test_collision_partner_rates_add_up_to_the_collision_rate():
    hits = [(0, "robot"), (0, "robot"), (0, ""), (0, "wall"), (1, ""), (1, "obstacle")]
    rates = metrics.mean_rates(hits, ("robot", "obstacle", "moving_obstacle", "wall"))
    assert rates == {"robot": 0.25, "obstacle": 0.25, "moving_obstacle": 0.0, "wall": 0.125}
    outcomes = [(e, "collision" if h else "reached") for e, h in hits]
    collision = sum(r["collision"] for r in metrics.episode_rates(outcomes)) / 2
    assert sum(rates.values()) == pytest.approx(collision)


def test_spread_and_histogram_quantiles():
    assert metrics.spread([3, None, 1, 2]) == {"median": 2, "min": 1, "max": 3, "n": 3}
    assert metrics.spread([None]) == {"median": None, "min": None, "max": None, "n": 0}
    hist = {0: 5, 1: 3, 4: 2}
    assert metrics.histogram_quantile(hist, 0.5) == 0
    assert metrics.histogram_quantile(hist, 0.8) == 1
    assert metrics.histogram_quantile(hist, 0.95) == 4
    assert metrics.histogram_quantile({}, 0.5) is None


STUDY = """
name = "tiny"
scenario = "{scenario}"
seeds = [5]
episodes = 4
eval_episodes = 2
window = 2
eval_every = 2
checkpoint_episodes = 2
runner = "{runner}"
cross_eval = ["{scenario}", "{other}"]

[[axes]]
field = "learning.sharing"
values = ["shared", "independent"]
"""


def run_study(tmp_path, runner):
    path = tmp_path / f"{runner}.toml"
    path.write_text(
        STUDY.format(
            scenario=SCENARIOS / "crossing3.toml",
            other=SCENARIOS / "narrow_passage.toml",
            runner=runner,
        )
    )
    out = tmp_path / runner
    done = subprocess.run(
        [sys.executable, "-m", "cli", "study", str(path), "--run-dir", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, start_new_session=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    with (out / "results.csv").open() as f:
        return out, list(csv.DictReader(f))


@pytest.mark.integration
def test_a_tiny_study_runs_end_to_end_and_both_runners_agree(procs, tmp_path):
    out, rows = run_study(tmp_path, "inprocess")
    assert [r["learning.sharing"] for r in rows] == ["shared", "independent"]
    assert all(r["runner"] == "inprocess" and r["train_episodes"] == "4" for r in rows)
    assert all(r["updates_lost"] == "0" for r in rows)
    assert sorted(p.name for p in (out / "tables").iterdir()) == [
        "sharing-independent-seed5.npz",
        "sharing-shared-seed5.npz",
    ]
    for name in ("curves.png", "greedy.png", "report.md", "curves.csv", "cells.json", "study.json"):
        assert (out / name).stat().st_size > 0
    report = (out / "report.md").read_text()
    assert "| sharing=shared | inprocess |" in report and "Speed-up of sharing" in report
    assert "## Speed-up of sharing, on the greedy curves" in report
    assert "on the training success rate" not in report  # the greedy measure replaces it
    assert (out / "greedy_curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with (out / "greedy_curves.csv").open() as f:
        greedy = list(csv.DictReader(f))
    assert [(g["learning.sharing"], g["seed"], g["episode"]) for g in greedy] == [
        (side, "5", e) for side in ("shared", "independent") for e in ("0", "2", "4")
    ]
    assert {g["robots"] for g in greedy} == {"3"} and greedy[0]["transitions"] == "0"
    assert (out / "curves.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The shared table is evaluated in both scenarios (its own is the evaluation itself); the
    # independent ones, whose robots the narrow passage does not have, are not.
    shared, independent = rows
    assert shared["cross_crossing3_success"] == shared["greedy_success"]
    assert shared["cross_narrow_passage_success"] != ""
    assert independent["cross_narrow_passage_success"] == ""
    assert "## Greedy evaluation in other scenarios" in report
    for r in rows:  # 4 episodes cannot fill the window of 2 at 90 % unless both succeed
        assert (r["sim_s_to_target"] == "") == (r["episodes_to_target"] == "")
    cells = json.loads((out / "cells.json").read_text())["cells"]
    assert cells[1]["scenario"]["learning"]["sharing"] == "independent" and cells[0]["seed"] == 5

    swarm_out, swarm_rows = run_study(tmp_path, "swarm")
    # The Q service's snapshots at episode boundaries are the in-process runner's: the same
    # greedy checkpoints, to the digit.
    with (swarm_out / "greedy_curves.csv").open() as f:
        assert list(csv.DictReader(f)) == greedy
    same = (
        "greedy_success",
        "greedy_collision",
        "greedy_timeout",
        "greedy_collision_robot",
        "greedy_collision_obstacle",
        "greedy_collision_moving_obstacle",
        "greedy_collision_wall",
        "updates_sent",
        "updates_applied",
        "episodes_to_target",
        "sim_s_to_target",
        "cross_narrow_passage_success",
        "cross_narrow_passage_collision",
        "cross_narrow_passage_timeout",
        "greedy_mean_time_to_goal",
        "greedy_mean_extra_time",
        "greedy_mean_time_to_goal_all",
        "greedy_mean_path_ratio",
        "greedy_contact_free",
        "greedy_min_separation",
        "greedy_mean_min_separation",
        "greedy_episodes_to_target",
        "greedy_auc",
        "greedy_lowest_after_target",
    )
    for a, b in zip(rows, swarm_rows, strict=True):
        assert b["runner"] == "swarm"
        assert {k: a[k] for k in same} == {k: b[k] for k in same}


@pytest.mark.parametrize(
    "path", sorted((ROOT / "deploy" / "studies").glob("*.toml")), ids=lambda p: p.stem
)
def test_shipped_studies_load_and_expand_into_valid_cells(path, tmp_path):
    from lab.study import cells, load_study

    study, axes = load_study(path)
    base = (path.parent / study.scenario).resolve()
    todo = cells(study, axes, base, study.sizes(quick=True), str(path), tmp_path)
    n_cells = 1
    for a in axes:
        n_cells *= len(a.values)
    assert len(todo) == n_cells * len(study.quick.seeds)


def test_study_errors_name_the_field(tmp_path):
    from lab.study import load_study
    from swarm.config import ConfigError

    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "x"\nscenario = "s.toml"\n[[axes]]\nfield = "nosuch.thing"\nvalues = [1]\n'
    )
    with pytest.raises(
        ConfigError, match=r"axes\[0\]\.field: expected SECTION\.FIELD, robots, scenario or preset"
    ):
        load_study(bad)
    bad.write_text('name = "x"\nscenario = "s.toml"\nepisodes = "many"\n')
    with pytest.raises(ConfigError, match="episodes: expected an integer"):
        load_study(bad)
    bad.write_text('name = "x"\nscenario = "s.toml"\ncross_eval = ["nowhere.toml"]\n')
    with pytest.raises(ConfigError, match=r"cross_eval\[0\]: no scenario file 'nowhere.toml'"):
        load_study(bad)


def test_scenario_and_preset_axes_expand_into_labelled_cells(tmp_path):
    from lab.study import cells, load_study

    study = tmp_path / "s.toml"
    study.write_text(
        f'name = "x"\nscenario = "{SCENARIOS / "crossing3.toml"}"\n'
        f'[[axes]]\nfield = "scenario"\nvalues = ["{SCENARIOS / "crossing3.toml"}", "{SCENARIOS / "narrow_passage.toml"}"]\n'
        '[[axes]]\nfield = "preset"\nlabels = ["paper", "held"]\n'
        'values = [{learning = {encoder = "paper", action_ticks = 1}}, {learning = {action_ticks = 4}, episode = {max_ticks = 50}}]\n'
    )
    s, axes = load_study(study)
    todo = cells(s, axes, SCENARIOS / "crossing3.toml", s.sizes(quick=True), str(study), tmp_path)
    assert [c.label for c in todo[:: len(s.quick.seeds)]] == [
        "crossing3, paper",
        "crossing3, held",
        "narrow_passage, paper",
        "narrow_passage, held",
    ]
    held = todo[-1]
    assert held.scenario["name"] == "narrow_passage" and held.base.endswith("narrow_passage.toml")
    assert (
        held.scenario["learning"]["action_ticks"] == 4
        and held.scenario["episode"]["max_ticks"] == 50
    )
    assert dict(held.columns) == {"scenario": "narrow_passage", "preset": "held"}


@pytest.mark.parametrize(
    ("axis", "reason"),
    [
        (
            'field = "scenario"\nvalues = ["nosuch.toml"]',
            r"values\[0\]: no scenario file 'nosuch.toml'",
        ),
        (
            'field = "preset"\nvalues = [{nosuch = {a = 1}}]',
            r"values\[0\]: expected a table of SECTION",
        ),
        (
            'field = "learning.alpha"\nvalues = [0.1, 0.2]\nlabels = ["a"]',
            r"labels: expected 2 strings",
        ),
    ],
)
def test_axis_errors_name_the_value(tmp_path, axis, reason):
    from lab.study import load_study
    from swarm.config import ConfigError

    bad = tmp_path / "bad.toml"
    bad.write_text(f'name = "x"\nscenario = "s.toml"\n[[axes]]\n{axis}\n')
    with pytest.raises(ConfigError, match=reason):
        load_study(bad)


def test_time_to_target_is_where_that_episode_ended():
    ends = [(39, 0.5), (99, 1.25), (140, 2.0)]  # (world tick, wall s) at each episode's end
    assert metrics.time_to(2, ends, 0.05) == (5.0, 1.25)  # 100 ticks of 50 ms
    assert metrics.time_to(3, ends, 0.05) == (7.05, 2.0)
    assert metrics.time_to(None, ends, 0.05) == (None, None)


@pytest.mark.integration
def test_a_study_stopped_by_sigterm_leaves_no_worker_running(tmp_path):
    path = tmp_path / "long.toml"
    study = STUDY.format(
        scenario=SCENARIOS / "crossing3.toml",
        other=SCENARIOS / "crossing3.toml",
        runner="inprocess",
    )
    path.write_text(study.replace("seeds = [5]", f"seeds = {list(range(40))}"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "study", str(path), "--run-dir", str(tmp_path / "out")],
        cwd=ROOT, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        for line in proc.stderr:  # the first finished run: both workers are busy with others
            if "[1/80]" in line:
                break
        workers = psutil.Process(proc.pid).children()
        assert len(workers) >= 2
        proc.terminate()
        assert proc.wait(timeout=30) != 0
        _, alive = psutil.wait_procs(workers, timeout=30)
        assert alive == [], f"still running after the study was stopped: {alive}"
    finally:
        with contextlib.suppress(ProcessLookupError):  # whatever of its group is left
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()


def test_episode_staleness_puts_each_batch_in_the_episode_that_holds_its_tick():
    ends = [(0, 10), (1, 25)]  # (episode, tick it ended at)
    batches = [  # (robot, seq, tick, transitions, staleness); robot 0's seq 3 applied twice
        (0, 1, 3, 2, 0), (0, 2, 10, 1, 3), (1, 1, 11, 4, 1), (0, 3, 20, 2, 5), (0, 3, 20, 2, 2),
        (0, 4, 30, 5, 1),
    ]  # fmt: skip
    assert metrics.episode_staleness(batches, ends) == [
        {"robot": 0, "episode": 0, "transitions": 3, "staleness_mean": 1.0, "staleness_max": 3},
        {"robot": 0, "episode": 1, "transitions": 2, "staleness_mean": 2.0, "staleness_max": 2},
        {"robot": 0, "episode": 2, "transitions": 5, "staleness_mean": 1.0, "staleness_max": 1},
        {"robot": 1, "episode": 1, "transitions": 4, "staleness_mean": 1.0, "staleness_max": 1},
    ]


@pytest.mark.parametrize(
    ("text", "seeds"),
    [("0-7", tuple(range(8))), ("0,2,5", (0, 2, 5)), ("0-3,9", (0, 1, 2, 3, 9)), ("4", (4,))],
)
def test_seeds_are_a_range_a_list_or_both(text, seeds):
    from lab.command import seeds as parse

    assert parse(text) == seeds


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "expected seeds as a range 0-7"),
        ("0-", "expected seeds as a range 0-7"),
        ("a,b", "expected seeds as a range 0-7"),
        ("-1", "expected seeds as a range 0-7"),
        ("7-0", "a range goes up"),
        ("0-3,2", "seed 2 given twice"),
    ],
)
def test_bad_seeds_are_refused_clearly(text, reason):
    import argparse

    from lab.command import seeds as parse

    with pytest.raises(argparse.ArgumentTypeError, match=reason):
        parse(text)


def test_flags_win_over_the_file_and_quick(tmp_path):
    from lab.study import Sizes, load_study

    path = tmp_path / "s.toml"
    path.write_text(
        'name = "x"\nscenario = "s.toml"\nseeds = [0, 1, 2]\nepisodes = 300\neval_episodes = 50\n'
        "[quick]\nseeds = [9]\nepisodes = 7\n"
    )
    study, _ = load_study(path)
    assert study.sizes(quick=False) == Sizes((0, 1, 2), 300, 50)
    assert study.sizes(quick=True) == Sizes((9,), 7, 5)  # [quick]'s own default eval_episodes
    assert study.sizes(True, seeds=(3, 4), eval_episodes=2) == Sizes((3, 4), 7, 2)
    assert study.sizes(False, episodes=10) == Sizes((0, 1, 2), 10, 50)


def test_evaluation_figures_from_a_hand_made_log():
    """The figures of `outcome_rates` by hand: crossing3 has 50 ms ticks, 0.5 m/s, a goal
    tolerance of 0.1 m and 400-tick episodes."""
    from swarm.config import load_scenario
    from swarm.evaluation import outcome_rates

    scenario = load_scenario(SCENARIOS / "crossing3.toml")
    log = [  # episode, outcome, ticks, path length, straight distance, hit, min separation
        (0, "reached", 50, 1.2, 1.1, "", 0.3),
        (0, "collision", 20, 0.5, 1.1, "robot", 0.0),
        (1, "timeout", 400, 3.0, 1.1, "", 0.5),
        (1, "reached", 60, 2.2, 1.1, "", 0.2),
    ]
    keys = ("episode", "outcome", "ticks", "path_length", "straight_distance", "hit")
    rows = [dict(zip((*keys, "min_separation"), r, strict=True)) for r in log]
    rates = outcome_rates(rows, scenario)
    assert rates["mean_time_to_goal"] == pytest.approx((2.5 + 3.0) / 2)
    # Straight on at 0.5 m/s, 1.1 m less the 0.1 m tolerance take 2 s.
    assert rates["mean_extra_time"] == pytest.approx((0.5 + 1.0) / 2)
    assert rates["mean_time_to_goal_all"] == pytest.approx((2.5 + 20 + 20 + 3.0) / 4)
    assert rates["mean_path_ratio"] == pytest.approx((1.2 / 1.1 + 2.2 / 1.1) / 2)
    assert rates["contact_free_rate"] == 0.75
    assert rates["min_separation"] == 0.0
    assert rates["mean_min_separation"] == pytest.approx(0.25)
    as_csv = [{k: str(v) for k, v in r.items()} for r in rows]  # episodes.csv rows
    assert outcome_rates(as_csv, scenario) == rates
    empty = outcome_rates([], scenario)
    assert empty["min_separation"] is None and empty["contact_free_rate"] is None


@pytest.mark.parametrize(
    ("name", "robots"),
    [("crossing3", None), ("dynamic8", None), ("narrow_passage", None), ("random", 4)],
)
def test_min_separation_is_what_pymunk_measures_at_every_tick(name, robots):
    """Each record's min_separation is the least, over the ticks the robot ran, of pymunk's own
    distance from the robot's disc to the nearest other shape (walls, boxes, discs, movers,
    robots), beyond IR range too; 0 if it collided."""
    import math

    import numpy as np
    import pymunk

    from swarm.config import load_scenario
    from swarm.protocol import IR_FREE, Outcome
    from world.core import Commands, World

    scenario = load_scenario(SCENARIOS / f"{name}.toml", robots=robots).replace(seed=3)
    world = World.for_scenario(scenario)
    for i in range(scenario.n_robots):
        world.join(i)
    rng = np.random.default_rng(0)
    rc, reach = scenario.robot, math.hypot(scenario.arena.width, scenario.arena.height)

    def measure(robots: list[int], least: dict[int, float]) -> None:
        for i in robots:
            body = world._robots[i].body
            hits = world._space.point_query(body.position, reach, pymunk.ShapeFilter())
            gap = min(q.distance for q in hits if q.shape.body is not body) - rc.radius
            least[i] = min(least.get(i, math.inf), gap)

    far = 0
    for _ in range(3):
        result, least = world.reset(), {}
        while True:
            obs = result.obs
            measure(obs.robots.tolist(), least)
            if result.episode_over:
                break
            to_goal = obs.goal - obs.pose[:, :2]
            error = np.arctan2(to_goal[:, 1], to_goal[:, 0]) - obs.pose[:, 2]
            turn = np.arctan2(np.sin(error), np.cos(error)) / scenario.clock.tick_s
            blocked = ((obs.ir_kind[:, 1:4] != IR_FREE) & (obs.ir_dist[:, 1:4] < 0.25)).any(1)
            turn = np.where(blocked, math.radians(rc.turn_rate_deg_s), turn)
            turn += rng.normal(0.0, 0.5, len(obs))
            result = world.step(Commands(obs.robots, np.full(len(obs), rc.max_speed / 2), turn))
        for r in world.records[-len(least) :]:
            collided = r.outcome == Outcome.COLLISION
            assert r.min_separation == pytest.approx(0.0 if collided else least[r.robot], abs=1e-12)
            assert collided or r.min_separation > 0
            far += r.min_separation > rc.ir_range
    if name == "random":  # 4 robots in 6 x 6 m: some never come within IR range of anything
        assert far


def test_runs_read_back_as_they_were_written_less_a_line_cut_short(tmp_path):
    from lab.report import append_run, read_runs

    curve = [{"reached": 1 / 3, "collision": 2 / 3, "timeout": 0.0}] * 3
    rows = [
        {"label": "a, b=1", "seed": s, "rate": 0.1 * s, "none": None, "runner": "inprocess"}
        | {"curve": curve}
        | {
            "greedy_curve": [
                {"label": "a, b=1", "seed": s, "episode": e, "greedy_success": 0.1 * e}
                for e in (0, 5)
            ]
        }
        for s in range(3)
    ]
    for r in rows:
        append_run(tmp_path, r, window=2)
    assert read_runs(tmp_path) == rows
    results = tmp_path / "results.csv"
    results.write_text(results.read_text()[:-5])  # killed while writing the last row
    assert read_runs(tmp_path) == rows[:2]


def quick_study(name: str, out: Path, *flags: str) -> None:
    """`swarm study deploy/studies/NAME.toml --quick --run-dir OUT FLAGS`, which must succeed."""
    done = subprocess.run(
        [sys.executable, "-m", "cli", "study", str(ROOT / "deploy/studies" / f"{name}.toml"),
         "--quick", "--run-dir", str(out), *flags],
        cwd=ROOT, capture_output=True, text=True, timeout=600, start_new_session=True,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr


@pytest.mark.integration
def test_the_lanes_sharing_study_reports_greedy_curves_and_a_speed_up(tmp_path):
    """`swarm study deploy/studies/sharing_lanes.toml --quick`: greedy_curves.csv has a row per
    checkpoint of every run with the cell's columns, and report.md the speed-up with its
    interval and verdict per number of lanes."""
    out = tmp_path / "lanes"
    quick_study("sharing_lanes", out)
    with (out / "greedy_curves.csv").open() as f:
        points = list(csv.DictReader(f))
    assert list(points[0])[:4] == ["label", "seed", "robots", "learning.sharing"]
    assert {"episode", "greedy_success", "greedy_collision"} <= set(points[0])
    runs = {(p["learning.sharing"], p["robots"], p["seed"]) for p in points}
    assert runs == {
        (s, n, seed) for s in ("shared", "independent") for n in "1248" for seed in "01"
    }
    assert sorted({int(p["episode"]) for p in points}) == [0, 3, 6]
    report = (out / "report.md").read_text()
    section = report.split("## Speed-up of sharing, on the greedy curves")[1]
    for n in (1, 2, 4, 8):
        assert f"| robots={n} |" in section
    assert "resolved" in section


@pytest.mark.integration
@pytest.mark.parametrize(
    "name", ["sharing_crossing", "sharing_shipped", "delay", "loss", "merge", "step_size", "crowd"]
)
def test_the_learning_studies_quick_forms_write_greedy_curves_and_effects(name, tmp_path):
    """Each study docs/RESULTS.md reads greedy curves from runs in its --quick form (one seed
    here): greedy_curves.csv has the cell's columns and a row per checkpoint of every run, and
    report.md the comparison its axes make (sharing's speed-up, or effects against a reference)."""
    from lab.study import load_study

    path = ROOT / "deploy/studies" / f"{name}.toml"
    study, axes = load_study(path)
    out = tmp_path / name
    quick_study(name, out, "--seeds", "0")
    with (out / "greedy_curves.csv").open() as f:
        points = list(csv.DictReader(f))
    fields = {a.field for a in axes}
    assert fields | {"seed", "episode", "greedy_success"} <= set(points[0])
    n_cells = math.prod(len(a.values) for a in axes)
    q = study.quick
    checkpoints = list(range(0, q.episodes + 1, q.eval_every))
    assert len(points) == n_cells * len(checkpoints)
    assert sorted({int(p["episode"]) for p in points}) == checkpoints
    report = (out / "report.md").read_text()
    wanted = "Speed-up of sharing, on the greedy" if "learning.sharing" in fields else "Effects on"
    assert wanted in report


@pytest.mark.integration
def test_the_zero_shot_study_reports_each_scene_s_success_collisions_and_timeouts(tmp_path):
    """`swarm study deploy/studies/zero_shot.toml --quick`: tables trained on random starts are
    evaluated in the three paper scenes, whose outcomes add up for every run."""
    out = tmp_path / "zero_shot"
    quick_study("zero_shot", out)
    with (out / "results.csv").open() as f:
        rows = list(csv.DictReader(f))
    presets = [
        "shipped learning",
        "map + avoid",
        "map, avoid alone",
        "map + tiles",
        "map (hit arc 0.5), avoid alone",
        "kept map (hit arc 0.5, no way: nearest), orca alone",
    ]
    assert [r["preset"] for r in rows] == presets
    for r in rows:
        for scene in ("dynamic8", "crossing3", "narrow_passage"):
            rates = [float(r[f"cross_{scene}_{o}"]) for o in ("success", "collision", "timeout")]
            assert sum(rates) == pytest.approx(1.0)
    section = (out / "report.md").read_text().split("## Greedy evaluation in other scenarios")[1]
    assert "Success / collision / timeout" in section
    assert "| cell | dynamic8 | crossing3 | narrow_passage |" in section


def test_the_training_rate_speed_up_shows_only_without_greedy_checkpoints():
    from lab.report import speedups
    from lab.study import Axis

    axes = (Axis("learning.sharing", ("shared", "independent")),)
    rows = [
        {"learning.sharing": side, "episodes_to_target": episodes, "greedy_curve": []}
        for side, episodes in (("shared", 10), ("independent", 30))
    ]
    lines = speedups(axes, rows)
    assert "## Speed-up of sharing, on the training success rate" in lines
    assert "| all | 3.00 |" in lines
    with_checkpoints = [r | {"greedy_curve": [{"episode": 0}]} for r in rows]
    assert speedups(axes, with_checkpoints) == []


def test_a_speed_up_with_a_side_at_episode_zero_says_why_there_is_none():
    from lab.report import _speed_up
    from lab.stats import ratio_of_medians

    assert _speed_up(ratio_of_medians([0, 0, 5], [0, 0, 0], True)).startswith("none to measure")
    assert _speed_up(ratio_of_medians([10, 20, 30], [0, 0, 5], True)).startswith("unbounded")
    assert _speed_up(ratio_of_medians([20, 40, 60], [10, 20, 30], True)).startswith("2.00 [")


def test_appending_rows_of_other_columns_is_refused(tmp_path):
    from lab.report import _append

    path = tmp_path / "greedy_curves.csv"
    _append(path, ["label", "seed", "episode"], [["a", 0, 0]])
    _append(path, ["label", "seed", "episode"], [["a", 0, 5]])
    with pytest.raises(ValueError, match="are not this run's"):
        _append(path, ["label", "episode", "seed"], [["a", 10, 0]])
    assert path.read_text().splitlines() == ["label,seed,episode", "a,0,0", "a,0,5"]


def test_a_cross_evaluation_takes_the_trained_robots_own_settings_elsewhere():
    from lab.runners import cross_scenario

    trained = load_scenario(SCENARIOS / "random.toml").replace(
        seed=5, map={"memory": "kept"}, learning={"actions": ["avoid"], "encoder": "kind"}
    )
    there = cross_scenario(trained, str(SCENARIOS / "narrow_passage.toml"))
    assert (there.map, there.learning, there.robot, there.seed) == (
        trained.map, trained.learning, trained.robot, 5,
    )  # fmt: skip
    assert there.obstacles == load_scenario(SCENARIOS / "narrow_passage.toml").obstacles
