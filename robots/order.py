"""Which observations can follow the last one a robot acted on.

Within one life of the world its episodes and ticks only go forward, an episode takes at least
a tick, and it lasts at most `episode.max_ticks` ticks (and a reset). An observation that breaks
this came from no world: the robot ignores it, and counts it. Observations that break it but
follow each other are the world's own, gone on while the robot was away (paused, or its
observations lost): after `RESYNC` of them the robot follows that world again.
"""

from __future__ import annotations

RESYNC = 3
"""Refused observations in a row, each after the one before, from which a robot follows them."""


class ObsOrder:
    """The (episode, tick) a robot acted on last, and whether another may follow it."""

    def __init__(self, max_ticks: int) -> None:
        self.span = max_ticks + 1
        """The most ticks one episode takes, its reset included."""
        self.last: tuple[int, int] | None = None
        self._run: tuple[int, int] | None = None
        self._run_length = 0

    def acted(self, episode: int, tick: int) -> None:
        self.last = (episode, tick)
        self._run, self._run_length = None, 0

    def forget(self) -> None:
        """The world vanished: a world that comes back may start its ticks anew."""
        self.last, self._run, self._run_length = None, None, 0

    def refuse(self, episode: int, tick: int) -> str | None:
        """Why an observation of `episode` at `tick` cannot follow the last one acted on, or
        None (also when it resumes a run of refused ones: see the module docstring)."""
        if self.last is None:
            return None
        why = self._gap(self.last, episode, tick)
        if why is None:
            return None
        follows = self._run is not None and tick > self._run[1]
        follows = follows and self._gap(self._run, episode, tick) is None
        self._run_length = self._run_length + 1 if follows else 1
        self._run = (episode, tick)
        if self._run_length >= RESYNC:
            self.forget()
            return None
        return why

    def _gap(self, since: tuple[int, int], episode: int, tick: int) -> str | None:
        e0, t0 = since
        if episode < e0:
            return f"episode {episode} after episode {e0}"
        if episode == e0:
            if tick < t0:
                return f"tick {tick} after tick {t0} of episode {episode}"
            if tick - t0 > self.span:
                return f"tick {tick}: more than an episode ({self.span} ticks) after tick {t0}"
            return None
        if episode - e0 > tick - t0:
            return (
                f"episode {episode} at tick {tick}: {episode - e0} episodes in "
                f"{tick - t0} ticks since episode {e0} at tick {t0}"
            )
        if tick - t0 > (episode - e0 + 1) * self.span:
            return f"tick {tick}: more than {episode - e0 + 1} episodes after tick {t0}"
        return None
