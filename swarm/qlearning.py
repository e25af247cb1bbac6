"""Watkins Q-learning arithmetic on a dense table, shared by the robots' replicas and the Q service."""

from __future__ import annotations

import numpy as np

from swarm.protocol import Transition

N_ACTIONS = 4


def td_delta(table: np.ndarray, t: Transition, alpha: float, gamma: float) -> float:
    """alpha * (r + gamma * max Q(s',.) - Q(s,a)); a terminal transition does not bootstrap."""
    s, a, r, s2, terminal = t
    target = r if terminal else r + gamma * float(table[s2].max())
    return alpha * (target - float(table[s, a]))


def q_update(table: np.ndarray, t: Transition, alpha: float, gamma: float) -> float:
    """Apply one transition in place: Q(s,a) += td_delta. Returns the new Q(s, a)."""
    s, a = t[0], t[1]
    value = float(table[s, a]) + td_delta(table, t, alpha, gamma)
    table[s, a] = value
    return value


def check_transition(
    t: Transition, n_states: int, reward_bounds: tuple[float, float]
) -> str | None:
    """Why a transition cannot be applied to a table of `n_states` rows, or None if it can."""
    s, a, r, s2, _ = t
    if not 0 <= s < n_states:
        return f"state {s} outside [0, {n_states})"
    if not 0 <= s2 < n_states:
        return f"next state {s2} outside [0, {n_states})"
    if not 0 <= a < N_ACTIONS:
        return f"action {a} outside [0, {N_ACTIONS})"
    lo, hi = reward_bounds
    if not lo <= r <= hi:
        return f"reward {r} outside [{lo}, {hi}]"
    return None


def greedy(row: np.ndarray) -> int:
    """The first action of highest value (ties to the lowest index, so runs are reproducible)."""
    return int(np.argmax(row))
