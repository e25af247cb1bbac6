"""The world's episode rules: goals, pymunk collisions, timeouts, failures, determinism."""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from swarm.config import Scenario, load_scenario, scenario_from_dict
from swarm.protocol import (
    EVENT_COLLISION,
    EVENT_REACHED,
    NO_ACTION,
    OTHER_OBSTACLE,
    OTHER_REACHED,
    OTHER_WALL,
    Action,
    Cmd,
    Obs,
    Status,
)
from swarm.protocol import IR_FREE as FREE
from swarm.protocol import IR_OBSTACLE as OBSTACLE
from swarm.protocol import IR_ROBOT as ROBOT
from tests.helpers import SCENARIOS
from world.core import StepResult, World


def scenario(robots: list[dict[str, Any]], **sections: Any) -> Scenario:
    raw = {"name": "test", "arena": {"width": 2.0, "height": 2.0}, "robots": robots, **sections}
    return scenario_from_dict(raw, source="test")


def started(
    sc: Scenario, seed: int = 0, joined: list[int] | None = None
) -> tuple[World, StepResult]:
    world = World(sc, np.random.default_rng(seed))
    for i in range(sc.n_robots) if joined is None else joined:
        world.join(i)
    return world, world.reset()


def straight(obs: dict[int, Obs], tick: int, speed: float = 0.5) -> dict[int, Cmd]:
    """Every observed robot drives straight ahead."""
    return {i: Cmd(i, tick, int(Action.IGNORE), speed, 0.0) for i in obs}


def towards_goal(obs: dict[int, Obs], tick: int) -> dict[int, Cmd]:
    """Turn towards the goal (clamped by the world) while driving at half speed."""
    cmds = {}
    for i, o in obs.items():
        error = math.atan2(o.goal_y - o.y, o.goal_x - o.x) - o.heading
        error = math.atan2(math.sin(error), math.cos(error))
        cmds[i] = Cmd(i, tick, int(Action.FOLLOW), 0.25, error / 0.05)
    return cmds


def run(
    world: World, first: StepResult, policy: Callable[[dict[int, Obs], int], dict[int, Cmd]]
) -> list[StepResult]:
    """Step until the episode ends, commanding the robots that are still running."""
    results, obs = [first], first.obs
    while not results[-1].episode_over:
        running = {i: o for i, o in obs.items() if o.status == Status.RUNNING}
        results.append(world.step(policy(running, world.tick + 1)))
        obs = results[-1].obs
    return results


def test_reset_places_robots_and_observes_them() -> None:
    world, first = started(scenario([{"start": [0.5, 1.0], "goal": [1.5, 1.0]}]))
    assert (world.tick, world.episode) == (0, 0)
    o = first.obs[0]
    assert (o.x, o.y, o.heading, o.speed) == (0.5, 1.0, 0.0, 0.0)
    assert (o.goal_x, o.goal_y, o.status) == (1.5, 1.0, int(Status.RUNNING))
    assert o.ir_kind == (FREE,) * 5 and o.ir_dist == (0.5,) * 5
    assert first.events == [] and not first.episode_over
    assert all(type(k) is int for k in o.ir_kind) and all(type(d) is float for d in o.ir_dist)


def test_robot_driven_at_its_goal_reaches_it() -> None:
    world, first = started(scenario([{"start": [0.5, 1.0], "goal": [1.49, 1.0]}]))
    results = run(world, first, straight)
    last = results[-1]
    assert last.obs[0].status == Status.REACHED
    assert last.events == [(EVENT_REACHED, 0, OTHER_REACHED)]
    assert last.episode_over
    # 36 ticks of 0.025 m bring the centre 0.09 m from the goal, inside the 0.1 m tolerance.
    assert len(results) - 1 == 36
    (record,) = world.records
    assert (record.episode, record.robot, record.outcome, record.ticks) == (0, 0, "reached", 36)
    assert record.path_length == pytest.approx(0.9)
    assert record.straight_distance == pytest.approx(0.99)
    with pytest.raises(RuntimeError):
        world.step({})


