"""The run of the world core (world/run.py) and the in-process run loop on it (lab/loop.py):
ticks and episodes counted, each episode's end reported, the run stopped where it should be."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from lab import loop
from swarm.config import Scenario, load_scenario, scenario_from_dict
from swarm.protocol import Action, Cmd, Episode, Status
from tests.helpers import SCENARIOS
from world.core import StepResult, World
from world.run import Run

MAX_TICKS = 40


def scenario(robots: list[dict[str, Any]]) -> Scenario:
    raw = {
        "name": "test",
        "arena": {"width": 2.0, "height": 2.0},
        "robots": robots,
        "episode": {"max_ticks": MAX_TICKS},
    }
    return scenario_from_dict(raw, source="test")


FOUR = scenario(
    [
        {"start": [0.5, 0.5], "goal": [0.9, 0.5]},  # drives to its goal: reached
        {"start": [0.3, 1.0], "goal": [1.0, 1.0], "heading_deg": 180.0},  # into the wall
        {"start": [1.5, 1.7], "goal": [1.0, 1.7]},  # never commanded: timeout
        {"start": [1.5, 0.5], "goal": [1.8, 0.5]},  # fails at once
    ]
)
"""One robot for each outcome, far enough apart never to meet."""


def joined(sc: Scenario, seed: int = 0) -> World:
    world = World(sc, np.random.default_rng(seed))
    for i in range(sc.n_robots):
        world.join(i)
    return world


def drive_two(result: StepResult) -> dict[int, Cmd]:
    """Robots 0 and 1 straight ahead at full speed; the others get no command."""
    return {
        i: Cmd(i, o.tick, int(Action.IGNORE), 0.5, 0.0)
        for i, o in result.obs.items()
        if i < 2 and o.status == Status.RUNNING
    }


def test_a_run_must_start_before_its_ticks() -> None:
    with pytest.raises(RuntimeError):
        Run(joined(FOUR)).result  # noqa: B018


def test_an_episode_end_reports_each_outcome_and_only_that_episode_s_records() -> None:
    world = joined(FOUR)
    run = Run(world)
    run.start()
    world.fail(3)
    ends = []
    while len(ends) < 2:
        commands = drive_two(run.result)
        end = run.end_tick()
        if end is not None:
            ends.append(end)
            world.join(3)  # back for the second episode
        run.advance(commands)
    first, second = ends
    # The episode's first tick is its reset, so it ends MAX_TICKS ticks after it.
    assert first.message == Episode(0, MAX_TICKS, MAX_TICKS, 1, 1, 1, 1)
    assert [(r.episode, r.robot, r.outcome) for r in first.records] == [
        (0, 0, "reached"),
        (0, 1, "collision"),
        (0, 2, "timeout"),
        (0, 3, "failed"),
    ]
    assert second.message == Episode(1, 2 * MAX_TICKS + 1, MAX_TICKS, 1, 1, 2, 0)
    assert {r.episode for r in second.records} == {1}
    assert world.records == first.records + second.records
    assert (run.ticks, run.episodes) == (2 * (MAX_TICKS + 1), 2)


def test_after_an_episode_s_last_tick_the_world_resets_and_its_commands_are_dropped() -> None:
    world = joined(scenario([{"start": [0.5, 1.0], "goal": [1.5, 1.0]}]))
    run = Run(world)
    run.start()
    while not run.result.episode_over:
        run.end_tick()
        run.advance({})
    assert run.end_tick() is not None
    result = run.advance({0: Cmd(0, world.tick, int(Action.IGNORE), 0.5, 0.0)})
    assert (world.episode, world.tick) == (1, MAX_TICKS + 1)
    assert not result.episode_over and result is run.result
    assert (result.obs[0].x, result.obs[0].y, result.obs[0].speed) == (0.5, 1.0, 0.0)


@pytest.mark.parametrize(
    ("ticks", "episodes", "ran"),
    [
        (5, 0, (5, 0)),  # mid-episode
        (0, 2, (2 * (MAX_TICKS + 1), 2)),
        (MAX_TICKS + 1, 0, (MAX_TICKS + 1, 1)),  # the tick limit falls on an episode's end
        (MAX_TICKS + 3, 1, (MAX_TICKS + 1, 1)),  # whichever comes first
        (7, 3, (7, 0)),
    ],
)
def test_a_run_stops_after_its_ticks_or_its_episodes(
    ticks: int, episodes: int, ran: tuple[int, int]
) -> None:
    run = Run(joined(scenario([{"start": [0.5, 1.0], "goal": [1.5, 1.0]}])))
    run.start(ticks, episodes)
    while True:
        run.end_tick()
        if run.done:
            break
        run.advance({})
    assert (run.ticks, run.episodes) == ran


def test_the_tick_announces_the_live_robots_and_the_state_the_late_ones() -> None:
    world = joined(FOUR)
    run = Run(world)
    run.start()
    assert run.announcement({0, 1, 2, 3}).robots == (0, 1, 2, 3)
    world.fail(1)  # as at a scheduled kill, after its observation
    tick = run.announcement({0, 2, 3})
    assert (tick.tick, tick.episode, tick.robots) == (0, 0, (0, 2, 3))
    state = run.state({3})
    assert state.late == (3,) and state.sensed == (0, 1, 2, 3) and state.tick == 0


def test_the_loop_drives_every_tick_and_reports_the_episode_ends() -> None:
    world = joined(FOUR)
    seen: list[tuple[int, bool]] = []
    began: list[int] = []

    def drive(result: StepResult) -> dict[int, Cmd]:
        seen.append((result.obs.tick, result.episode_over))
        return drive_two(result)

    ran = loop.run(world, drive, episodes=2, on_episode=lambda: began.append(world.episode))
    assert (ran.ticks, ran.episodes) == (2 * (MAX_TICKS + 1), 2)
    assert [tick for tick, _ in ran.episode_ends] == [MAX_TICKS, 2 * MAX_TICKS + 1]
    assert all(s >= 0 for _, s in ran.episode_ends)
    assert seen == [(t, t in (MAX_TICKS, 2 * MAX_TICKS + 1)) for t in range(ran.ticks)]
    assert began == [-1, 0]  # before each episode's reset
    assert [r.outcome for r in world.records] == ["reached", "collision", "timeout", "timeout"] * 2
    with pytest.raises(ValueError):
        loop.run(world, drive)


def test_the_loop_gives_what_a_hand_written_loop_gives() -> None:
    sc = load_scenario(SCENARIOS / "crossing3.toml").replace(seed=5)

    def to_goal(result: StepResult) -> dict[int, Cmd]:
        cmds = {}
        for i, o in result.obs.items():
            bearing = np.arctan2(o.goal_y - o.y, o.goal_x - o.x) - o.heading
            turn = float(np.arctan2(np.sin(bearing), np.cos(bearing))) / sc.clock.tick_s
            cmds[i] = Cmd(i, o.tick, int(Action.FOLLOW), 0.3, turn)
        return cmds

    by_hand = World.for_scenario(sc)
    for i in range(sc.n_robots):
        by_hand.join(i)
    done, ends, result = 0, [], by_hand.reset()
    while True:
        commands = to_goal(result)
        done += 1
        if result.episode_over:
            ends.append(by_hand.tick)
            if len(ends) == 3:
                break
        if done >= 500:
            break
        result = by_hand.reset() if result.episode_over else by_hand.step(commands)

    world = World.for_scenario(sc)
    for i in range(sc.n_robots):
        world.join(i)
    ran = loop.run(world, to_goal, ticks=500, episodes=3)
    assert (ran.ticks, ran.episodes) == (done, len(ends))
    assert [tick for tick, _ in ran.episode_ends] == ends
    assert world.records == by_hand.records
