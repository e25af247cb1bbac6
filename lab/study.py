"""`swarm study STUDY.toml`: a sweep of training runs and greedy evaluations, several seeds per
cell, into a results table, learning curves, plots and a short report.

A study file names a base scenario, the seeds, the training and evaluation episodes, and axes
whose values multiply into cells (`field = "learning.sharing"`, or `field = "robots"`). Cells
run in lockstep, in parallel on `--jobs` processes, with the in-process runner (identical to the
multi-process swarm, see lab/inprocess.py) or, with `runner = "swarm"`, as real `swarm up` and
`swarm eval` process trees. The report says which runner produced each cell.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import json
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import tomllib
import uuid
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from qserver import store
from swarm import metrics
from swarm.config import (
    SECTIONS,
    ConfigError,
    Scenario,
    build_dataclass,
    load_scenario,
    scenario_from_dict,
)
from swarm.evaluation import greedy_scenario
from swarm.protocol import Hit, Outcome
from swarm.runtime import die_with_parent, write_json
from swarm.transport import free_endpoint

if TYPE_CHECKING:
    from lab.inprocess import InProcessRun


@dataclass(frozen=True)
class Axis:
    """One swept setting."""

    field: str
    """`SECTION.FIELD` of the scenario; `robots` (the number of robots); `scenario` (scenario
    files, relative to the study file); or `preset` (tables of `SECTION = {FIELD = value}`, to
    change several settings at once, e.g. the paper's reference configuration)."""
    values: tuple[Any, ...]
    """Its values, in TOML types."""
    labels: tuple[str, ...] = ()
    """What the report calls each value (by default `field=value`)."""

    def column(self, i: int) -> Any:
        """The value of the results table's column for this axis."""
        if self.labels or self.field in ("scenario", "preset"):
            return self.label(i)
        return self.values[i]

    def label(self, i: int) -> str:
        if self.labels:
            return self.labels[i]
        if self.field == "scenario":
            return Path(self.values[i]).stem
        return f"{self.field.rpartition('.')[2]}={self.values[i]}"


@dataclass(frozen=True)
class Quick:
    """What --quick shrinks."""

    seeds: tuple[int, ...] = (0, 1)
    """Seeds of every cell."""
    episodes: int = 20
    """Training episodes."""
    eval_episodes: int = 5
    """Greedy evaluation episodes."""


@dataclass(frozen=True)
class Study:
    """A sweep: the base scenario, what varies, and how long each run trains and evaluates."""

    name: str
    """Short name, used in the run directory name."""
    scenario: str
    """Base scenario file, relative to the study file."""
    seeds: tuple[int, ...] = (0, 1, 2, 3)
    """Seeds of every cell."""
    episodes: int = 400
    """Training episodes per run."""
    eval_episodes: int = 100
    """Greedy evaluation episodes per run (frozen table, jittered starts)."""
    window: int = 50
    """Episodes in the moving window of the learning curves."""
    target: float = 0.9
    """Success rate whose first crossing (moving window) counts as learnt."""
    jitter: float = 0.1
    """Start and goal jitter of the evaluation, metres."""
    runner: Literal["inprocess", "swarm"] = "inprocess"
    """In one process (fast, identical), or as real process trees."""
    description: str = ""
    """What the study asks."""
    cross_eval: tuple[str, ...] = ()
    """Scenario files (relative to the study file) in which every shared-table run's trained
    table is also evaluated greedily, with the run's robot and learning settings: how far what
    was learnt carries over to other environments."""
    quick: Quick = field(default_factory=Quick)
    """The --quick sizes."""


@dataclass(frozen=True)
class Cell:
    """One run: a setting of every axis and a seed."""

    label: str
    base: str
    settings: tuple[tuple[str, Any], ...]
    columns: tuple[tuple[str, Any], ...]
    """Per axis, what the results table says of this cell."""
    seed: int
    scenario: dict
    episodes: int
    eval_episodes: int
    window: int
    target: float
    jitter: float
    runner: str
    table: str
    """Where the trained table is saved (a qtable.npz, for `swarm eval` elsewhere)."""
    cross_eval: tuple[str, ...] = ()
    """Absolute paths of the scenarios to evaluate the table in as well."""


def load_study(path: Path) -> tuple[Study, tuple[Axis, ...]]:
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such study file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    raw.setdefault("name", path.stem)
    axes_raw = raw.pop("axes", [])
    study = build_dataclass(Study, raw, str(path), "")
    for j, other in enumerate(study.cross_eval):
        if not (path.parent / other).is_file():
            raise ConfigError(f"{path}: cross_eval[{j}]: no scenario file {other!r}")
    if not isinstance(axes_raw, list):
        raise ConfigError(f"{path}: axes: expected an array of tables")
    axes = []
    for i, a in enumerate(axes_raw):
        where = f"{path}: axes[{i}]"
        if not isinstance(a, dict) or not {"field", "values"} <= set(a) <= {
            "field",
            "values",
            "labels",
        }:
            raise ConfigError(f"{where}: expected a table with field, values and maybe labels")
        name, values, labels = a["field"], a["values"], a.get("labels", [])
        if name not in ("robots", "scenario", "preset") and name.partition(".")[0] not in SECTIONS:
            raise ConfigError(
                f"{where}.field: expected SECTION.FIELD, robots, scenario or preset, got {name!r}"
            )
        if not isinstance(values, list) or not values:
            raise ConfigError(f"{where}.values: expected a non-empty array")
        if labels and (
            not isinstance(labels, list)
            or len(labels) != len(values)
            or not all(isinstance(x, str) for x in labels)
        ):
            raise ConfigError(f"{where}.labels: expected {len(values)} strings, one per value")
        for j, v in enumerate(values):
            if name == "scenario" and not (isinstance(v, str) and (path.parent / v).is_file()):
                raise ConfigError(f"{where}.values[{j}]: no scenario file {v!r}")
            if name == "preset" and not (
                isinstance(v, dict)
                and all(k in SECTIONS and isinstance(t, dict) for k, t in v.items())
            ):
                raise ConfigError(
                    f"{where}.values[{j}]: expected a table of SECTION = {{FIELD = value}}"
                )
        axes.append(Axis(name, tuple(values), tuple(labels)))
    return study, tuple(axes)


def flat_settings(settings: tuple[tuple[str, Any], ...]) -> list[tuple[str, Any]]:
    """A cell's settings as (`SECTION.FIELD` or `robots`, value), presets spelled out; the
    scenario file is the cell's base instead."""
    out = []
    for name, value in settings:
        if name == "preset":
            out += [(f"{sec}.{k}", v) for sec, table in value.items() for k, v in table.items()]
        elif name != "scenario":
            out.append((name, value))
    return out


def scenario_for(
    base: Path, settings: tuple[tuple[str, Any], ...], seed: int, source: str
) -> Scenario:
    robots = dict(settings).get("robots")
    scenario = load_scenario(base, robots=robots)
    for name, value in flat_settings(settings):
        if name != "robots":
            section, _, key = name.partition(".")
            scenario = scenario.replace(source=f"{source}: {name}", **{section: {key: value}})
    return scenario.replace(seed=seed)


def cells(
    study: Study, axes: tuple[Axis, ...], base: Path, quick: bool, source: str, tables: Path
) -> list[Cell]:
    seeds = study.quick.seeds if quick else study.seeds
    episodes = study.quick.episodes if quick else study.episodes
    eval_episodes = study.quick.eval_episodes if quick else study.eval_episodes
    out = []
    for combo in itertools.product(*(range(len(a.values)) for a in axes)):
        settings = tuple((a.field, a.values[i]) for a, i in zip(axes, combo, strict=True))
        label = ", ".join(a.label(i) for a, i in zip(axes, combo, strict=True)) or "base"
        columns = tuple((a.field, a.column(i)) for a, i in zip(axes, combo, strict=True))
        cell_base = base
        for name, value in settings:
            if name == "scenario":
                cell_base = (Path(source).parent / value).resolve()
        for seed in seeds:
            scenario = scenario_for(cell_base, settings, seed, source)
            out.append(
                Cell(
                    label,
                    str(cell_base),
                    settings,
                    columns,
                    seed,
                    scenario.to_dict(),
                    episodes,
                    eval_episodes,
                    study.window,
                    study.target,
                    study.jitter,
                    study.runner,
                    str(
                        tables
                        / f"{re.sub(r'[^A-Za-z0-9._-]+', '-', label.replace(', ', '_'))}-seed{seed}.npz"
                    ),
                    tuple(str((Path(source).parent / p).resolve()) for p in study.cross_eval),
                )
            )
    return out


def eval_scenario(scenario: Scenario, jitter: float) -> Scenario:
    """A cell's greedy evaluation: jittered at least as much as the scenario's own episodes."""
    return greedy_scenario(scenario, max(scenario.episode.start_jitter, jitter))


def cross_scenario(trained: Scenario, path: str) -> Scenario:
    """The world of the scenario at `path` (arena, obstacles, robots, episode rules) with the
    robot and learning settings of a run trained in `trained`: the same robots, elsewhere."""
    d = load_scenario(path).to_dict()
    mine = trained.to_dict()
    d.update(robot=mine["robot"], learning=mine["learning"], seed=trained.seed)
    return scenario_from_dict(d, source=f"{path}, with the robots of {trained.name}")


@dataclass(frozen=True)
class Episodes:
    """What a run's episodes came to, as either runner reports it."""

    outcomes: list[tuple[int, str]]
    """(episode, outcome) per robot-episode."""
    hits: list[tuple[int, str]]
    """(episode, what the robot collided with) per robot-episode ('' if it did not)."""
    ends: list[tuple[int, float]]
    """Per episode in order: the world tick it ended at, wall seconds from the run's start."""


def greedy_rates(episodes: Episodes, prefix: str) -> dict[str, float]:
    """`PREFIX_success`, `_collision`, `_timeout`: the mean over episodes of each outcome's share."""
    rates = metrics.mean_rates(episodes.outcomes)
    names = {"success": Outcome.REACHED, "collision": Outcome.COLLISION, "timeout": Outcome.TIMEOUT}
    return {f"{prefix}_{name}": rates[outcome] for name, outcome in names.items()}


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
    train, evaluation, counters = runner.train_and_eval(cell, scenario)
    cross: dict[str, float] = {}
    for path in cell.cross_eval:
        if path == cell.base:
            outcomes = evaluation
        elif scenario.learning.sharing == "shared":
            outcomes = runner.cross_eval(cell, scenario, path)
        else:
            continue  # independent tables belong to robots that the other scenario may not have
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
        **cross,
        **counters,
        "curve": curve,
    }


