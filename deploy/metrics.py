"""Learning metrics from episode outcomes: rates, moving windows, episodes and seconds to a
target, spread."""

from __future__ import annotations

import statistics
from collections import defaultdict
from collections.abc import Iterable, Sequence

OUTCOMES = ("reached", "collision", "timeout", "failed")


def episode_rates(records: Iterable[tuple[int, str]]) -> list[dict[str, float]]:
    """Per episode (in order): the fraction of its robots with each outcome."""
    by_episode: dict[int, list[str]] = defaultdict(list)
    for episode, outcome in records:
        by_episode[episode].append(outcome)
    return [
        {o: outs.count(o) / len(outs) for o in OUTCOMES} for _, outs in sorted(by_episode.items())
    ]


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
