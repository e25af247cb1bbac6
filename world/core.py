"""The world as a pure class: pymunk physics, IR sensing and episodes, with no networking.

The world process wraps this class with zenoh; keeping it free of I/O makes every rule of an
episode testable in-process and deterministic for a given RNG seed.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pymunk

from swarm.config import BoxObstacle, CircleObstacle, MovingObstacle, RobotSpec, Scenario
from swarm.protocol import (
    EVENT_COLLISION,
    EVENT_REACHED,
    IR_OBSTACLE,
    IR_ROBOT,
    NO_ACTION,
    OTHER_OBSTACLE,
    OTHER_REACHED,
    OTHER_WALL,
    Cmd,
    Obs,
    State,
    Status,
)
from world.sensors import sense, wrap_angle

SUBSTEPS = 2
"""Physics substeps per tick (robots move at most max_speed * tick_s / SUBSTEPS per substep)."""

_ROBOT, _OBSTACLE, _WALL, _MOVER = 1, 2, 3, 4  # pymunk collision types
_OTHER_OF_TYPE = {_OBSTACLE: OTHER_OBSTACLE, _WALL: OTHER_WALL, _MOVER: OTHER_OBSTACLE}
_OUTCOME = {
    Status.REACHED: "reached",
    Status.COLLISION: "collision",
    Status.TIMEOUT: "timeout",
    Status.FAILED: "failed",
}


@dataclass
class EpisodeRecord:
    """One robot's outcome in one episode (lengths in metres, ticks of simulated time)."""

    episode: int
    robot: int
    outcome: str
    """'reached' | 'collision' | 'timeout' | 'failed'."""
    ticks: int
    """Ticks the robot ran before its episode ended for it."""
    path_length: float
    """Sum of its displacements, m."""
    straight_distance: float
    """|goal - start| of this episode (after jitter), m."""


@dataclass
class StepResult:
    """What one reset() or step() produced."""

    obs: dict[int, Obs]
    """Robot id -> observation at the new tick (every robot that was running before it)."""
    events: list[tuple[int, int, int]]
    """(kind, robot, other): EVENT_COLLISION with a robot id, OTHER_OBSTACLE or OTHER_WALL;
    EVENT_REACHED with OTHER_REACHED."""
    episode_over: bool


@dataclass
class _Robot:
    """Everything the world tracks about one robot, across episodes."""

    spec: RobotSpec
    status: Status = Status.ABSENT
    joined: bool = False
    body: pymunk.Body | None = None
    """Its body while it is in the arena (sensed and collidable), else None."""
    pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    start: tuple[float, float] = (0.0, 0.0)
    goal: tuple[float, float] = (0.0, 0.0)
    took_part: bool = False
    outcome: Status | None = None
    ticks: int = 0
    path_length: float = 0.0
    leaving: bool = False
    """It finished at this tick; it is parked or removed when the next step begins."""


class _Mover:
    """A moving obstacle's ping-pong trajectory along its waypoints at constant speed."""

    def __init__(self, spec: MovingObstacle) -> None:
        self.radius = spec.radius
        self.speed = spec.speed
        self.points = np.asarray(spec.waypoints, dtype=float).reshape(-1, 2)
        legs = np.linalg.norm(np.diff(self.points, axis=0), axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(legs)])

    def at(self, t: float) -> np.ndarray:
        """Position after t seconds from the first waypoint (there and back, repeatedly)."""
        total = self.cum[-1]
        if total <= 0 or self.speed <= 0:
            return self.points[0]
        s = (self.speed * t) % (2 * total)
        if s > total:
            s = 2 * total - s
        i = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.points) - 2))
        leg = max(self.cum[i + 1] - self.cum[i], 1e-12)
        return self.points[i] + (s - self.cum[i]) / leg * (self.points[i + 1] - self.points[i])


