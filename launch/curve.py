"""`swarm up --eval-every K`: the greedy learning curve of a run, from the Q service's snapshots.

The Q service (`--snapshot-every K`) copies its tables to `RUN_DIR/snapshots/` at every K-th
episode boundary and after the last episode (`qserver/snapshots.py`). Once the run is over and
its processes are gone, the launcher evaluates each copy greedily in process
(`lab.checkpoints.curve`: lockstep, frozen, ε = 0, with the evaluation's jitter), as `swarm eval`
would evaluate it, and writes `greedy_curve.csv`.
"""

from __future__ import annotations

import csv
from pathlib import Path

from lab.checkpoints import Checkpoint, curve
from lab.inprocess import Snapshot
from launch.supervisor import console
from qserver import snapshots, store
from swarm import evaluation
from swarm.config import ConfigError, Scenario

FILE = "greedy_curve.csv"
COLUMNS = ("episode", "transitions", "greedy_success", "greedy_collision", "greedy_timeout")


def greedy(scenario: Scenario) -> Scenario:
    """The greedy evaluation of a run's tables: `swarm eval`'s defaults of jitter, and at least
    the jitter the scenario trained with (as a study's `eval_scenario`)."""
    ep = scenario.episode
    return evaluation.greedy_scenario(
        scenario,
        max(ep.start_jitter, evaluation.START_JITTER),
        max(ep.heading_jitter_deg, evaluation.HEADING_JITTER_DEG),
    )


def load(greedy: Scenario, path: Path, episode: int) -> Snapshot:
    """One snapshot file (or checkpoint) as the Snapshot of boundary `episode`: its tables as
    the Q service of `greedy` loads a table to start from (`swarm eval --table`)."""
    tables, transitions = store.tables_of(greedy, path)
    return Snapshot(episode, transitions, tables)


def load_snapshots(
    run_dir: Path, greedy: Scenario, finished: int | None, final: Path | None
) -> list[Snapshot]:
    """The snapshots the Q service wrote in `run_dir`, in episode order: those of boundaries up
    to `finished`, the episodes the world ran (None: unknown, every one). With `final`, the Q
    service's last checkpoint when it exited cleanly, the tables after the last episode too if
    no snapshot of it was written: a run that stopped mid-episode (`--ticks`), or one whose
    last Episode message the Q service did not get before it was stopped."""
    found: dict[int, Path] = {}
    for episode, path in snapshots.files(run_dir).items():
        if finished is not None and episode > finished:
            console.print(
                f"[yellow]{path}: of episode {episode}, after the run's last ({finished}): "
                "ignored[/yellow]"
            )
            continue
        found[episode] = path
    if final is not None and finished is not None and finished not in found and final.is_file():
        found[finished] = final
    out = []
    for episode, path in sorted(found.items()):
        try:
            out.append(load(greedy, path, episode))
        except (ConfigError, OSError) as exc:
            console.print(f"[yellow]snapshot of episode {episode} left out: {exc}[/yellow]")
    return out


def write(path: Path, points: list[Checkpoint]) -> None:
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(p.row() for p in points)


def greedy_curve(
    run_dir: Path, scenario: Scenario, episodes: int, finished: int | None, final: Path | None
) -> list[Checkpoint]:
    """Evaluate every snapshot of the run with `episodes` greedy episodes (the same ones for
    each: one seed), write `greedy_curve.csv` and say what it came to in one line."""
    g = greedy(scenario)
    found = load_snapshots(run_dir, g, finished, final)
    if not found:
        console.print(f"[yellow]greedy curve: no snapshot in {run_dir / snapshots.DIRECTORY}[/]")
        return []
    console.print(
        f"greedy curve: {len(found)} checkpoint(s), {episodes} greedy episode(s) each, in process"
    )
    points = curve(g, found, episodes)
    write(run_dir / FILE, points)
    best = max(points, key=lambda p: p.success)
    first, last = points[0], points[-1]
    console.print(
        f"greedy success {first.success:.1%} at episode {first.episode}, {last.success:.1%} at "
        f"{last.episode} (best {best.success:.1%} at {best.episode}): {run_dir / FILE}",
        markup=False,
        soft_wrap=True,
    )
    return points