class _InProcessRunner:
    def train_and_eval(self, cell: Cell, scenario: Scenario) -> tuple[Episodes, Episodes, dict]:
        from lab.inprocess import run_lockstep

        run = run_lockstep(scenario, episodes=cell.episodes)
        store.save(run.service, Path(cell.table))
        staleness: dict[int, int] = {}
        for c in run.service.robots.values():
            for k, v in c.staleness.items():
                staleness[k] = staleness.get(k, 0) + v
        sent = sum(learner.stats.updates_sent for learner in run.learners)
        dropped = sum(learner.stats.updates_dropped for learner in run.learners)
        counters = _counters(sent, run.service.totals()["updates_applied"], dropped, staleness)
        return _episodes(run), self.evaluate(cell, scenario), counters

    def cross_eval(self, cell: Cell, trained: Scenario, path: str) -> Episodes:
        return self.evaluate(cell, cross_scenario(trained, path))

    def evaluate(self, cell: Cell, scenario: Scenario) -> Episodes:
        """Greedy episodes of the cell's saved table in `scenario`, loaded as `swarm eval` loads it."""
        from lab.inprocess import run_lockstep
        from qserver.merge import QService

        ev = eval_scenario(scenario, cell.jitter)
        service = QService(ev)
        store.load(service, Path(cell.table), resume=False)
        tables = {t: v.copy() for t, v in service.tables.items()}
        return _episodes(run_lockstep(ev, episodes=cell.eval_episodes, tables=tables))