class World:
    """The arena of a scenario: unicycle robots, walls, static and moving obstacles.

    Units are metres, seconds and radians (headings counter-clockwise from +x); one tick is
    `clock.tick_s` simulated seconds. Robots are pymunk dynamic discs driven by their commands;
    contacts are found only by pymunk collision callbacks. For a robot, an episode terminates
    when it touches a robot, an obstacle or a wall (COLLISION) or when its centre comes within
    `episode.goal_tolerance` of its target (REACHED); it is truncated (TIMEOUT) when the episode
    reaches `episode.max_ticks` ticks. The episode ends when no robot runs any more or at the
    truncation. A robot whose process vanished (FAILED) or never joined (ABSENT) stands still as
    an obstacle. Deterministic for a given RNG: robots are always visited in id order.
    """

    def __init__(self, scenario: Scenario, rng: np.random.Generator) -> None:
        self.scenario = scenario
        self.rng = rng
        self.tick = -1
        self.episode = -1
        self.records: list[EpisodeRecord] = []
        self._robots = [_Robot(spec) for spec in scenario.robots]
        self._movers = [_Mover(m) for m in scenario.moving_obstacles]
        self._discs = np.array(
            [(*o.center, o.radius) for o in scenario.obstacles if isinstance(o, CircleObstacle)],
            dtype=float,
        ).reshape(-1, 3)
        self._boxes = [_box_corners(o) for o in scenario.obstacles if isinstance(o, BoxObstacle)]
        w, h = scenario.arena.width, scenario.arena.height
        self._walls = [((0, 0), (w, 0)), ((w, 0), (w, h)), ((w, h), (0, h)), ((0, h), (0, 0))]
        box_edges = [(*c[i], *c[(i + 1) % 4]) for c in self._boxes for i in range(4)]
        self._segments = np.array(
            [(*a, *b) for a, b in self._walls] + box_edges, dtype=float
        ).reshape(-1, 4)
        r = scenario.robot
        self._sensor_angles = np.radians(np.asarray(r.sensor_angles_deg, dtype=float))
        self._half_width = math.radians(r.sensor_half_width_deg)
        self._max_turn = math.radians(max(r.turn_rate_deg_s, r.max_turn_rate_deg_s))
        self._space = pymunk.Space()
        self._mover_bodies: list[pymunk.Body] = []
        self._robot_of_shape: dict[pymunk.Shape, int] = {}
        self._hits: dict[int, int] = {}
        self._episode_start = 0
        self._over = True

    # --- robot processes ---------------------------------------------------------------------

    def join(self, robot: int) -> None:
        """A robot process joined: it takes part from the next reset()."""
        self._robot(robot).joined = True

    def fail(self, robot: int) -> None:
        """Its process vanished: it freezes where it is, as an obstacle, until a join and reset."""
        r = self._robot(robot)
        r.joined = False
        if r.leaving:
            self._retire(robot)
        if r.status is Status.RUNNING:
            r.outcome = Status.FAILED
        r.status = Status.FAILED
        if r.body is not None:
            _freeze(r.body)

    def status(self, robot: int) -> Status:
        return self._robot(robot).status

    def _robot(self, robot: int) -> _Robot:
        if not 0 <= robot < len(self._robots):
            raise ValueError(f"robot {robot}: no such robot (the scenario has {len(self._robots)})")
        return self._robots[robot]

    # --- episodes ----------------------------------------------------------------------------

    def reset(self) -> StepResult:
        """Start the next episode: every joined robot at its (jittered) start, running.

        An episode still in progress is abandoned without records.
        """
        self.tick += 1
        self.episode += 1
        self._episode_start = self.tick
        self._over = False
        ep = self.scenario.episode
        w, h, radius = (
            self.scenario.arena.width,
            self.scenario.arena.height,
            self.scenario.robot.radius,
        )
        # One row per robot of the scenario, in id order, so a robot's join never shifts the
        # draws of the others.
        scale = np.array([ep.start_jitter] * 4 + [math.radians(ep.heading_jitter_deg)])
        jitter = self.rng.uniform(-1.0, 1.0, size=(len(self._robots), 5)) * scale
        frozen = [r.status is Status.FAILED and r.body is not None for r in self._robots]
        self._build_space()
        for i, (r, (sx, sy, gx, gy, dh)) in enumerate(zip(self._robots, jitter, strict=True)):
            start = (
                float(np.clip(r.spec.start[0] + sx, radius, w - radius)),
                float(np.clip(r.spec.start[1] + sy, radius, h - radius)),
            )
            r.goal = (
                float(np.clip(r.spec.goal[0] + gx, 0.0, w)),
                float(np.clip(r.spec.goal[1] + gy, 0.0, h)),
            )
            if r.spec.heading_deg is None:
                heading = math.atan2(r.goal[1] - start[1], r.goal[0] - start[0])
            else:
                heading = math.radians(r.spec.heading_deg)
            r.leaving = False
            r.took_part = r.joined
            if r.joined:
                r.status, r.outcome = Status.RUNNING, None
                r.start, r.ticks, r.path_length = start, 0, 0.0
                self._place(i, (*start, float(wrap_angle(heading + dh))), dynamic=True)
            elif frozen[i]:
                self._place(i, r.pose, dynamic=False)
            elif r.status is not Status.FAILED:
                r.status = Status.ABSENT
                self._place(i, (*start, float(wrap_angle(heading + dh))), dynamic=False)
        running = [i for i, r in enumerate(self._robots) if r.status is Status.RUNNING]
        return StepResult(self._observe(running), [], False)

    def step(self, commands: Mapping[int, Cmd]) -> StepResult:
        """Advance one tick: apply the running robots' commands, move, detect contacts and goals."""
        if self._over:
            raise RuntimeError("no episode in progress: call reset() first")
        self.tick += 1
        dt = self.scenario.clock.tick_s
        for i, r in enumerate(self._robots):
            if r.leaving:
                self._retire(i)
        running = [i for i, r in enumerate(self._robots) if r.status is Status.RUNNING]
        before = {i: np.array(self._robots[i].pose[:2]) for i in running}
        for i in running:
            self._drive(self._robots[i].body, commands.get(i), dt)
        t_next = (self.tick - self._episode_start) * dt
        targets = [m.at(t_next) for m in self._movers]
        for body, target in zip(self._mover_bodies, targets, strict=True):
            body.velocity = tuple((target - np.array(body.position)) / dt)

        self._hits = {}
        for _ in range(SUBSTEPS):
            self._space.step(dt / SUBSTEPS)
        for body, target in zip(self._mover_bodies, targets, strict=True):
            body.position = tuple(target)

        events: list[tuple[int, int, int]] = []
        tolerance = self.scenario.episode.goal_tolerance
        for i in running:
            r = self._robots[i]
            r.pose = _pose(r.body)
            r.ticks += 1
            r.path_length += float(np.linalg.norm(np.array(r.pose[:2]) - before[i]))
            if i in self._hits:
                r.status = Status.COLLISION
                events.append((EVENT_COLLISION, i, self._hits[i]))
            elif math.dist(r.pose[:2], r.goal) <= tolerance:
                r.status = Status.REACHED
                events.append((EVENT_REACHED, i, OTHER_REACHED))
            if r.status is not Status.RUNNING:
                r.outcome, r.leaving = r.status, True

        still = [i for i in running if self._robots[i].status is Status.RUNNING]
        truncated = self.tick - self._episode_start >= self.scenario.episode.max_ticks
        self._over = not still or truncated
        if self._over:
            for i in still:
                self._robots[i].status = self._robots[i].outcome = Status.TIMEOUT
        result = StepResult(self._observe(running), events, self._over)
        if self._over:
            self._record()
        return result

    def state(self, events: list[tuple[int, int, int]]) -> State:
        """The protocol State of the current tick: robots in the arena, movers, the given events."""
        ids = [i for i, r in enumerate(self._robots) if r.body is not None]
        poses = [self._robots[i].pose for i in ids]
        return State(
            tick=self.tick,
            episode=self.episode,
            ids=tuple(ids),
            x=tuple(p[0] for p in poses),
            y=tuple(p[1] for p in poses),
            heading=tuple(p[2] for p in poses),
            status=tuple(int(self._robots[i].status) for i in ids),
            movers=tuple(float(v) for b in self._mover_bodies for v in b.position),
            events=tuple((int(k), int(a), int(b)) for k, a, b in events),
        )

    def _record(self) -> None:
        for i, r in enumerate(self._robots):
            if r.took_part:
                self.records.append(
                    EpisodeRecord(
                        episode=self.episode,
                        robot=i,
                        outcome=_OUTCOME[r.outcome],
                        ticks=r.ticks,
                        path_length=r.path_length,
                        straight_distance=math.dist(r.start, r.goal),
                    )
                )

    # --- physics -----------------------------------------------------------------------------

    def _build_space(self) -> None:
        """A fresh space per episode: static geometry, movers at their first waypoint, handlers."""
        space = pymunk.Space()
        static = space.static_body
        shapes: list[pymunk.Shape] = []
        for a, b in self._walls:
            shapes.append(_typed(pymunk.Segment(static, a, b, 0.0), _WALL))
        for corners in self._boxes:
            shapes.append(_typed(pymunk.Poly(static, [tuple(c) for c in corners]), _OBSTACLE))
        for x, y, r in self._discs:
            shapes.append(_typed(pymunk.Circle(static, float(r), (float(x), float(y))), _OBSTACLE))
        space.add(*shapes)
        self._mover_bodies = []
        for m in self._movers:
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            body.position = tuple(m.at(0.0))
            space.add(body, _typed(pymunk.Circle(body, m.radius), _MOVER))
            self._mover_bodies.append(body)
        for other in (_ROBOT, _OBSTACLE, _WALL, _MOVER):
            space.on_collision(_ROBOT, other, begin=self._on_contact)
        self._space = space
        self._robot_of_shape = {}
        for r in self._robots:
            r.body = None

    def _place(self, robot: int, pose: tuple[float, float, float], dynamic: bool) -> None:
        """Put a robot's disc in the space: dynamic if it runs, kinematic if it only stands."""
        r = self._robots[robot]
        if dynamic:
            body = pymunk.Body(1.0, float("inf"))
        else:
            body = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        body.position = pose[:2]
        body.angle = pose[2]
        shape = _typed(pymunk.Circle(body, self.scenario.robot.radius), _ROBOT)
        self._space.add(body, shape)
        self._robot_of_shape[shape] = robot
        r.body, r.pose = body, pose

    def _retire(self, robot: int) -> None:
        """A robot that finished leaves the arena ('remove') or stays as an obstacle ('park')."""
        r = self._robots[robot]
        r.leaving = False
        if self.scenario.episode.on_finish == "remove":
            self._space.remove(r.body, *r.body.shapes)
            r.body = None
        else:
            _freeze(r.body)

    def _drive(self, body: pymunk.Body, cmd: Cmd | None, dt: float) -> None:
        """Unicycle: turn by the clamped rate over the tick, then move along the new heading."""
        speed = turn = 0.0
        if cmd is not None and cmd.action != NO_ACTION:
            speed = min(max(cmd.speed, 0.0), self.scenario.robot.max_speed)
            turn = min(max(cmd.turn_rate, -self._max_turn), self._max_turn)
        heading = float(wrap_angle(body.angle + turn * dt))
        body.angle = heading
        body.velocity = (speed * math.cos(heading), speed * math.sin(heading))

    def _on_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        """pymunk begin callback: a running robot that touches anything collides (first hit)."""
        a, b = arbiter.shapes
        robot = self._robot_of_shape[a]
        if b.collision_type == _ROBOT:
            other = self._robot_of_shape[b]
            self._hit(robot, other)
            self._hit(other, robot)
        else:
            self._hit(robot, _OTHER_OF_TYPE[b.collision_type])

    def _hit(self, robot: int, other: int) -> None:
        if self._robots[robot].status is Status.RUNNING and robot not in self._hits:
            self._hits[robot] = other

    # --- sensing -----------------------------------------------------------------------------

    def _observe(self, ids: list[int]) -> dict[int, Obs]:
        """Observations of robots `ids` at the current tick, with exact IR readings."""
        if not ids:
            return {}
        rc = self.scenario.robot
        in_arena = [i for i, r in enumerate(self._robots) if r.body is not None]
        index = {robot: k for k, robot in enumerate(ids)}
        robot_discs = [(*self._robots[i].pose[:2], rc.radius) for i in in_arena]
        mover_discs = [
            (*b.position, m.radius) for b, m in zip(self._mover_bodies, self._movers, strict=True)
        ]
        circles = np.concatenate(
            [
                np.array(d, dtype=float).reshape(-1, 3)
                for d in (robot_discs, self._discs, mover_discs)
            ]
        )
        kind = np.full(len(circles), IR_OBSTACLE, dtype=np.int8)
        kind[: len(in_arena)] = IR_ROBOT
        owner = np.full(len(circles), -1)
        owner[: len(in_arena)] = [index.get(i, -1) for i in in_arena]
        poses = np.array([self._robots[i].pose for i in ids], dtype=float)
        kinds, dists = sense(
            poses,
            rc.radius,
            self._sensor_angles,
            self._half_width,
            rc.ir_range,
            circles,
            kind,
            owner,
            self._segments,
        )
        gaps = np.hypot(*(poses[:, None, :2] - poses[None, :, :2]).transpose(2, 0, 1))
        linked = (gaps <= rc.link_range) & ~np.eye(len(ids), dtype=bool)
        obs = {}
        for k, i in enumerate(ids):
            r = self._robots[i]
            obs[i] = Obs(
                tick=self.tick,
                episode=self.episode,
                status=int(r.status),
                x=r.pose[0],
                y=r.pose[1],
                heading=r.pose[2],
                speed=float(np.hypot(*r.body.velocity)) if r.body is not None else 0.0,
                goal_x=r.goal[0],
                goal_y=r.goal[1],
                ir_kind=tuple(kinds[k].tolist()),
                ir_dist=tuple(dists[k].tolist()),
                ir_peers=tuple(ids[j] for j in np.flatnonzero(linked[k]).tolist()),
            )
        return obs


def _typed(shape: pymunk.Shape, collision_type: int) -> pymunk.Shape:
    shape.collision_type = collision_type
    shape.friction = 0.0
    shape.elasticity = 0.0
    return shape


def _freeze(body: pymunk.Body) -> None:
    body.body_type = pymunk.Body.KINEMATIC
    body.velocity = (0.0, 0.0)


def _pose(body: pymunk.Body) -> tuple[float, float, float]:
    return (float(body.position.x), float(body.position.y), float(wrap_angle(body.angle)))


def _box_corners(box: BoxObstacle) -> np.ndarray:
    """The box's four corners, counter-clockwise, in metres."""
    a = math.radians(box.angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.asarray(box.size) / 2
    return np.asarray(box.center, dtype=float) + half @ rot.T
