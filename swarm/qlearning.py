"""Watkins Q-learning arithmetic on a dense table, shared by the robots' replicas and the Q service.

A table's row is a state (`q_update` and its kin), or, with `encoder = "tiles"`, the Q-value of
a state is the sum of the rows it activates: linear Q with binary features (`TileQ`)."""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from swarm.protocol import DELTA_COLUMNS, Delta, Transition

if TYPE_CHECKING:
    from swarm.config import LearningConfig
    from swarm.encoders import Encoder

Table = np.ndarray | Mapping[int, list[float]] | list[list[float]]
"""Q-values by state then action."""


@dataclass(frozen=True)
class StepSize:
    """The step size of an update of (s, a) by n, the updates (s, a) had before it:
    `learning.alpha` always, or max(alpha_min, alpha * (1 + n) ** -alpha_decay) (the
    `"visits"` schedule of `LearningConfig.alpha_schedule`)."""

    alpha: float
    visits: bool = False
    decay: float = 0.0
    floor: float = 0.0

    @classmethod
    def of(cls, lrn: LearningConfig, writers: int = 1) -> StepSize:
        """The step size of a table that `writers` robots update (`learning.alpha_floor`)."""
        floor = lrn.alpha_min / writers if lrn.alpha_floor == "robot" else lrn.alpha_min
        return cls(lrn.alpha, lrn.alpha_schedule == "visits", lrn.alpha_decay, floor)

    def __call__(self, n: int) -> float:
        if not self.visits:
            return self.alpha
        return max(self.floor, self.alpha * (1.0 + n) ** -self.decay)

    def of_counts(self, n: np.ndarray) -> np.ndarray | float:
        """The step sizes of updates of entries that had `n` updates before (`__call__` each)."""
        if not self.visits:
            return self.alpha
        return np.maximum(self.floor, self.alpha * (1.0 + n) ** -self.decay)


def initial_table(lrn: LearningConfig, encoder: Encoder) -> np.ndarray:
    """A table before any update (the Q service's, every replica and the viewer's alike): every
    state's Q-values `lrn.initial_q`, so each of the `encoder.n_active` rows a state sums holds
    that share of it."""
    return np.full((encoder.n_rows, lrn.n_actions), lrn.initial_q / encoder.n_active)


class TableQ:
    """Q-values of a table whose rows are the states: `q_update` and `td_delta`."""

    @staticmethod
    def values(table: np.ndarray, state: int) -> np.ndarray:
        return table[state]

    @staticmethod
    def td_delta(table: np.ndarray, t: Transition, alpha: float, gamma: float) -> float:
        return td_delta(table, t, alpha, gamma)

    @staticmethod
    def update(
        table: np.ndarray, t: Transition, step: StepSize, gamma: float, visits: np.ndarray
    ) -> None:
        """One transition's update, its step size by the visits of (s, a) (counted here)."""
        n = int(visits[t[0], t[1]])
        visits[t[0], t[1]] = n + 1
        q_update(table, t, step(n), gamma)


class TileQ:
    """Linear Q over binary features: Q(s, .) is the sum of the rows `active(s)` of the table
    (swarm/encoders.py `TileEncoder`), and an update moves each of those n rows by its step size
    / n times the TD error (semi-gradient Q-learning; Sutton & Barto 2018, 10.1 and 9.5.4), its
    value then kept within the value bounds, so that a Delta's every value can be checked as a
    table's are."""

    def __init__(
        self, active: Callable[[int], np.ndarray], n_active: int, bounds: tuple[float, float]
    ) -> None:
        self.rows = active
        self.n_active = n_active
        self.bounds = bounds

    def values(self, table: np.ndarray, state: int) -> np.ndarray:
        return table[self.rows(state)].sum(axis=0)

    def error(self, table: np.ndarray, t: Transition, gamma: float) -> float:
        """r + gamma * max Q(s',.) - Q(s,a); a terminal transition does not bootstrap."""
        s, a, r, s2, terminal = t
        target = r if terminal else r + gamma * float(self.values(table, s2).max())
        return target - float(self.values(table, s)[a])

    def td_delta(self, table: np.ndarray, t: Transition, alpha: float, gamma: float) -> float:
        return alpha * self.error(table, t, gamma)

    def update(
        self, table: np.ndarray, t: Transition, step: StepSize, gamma: float, visits: np.ndarray
    ) -> None:
        """One transition's update, each row's step size by its own visits (counted here)."""
        rows, a = self.rows(t[0]), t[1]
        error = self.error(table, t, gamma)
        alpha = step.of_counts(visits[rows, a])
        if step.visits:
            visits[rows, a] += 1
        table[rows, a] = np.clip(table[rows, a] + alpha / self.n_active * error, *self.bounds)

    def add(self, table: np.ndarray, state: int, action: int, delta: float) -> None:
        """A robot's TD delta (alpha * error) into Q(state, action): its share into each row."""
        table[self.rows(state), action] += delta / self.n_active


