"""One run of the world core as a pure class: what a tick does with the world once its commands
are in, what an episode's end reports, and when the run stops.

The world node drives it in both clock modes (the node only publishes and waits: for every
command in lockstep, for the next period in realtime) and lab/loop.py drives it in process, so
a run's ticks, episodes, records and Episode messages are the same whoever drives it.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Collection, Iterable, Mapping
from dataclasses import dataclass

from swarm.protocol import Cmd, Episode, Outcome, State, Tick
from world.core import Commands, EpisodeRecord, StepResult, World


@dataclass(frozen=True)
class EpisodeEnd:
    """An episode that ended: the Episode message that reports it and its robots' records."""

    message: Episode
    records: list[EpisodeRecord]


class Run:
    """Counts the ticks and episodes of a run over `world` and says when it stops.

    A tick: the observations of `result` go out, the commands come back, `end_tick()` counts the
    tick (and its episode, if it ended there), and unless `done`, `advance(commands)` steps the
    world, or resets it for the next episode after an episode's last tick (the robots still act
    on that tick, to learn from its outcome, but their commands are not used).
    """

    def __init__(self, world: World) -> None:
        self.world = world
        self.ticks = 0
        self.episodes = 0
        self._limits = (0, 0)
        self._result: StepResult | None = None
        self._reported = len(world.records)
        """How many of the world's records earlier episode ends reported."""

    @property
    def result(self) -> StepResult:
        """The current tick's result: its observations, events and whether the episode ended."""
        if self._result is None:
            raise RuntimeError("the run has not started: call start() first")
        return self._result

    def start(self, ticks: int = 0, episodes: int = 0) -> StepResult:
        """The first tick (the world's reset); the run stops after `ticks` ticks or `episodes`
        episodes, whichever comes first (0: no limit)."""
        self._limits = ticks, episodes
        self._result = self.world.reset()
        return self._result

    def announcement(self, alive: Collection[int]) -> Tick:
        """The Tick of the current tick: the robots observed that are still alive are to act (one
        that failed since its observation, as at a scheduled kill, is not)."""
        acting = tuple(sorted(r for r in self.result.obs if r in alive))
        return Tick(self.world.tick, self.world.episode, acting)

    def state(self, late: Iterable[int]) -> State:
        """The State of the current tick, with what its observations sense and the robots `late`."""
        return self.world.state(self.result.events, self.result.obs, late)

    def end_tick(self) -> EpisodeEnd | None:
        """The current tick's commands are in: count it, and report its episode if it ended here."""
        self.ticks += 1
        if not self.result.episode_over:
            return None
        self.episodes += 1
        records = self.world.records[self._reported :]
        self._reported = len(self.world.records)
        outcomes = Counter(r.outcome for r in records)
        message = Episode(
            self.world.episode,
            self.world.tick,
            max((r.ticks for r in records), default=0),
            outcomes[Outcome.REACHED],
            outcomes[Outcome.COLLISION],
            outcomes[Outcome.TIMEOUT],
            outcomes[Outcome.FAILED],
        )
        return EpisodeEnd(message, records)

    @property
    def done(self) -> bool:
        """Whether the run has had its ticks or its episodes."""
        ticks, episodes = self._limits
        return bool(ticks and self.ticks >= ticks) or bool(episodes and self.episodes >= episodes)

    def advance(self, commands: Mapping[int, Cmd] | Commands) -> StepResult:
        """The next tick: the world stepped with `commands`, or reset after an episode's end."""
        result = self.result
        self._result = self.world.reset() if result.episode_over else self.world.step(commands)
        return self._result