def test_head_on_robots_both_collide_through_pymunk() -> None:
    world, first = started(
        scenario(
            [{"start": [0.5, 1.0], "goal": [1.5, 1.0]}, {"start": [1.5, 1.0], "goal": [0.5, 1.0]}]
        )
    )
    results = run(world, first, straight)
    assert any(r.obs[0].ir_kind[2] == ROBOT for r in results[:-1])  # each saw the other coming
    last = results[-1]
    assert {i: o.status for i, o in last.obs.items()} == {0: Status.COLLISION, 1: Status.COLLISION}
    assert last.events == [(EVENT_COLLISION, 0, 1), (EVENT_COLLISION, 1, 0)]
    assert last.episode_over
    assert math.dist((last.obs[0].x, last.obs[0].y), (last.obs[1].x, last.obs[1].y)) <= 0.2 + 1e-9
    assert [(r.outcome, r.hit) for r in world.records] == [("collision", "robot")] * 2
    state = world.state(last.events)
    assert state.ids == (0, 1) and state.status == (int(Status.COLLISION),) * 2
    assert state.events == ((EVENT_COLLISION, 0, 1), (EVENT_COLLISION, 1, 0))


def test_robot_driven_into_a_wall_collides() -> None:
    world, first = started(
        scenario([{"start": [0.5, 1.0], "goal": [1.5, 1.0], "heading_deg": 180.0}])
    )
    assert first.obs[0].ir_kind[2] == OBSTACLE  # the wall is 0.4 m from the robot's edge
    assert first.obs[0].ir_dist[2] == pytest.approx(0.4)
    last = run(world, first, straight)[-1]
    assert last.obs[0].status == Status.COLLISION
    assert last.events == [(EVENT_COLLISION, 0, OTHER_WALL)]
    assert (world.records[0].outcome, world.records[0].hit) == ("collision", "wall")


def test_robot_driven_into_a_static_obstacle_collides_and_the_record_says_with_what() -> None:
    disc = {"kind": "circle", "center": [1.2, 1.0], "radius": 0.1}
    sc = scenario(
        [{"start": [0.5, 1.0], "goal": [1.5, 1.0]}, {"start": [0.5, 1.6], "goal": [0.6, 1.6]}],
        obstacles=[disc],
    )
    world, first = started(sc)
    last = run(world, first, straight)[-1]
    assert (EVENT_COLLISION, 0, OTHER_OBSTACLE) in last.events
    assert [(r.robot, r.outcome, r.hit) for r in world.records] == [
        (0, "collision", "obstacle"),
        (1, "reached", ""),
    ]


def test_robot_driven_into_a_moving_obstacle_collides() -> None:
    mover = {"radius": 0.1, "waypoints": [[1.5, 1.0], [0.3, 1.0]], "speed": 0.5}
    sc = scenario([{"start": [0.3, 1.0], "goal": [0.3, 1.8]}], moving_obstacles=[mover])
    world, first = started(sc)
    assert world.state([]).movers == (1.5, 1.0)
    results = run(world, first, lambda obs, tick: {})
    assert results[-1].events == [(EVENT_COLLISION, 0, OTHER_OBSTACLE)]
    assert world.records[0].hit == "moving_obstacle"  # the event says only "obstacle"
    # The mover covers 1.2 m less two radii at 0.025 m per tick before it touches the robot.
    assert len(results) - 1 == pytest.approx(40, abs=1)


def test_robot_without_commands_times_out() -> None:
    world, first = started(
        scenario([{"start": [0.5, 1.0], "goal": [1.5, 1.0]}], episode={"max_ticks": 20})
    )
    results = run(world, first, lambda obs, tick: {})
    assert len(results) - 1 == 20
    assert all(not r.episode_over for r in results[:-1])
    last = results[-1]
    assert last.episode_over and last.events == []
    assert last.obs[0].status == Status.TIMEOUT
    assert (last.obs[0].x, last.obs[0].y) == (0.5, 1.0)
    (record,) = world.records
    assert (record.outcome, record.ticks, record.path_length) == ("timeout", 20, 0.0)