def _episodes(run: InProcessRun) -> Episodes:
    return Episodes(
        [(r.episode, r.outcome) for r in run.records],
        [(r.episode, r.hit) for r in run.records],
        run.episode_ends,
    )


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
            train = _swarm(cell, "up", cell.base, [*settings, "--episodes", str(cell.episodes)], up)
            summary = json.loads((up / "summary.json").read_text())
            shutil.copyfile(up / "qtable.npz", cell.table)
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
        return train, evaluation, counters

    def cross_eval(self, cell: Cell, trained: Scenario, path: str) -> Episodes:
        """`swarm eval` in the scenario at `path` with every robot and learning field of the
        trained run set on the command line, so that the file's own do not apply."""
        settings = [
            f"--set={section}.{k}={json.dumps(v)}"
            for section in ("robot", "learning")
            for k, v in trained.to_dict()[section].items()
        ]
        args = [*settings, *_eval_args(cell, cross_scenario(trained, path))]
        with tempfile.TemporaryDirectory(prefix="study-") as tmp:
            return _swarm(cell, "eval", path, args, Path(tmp) / "eval")


def _eval_args(cell: Cell, scenario: Scenario) -> list[str]:
    """`swarm eval` flags for the greedy episodes of the cell's table, jittered as in process."""
    ev = eval_scenario(scenario, cell.jitter)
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
    return Episodes(
        [(int(r["episode"]), r["outcome"]) for r in records],
        [(int(r["episode"]), r["hit"]) for r in records],
        ends,
    )


