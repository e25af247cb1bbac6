"""Learning metrics from episode outcomes: rates, moving windows, episodes and seconds to a
target, spread."""

from __future__ import annotations

import bisect
import statistics
from collections import defaultdict
from collections.abc import Iterable, Sequence

from swarm.protocol import Outcome

OUTCOMES = tuple(Outcome)


def episode_rates(
    records: Iterable[tuple[int, str]], kinds: Sequence[str] = OUTCOMES
) -> list[dict[str, float]]:
    """Per episode (in order): the fraction of its robots with each of `kinds` (outcomes, or
    what a collision was with)."""
    by_episode: dict[int, list[str]] = defaultdict(list)
    for episode, kind in records:
        by_episode[episode].append(kind)
    return [{k: got.count(k) / len(got) for k in kinds} for _, got in sorted(by_episode.items())]


def mean_rates(
    records: Iterable[tuple[int, str]], kinds: Sequence[str] = OUTCOMES
) -> dict[str, float]:
    """The mean over episodes of `episode_rates`: what a greedy evaluation reports."""
    per_episode = episode_rates(records, kinds)
    n = max(1, len(per_episode))
    return {k: sum(e[k] for e in per_episode) / n for k in kinds}


def moving_mean(values: Sequence[float], window: int) -> list[float]:
    """Mean of the last `window` values at each point (fewer at the start)."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def episodes_to(values: Sequence[float], target: float, window: int) -> int | None:
    """Episodes until the moving mean over a full window first reaches `target` (None: never)."""
    for i, m in enumerate(moving_mean(values, window)):
        if i + 1 >= window and m >= target:
            return i + 1
    return None


def time_to(
    episodes: int | None, ends: Sequence[tuple[int, float]], tick_s: float
) -> tuple[float | None, float | None]:
    """Simulated and wall-clock seconds from the start of a run to the end of its first
    `episodes` episodes (None, None if `episodes` is None), from the (world tick, wall seconds)
    at the end of each episode."""
    if episodes is None:
        return None, None
    tick, wall_s = ends[episodes - 1]
    return round((tick + 1) * tick_s, 2), wall_s


def episode_staleness(
    batches: Iterable[tuple[int, int, int, int, int]], ends: Sequence[tuple[int, int]]
) -> list[dict[str, float | int]]:
    """Per robot and episode, the transitions the Q service applied and how stale they were
    (table versions applied beyond the one the robot acted on; mean over transitions, and max).

    `batches` are (robot, seq, tick sent, transitions, staleness), in the order applied; `ends`
    (episode, tick it ended at), in order. A batch belongs to the episode whose ticks hold its
    tick; one after the last end, to the episode that was still running when the run stopped. A
    batch applied again (after the Q service restarted from a checkpoint that did not hold it)
    counts once, as last applied, as the service's own counters do."""
    last = {(robot, seq): (robot, tick, n, stale) for robot, seq, tick, n, stale in batches}
    end_ticks = [tick for _, tick in ends]
    acc: dict[tuple[int, int], list[int]] = {}
    for robot, tick, n, stale in last.values():
        i = bisect.bisect_left(end_ticks, tick)
        episode = ends[i][0] if i < len(ends) else (ends[-1][0] + 1 if ends else 0)
        a = acc.setdefault((robot, episode), [0, 0, 0])
        a[0] += n
        a[1] += n * stale
        a[2] = max(a[2], stale)
    return [
        {
            "robot": robot,
            "episode": episode,
            "transitions": n,
            "staleness_mean": round(total / n, 3) if n else 0.0,
            "staleness_max": worst,
        }
        for (robot, episode), (n, total, worst) in sorted(acc.items())
    ]


def spread(values: Iterable[float | None]) -> dict[str, float | int | None]:
    """Median, min and max of the values that exist, and how many exist."""
    xs = [v for v in values if v is not None]
    if not xs:
        return {"median": None, "min": None, "max": None, "n": 0}
    return {"median": statistics.median(xs), "min": min(xs), "max": max(xs), "n": len(xs)}


def histogram_quantile(hist: dict[int, int], q: float) -> int | None:
    """The q-quantile of a {value: count} histogram."""
    total = sum(hist.values())
    if not total:
        return None
    seen = 0
    for value in sorted(hist):
        seen += hist[value]
        if seen >= q * total:
            return value
    return max(hist)