def make_q(encoder: Encoder, bounds: tuple[float, float]) -> TableQ | TileQ:
    """The Q arithmetic of this encoder's table: a table's, or linear over its active rows."""
    if encoder.n_active == 1:
        return TableQ()
    return TileQ(encoder.active, encoder.n_active, bounds)


def td_delta(table: Table, t: Transition, alpha: float, gamma: float) -> float:
    """alpha * (r + gamma * max Q(s',.) - Q(s,a)); a terminal transition does not bootstrap."""
    s, a, r, s2, terminal = t
    target = r if terminal else r + gamma * float(max(table[s2]))
    return alpha * (target - float(table[s][a]))


def q_update(table: Table, t: Transition, alpha: float, gamma: float) -> float:
    """Apply one transition in place: Q(s,a) += td_delta. Returns the new Q(s, a).

    `table` is a numpy array or, much faster per transition (the Q service's merge), its rows
    as lists: the arithmetic is the same float64 either way."""
    row = table[t[0]]
    value = float(row[t[1]]) + td_delta(table, t, alpha, gamma)
    row[t[1]] = value
    return value


def q_update_rows(
    rows: Mapping[int, list[float]] | list[list[float]],
    transitions: Iterable[Transition],
    step: StepSize,
    gamma: float,
    visits: np.ndarray | None = None,
) -> None:
    """`q_update` of each transition in order, on a table's rows as lists: the same float64
    arithmetic (the same operations in the same order), without two calls per transition.
    With a visits schedule, `visits` (states x actions) counts the updates and sets the step."""
    if not step.visits:
        alpha = step.alpha
        for s, a, r, s2, terminal in transitions:
            row = rows[s]
            q = row[a]
            row[a] = q + alpha * ((r if terminal else r + gamma * max(rows[s2])) - q)
        return
    assert visits is not None, "a visits schedule counts visits"
    for s, a, r, s2, terminal in transitions:
        row = rows[s]
        q = row[a]
        n = int(visits[s, a])
        visits[s, a] = n + 1
        row[a] = q + step(n) * ((r if terminal else r + gamma * max(rows[s2])) - q)


def check_transitions(
    columns: Sequence[Sequence[Any]],
    shape: tuple[int, int],
    reward_bounds: tuple[float, float],
) -> str | None:
    """`check_transition` of a whole batch given as columns (state, action, reward, next state,
    terminal) of equal length: their ranges at once, each transition only to name the one that
    is wrong."""
    s, a, r, s2, _ = columns
    if not s:
        return None
    n_states, n_actions = shape
    lo, hi = reward_bounds
    if (
        min(s) >= 0
        and min(s2) >= 0
        and max(s) < n_states
        and max(s2) < n_states
        and min(a) >= 0
        and max(a) < n_actions
        and lo <= min(r)
        and max(r) <= hi
    ):
        return None
    rows = zip(*columns, strict=True)
    return next(filter(None, (check_transition(t, shape, reward_bounds) for t in rows)))


def check_transition(
    t: Transition, shape: tuple[int, int], reward_bounds: tuple[float, float]
) -> str | None:
    """Why a transition cannot be applied to a table of `shape` (states, actions), or None if it
    can."""
    s, a, r, s2, _ = t
    n_states, n_actions = shape
    if not 0 <= s < n_states:
        return f"state {s} outside [0, {n_states})"
    if not 0 <= s2 < n_states:
        return f"next state {s2} outside [0, {n_states})"
    if not 0 <= a < n_actions:
        return f"action {a} outside [0, {n_actions})"
    lo, hi = reward_bounds
    if not lo <= r <= hi:
        return f"reward {r} outside [{lo}, {hi}]"
    return None


def delta_arrays(delta: Delta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A Delta's states, actions and values as numpy arrays: views of its packed columns, not a
    second unpacking; ValueError if they do not pair up (`decode` refuses such a Delta)."""
    if why := delta.unpaired():
        raise ValueError(why)
    states, actions, values = (
        np.frombuffer(getattr(delta, name), dtype) for name, dtype in DELTA_COLUMNS
    )
    return states, actions, values


def delta_columns(table: np.ndarray, cells: Collection[tuple[int, int]]) -> tuple[bytes, ...]:
    """A Delta's packed columns for these (state, action) cells of `table`, in ascending order."""
    if not cells:  # most ticks change nothing a robot follows
        return b"", b"", b""
    sa = np.array(sorted(cells), dtype=np.int64).reshape(-1, 2)
    s, a = sa[:, 0], sa[:, 1]
    values = table[s, a]
    return tuple(
        c.astype(t).tobytes() for c, (_, t) in zip((s, a, values), DELTA_COLUMNS, strict=True)
    )


def greedy(row: np.ndarray) -> int:
    """The first action of highest value (ties to the lowest index, so runs are reproducible)."""
    return int(np.argmax(row))
