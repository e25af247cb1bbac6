"""deploy/scenarios/lanes.toml: isolated copies of narrow_passage, one robot in each lane.

No robot ever senses or hears another (over a learning run, under a driver that rams the lane
walls and one that wanders at random; a control shows the same watch does see robots close
together), `--robots N` picks N lanes, each narrow_passage's scene moved up by its lane's
offset, and lane 0 alone is narrow_passage: the same run for the same seed.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import numpy as np
import pytest

from lab import loop
from lab.inprocess import run_lockstep
from swarm.config import BoxObstacle, ConfigError, Scenario, SegmentObstacle, load_scenario
from swarm.geometry import wrap_angle
from swarm.protocol import IR_ROBOT, OTHER_OBSTACLE, OTHER_WALL, Hit
from tests.helpers import SCENARIOS
from world.core import Commands, EpisodeRecord, StepResult, World

LANES = SCENARIOS / "lanes.toml"
NARROW = SCENARIOS / "narrow_passage.toml"
PITCH = 5.0
"""Lane k is narrow_passage moved up by k * PITCH m: its 4 m, then 1 m of wall."""


class Watch:
    """What the robots of a run sense of each other, tick by tick, from their observations."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.ticks = 0
        self.robot_readings = 0
        """IR sectors that read another robot, over every robot and tick."""
        self.links = 0
        """IR peers (`Obs.ir_peers`), over every robot and tick."""
        self.closest = math.inf
        """The least centre-to-centre distance between two robots observed at one tick."""
        self.lane_ys: list[float] = []
        """Each observed robot's y less its lane's floor (robot k in lane k)."""

    def see(self, result: StepResult) -> None:
        obs = result.obs
        self.ticks += 1
        for robot in obs:
            o = obs[robot]
            self.robot_readings += o.ir_kind.count(IR_ROBOT)
            self.links += len(o.ir_peers)
            self.lane_ys.append(o.y - robot * PITCH)
        xy = obs.pose[:, :2]
        if len(xy) > 1:
            d = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
            np.fill_diagonal(d, np.inf)
            self.closest = min(self.closest, float(d.min()))

    def spying(self, drive: loop.Driver) -> loop.Driver:
        def spy(result: StepResult):
            self.see(result)
            return drive(result)

        return spy


def watched_lockstep(
    monkeypatch: pytest.MonkeyPatch, scenario: Scenario, episodes: int
) -> tuple[Watch, list[EpisodeRecord]]:
    """`run_lockstep` (the learners, the merge, one shared table) with every tick's
    observations seen by a Watch on their way to the robots."""
    watch = Watch(scenario)
    run = loop.run
    monkeypatch.setattr(
        loop, "run", lambda world, drive, *a, **kw: run(world, watch.spying(drive), *a, **kw)
    )
    records = run_lockstep(scenario, episodes=episodes).records
    assert watch.ticks > episodes
    return watch, records


def driven(scenario: Scenario, drive: Callable[[StepResult], Commands], episodes: int) -> Watch:
    """The world core driven by `drive` in place of robots, every tick seen by a Watch."""
    watch = Watch(scenario)
    world = World.for_scenario(scenario)
    for i in range(scenario.n_robots):
        world.join(i)
    loop.run(world, watch.spying(drive), episodes=episodes)
    return watch


def assert_isolated(watch: Watch) -> None:
    s = watch.scenario
    assert watch.robot_readings == 0 and watch.links == 0
    assert watch.closest > s.robot.link_range
    # Every robot stays in its lane: its body inside the lane's 4 m, but for the little it goes
    # into a wall at the tick it touches it.
    overshoot = s.robot.max_speed * s.clock.tick_s
    ys = np.array(watch.lane_ys)
    assert ys.min() >= s.robot.radius - overshoot and ys.max() <= 4.0 - s.robot.radius + overshoot


