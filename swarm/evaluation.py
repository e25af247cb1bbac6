"""What a greedy evaluation is, for `swarm eval`, the studies and the baselines alike: the
scenario it runs (the table frozen, epsilon 0, starts jittered) and the rates it reports."""

from __future__ import annotations

import statistics
from typing import Any

from swarm.config import Scenario
from swarm.protocol import Hit, Outcome

EPISODES = 100
"""Greedy episodes of `swarm eval` without --episodes or --ticks."""
START_JITTER = 0.1
"""Start and goal jitter of a greedy evaluation unless told otherwise, metres."""
CURVE_EPISODES = 20
"""Greedy episodes per checkpoint of a learning curve (`swarm up --eval-every`) unless told
otherwise."""
HEADING_JITTER_DEG = 10.0
"""Start heading jitter of a greedy evaluation unless told otherwise."""


def greedy_settings(start_jitter: float, heading_jitter_deg: float) -> dict[str, dict[str, Any]]:
    """The scenario fields a greedy evaluation sets, by section: a frozen table (epsilon 0, no
    update sent) and jittered starts and goals, so it is not one memorised trajectory."""
    return {
        "learning": {"frozen": True},
        "episode": {"start_jitter": start_jitter, "heading_jitter_deg": heading_jitter_deg},
    }


def greedy_scenario(
    scenario: Scenario, start_jitter: float, heading_jitter_deg: float = HEADING_JITTER_DEG
) -> Scenario:
    return scenario.replace(**greedy_settings(start_jitter, heading_jitter_deg))


FIGURES = (
    "mean_time_to_goal",
    "mean_extra_time",
    "mean_time_to_goal_all",
    "mean_path_ratio",
    "contact_free_rate",
    "min_separation",
    "mean_min_separation",
)
"""The figures of `outcome_rates` besides the outcome rates: what a study's row reports of its
greedy evaluation too (`greedy_<figure>`, less `_rate`)."""


def outcome_rates(rows: list[dict], scenario: Scenario) -> dict:
    """Rates and figures over robot-episodes (episodes.csv rows, or EpisodeRecord fields);
    `collision_with` splits the collision rate by what the robots hit. Times are in seconds,
    lengths in metres; a figure of no robot-episode is None. README.md's `swarm eval` section
    defines each."""
    n = len(rows)
    reached = [r for r in rows if r["outcome"] == Outcome.REACHED]
    share = lambda field, value: sum(r.get(field) == value for r in rows) / n if n else None  # noqa: E731
    mean = lambda xs: statistics.fmean(xs) if xs else None  # noqa: E731
    tick_s, ep = scenario.clock.tick_s, scenario.episode
    # The least time to come within the goal tolerance, straight on at full speed.
    straight = [
        max(0.0, float(r["straight_distance"]) - ep.goal_tolerance) / scenario.robot.max_speed
        for r in reached
    ]
    separation = [float(r["min_separation"]) for r in rows]
    return {
        "episodes": len({r["episode"] for r in rows}),
        "robot_episodes": n,
        "success_rate": share("outcome", Outcome.REACHED),
        "collision_rate": share("outcome", Outcome.COLLISION),
        "timeout_rate": share("outcome", Outcome.TIMEOUT),
        "mean_time_to_goal": mean([int(r["ticks"]) * tick_s for r in reached]),
        "mean_extra_time": mean(
            [int(r["ticks"]) * tick_s - t for r, t in zip(reached, straight, strict=True)]
        ),
        # A robot that did not arrive counts as the longest an episode runs.
        "mean_time_to_goal_all": mean(
            [
                int(r["ticks"]) * tick_s
                if r["outcome"] == Outcome.REACHED
                else ep.max_ticks * tick_s
                for r in rows
            ]
        ),
        "mean_path_ratio": mean(
            [
                float(r["path_length"]) / float(r["straight_distance"])
                for r in reached
                if float(r["straight_distance"]) > 0
            ]
        ),
        "contact_free_rate": sum(s > 0 for s in separation) / n if n else None,
        "min_separation": min(separation, default=None),
        "mean_min_separation": mean(separation),
        "collision_with": {h.value: share("hit", h) for h in Hit},
    }
