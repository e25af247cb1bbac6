"""How one cell of a study is trained and evaluated: in process, or as real `swarm up` and
`swarm eval` process trees, with the same figures for the same seed."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from dataclasses import asdict, dataclass
from pathlib import Path

from lab import checkpoints
from lab.inprocess import InProcessRun, Snapshot
from lab.study import Cell, flat_settings
from qserver import snapshots, store
from swarm import metrics
from swarm.config import (
    Scenario,
    load_scenario,
    scenario_from_dict,
)
from swarm.evaluation import FIGURES, greedy_scenario, outcome_rates
from swarm.protocol import Hit, Outcome
from swarm.runtime import die_with_parent
from swarm.transport import free_endpoint


def eval_scenario(cell: Cell, scenario: Scenario) -> Scenario:
    """A cell's greedy evaluation: jittered at least as much as the scenario's own episodes."""
    ep = scenario.episode
    return greedy_scenario(
        scenario,
        max(ep.start_jitter, cell.jitter),
        max(ep.heading_jitter_deg, cell.heading_jitter),
    )


ROBOT_SECTIONS = ("robot", "learning", "map")
"""The sections a robot brings along from its training: its body and sensors, its learning,
and its own map's settings."""


def cross_scenario(trained: Scenario, path: str) -> Scenario:
    """The world of the scenario at `path` (arena, obstacles, robots, episode rules) with the
    robot-side settings (`ROBOT_SECTIONS`) of a run trained in `trained`: the same robots,
    elsewhere."""
    d = load_scenario(path).to_dict()
    mine = trained.to_dict()
    d.update({section: mine[section] for section in ROBOT_SECTIONS}, seed=trained.seed)
    return scenario_from_dict(d, source=f"{path}, with the robots of {trained.name}")


@dataclass(frozen=True)
class Episodes:
    """What a run's episodes came to, as either runner reports it."""

    rows: list[dict]
    """Per robot-episode, its `EpisodeRecord` fields (episodes.csv rows: strings)."""
    ends: list[tuple[int, float]]
    """Per episode in order: the world tick it ended at, wall seconds from the run's start."""

    @property
    def outcomes(self) -> list[tuple[int, str]]:
        """(episode, outcome) per robot-episode."""
        return [(int(r["episode"]), r["outcome"]) for r in self.rows]

    @property
    def hits(self) -> list[tuple[int, str]]:
        """(episode, what the robot collided with) per robot-episode ('' if it did not)."""
        return [(int(r["episode"]), r["hit"]) for r in self.rows]


_RATES = {"success": Outcome.REACHED, "collision": Outcome.COLLISION, "timeout": Outcome.TIMEOUT}


def greedy_rates(episodes: Episodes | None, prefix: str) -> dict[str, float | None]:
    """`PREFIX_success`, `_collision`, `_timeout`: the mean over episodes of each outcome's
    share (None for a run not evaluated there, so every row has the same columns)."""
    rates = metrics.mean_rates(episodes.outcomes) if episodes is not None else {}
    return {f"{prefix}_{name}": rates.get(outcome) for name, outcome in _RATES.items()}


def greedy_figures(episodes: Episodes, scenario: Scenario) -> dict[str, float | None]:
    """`greedy_<figure>` (less `_rate`) of every figure of `evaluation.FIGURES`, as `swarm
    eval` reports them of its episodes.csv."""
    rates = outcome_rates(episodes.rows, scenario)
    return {f"greedy_{k.removesuffix('_rate')}": rates[k] for k in FIGURES}


def collision_partners(episodes: Episodes, prefix: str) -> dict[str, float]:
    """`PREFIX_collision_<what>`: the share of collisions with robots, static obstacles, moving
    obstacles and walls (adding up to `PREFIX_collision`)."""
    rates = metrics.mean_rates(episodes.hits, tuple(Hit))
    return {f"{prefix}_collision_{h}": rate for h, rate in rates.items()}