def test_no_robot_ever_senses_or_hears_another_while_learning(monkeypatch):
    lanes = load_scenario(LANES)
    assert lanes.n_robots == 8 and lanes.learning.epsilon > 0  # exploration on
    watch, records = watched_lockstep(monkeypatch, lanes, episodes=30)
    assert len(records) == 30 * 8
    assert not any(r.hit == Hit.ROBOT for r in records)
    assert_isolated(watch)


def test_robots_ramming_their_lane_walls_or_wandering_stay_out_of_each_others_range():
    """Worst cases for isolation: the robots of two adjacent lanes drive straight at the wall
    between them, from either side at once (each wall in one of two episodes); then every robot
    wanders with random speeds and turns."""
    lanes = load_scenario(LANES)
    rc, dt = lanes.robot, lanes.clock.tick_s
    rng = np.random.default_rng(5)

    def ram(result: StepResult) -> Commands:
        obs = result.obs
        up = (obs.robots + obs.episode) % 2 == 0  # episode 0: lanes 0 and 1 meet at wall 0
        turn = wrap_angle(np.where(up, math.pi / 2, -math.pi / 2) - obs.pose[:, 2]) / dt
        return Commands(obs.robots, np.full(len(obs), rc.max_speed), turn)

    def wander(result: StepResult) -> Commands:
        n = len(result.obs)
        return Commands(
            result.obs.robots,
            rng.uniform(0.0, rc.max_speed, n),
            rng.uniform(-rc.turn_limit, rc.turn_limit, n),
        )

    rammed = driven(lanes, ram, episodes=2)
    assert_isolated(rammed)
    # They did meet across the walls: each came within a tick's travel of touching its wall.
    wall = 1.0
    assert rammed.closest < wall + 2 * rc.radius + 0.05
    assert_isolated(driven(lanes, wander, episodes=4))


def test_the_watch_sees_robots_that_are_close(monkeypatch):
    """The control: the same run and watch on the lanes' robots squeezed 0.3 m apart, walls
    and boxes gone, do sense each other and link (so a leak between lanes would show)."""
    lanes = load_scenario(LANES)
    squeezed = lanes.replace(
        obstacles=[],
        robots=[{"start": [1.4, 1.0 + 0.3 * k], "goal": [3.6, 1.0 + 0.3 * k]} for k in range(8)],
    )
    watch, _ = watched_lockstep(monkeypatch, squeezed, episodes=2)
    assert watch.robot_readings > 0 and watch.links > 0
    assert watch.closest < lanes.robot.link_range


@pytest.mark.parametrize("n", [1, 3, 8])
def test_robots_n_gives_n_lanes_each_narrow_passage_moved_up(n):
    narrow = load_scenario(NARROW)
    lanes = load_scenario(LANES, robots=n)
    assert lanes.n_robots == n
    assert lanes.with_robots(n) == lanes and load_scenario(LANES).with_robots(n) == lanes
    # The same robot, episodes and learning; the arena is the stack of lanes.
    for section in ("robot", "learning", "clock", "episode", "run"):
        assert getattr(lanes, section) == getattr(narrow, section), section
    assert lanes.seed == narrow.seed and not lanes.moving_obstacles
    assert lanes.arena.width == narrow.arena.width
    assert lanes.arena.height == 7 * PITCH + narrow.arena.height

    (spec,) = narrow.robots
    boxes = [o for o in lanes.obstacles if isinstance(o, BoxObstacle)]
    walls = [o for o in lanes.obstacles if isinstance(o, SegmentObstacle)]
    assert len(boxes) + len(walls) == len(lanes.obstacles) and len(walls) == 7

    def up(p, k):
        return pytest.approx((p[0], p[1] + k * PITCH), abs=1e-12)

    for k, robot in enumerate(lanes.robots):
        assert robot.start == up(spec.start, k) and robot.goal == up(spec.goal, k)
        assert robot.heading_deg == spec.heading_deg
    for k in range(8):  # every lane's boxes are there, whatever N
        for box, original in zip(boxes[2 * k : 2 * k + 2], narrow.obstacles, strict=True):
            assert box.center == up(original.center, k)
            assert (box.size, box.angle_deg) == (original.size, original.angle_deg)
    # Each lane's free interior is narrow_passage's arena: x = 0 .. width, y = k PITCH + 0 .. 4,
    # between walls across the arena's whole width.
    for wall in walls:
        assert wall.start[1] == wall.end[1] and (wall.start[0], wall.end[0]) == (0.0, 5.0)
    floors = [0.0] + [w.start[1] + w.thickness / 2 for w in walls]
    ceilings = [w.start[1] - w.thickness / 2 for w in walls] + [lanes.arena.height]
    for k, (floor, ceiling) in enumerate(zip(floors, ceilings, strict=True)):
        assert floor == k * PITCH and ceiling - floor == narrow.arena.height
    # Isolation by construction: two robots of adjacent lanes, each at most a tick's travel
    # into the wall between them, are farther apart than the IR link range.
    rc = lanes.robot
    for wall in walls:
        apart = wall.thickness + 2 * rc.radius - 2 * rc.max_speed * lanes.clock.tick_s
        assert apart > rc.link_range


