"""The lockstep swarm in one process: the same world, learner and merge cores, wired without zenoh.

It follows the multi-process lockstep tick by tick (tests/test_inprocess.py checks that a run
gives the same table, outcomes and counters as `swarm up` with the same seed), so long studies
can run many cells quickly. What it cannot reproduce is timing: no late commands and no
staleness other than `learning.sync_delay_ticks` and `learning.sync_jitter_ticks`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from qserver.merge import LockstepMerger, QService
from robots.learner import Learner
from swarm.config import Scenario
from swarm.protocol import SHARED_TABLE, Motion
from world.core import EpisodeRecord, World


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

    @property
    def records(self) -> list[EpisodeRecord]:
        return self.world.records


def run_lockstep(
    scenario: Scenario,
    ticks: int = 0,
    episodes: int = 0,
    tables: dict[int, np.ndarray] | None = None,
) -> InProcessRun:
    """Run until `ticks` ticks or `episodes` episodes (at least one of them non-zero), starting
    from `tables` (table id -> values, as a Q service loads them) if given."""
    if not ticks and not episodes:
        raise ValueError("give ticks or episodes")
    world = World.for_scenario(scenario)
    learners = [Learner.for_robot(scenario, i) for i in range(scenario.n_robots)]
    service = QService(scenario)
    if tables is not None:
        service.restore(tables, dict.fromkeys(tables, 0), {}, [])
        for learner in learners:
            learner.load_table(service.snapshot(service.table_of(learner.robot)))
    merger = LockstepMerger(service, timeout_s=math.inf)
    for i in range(scenario.n_robots):
        world.join(i)
    done_ticks = done_episodes = 0
    ends: list[tuple[int, float]] = []
    started = time.perf_counter()
    result = world.reset()
    while True:
        merger.on_tick(world.tick, sorted(result.obs), now=0.0)
        broadcasts = {
            r: Motion(r, o.tick, o.x, o.y, o.heading, o.speed) for r, o in result.obs.items()
        }
        commands = {}
        for robot in sorted(result.obs):
            obs, learner = result.obs[robot], learners[robot]
            learner.sync(obs.tick)
            neighbours = {j: broadcasts[j] for j in sorted(obs.ir_peers)}
            commands[robot], _ = learner.step(obs, neighbours)
            merger.on_update(learner.outgoing(obs.tick, lockstep=True))
        while merger.merge_next(math.inf) is not None:
            for delta in service.take_deltas():
                for learner in learners:
                    if delta.table in (SHARED_TABLE, learner.robot):
                        learner.pending.append(delta)
        done_ticks += 1
        if result.episode_over:
            ends.append((world.tick, round(time.perf_counter() - started, 3)))
            done_episodes += 1
            if episodes and done_episodes >= episodes:
                break
        if ticks and done_ticks >= ticks:
            break
        result = world.reset() if result.episode_over else world.step(commands)
    return InProcessRun(world, learners, service, done_ticks, done_episodes, ends)