def run_cell(cell: Cell) -> dict:
    """Train, then evaluate greedily (in other scenarios too); the row of the results table and
    the learning curve."""
    scenario = scenario_from_dict(cell.scenario, source=cell.label)
    started = time.perf_counter()
    runner = _SwarmRunner() if cell.runner == "swarm" else _InProcessRunner()
    train, evaluation, counters, snapshots = runner.train_and_eval(cell, scenario)
    points = checkpoints.curve(eval_scenario(cell, scenario), snapshots, cell.checkpoint_episodes)
    cross: dict[str, float] = {}
    for path in cell.cross_eval:
        if path == cell.base:
            outcomes = evaluation
        elif scenario.learning.sharing == "shared":
            outcomes = runner.cross_eval(cell, scenario, path)
        else:  # independent tables belong to robots that the other scenario may not have
            outcomes = None
        cross |= greedy_rates(outcomes, f"cross_{Path(path).stem}")
    curve = metrics.episode_rates(train.outcomes)
    success = [e["reached"] for e in curve]
    episodes_to = metrics.episodes_to(success, cell.target, cell.window)
    sim_s, wall_s = metrics.time_to(episodes_to, train.ends, scenario.clock.tick_s)
    return {
        "label": cell.label,
        "seed": cell.seed,
        "runner": cell.runner,
        "robots": scenario.n_robots,
        **dict(cell.columns),
        "train_episodes": len(curve),
        "episodes_to_target": episodes_to,
        "sim_s_to_target": sim_s,
        "wall_s_to_target": wall_s,
        "wall_s": round(time.perf_counter() - started, 2),
        **greedy_rates(evaluation, "greedy"),
        **collision_partners(evaluation, "greedy"),
        **greedy_figures(evaluation, eval_scenario(cell, scenario)),
        **cross,
        **counters,
        **greedy_progress(points, cell.target),
        "curve": curve,
        "greedy_curve": [
            {"label": cell.label, "seed": cell.seed, "robots": scenario.n_robots}
            | dict(cell.columns)
            | p.row()
            for p in points
        ],
    }


def greedy_progress(points: list[checkpoints.Checkpoint], target: float) -> dict:
    """What a run's greedy checkpoints say of its learning (None without checkpoints): the
    training episodes to greedy success `target` held for `checkpoints.HOLD` more checkpoints
    (and a lower bound of them for a run that did not get there by its end), the area under
    the greedy curve, and the lowest greedy success after first reaching it."""
    return {
        "greedy_episodes_to_target": checkpoints.episodes_to(points, target),
        "greedy_episodes_at_least": checkpoints.episodes_at_least(points, target)
        if points
        else None,
        "greedy_auc": None if not points else checkpoints.area(points),
        "greedy_lowest_after_target": checkpoints.lowest_after(points, target),
    }


class _InProcessRunner:
    def train_and_eval(
        self, cell: Cell, scenario: Scenario
    ) -> tuple[Episodes, Episodes, dict, list[Snapshot]]:
        from lab.inprocess import run_lockstep

        run = run_lockstep(scenario, episodes=cell.episodes, snapshot_every=cell.eval_every)
        store.save(run.service, Path(cell.table))
        staleness: dict[int, int] = {}
        for c in run.service.robots.values():
            for k, v in c.staleness.items():
                staleness[k] = staleness.get(k, 0) + v
        sent = sum(learner.stats.updates_sent for learner in run.learners)
        dropped = sum(learner.stats.updates_dropped for learner in run.learners)
        counters = _counters(sent, run.service.totals()["updates_applied"], dropped, staleness)
        return _episodes(run), self.evaluate(cell, scenario), counters, run.snapshots

    def cross_eval(self, cell: Cell, trained: Scenario, path: str) -> Episodes:
        return self.evaluate(cell, cross_scenario(trained, path))

    def evaluate(self, cell: Cell, scenario: Scenario) -> Episodes:
        """Greedy episodes of the cell's saved table in `scenario`, loaded as `swarm eval` loads it."""
        from lab.inprocess import load_tables, run_lockstep

        ev = eval_scenario(cell, scenario)
        tables = load_tables(ev, Path(cell.table))
        return _episodes(run_lockstep(ev, episodes=cell.eval_episodes, tables=tables))


def _episodes(run: InProcessRun) -> Episodes:
    return Episodes([asdict(r) for r in run.records], run.episode_ends)