def _counters(sent: int, applied: int, dropped: int, staleness: dict[int, int]) -> dict:
    return {
        "updates_sent": sent,
        "updates_applied": applied,
        "updates_dropped": dropped,
        "updates_lost": sent - applied - dropped,
        "staleness_p50": metrics.histogram_quantile(staleness, 0.5),
        "staleness_p95": metrics.histogram_quantile(staleness, 0.95),
    }


# --- writing the results --------------------------------------------------------------------------


def write_outputs(
    study: Study, axes: tuple[Axis, ...], rows: list[dict], run_dir: Path, study_path: Path
) -> None:
    fields = [k for k in dict.fromkeys(k for r in rows for k in r) if k != "curve"]
    with (run_dir / "results.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in fields})
    with (run_dir / "curves.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(
            ["label", "seed", "episode", "success", "collision", "timeout", "success_window"]
        )
        for r in rows:
            window = metrics.moving_mean([e["reached"] for e in r["curve"]], study.window)
            for i, (e, m) in enumerate(zip(r["curve"], window, strict=True)):
                w.writerow(
                    [
                        r["label"],
                        r["seed"],
                        i,
                        e["reached"],
                        e["collision"],
                        e["timeout"],
                        round(m, 4),
                    ]
                )
    plot_curves(rows, study.window, run_dir / "curves.png")
    plot_final(rows, run_dir / "greedy.png")
    (run_dir / "report.md").write_text(report(study, axes, rows, study_path), encoding="utf-8")


def by_label(rows: list[dict]) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for r in rows:
        out.setdefault(r["label"], []).append(r)
    return out


def plot_curves(rows: list[dict], window: int, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for label, group in by_label(rows).items():
        curves = [metrics.moving_mean([e["reached"] for e in r["curve"]], window) for r in group]
        n = min(len(c) for c in curves)
        med = [statistics.median(c[i] for c in curves) for i in range(n)]
        lo = [min(c[i] for c in curves) for i in range(n)]
        hi = [max(c[i] for c in curves) for i in range(n)]
        (line,) = ax.plot(range(1, n + 1), med, label=f"{label} (median of {len(curves)})")
        ax.fill_between(range(1, n + 1), lo, hi, color=line.get_color(), alpha=0.15)
    ax.set_xlabel("training episode")
    ax.set_ylabel(f"success rate (moving window of {window})")
    ax.set_ylim(-0.02, 1.02)  # so that curves at 0 or 1 stay visible
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_final(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups = by_label(rows)
    fig, ax = plt.subplots(figsize=(max(5, 1.4 * len(groups)), 4))
    for i, group in enumerate(groups.values()):
        for j, key in enumerate(("greedy_success", "greedy_collision")):
            xs = [r[key] for r in group]
            x = i + (j - 0.5) * 0.35
            ax.bar(
                x,
                statistics.median(xs),
                width=0.33,
                color=("tab:green", "tab:red")[j],
                alpha=0.6,
                label=("success", "collision")[j] if i == 0 else None,
            )
            ax.scatter([x] * len(xs), xs, color="black", s=8, zorder=3)
    ax.set_xticks(range(len(groups)), list(groups), rotation=20, ha="right", fontsize=8)
    ax.set_ylabel("greedy evaluation rate (bars: median, dots: seeds)")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _fmt(s: dict, pct: bool = True) -> str:
    if s["median"] is None:
        return "–"
    f = (lambda v: f"{v:.0%}") if pct else (lambda v: f"{v:g}")
    return f"{f(s['median'])} [{f(s['min'])}–{f(s['max'])}]"


def _median(values: Iterable[float | None]) -> str:
    m = metrics.spread(values)["median"]
    return "–" if m is None else f"{m:.0f}"


def report(study: Study, axes: tuple[Axis, ...], rows: list[dict], study_path: Path) -> str:
    groups = by_label(rows)
    out = [
        f"# Study: {study.name}",
        "",
        study.description,
        "",
        f"Study file `{study_path}`, base scenario `{study.scenario}`; seeds {sorted({r['seed'] for r in rows})}; "
        f"{rows[0]['train_episodes']} training episodes and a greedy evaluation of the frozen table per run. "
        f"Values are medians over seeds with [min–max]. Episodes to {study.target:.0%}: first episode where the "
        f"success rate over the last {study.window} training episodes reaches it (– if never; n = seeds that did); "
        "seconds to it: simulated (world ticks until the end of that episode) and wall-clock (what the "
        "runner took to get there), medians over the seeds that did. "
        "Wall s: the whole run, training and evaluation.",
        "",
        "| cell | runner | greedy success | greedy collision | episodes to target (n) | seconds to target, simulated / wall | wall s | staleness p50/p95 | updates dropped (injected) / lost |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, g in groups.items():
        ep = metrics.spread(r["episodes_to_target"] for r in g)
        stale = f"{metrics.spread(r['staleness_p50'] for r in g)['median']}/{metrics.spread(r['staleness_p95'] for r in g)['median']}"
        out.append(
            f"| {label} | {g[0]['runner']} | {_fmt(metrics.spread(r['greedy_success'] for r in g))} | "
            f"{_fmt(metrics.spread(r['greedy_collision'] for r in g))} | {_fmt(ep, pct=False)} ({ep['n']}/{len(g)}) | "
            f"{_median(r['sim_s_to_target'] for r in g)} / {_median(r['wall_s_to_target'] for r in g)} | "
            f"{metrics.spread(r['wall_s'] for r in g)['median']:.1f} | {stale} | {sum(r['updates_dropped'] for r in g)} / {sum(r['updates_lost'] for r in g)} |"
        )
    out += partners(rows)
    out += speedups(axes, rows)
    out += generalisation(study, rows)
    out += ["", "![learning curves](curves.png)", "", "![greedy evaluation](greedy.png)", ""]
    return "\n".join(out)


def partners(rows: list[dict]) -> list[str]:
    """What the greedy collisions were with, per cell (nothing if no cell collided)."""
    if not any(r["greedy_collision"] for r in rows):
        return []
    lines = [
        "",
        "## What the greedy collisions were with",
        "",
        "Share of greedy robot-episodes ending in a collision with each kind of thing (adding up "
        "to the greedy collision rate); medians over seeds with [min–max].",
        "",
        f"| cell | {' | '.join(h.replace('_', ' ') for h in Hit)} |",
        f"|---|{'---|' * len(Hit)}",
    ]
    for label, g in by_label(rows).items():
        got = [_fmt(metrics.spread(r[f"greedy_collision_{h}"] for r in g)) for h in Hit]
        lines.append(f"| {label} | {' | '.join(got)} |")
    return lines


def generalisation(study: Study, rows: list[dict]) -> list[str]:
    """Greedy success / collision of each cell's tables in each `cross_eval` scenario."""
    names = [Path(p).stem for p in study.cross_eval]
    if not names:
        return []
    lines = [
        "",
        "## Greedy evaluation in other scenarios",
        "",
        "Each shared-table run's table, evaluated greedily in each scenario with the run's robot "
        "and learning settings (independent tables are not: their robots differ). Success / "
        "collision, medians over seeds with [min–max].",
        "",
        f"| cell | {' | '.join(names)} |",
        f"|---|{'---|' * len(names)}",
    ]
    for label, g in by_label(rows).items():
        got = []
        for name in names:
            success = metrics.spread(r.get(f"cross_{name}_success") for r in g)
            collision = metrics.spread(r.get(f"cross_{name}_collision") for r in g)
            got.append("–" if success["n"] == 0 else f"{_fmt(success)} / {_fmt(collision)}")
        lines.append(f"| {label} | {' | '.join(got)} |")
    return lines


def speedups(axes: tuple[Axis, ...], rows: list[dict]) -> list[str]:
    """Episodes-to-target of independent tables over that of the shared one, per other setting."""
    if not any(a.field == "learning.sharing" for a in axes):
        return []
    lines = [
        "",
        "## Speed-up of sharing",
        "",
        "| setting | independent / shared (median episodes to target) |",
        "|---|---|",
    ]
    others = [a.field for a in axes if a.field != "learning.sharing"]
    keyed: dict[tuple, dict[str, list]] = {}
    for r in rows:
        key = tuple((f, r.get(f)) for f in others)
        keyed.setdefault(key, {}).setdefault(r["learning.sharing"], []).append(
            r["episodes_to_target"]
        )
    for key, got in keyed.items():
        shared = metrics.spread(got.get("shared", []))["median"]
        indep = metrics.spread(got.get("independent", []))["median"]
        ratio = (
            f"{indep / shared:.2f}" if shared and indep else "– (a side never reached the target)"
        )
        lines.append(f"| {', '.join(f'{k}={v}' for k, v in key) or 'all'} | {ratio} |")
    return lines


def main(ns: argparse.Namespace) -> int:
    study_path: Path = ns.study
    study, axes = load_study(study_path)
    base = (study_path.parent / study.scenario).resolve()
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    run_dir = (
        ns.run_dir or Path("runs") / f"study-{study.name}{'-quick' if ns.quick else ''}-{stamp}"
    )
    todo = cells(study, axes, base, ns.quick, str(study_path), run_dir / "tables")
    (run_dir / "tables").mkdir(parents=True, exist_ok=True)
    write_json(
        run_dir / "study.json",
        {"study": asdict(study), "axes": [asdict(a) for a in axes], "quick": ns.quick},
    )
    write_json(run_dir / "cells.json", {"cells": [asdict(c) for c in todo]})
    print(
        f"study {study.name}: {len(todo)} runs ({len(todo) // max(1, len(study.quick.seeds if ns.quick else study.seeds))} cells) on {ns.jobs} jobs -> {run_dir}",
        file=sys.stderr,
    )
    rows = []
    started = time.perf_counter()
    # Workers (and the swarms they start) die with this process, however it ends: SIGTERM's
    # default action would leave them running on, orphaned.
    with ProcessPoolExecutor(
        max_workers=ns.jobs, mp_context=get_context("spawn"), initializer=die_with_parent
    ) as pool:
        for row in pool.map(run_cell, todo):
            rows.append(row)
            print(
                f"  [{len(rows)}/{len(todo)}] {row['label']} seed {row['seed']}: greedy success {row['greedy_success']:.0%}, collision {row['greedy_collision']:.0%} ({row['wall_s']:.0f} s)",
                file=sys.stderr,
            )
    write_outputs(study, axes, rows, run_dir, study_path)
    print(
        f"done in {time.perf_counter() - started:.0f} s: {run_dir / 'report.md'}", file=sys.stderr
    )
    return 0
