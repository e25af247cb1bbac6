"""The lockstep swarm in one process: the same world, learner and merge cores, wired without zenoh.

It follows the multi-process lockstep tick by tick (tests/test_inprocess.py checks that a run
gives the same table, outcomes and counters as `swarm up` with the same seed), so long studies
can run many cells quickly. What it cannot reproduce is timing: no late commands and no
staleness other than `learning.sync_delay_ticks` and `learning.sync_jitter_ticks`.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lab import loop
from qserver import store
from qserver.merge import LockstepMerger, QService
from robots.learner import Learner
from robots.policy import Policy
from swarm.config import Scenario
from swarm.protocol import Cmd
from world.core import EpisodeRecord, StepResult, World


@dataclass
class InProcessRun:
    """What a run leaves: the cores themselves, for their counters and tables."""

    world: World
    learners: list[Learner]
    service: QService
    ticks: int
    episodes: int
    episode_ends: list[tuple[int, float]]
    """Per episode in order, the world tick it ended at and wall-clock seconds from the start of
    the run to then (what the world process writes to episode-times.csv)."""

    snapshots: list[Snapshot]
    """The tables at every `snapshot_every`-th episode boundary, the first (untrained) and
    the last included."""

    @property
    def records(self) -> list[EpisodeRecord]:
        return self.world.records


@dataclass(frozen=True)
class Snapshot:
    """The Q service's tables between two episodes: every update of the episodes before merged,
    none of the next (lockstep), as a greedy evaluation loads them."""

    episode: int
    """Training episodes finished."""
    transitions: int
    """Transitions merged into the tables by then (`updates_applied`, all robots)."""
    tables: dict[int, np.ndarray]


def snapshot(service: QService, episode: int) -> Snapshot:
    tables = {t: v.copy() for t, v in service.tables.items()}
    return Snapshot(episode, service.totals()["updates_applied"], tables)


def pull_table(learner: Learner, service: QService) -> None:
    """What a robot that missed a table version does: load the whole table of the moment."""
    learner.load_table(service.snapshot(learner.table_id))


def load_tables(scenario: Scenario, path: Path) -> dict[int, np.ndarray]:
    """The tables of a saved table file, loaded as the Q service of `scenario` loads them
    (`swarm eval`); `store.load`'s errors name what does not fit."""
    service = QService(scenario)
    store.load(service, path, resume=False)
    return {t: v.copy() for t, v in service.tables.items()}


def run_lockstep(
    scenario: Scenario,
    ticks: int = 0,
    episodes: int = 0,
    tables: dict[int, np.ndarray] | None = None,
    snapshot_every: int = 0,
    on_tick: Callable[[StepResult, Mapping[int, Cmd]], None] | None = None,
    policy: Policy | None = None,
) -> InProcessRun:
    """Run until `ticks` ticks or `episodes` episodes (at least one of them non-zero), starting
    from `tables` (table id -> values, as a Q service loads them) if given; with
    `snapshot_every`, the tables are copied before the first episode, after every
    `snapshot_every` episodes and after the last. `on_tick` sees each tick's observations and
    the commands the robots chose on them (`lab.trace`). With `policy`, every robot acts by it
    in place of the table and learns nothing, as `swarm up --policy` runs it."""
    world = World.for_scenario(scenario)
    # Its robots are lockstep ones whatever the scenario's clock: one batch a tick, deltas due.
    robots = scenario.replace(clock={"mode": "lockstep"})
    learners = [Learner.for_robot(robots, i) for i in range(scenario.n_robots)]
    for learner in learners:
        learner.policy = policy
    service = QService(scenario)
    if tables is not None:
        service.restore(tables, dict.fromkeys(tables, 0), {}, [])
        for learner in learners:
            learner.load_table(service.snapshot(service.table_of(learner.robot)))
    pulls = [functools.partial(pull_table, learner, service) for learner in learners]
    merger = LockstepMerger(service, timeout_s=math.inf)
    for i in range(scenario.n_robots):
        world.join(i)
    # A frozen table takes no transition: unless the merge averages the robots' tables on a
    # clock of its own, the Q service has nothing to merge or publish, and the robots' empty
    # batches would only go round. Greedy runs, most of a study's episodes, skip it.
    inert = scenario.learning.frozen and scenario.learning.merge != "average"

    def drive(result: StepResult) -> dict[int, Cmd]:
        """One lockstep tick of every robot, then the merge of the tick, as the processes do."""
        if not inert:
            merger.on_tick(world.tick, sorted(result.obs), now=0.0)
        observed = {r: result.obs[r] for r in sorted(result.obs)}
        commands = {}
        for robot, obs in observed.items():
            neighbours = loop.broadcasts(observed, sorted(obs.ir_peers))
            commands[robot], update = learners[robot].act(obs, neighbours, pulls[robot])
            if not inert:
                merger.on_update(update)
        while not inert and merger.merge_next(math.inf) is not None:
            for delta in service.take_deltas():
                for learner in learners:
                    if delta.table == learner.table_id:
                        learner.receive(delta)
        if on_tick is not None:
            on_tick(result, commands)
        return commands

    snapshots: list[Snapshot] = []
    begun = 0

    def on_episode() -> None:
        nonlocal begun
        if snapshot_every and begun % snapshot_every == 0:
            snapshots.append(snapshot(service, begun))
        begun += 1

    ran = loop.run(world, drive, ticks, episodes, on_episode)
    if snapshot_every and (not snapshots or snapshots[-1].episode != ran.episodes):
        snapshots.append(snapshot(service, ran.episodes))
    return InProcessRun(
        world, learners, service, ran.ticks, ran.episodes, ran.episode_ends, snapshots
    )