def test_more_robots_than_lanes_is_refused():
    with pytest.raises(ConfigError, match="--robots 9 asks for more robots than the 8"):
        load_scenario(LANES, robots=9)


def test_lane_0_alone_is_narrow_passage():
    """The learning run of one lane is narrow_passage's, record for record and table for table
    (seed 2: some episodes reach the goal within 30)."""
    narrow = load_scenario(NARROW).replace(seed=2)
    lane = load_scenario(LANES, robots=1).replace(seed=2)
    a, b = run_lockstep(narrow, episodes=30), run_lockstep(lane, episodes=30)
    assert a.records == b.records and a.ticks == b.ticks
    assert {r.outcome for r in a.records} >= {"reached", "collision"}
    assert a.service.tables.keys() == b.service.tables.keys()
    for table, values in a.service.tables.items():
        assert np.array_equal(values, b.service.tables[table])


def test_a_wandering_robot_meets_the_lane_wall_where_narrow_passage_has_its_wall():
    """Driven at random (it reaches the walls, which the learner seldom does), the robot of lane
    0 runs as narrow_passage's does, but for what the records call the lane's top wall (an
    obstacle, not a wall) and the rounding of the 39 m side walls' arithmetic at the tick of a
    contact."""

    def records(scenario: Scenario) -> tuple[list[EpisodeRecord], list[tuple[int, int, int]]]:
        rng = np.random.default_rng(1)
        rc = scenario.robot
        events: list[tuple[int, int, int]] = []

        def wander(result: StepResult) -> Commands:
            events.extend(result.events)
            n = len(result.obs)
            return Commands(
                result.obs.robots,
                rng.uniform(0.0, rc.max_speed, n),
                rng.uniform(-rc.turn_limit, rc.turn_limit, n),
            )

        world = World.for_scenario(scenario)
        world.join(0)
        loop.run(world, wander, episodes=8)
        return world.records, events

    (a, hits_a), (b, hits_b) = (
        records(load_scenario(NARROW)),
        records(load_scenario(LANES, robots=1)),
    )
    top = [i for i, (x, y) in enumerate(zip(a, b, strict=True)) if x.hit != y.hit]
    assert top and all((a[i].hit, b[i].hit) == (Hit.WALL, Hit.OBSTACLE) for i in top)
    assert [e[:2] for e in hits_a] == [e[:2] for e in hits_b]
    assert {e[2] for e, f in zip(hits_a, hits_b, strict=True) if e != f} == {OTHER_WALL}
    assert {f[2] for e, f in zip(hits_a, hits_b, strict=True) if e != f} == {OTHER_OBSTACLE}
    for x, y in zip(a, b, strict=True):
        assert dataclasses.replace(x, hit="", path_length=0.0) == dataclasses.replace(
            y, hit="", path_length=0.0
        )
        assert x.path_length == pytest.approx(y.path_length, rel=1e-12)
