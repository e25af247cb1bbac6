"""When the Q service copies its tables for a greedy learning curve (`swarm qserver
--snapshot-every K`, which `swarm up --eval-every K` passes): at episode boundaries.

Pure: no zenoh, no files. Boundary e lies between the world's episodes e − 1 and e: e training
episodes finished. The copy of boundary e holds every update of the episodes before it and none
of episode e, as `lab.inprocess.run_lockstep(snapshot_every=K)` copies it in process.

Where the boundaries are comes from the world's announcements, both untrusted:
- Every Tick carries its episode: the first tick of a later episode than the ticks before it
  crosses a boundary. In lockstep the Q service copies the tables just before it merges that
  tick's updates, after every earlier tick's: exact. In realtime it copies them when the Tick
  arrives, with whatever batches have arrived by then: approximate (a robot's last batch of an
  episode may still be on its way, an early one of the next already merged).
- No tick follows the last episode: the world's Episode message of the latest tick announced
  tells that the run's last tick ended an episode, and the copy after it is taken at the end of
  the run, once every update is merged. An Episode message that cannot be true (of more robots
  than the scenario has, longer than an episode lasts, repeated, of a tick or an episode the
  world has not announced, or of an episode that went on after it) is refused; one that a
  later tick of its own episode contradicts is refused then. Only a standing one, of the very
  last tick, makes a copy, so none is ever copied mid-episode on an Episode message's word.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import NamedTuple

from swarm.protocol import Episode

DIRECTORY = "snapshots"
"""The run directory's subdirectory of the snapshot files."""

RESYNC = 3
"""Ticks that follow one another but not the latest, after which they are followed."""
MAX_TICK_GAP = 1000
"""Ticks an announcement may skip ahead of the latest (as the lockstep merge allows)."""


def file_name(episode: int) -> str:
    """The snapshot file of boundary `episode` (the checkpoint format of `qserver/store.py`)."""
    return f"episode-{episode:05d}.npz"


def episode_of(name: str) -> int | None:
    """The boundary a snapshot file is of, from its name (None: not a snapshot file's name)."""
    m = re.fullmatch(r"episode-([0-9]+)\.npz", name)
    if m is None or file_name(int(m.group(1))) != name:
        return None
    return int(m.group(1))


def files(run_dir: Path) -> dict[int, Path]:
    """The snapshot files of a run directory by boundary (none: no snapshots there)."""
    directory = run_dir / DIRECTORY
    found = {}
    for path in sorted(directory.glob("episode-*.npz")) if directory.is_dir() else []:
        episode = episode_of(path.name)
        if episode is not None:
            found[episode] = path
    return found


class Heard(NamedTuple):
    """What a Tick announcement says of episodes."""

    episode: int | None
    """Its episode, for `Boundaries.cross` when the tick merges (lockstep) or at once (realtime);
    None: the tick cannot follow the ones before, or was announced before, and says nothing."""
    refuted: str | None
    """Why the Episode message taken before is refused, now that this tick came (None: none)."""


