"""Greedy checkpoints: how good the table is while it trains, measured on the greedy policy.

A run's tables are copied at episode boundaries (`lab.inprocess.Snapshot`; the Q service of
`swarm up --eval-every` writes the same as files) and each copy is evaluated greedily, frozen,
for a few episodes with the evaluation's jitter. The curve of greedy success against training
episodes is what a learning speed is read from: the training success rate counts exploration as
failure, and a moving window of it lags.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from lab.inprocess import Snapshot, run_lockstep
from swarm import metrics
from swarm.config import Scenario
from swarm.protocol import Outcome

HOLD = 2
"""Checkpoints after the first one at or above a threshold that must stay there for the run to
count as having reached it (`episodes_to`): one lucky checkpoint is not learning."""


@dataclass(frozen=True)
class Checkpoint:
    """One point of a greedy curve."""

    episode: int
    """Training episodes before the snapshot."""
    transitions: int
    """Transitions merged into the tables by then."""
    success: float
    collision: float
    timeout: float

    def row(self) -> dict[str, float | int]:
        """Its columns of greedy_curves.csv."""
        return {
            "episode": self.episode,
            "transitions": self.transitions,
            "greedy_success": self.success,
            "greedy_collision": self.collision,
            "greedy_timeout": self.timeout,
        }


def evaluate(greedy: Scenario, snapshot: Snapshot, episodes: int) -> Checkpoint:
    """`episodes` greedy episodes of `snapshot`'s tables in `greedy` (a greedy scenario: frozen,
    jittered), in lockstep: the rates `swarm eval` would report of the same tables and seed."""
    tables = {t: v.copy() for t, v in snapshot.tables.items()}
    run = run_lockstep(greedy, episodes=episodes, tables=tables)
    rates = metrics.mean_rates([(r.episode, r.outcome) for r in run.records])
    return Checkpoint(
        snapshot.episode,
        snapshot.transitions,
        rates[Outcome.REACHED],
        rates[Outcome.COLLISION],
        rates[Outcome.TIMEOUT],
    )


def curve(greedy: Scenario, snapshots: Sequence[Snapshot], episodes: int) -> list[Checkpoint]:
    """Every snapshot evaluated on the same greedy episodes (one seed: the same starts, so
    checkpoints differ only by their tables)."""
    return [evaluate(greedy, s, episodes) for s in snapshots]


def episodes_to(points: Sequence[Checkpoint], threshold: float, hold: int = HOLD) -> int | None:
    """Training episodes at the first checkpoint from which greedy success is at least
    `threshold` at it and at the `hold` checkpoints after it (None: never, or not for long
    enough before the run ended)."""
    ok = [p.success >= threshold for p in points]
    for i in range(len(points) - hold):
        if all(ok[i : i + hold + 1]):
            return points[i].episode
    return None


def episodes_at_least(points: Sequence[Checkpoint], threshold: float, hold: int = HOLD) -> int:
    """A lower bound of `episodes_to` for a run that may not have reached it by its end: the
    value itself if it did, else the earliest checkpoint from which it still could, had the
    run gone on and held the threshold (the first of the last `hold` checkpoints from which
    every one is at it), else one checkpoint interval past the last."""
    reached = episodes_to(points, threshold, hold)
    if reached is not None:
        return reached
    ok = [p.success >= threshold for p in points]
    for i in range(max(0, len(points) - hold), len(points)):
        if all(ok[i:]):
            return points[i].episode
    interval = points[-1].episode - points[-2].episode if len(points) > 1 else 0
    return points[-1].episode + interval


def area(points: Sequence[Checkpoint]) -> float | None:
    """The area under the greedy success curve over training episodes, as a fraction of the
    whole (trapezoids; 1: greedy success 1 from the first episode on). None without two
    checkpoints."""
    if len(points) < 2:
        return None
    x = np.array([p.episode for p in points], dtype=float)
    y = np.array([p.success for p in points])
    return float(np.trapezoid(y, x) / (x[-1] - x[0]))


def lowest_after(points: Sequence[Checkpoint], threshold: float) -> float | None:
    """The lowest greedy success at any checkpoint after the first one at `threshold` or above
    (None: never there, or no checkpoint after it): how far a table falls back once good."""
    for i, p in enumerate(points):
        if p.success >= threshold:
            later = [q.success for q in points[i + 1 :]]
            return min(later) if later else None
    return None
