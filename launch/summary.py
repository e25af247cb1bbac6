"""What a run came to: summary.json from every process's counters, episode-staleness.csv, the
greedy evaluation's rates, and the closing lines on the console."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from launch.supervisor import Child, console
from swarm import evaluation, metrics
from swarm.config import Scenario
from swarm.runtime import write_json


def eval_block(run_dir: Path, scenario: Scenario) -> dict:
    """`outcome_rates` of the run's episodes.csv."""
    try:
        with (run_dir / "episodes.csv").open(encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError:
        rows = []
    return evaluation.outcome_rates(rows, scenario)


def _read(path: Path) -> dict:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}


def _journal_totals(path: Path) -> dict:
    """A robot's exact update counters from its journal (its counters file may be up to a
    second old if the robot was killed)."""
    try:
        with path.open(encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except OSError:
        return {}
    if not rows:
        return {}
    return {k: int(rows[-1][k]) for k in ("updates_sent", "updates_dropped")}


def write_summary(
    run_dir: Path,
    scenario: Scenario,
    children: list[Child],
    rates: dict | None,
    greedy_curve: list[dict] | None = None,
) -> dict:
    world, q = _read(run_dir / "world.json"), _read(run_dir / "qserver.json")
    pids = {c.name: c.proc.pid if c.proc else None for c in children}
    codes = {c.name: c.proc.returncode if c.proc else None for c in children}
    robots = {}
    for i in range(scenario.n_robots):
        if f"robot-{i}" not in pids and not (run_dir / f"robot-{i}.json").exists():
            continue  # a robot another host's launcher ran (`swarm up --only`, `swarm robots`)
        r = _read(run_dir / f"robot-{i}.json") | _journal_totals(run_dir / f"robot-{i}-updates.csv")
        robots[str(i)] = {
            "pid": pids.get(f"robot-{i}"),
            "exit_code": codes.get(f"robot-{i}"),
            **{k: v for k, v in r.items() if k != "pid"},
        }
    summary = {
        "scenario": scenario.name,
        "mode": scenario.clock.mode,
        "seed": scenario.seed,
        "n_robots": scenario.n_robots,
        "world": {
            "pid": pids.get("world"),
            "exit_code": codes.get("world"),
            **{k: v for k, v in world.items() if k != "pid"},
        },
        "qserver": {
            "pid": pids.get("qserver"),
            "exit_code": codes.get("qserver"),
            **{k: v for k, v in q.items() if k not in ("pid", "robots")},
            "per_robot": q.get("robots", {}),
        },
        "robots": robots,
        "router": {"pid": pids.get("router"), "exit_code": codes.get("router")},
    }
    if "viz" in pids:
        counters = _read(run_dir / "viz.json")
        summary["viz"] = {
            "pid": pids["viz"],
            "exit_code": codes["viz"],
            **{k: v for k, v in counters.items() if k != "pid"},
        }
    if rates is not None:
        summary["eval"] = rates
    if greedy_curve is not None:  # `swarm up --eval-every`: greedy_curve.csv's rows
        summary["greedy_curve"] = greedy_curve
    write_json(run_dir / "summary.json", summary)
    if {"world", "qserver"} <= pids.keys():
        _write_episode_staleness(run_dir)
    return summary


def _write_episode_staleness(run_dir: Path) -> None:
    """episode-staleness.csv: the Q service's batches (qserver-batches.csv) by robot and episode
    (episode-times.csv)."""
    try:
        with (run_dir / "qserver-batches.csv").open(encoding="utf-8") as f:
            batches = [
                (int(r["robot"]), int(r["seq"]), int(r["tick"]), int(r["transitions"]),
                 int(r["staleness"]))
                for r in csv.DictReader(f)
            ]  # fmt: skip
        with (run_dir / "episode-times.csv").open(encoding="utf-8") as f:
            ends = [(int(r["episode"]), int(r["tick"])) for r in csv.DictReader(f)]
    except (OSError, KeyError, ValueError) as exc:
        console.print(f"[yellow]no episode-staleness.csv[/]: {exc}")
        return
    rows = metrics.episode_staleness(batches, ends)
    with (run_dir / "episode-staleness.csv").open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(
            f, fieldnames=["robot", "episode", "transitions", "staleness_mean", "staleness_max"]
        )
        w.writeheader()
        w.writerows(rows)


def report(summary: dict, failed: list[str], run_dir: Path) -> None:
    w, q, robots = summary["world"], summary["qserver"], summary["robots"].values()
    sent = sum(r.get("updates_sent", 0) for r in robots)
    dropped = sum(r.get("updates_dropped", 0) for r in robots)
    reached = sum(r.get("reached", 0) for r in robots)
    coll = sum(r.get("collisions", 0) for r in robots)
    console.print(
        f"ticks {w.get('ticks')}, episodes {w.get('episodes')}, late commands {w.get('late_commands')}; "
        f"robots reached {reached}, collided {coll}; updates sent {sent}, applied {q.get('updates_applied')}, "
        f"dropped by injected loss {dropped}, "
        f"Q version {q.get('version')}"
    )
    if failed:
        console.print(f"[red]failed: {', '.join(failed)} (logs in {run_dir})[/red]")
    console.print(f"summary: {run_dir / 'summary.json'}")
