"""One run loop for in-process drivers: a driver stands in for the robot processes and the world
core ticks through world/run.py, as in the world process, so a run in process has the ticks,
episodes and records the world process would give its robots' commands."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass

from swarm.protocol import Cmd, Motion, Obs
from world.core import Commands, StepResult, World
from world.run import Run

Driver = Callable[[StepResult], Mapping[int, Cmd] | Commands]
"""A tick's result -> the commands for it. It sees every tick, an episode's last too (robots
learn from its outcome there), whose commands the next episode's reset drops."""


@dataclass(frozen=True)
class Ran:
    """What a run loop leaves besides the world's records."""

    ticks: int
    episodes: int
    episode_ends: list[tuple[int, float]]
    """Per episode in order, the world tick it ended at and wall-clock seconds from the start of
    the run to then (what the world process writes to episode-times.csv)."""


def broadcasts(observed: Mapping[int, Obs], robots: Iterable[int]) -> dict[int, Motion]:
    """The motion broadcasts of `robots` (ids in `observed`) at this tick, from their
    observations: what a robot hears over its IR links of the robots in its range."""
    heard = {}
    for j in robots:
        o = observed[j]
        heard[j] = Motion(j, o.tick, o.x, o.y, o.heading, o.speed)
    return heard


def run(
    world: World,
    drive: Driver,
    ticks: int = 0,
    episodes: int = 0,
    on_episode: Callable[[], None] = lambda: None,
) -> Ran:
    """Drive `world` until `ticks` ticks or `episodes` episodes (at least one of them non-zero);
    `on_episode` is called as each episode begins, before the world's reset."""
    if not ticks and not episodes:
        raise ValueError("give ticks or episodes")
    progress = Run(world)
    ends: list[tuple[int, float]] = []
    started = time.perf_counter()
    on_episode()
    progress.start(ticks, episodes)
    while True:
        commands = drive(progress.result)
        end = progress.end_tick()
        if end is not None:
            ends.append((end.message.tick, round(time.perf_counter() - started, 3)))
        if progress.done:
            return Ran(progress.ticks, progress.episodes, ends)
        if progress.result.episode_over:
            on_episode()
        progress.advance(commands)