class _SwarmRunner:
    """The same cell as real process trees: `swarm up`, then `swarm eval` on its table."""

    def train_and_eval(self, cell: Cell, scenario: Scenario) -> tuple[Episodes, Episodes, dict]:
        settings = []
        for name, value in flat_settings(cell.settings):
            settings += (
                ["--robots", str(value)]
                if name == "robots"
                else ["--set", f"{name}={json.dumps(value)}"]
            )
        with tempfile.TemporaryDirectory(prefix="study-") as tmp:
            up = Path(tmp) / "up"
            every = ["--snapshot-every", str(cell.eval_every)] if cell.eval_every else []
            up_args = [*settings, "--episodes", str(cell.episodes), *every]
            train = _swarm(cell, "up", cell.base, up_args, up)
            summary = json.loads((up / "summary.json").read_text())
            shutil.copyfile(up / "qtable.npz", cell.table)
            snaps = (
                _snapshots(up, eval_scenario(cell, scenario), cell.episodes)
                if cell.eval_every
                else []
            )
            evaluation = _swarm(
                cell,
                "eval",
                cell.base,
                [*settings, *_eval_args(cell, scenario)],
                Path(tmp) / "eval",
            )
        sent = sum(r.get("updates_sent", 0) for r in summary["robots"].values())
        dropped = sum(r.get("updates_dropped", 0) for r in summary["robots"].values())
        staleness: dict[int, int] = {}
        for r in summary["qserver"].get("per_robot", {}).values():
            for k, v in r["staleness"].items():
                staleness[int(k)] = staleness.get(int(k), 0) + v
        counters = _counters(sent, summary["qserver"]["updates_applied"], dropped, staleness)
        return train, evaluation, counters, snaps

    def cross_eval(self, cell: Cell, trained: Scenario, path: str) -> Episodes:
        """`swarm eval` in the scenario at `path` with every robot-side field of the trained
        run (`ROBOT_SECTIONS`) set on the command line, so that the file's own do not apply."""
        settings = [
            f"--set={section}.{k}={json.dumps(v)}"
            for section in ROBOT_SECTIONS
            for k, v in trained.to_dict()[section].items()
        ]
        args = [*settings, *_eval_args(cell, cross_scenario(trained, path))]
        with tempfile.TemporaryDirectory(prefix="study-") as tmp:
            return _swarm(cell, "eval", path, args, Path(tmp) / "eval")


def _snapshots(run_dir: Path, greedy: Scenario, episodes: int) -> list[Snapshot]:
    """The Q service's snapshots of a `swarm up --eval-every` run of `episodes` episodes, in
    episode order, loaded as the greedy evaluation's Q service loads a table; its final table
    stands for the last one if the Q service missed it (launch/curve.py says when). The cell
    evaluates them itself, with its own jitter."""
    found = {e: path for e, path in snapshots.files(run_dir).items() if e <= episodes}
    found.setdefault(episodes, run_dir / "qtable.npz")
    out = []
    for episode, path in sorted(found.items()):
        tables, transitions = store.tables_of(greedy, path)
        out.append(Snapshot(episode, transitions, tables))
    return out


def _eval_args(cell: Cell, scenario: Scenario) -> list[str]:
    """`swarm eval` flags for the greedy episodes of the cell's table, jittered as in process."""
    ev = eval_scenario(cell, scenario)
    return [
        "--episodes", str(cell.eval_episodes), "--table", cell.table,
        "--jitter", repr(ev.episode.start_jitter),
        "--heading-jitter", repr(ev.episode.heading_jitter_deg),
    ]  # fmt: skip


def _swarm(cell: Cell, kind: str, base: str, args: list[str], run_dir: Path) -> Episodes:
    """Run `swarm KIND BASE ARGS` as its own process tree; its episodes.csv and episode-times.csv."""
    cmd = [
        sys.executable, "-m", "cli", kind, base, *args, "--seed", str(cell.seed),
        "--swarm", f"study-{uuid.uuid4().hex[:10]}", "--listen", free_endpoint(),
        "--run-dir", str(run_dir), "--quiet",
    ]  # fmt: skip
    done = subprocess.run(
        cmd,
        capture_output=True,
        text=True,
        start_new_session=True,
        timeout=3600,
        preexec_fn=die_with_parent,
    )
    if done.returncode != 0:
        raise RuntimeError(
            f"{cell.label} seed {cell.seed}: `{' '.join(cmd)}` failed: {done.stderr[-2000:]}"
        )
    with (run_dir / "episodes.csv").open(encoding="utf-8") as f:
        records = list(csv.DictReader(f))
    with (run_dir / "episode-times.csv").open(encoding="utf-8") as f:
        ends = [(int(r["tick"]), float(r["wall_s"])) for r in csv.DictReader(f)]
    return Episodes(records, ends)


def _counters(sent: int, applied: int, dropped: int, staleness: dict[int, int]) -> dict:
    return {
        "updates_sent": sent,
        "updates_applied": applied,
        "updates_dropped": dropped,
        "updates_lost": sent - applied - dropped,
        "staleness_p50": metrics.histogram_quantile(staleness, 0.5),
        "staleness_p95": metrics.histogram_quantile(staleness, 0.95),
    }