class Boundaries:
    """The episode boundaries a run's tables are copied at, every `every` episodes from the first
    (boundary 0: before any training), and after the run's last episode."""

    def __init__(self, every: int, n_robots: int, max_ticks: int) -> None:
        if every < 1:
            raise ValueError(f"snapshots every {every} episodes: must be at least 1")
        self.every = every
        self.n_robots = n_robots
        self.max_ticks = max_ticks
        self.latest: tuple[int, int] | None = None
        """(tick, episode) of the latest tick announced that could follow the ones before."""
        self.crossed: int | None = None
        """The latest boundary the ticks crossed (episodes finished then); None before any."""
        self.ended: Episode | None = None
        """The latest Episode message taken, while no later tick of its episode contradicts it."""
        self.taken = -1
        """The latest episode an Episode message was taken for (an earlier or equal one repeats)."""
        self.ignored_ticks = 0
        """Ticks that could not follow the ones before (an episode number that went back, or
        moved on by more than one, or a tick too far ahead): no boundary is read in them."""
        self._run: list[tuple[int, int]] = []
        """Ignored ticks that follow one another (tick + 1, the same episode or the next): after
        `RESYNC` of them the world has gone on (or was forged ahead before), and they are
        followed, with no boundary read at the jump."""

    def heard(self, tick: int, episode: int) -> Heard:
        """A Tick announcement (lockstep: one the merge took)."""
        if self.latest is not None:
            t0, e0 = self.latest
            if tick <= t0:
                if (tick, episode) != self.latest:
                    self._ignore(tick, episode)
                return Heard(None, None)
            # An episode moves on by one at a time, however many ticks went by unheard: a
            # forged tick far ahead cannot carry the boundaries with it.
            if tick - t0 > MAX_TICK_GAP or not e0 <= episode <= e0 + 1:
                self._ignore(tick, episode)
                return Heard(None, None)
        self._run = []
        refuted = None
        e = self.ended
        if e is not None and e.episode == episode and e.tick < tick:
            refuted = f"episode {e.episode} did not end at tick {e.tick}: tick {tick} is of it"
            self.ended = None
            self.taken = e.episode - 1  # the true end of that episode may still come
        self.latest = (tick, episode)
        return Heard(episode, refuted)

    def _ignore(self, tick: int, episode: int) -> None:
        self.ignored_ticks += 1
        run = self._run
        if run and (tick != run[-1][0] + 1 or not run[-1][1] <= episode <= run[-1][1] + 1):
            run.clear()
        run.append((tick, episode))
        if len(run) >= RESYNC:  # follow the world from here, as the robots do (robots/order.py)
            self.latest = (tick, episode)
            if self.crossed is not None:
                self.crossed = max(self.crossed, episode)
            run.clear()

    def cross(self, episode: int) -> int | None:
        """A tick of `episode` merges next (realtime: was heard): the boundary to copy the tables
        at now, before it, or None. The first tick seen crosses boundary 0 if it is of the first
        episode; a service that comes in later (restarted) copies from the next boundary on."""
        if self.crossed is None:
            self.crossed = episode
            return 0 if episode == 0 else None
        if episode <= self.crossed:
            return None
        self.crossed = episode
        return episode if episode % self.every == 0 else None

    def on_episode(self, msg: Episode) -> str | None:
        """Why an Episode message is refused, or None: taken as the end of its episode."""
        k, tick = msg.episode, msg.tick
        outcomes = msg.reached + msg.collisions + msg.timeouts + msg.failed
        if outcomes > self.n_robots:
            return f"episode {k} with {outcomes} robot outcomes, of {self.n_robots} robots"
        if msg.ticks > self.max_ticks:
            return f"episode {k} of {msg.ticks} ticks, beyond episode.max_ticks {self.max_ticks}"
        if k <= self.taken:
            return f"episode {k} repeated (episode {self.taken} has ended already)"
        if self.latest is None:
            return f"episode {k} ended at tick {tick} before any tick was announced"
        t0, e0 = self.latest
        if tick > t0 or k > e0:
            return (
                f"episode {k} ended at tick {tick}, ahead of the world's tick {t0} of episode {e0}"
            )
        if tick == t0 and k != e0:
            return f"episode {k} ended at tick {tick}, which is of episode {e0}"
        if k == e0 and tick < t0:
            return f"episode {k} ended at tick {tick}, yet tick {t0} is of it"
        self.taken = k
        self.ended = msg
        return None

    def final(self) -> int | None:
        """At the end of the run, every update merged: the boundary after the last episode if
        the world's last tick ended it and it is not copied yet, else None (a run that stopped
        mid-episode, or an Episode message that never came: the launcher's `greedy_curve` then
        takes the final checkpoint instead)."""
        e = self.ended
        if e is None or self.latest != (e.tick, e.episode):
            return None
        boundary = e.episode + 1
        return boundary if self.crossed is None or boundary > self.crossed else None