def test_no_action_stands_still_and_commands_are_clamped() -> None:
    world, _ = started(scenario([{"start": [0.5, 1.0], "goal": [1.5, 1.0]}]))
    o = world.step({0: Cmd(0, 1, NO_ACTION, 0.5, 1.0)}).obs[0]
    assert (o.x, o.y, o.heading, o.speed) == (0.5, 1.0, 0.0, 0.0)
    o = world.step({0: Cmd(0, 2, int(Action.TURN_L), 9.0, 100.0)}).obs[0]
    turn = math.radians(360.0) * 0.05  # max_turn_rate_deg_s over one tick
    assert o.heading == pytest.approx(turn)
    assert o.speed == pytest.approx(0.5)
    assert (o.x, o.y) == pytest.approx((0.5 + 0.025 * math.cos(turn), 1.0 + 0.025 * math.sin(turn)))
    o = world.step({0: Cmd(0, 3, int(Action.IGNORE), -1.0, 0.0)}).obs[0]
    assert o.speed == 0.0


def test_failed_robot_stays_as_an_obstacle_others_sense() -> None:
    sc = scenario(
        [{"start": [0.5, 1.0], "goal": [1.5, 1.0]}, {"start": [1.0, 1.0], "goal": [1.0, 1.8]}]
    )
    world, first = started(sc)
    world.step({1: Cmd(1, 1, int(Action.IGNORE), 0.5, 0.0)})  # robot 1 moves up a little
    world.fail(1)
    assert world.status(1) is Status.FAILED
    frozen = world.state([])
    assert frozen.ids == (0, 1) and frozen.status[1] == int(Status.FAILED)
    result = world.step(straight({0: first.obs[0]}, world.tick + 1, speed=0.0))
    assert set(result.obs) == {0}
    assert result.obs[0].ir_kind[2] == ROBOT
    assert result.obs[0].ir_dist[2] == pytest.approx(math.hypot(0.5, 0.025) - 0.2)
    assert world.state([]).y[1] == frozen.y[1]  # it does not move
    results = run(world, result, straight)
    assert results[-1].events == [(EVENT_COLLISION, 0, 1)]
    assert [(r.robot, r.outcome, r.hit) for r in world.records] == [
        (0, "collision", "robot"),
        (1, "failed", ""),
    ]

    # Not joined again: it stays frozen through the next episode, without an observation.
    second = world.reset()
    assert set(second.obs) == {0}
    assert world.state([]).y[1] == frozen.y[1] and world.status(1) is Status.FAILED
    world.join(1)
    third = world.reset()
    assert set(third.obs) == {0, 1}
    assert (third.obs[1].x, third.obs[1].y) == (1.0, 1.0)


def test_robot_that_never_joined_stands_as_an_absent_obstacle() -> None:
    sc = scenario(
        [{"start": [0.5, 1.0], "goal": [1.5, 1.0]}, {"start": [1.0, 1.0], "goal": [1.0, 1.8]}]
    )
    world, first = started(sc, joined=[0])
    assert set(first.obs) == {0}
    assert world.state([]).status == (int(Status.RUNNING), int(Status.ABSENT))
    assert first.obs[0].ir_kind[2] == ROBOT


def _observations(seed: int) -> list[list[Obs]]:
    sc = scenario(
        [
            {"start": [0.4, 0.4], "goal": [1.6, 1.6]},
            {"start": [1.6, 0.4], "goal": [0.4, 1.6]},
            {"start": [1.0, 1.6], "goal": [1.0, 0.3]},
        ],
        episode={"start_jitter": 0.05, "heading_jitter_deg": 10.0, "max_ticks": 150},
        obstacles=[{"kind": "box", "center": [1.0, 1.0], "size": [0.2, 0.1], "angle_deg": 30.0}],
        moving_obstacles=[{"radius": 0.05, "waypoints": [[0.2, 1.0], [1.8, 1.0]], "speed": 0.3}],
    )
    world = World(sc, np.random.default_rng(seed))
    for i in range(sc.n_robots):
        world.join(i)
    episodes = []
    for _ in range(2):
        episodes.append(
            [o for r in run(world, world.reset(), towards_goal) for o in r.obs.values()]
        )
    return episodes


