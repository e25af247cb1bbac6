"""A greedy evaluation tick by tick: where each robot was and what it chose, as CSV.

    python -m lab.trace deploy/scenarios/lanes.toml --robots 4 --seed 4 \\
        --table RUN_DIR/tables/sharing-shared_robots-4-seed4.npz --episodes 4 --out trace.csv

The greedy episodes `swarm eval` runs with the same table, seed and jitter (in lockstep, in
process: the same records, `tests/test_inprocess.py`), and for every robot at every tick of
them a row: `episode`, `tick`, `robot`, `status`, `x`, `y`, `heading_deg`, `speed`,
`goal_distance`, `ir_kinds` (one digit per sector, left to right: 0 free, 1 obstacle, 2 robot),
the `action` it chose on that observation and the command's `speed_cmd` and `turn_rate`. What
a timeout or a collision was, in numbers, where the viewer (`swarm eval --viz`) shows it. It
also prints, per robot-episode, its outcome, its ticks and the ticks it held each action.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections import Counter
from collections.abc import Mapping
from pathlib import Path

from lab.inprocess import load_tables, run_lockstep
from swarm import evaluation
from swarm.args import add_scenario_args, non_negative, positive, scenario_from_args
from swarm.config import ConfigError, Scenario
from swarm.protocol import NO_ACTION, Cmd
from world.core import StepResult

COLUMNS = (
    "episode",
    "tick",
    "robot",
    "status",
    "x",
    "y",
    "heading_deg",
    "speed",
    "goal_distance",
    "ir_kinds",
    "action",
    "speed_cmd",
    "turn_rate",
)
EPISODE, ROBOT, ACTION = (COLUMNS.index(c) for c in ("episode", "robot", "action"))


def action_names(scenario: Scenario) -> dict[int, str]:
    """What the `action` column calls each command's action: its column's name in
    `learning.actions` (`none`: the robot's episode had ended)."""
    return {NO_ACTION: "none", **dict(enumerate(scenario.learning.actions))}


def rows(
    result: StepResult, commands: Mapping[int, Cmd], names: Mapping[int, str]
) -> list[list[object]]:
    """One tick's rows: every robot observed, with the command it chose on that observation
    (`names`: `action_names`)."""
    out: list[list[object]] = []
    for robot in sorted(result.obs):
        o, cmd = result.obs[robot], commands[robot]
        out.append(
            [
                o.episode,
                o.tick,
                robot,
                o.status,
                round(o.x, 4),
                round(o.y, 4),
                round(math.degrees(o.heading), 2),
                round(o.speed, 4),
                round(math.hypot(o.goal_x - o.x, o.goal_y - o.y), 4),
                "".join(map(str, o.ir_kind)),
                names[cmd.action],
                round(cmd.speed, 4),
                round(cmd.turn_rate, 4),
            ]
        )
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lab.trace", description=__doc__.splitlines()[0])
    add_scenario_args(ap, None)
    ap.add_argument("--table", type=Path, required=True, help="the table (qtable.npz of a run)")
    ap.add_argument("--seed", type=non_negative, help="seed (default: the scenario's)")
    ap.add_argument("--episodes", type=positive, default=1, help="greedy episodes (default: 1)")
    ap.add_argument("--jitter", type=float, default=evaluation.START_JITTER, metavar="M")
    ap.add_argument(
        "--heading-jitter", type=float, default=evaluation.HEADING_JITTER_DEG, metavar="DEG"
    )
    ap.add_argument("--out", type=Path, required=True, help="the CSV to write")
    ns = ap.parse_args(argv)
    try:
        if ns.jitter < 0 or ns.heading_jitter < 0:
            raise ConfigError("--jitter and --heading-jitter must be >= 0")
        greedy = evaluation.greedy_scenario(scenario_from_args(ns), ns.jitter, ns.heading_jitter)
        tables = load_tables(greedy, ns.table)
    except FileNotFoundError:
        print(f"error: {ns.table}: no such table", file=sys.stderr)
        return 2
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    held: Counter[tuple[int, int, str]] = Counter()
    names = action_names(greedy)
    with ns.out.open("w", newline="", encoding="utf-8") as f:
        writer = csv.writer(f)
        writer.writerow(COLUMNS)

        def write(result: StepResult, commands: Mapping[int, Cmd]) -> None:
            for row in rows(result, commands, names):
                writer.writerow(row)
                held[(row[EPISODE], row[ROBOT], row[ACTION])] += 1

        run = run_lockstep(greedy, episodes=ns.episodes, tables=tables, on_tick=write)
    print(f"{ns.out}: {sum(held.values())} rows")
    for r in run.records:
        actions = ", ".join(
            f"{name} {held[(r.episode, r.robot, name)]}"
            for name in names.values()
            if held[(r.episode, r.robot, name)]
        )
        print(f"episode {r.episode} robot {r.robot}: {r.outcome.value}, {r.ticks} ticks; {actions}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
