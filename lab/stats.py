"""Confidence intervals a study's report gives: bootstrap (scipy.stats.bootstrap, percentile
intervals, a fixed seed so a report is reproducible), and whether a difference is resolved."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

LEVEL = 0.95
"""The confidence level of every interval."""
RESAMPLES = 9999
"""Bootstrap resamples per interval."""
SEED = 0x5747
"""The bootstrap's random stream: the same rows, the same interval."""


@dataclass(frozen=True)
class Estimate:
    """A statistic of seeds' values and its bootstrap interval (lo, hi None: fewer than two
    values, or an infinite statistic, so no interval)."""

    value: float
    lo: float | None
    hi: float | None
    n: int

    def excludes(self, x: float) -> bool:
        """The interval lies wholly on one side of `x` (a resolved difference from it)."""
        return self.lo is not None and self.hi is not None and (self.lo > x or self.hi < x)

    def fmt(self, spec: str = ".2f") -> str:
        if not math.isfinite(self.value):
            return f"undefined ({self.value}, n = {self.n})"
        if self.lo is None or self.hi is None:
            return f"{self.value:{spec}} (n = {self.n}, no interval)"
        return f"{self.value:{spec}} [{self.lo:{spec}}, {self.hi:{spec}}]"


def _interval(
    data: tuple[np.ndarray, ...],
    statistic: Callable[..., float],
    paired: bool,
    vectorized: bool = False,
) -> tuple[float | None, float | None]:
    n = min(len(d) for d in data)
    if n < 2:
        return None, None
    if all(np.all(d == d[0]) for d in data):  # every resample is the sample itself
        v = float(statistic(*data))
        return (v, v) if math.isfinite(v) else (None, None)
    res = stats.bootstrap(
        data,
        statistic,
        paired=paired,
        vectorized=vectorized,
        confidence_level=LEVEL,
        n_resamples=RESAMPLES,
        method="percentile",
        random_state=np.random.default_rng(SEED),
    )
    lo, hi = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return (lo, hi) if math.isfinite(lo) and math.isfinite(hi) else (None, None)


def median(values: Sequence[float]) -> Estimate:
    x = np.asarray(values, dtype=float)
    return Estimate(float(np.median(x)), *_interval((x,), np.median, False, True), len(x))


def mean(values: Sequence[float]) -> Estimate:
    x = np.asarray(values, dtype=float)
    return Estimate(float(np.mean(x)), *_interval((x,), np.mean, False, True), len(x))


def ratio_of_medians(num: Sequence[float], den: Sequence[float], paired: bool) -> Estimate:
    """median(num) / median(den), resampled by seed together when `paired` (the same seeds in
    the same order on both sides)."""
    a, b = np.asarray(num, dtype=float), np.asarray(den, dtype=float)

    def ratio(x: np.ndarray, y: np.ndarray, axis: int = -1) -> np.ndarray:
        """Vectorised over resamples (scipy passes `axis`); nan: both sides at the target
        from the start, inf: only the denominator."""
        u, d = np.median(x, axis=axis), np.median(y, axis=axis)
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.where(d > 0, u / np.where(d > 0, d, 1.0), np.where(u == 0, np.nan, np.inf))

    value, n = float(ratio(a, b)), min(len(a), len(b))
    if not math.isfinite(value):  # a side at zero: no ratio to resample
        return Estimate(value, None, None, n)
    return Estimate(value, *_interval((a, b), ratio, paired, True), n)


def mean_difference(a: Sequence[float], b: Sequence[float], paired: bool) -> Estimate:
    """mean(a) - mean(b), paired by seed when `paired`."""
    x, y = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if paired:
        return mean(x - y)

    def diff(u: np.ndarray, v: np.ndarray, axis: int = -1) -> np.ndarray:
        return np.mean(u, axis=axis) - np.mean(v, axis=axis)

    return Estimate(float(diff(x, y)), *_interval((x, y), diff, False, True), min(len(x), len(y)))


def verdict(estimate: Estimate, null: float, what: str) -> str:
    """In words: whether the interval excludes `null`."""
    if estimate.lo is None:
        return f"{what}: not resolved (no interval: {estimate.n} seed(s), or a side at zero)"
    if estimate.excludes(null):
        return f"{what}: resolved (the {LEVEL:.0%} interval excludes {null:g})"
    return f"{what}: not resolved (the {LEVEL:.0%} interval includes {null:g})"