def test_same_seed_gives_identical_observations() -> None:
    a, b = _observations(7), _observations(7)
    assert a == b
    start = (a[0][0].x, a[0][0].y, a[0][0].heading)
    assert start != (a[1][0].x, a[1][0].y, a[1][0].heading)  # jitter differs between episodes
    other = _observations(8)[0][0]
    assert start != (other.x, other.y, other.heading)


def _remove_or_park(on_finish: str) -> tuple[World, list[StepResult], list[tuple[int, ...]]]:
    """Robot 0 reaches its goal early; robot 1, behind it, drives on through that spot."""
    sc = scenario(
        [{"start": [0.6, 1.0], "goal": [0.8, 1.0]}, {"start": [0.2, 1.0], "goal": [1.6, 1.0]}],
        episode={"on_finish": on_finish},
    )
    world, result = started(sc)
    results, in_arena = [result], [world.state([]).ids]
    while not result.episode_over:
        running = {i: o for i, o in result.obs.items() if o.status == Status.RUNNING}
        result = world.step(straight(running, world.tick + 1))
        results.append(result)
        in_arena.append(world.state(result.events).ids)
    return world, results, in_arena


def test_on_finish_remove_takes_the_robot_out_of_the_arena() -> None:
    world, results, in_arena = _remove_or_park("remove")
    reached_at = next(k for k, r in enumerate(results) if r.events)
    assert results[reached_at].events == [(EVENT_REACHED, 0, OTHER_REACHED)]
    assert results[reached_at].obs[0].status == Status.REACHED  # its terminal obs, once
    assert in_arena[reached_at] == (0, 1)  # still there at the tick it reached its goal
    assert in_arena[reached_at + 1] == (1,)
    assert set(results[reached_at + 1].obs) == {1}
    assert all(ROBOT not in r.obs[1].ir_kind for r in results[reached_at + 1 :])
    assert results[-1].events == [(EVENT_REACHED, 1, OTHER_REACHED)]
    assert [r.outcome for r in world.records] == ["reached", "reached"]


def test_on_finish_park_leaves_the_robot_as_an_obstacle() -> None:
    world, results, in_arena = _remove_or_park("park")
    assert results[-1].events == [(EVENT_COLLISION, 1, 0)]
    assert in_arena[-1] == (0, 1)
    assert world.state([]).status == (int(Status.REACHED), int(Status.COLLISION))
    assert [r.outcome for r in world.records] == ["reached", "collision"]


def test_the_state_carries_what_each_observation_senses() -> None:
    """The viewer draws IR sectors, targets and links from the State alone: its columns must
    hold exactly what the robots' Obs hold, robots in the same order, each link once."""
    sc = load_scenario(SCENARIOS / "random.toml", robots=12)
    world, result = started(sc, seed=3, joined=list(range(11)))  # robot 11 stays absent
    rng = np.random.default_rng(3)
    linked = 0
    for _ in range(60):
        obs = {i: result.obs[i] for i in result.obs}
        state = world.state(result.events, result.obs, late={4})
        assert state.sensed == tuple(obs) and state.late == (4,)
        assert state.goal == tuple(v for o in obs.values() for v in (o.goal_x, o.goal_y))
        assert state.ir_kind == sum((o.ir_kind for o in obs.values()), ())
        assert state.ir_dist == sum((o.ir_dist for o in obs.values()), ())
        pairs = list(zip(state.links[::2], state.links[1::2], strict=True))
        expected = {(r, p) for r, o in obs.items() for p in o.ir_peers if p > r or p not in obs}
        assert len(pairs) == len(set(pairs)) and set(pairs) == expected
        linked += bool(pairs)
        if result.episode_over:
            result = world.reset()
            continue
        turns = rng.uniform(-2.0, 2.0, len(obs))
        cmds = {i: Cmd(i, world.tick, 0, 0.5, float(w)) for i, w in zip(obs, turns, strict=True)}
        result = world.step({i: c for i, c in cmds.items() if obs[i].status == Status.RUNNING})
    assert linked >= 10  # the check means something only if robots were in range of others
