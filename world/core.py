"""The world as a pure class: pymunk physics, IR sensing and episodes, with no networking.

The world process wraps this class with zenoh; keeping it free of I/O makes every rule of an
episode testable in-process and deterministic for a given RNG seed.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from itertools import chain
from typing import Any

import numpy as np
import pymunk
import pymunk.batch as batch

from swarm import seeding
from swarm.config import CircleObstacle, MovingObstacle, RobotSpec, Scenario
from swarm.geometry import convex_pieces, outline, outline_edges, wrap_angle
from swarm.protocol import (
    EVENT_COLLISION,
    EVENT_REACHED,
    NO_ACTION,
    OTHER_OBSTACLE,
    OTHER_REACHED,
    OTHER_WALL,
    Cmd,
    Hit,
    Obs,
    Outcome,
    State,
    Status,
)
from world import drive
from world.sensors import observe

SUBSTEPS = 2
"""Physics substeps per tick (robots move at most max_speed * tick_s / SUBSTEPS per substep)."""

_ROBOT, _OBSTACLE, _WALL, _MOVER = 1, 2, 3, 4  # pymunk collision types
_OTHER_OF_TYPE = {_OBSTACLE: OTHER_OBSTACLE, _WALL: OTHER_WALL, _MOVER: OTHER_OBSTACLE}
_HIT_OF_TYPE = {_OBSTACLE: Hit.OBSTACLE, _WALL: Hit.WALL, _MOVER: Hit.MOVING_OBSTACLE}
"""`EpisodeRecord.hit` of a contact with a shape of each type other than a robot."""


def _columns(fields: batch.BodyFields, *parts: batch.BodyFields) -> list[int]:
    """Columns of every component of `parts`, in order, in a float record of a batch of `fields`."""
    layout = batch.get_body_layout(fields)
    return [layout[f][0] + k for f in parts for k in range(layout[f][1])]


_RUNNING, _FAILED = int(Status.RUNNING), int(Status.FAILED)
"""Statuses as ints: comparing an array with the IntEnum costs numpy six times as much."""

_F = batch.BodyFields
_READ = _F.BODY_ID | _F.ANGLE | _F.POSITION | _F.VELOCITY
_READ_COLUMNS = np.array(_columns(_READ, _F.ANGLE, _F.POSITION, _F.VELOCITY))
"""angle, x, y, vx, vy of a body read in one batch (a Python access per body costs ~1 us)."""
_WRITE = _F.ANGLE | _F.VELOCITY
_WRITE_COLUMNS = np.array(_columns(_WRITE, _F.ANGLE, _F.VELOCITY))
"""angle, vx, vy of a body written in one batch."""
_WRITE_WIDTH = sum(batch.get_body_layout(_WRITE)[f][1] for f in (_F.ANGLE, _F.VELOCITY))
"""Floats per body in a batch written."""
_ID_BYTES = np.dtype(np.uintp).itemsize
"""Bytes of a body id in a batch read."""
_NO_DISCS = np.empty((0, 3))
"""No moving obstacle's disc (x, y, r), made once: most scenes have none."""


@dataclass
class EpisodeRecord:
    """One robot's outcome in one episode (lengths in metres, ticks of simulated time)."""

    episode: int
    robot: int
    outcome: Outcome
    ticks: int
    """Ticks the robot ran before its episode ended for it."""
    path_length: float
    """Sum of its displacements, m."""
    straight_distance: float
    """|goal - start| of this episode (after jitter), m."""
    hit: Hit | str = ""
    """What a collision was with (a `Hit`: a robot, a static or moving obstacle, a wall); ''
    for other outcomes. The protocol's events say only obstacle or wall; this tells what
    robots run into, the first thing to know when they collide."""
    min_separation: float = 0.0
    """The smallest surface-to-surface distance from the robot to any other body (robot,
    static or moving obstacle, wall) at the ticks it ran, its start included, m; 0 if it
    collided. Exact: how near it came, however far that is (`world.sensors.observe`)."""


@dataclass(frozen=True)
class Commands:
    """Commands as columns, for in-process drivers of large swarms (no Cmd object per robot).

    Each row means what a Cmd with that speed and turn rate means; a running robot without a
    row stands still, as it does without a Cmd.
    """

    robots: np.ndarray
    speed: np.ndarray
    turn_rate: np.ndarray


class Observations(Mapping[int, Obs]):
    """One tick's observations as columns; the Obs of a robot is built when it is looked up.

    At thousands of robots building every frozen Obs costs more than the whole tick, so
    in-process drivers read the columns (rows in robot id order) and the world node builds each
    Obs as it publishes it.
    """

    def __init__(
        self,
        tick: int,
        episode: int,
        robots: np.ndarray,
        status: np.ndarray,
        pose: np.ndarray,
        speed: np.ndarray,
        goal: np.ndarray,
        ir_kind: np.ndarray,
        ir_dist: np.ndarray,
        peers: tuple[np.ndarray, np.ndarray],
    ) -> None:
        self.tick, self.episode = tick, episode
        self.robots, self.status = robots, status
        self.pose, self.speed, self.goal = pose, speed, goal
        self.ir_kind, self.ir_dist = ir_kind, ir_dist
        self._ids: list[int] = robots.tolist()
        self._peers = peers
        self._lists: tuple[list[Any], ...] | None = None

    def __getitem__(self, robot: int) -> Obs:
        k = bisect_left(self._ids, robot)
        if k == len(self._ids) or self._ids[k] != robot:
            raise KeyError(robot)
        status, pose, speed, goal, ir_kind, ir_dist, peer_start, peer_ids = self._rows()
        return Obs(
            self.tick,
            self.episode,
            status[k],
            *pose[k],
            speed[k],
            *goal[k],
            tuple(ir_kind[k]),
            tuple(ir_dist[k]),
            tuple(peer_ids[peer_start[k] : peer_start[k + 1]]),
        )

    def _rows(self) -> tuple[list[Any], ...]:
        """The columns as lists, made once: converting row by row costs more than an Obs."""
        if self._lists is None:
            columns = (self.status, self.pose, self.speed, self.goal, self.ir_kind, self.ir_dist)
            self._lists = tuple(a.tolist() for a in (*columns, *self._peers))
        return self._lists

    def __contains__(self, robot: object) -> bool:
        if not isinstance(robot, int):
            return False
        k = bisect_left(self._ids, robot)
        return k < len(self._ids) and self._ids[k] == robot

    def __iter__(self) -> Iterator[int]:
        return iter(self._ids)

    def __len__(self) -> int:
        return len(self._ids)

    def __repr__(self) -> str:
        return f"Observations({dict(self)!r})"

    def sensed(self) -> tuple[tuple[Any, ...], ...]:
        """The columns of `State.sensed`, `goal`, `ir_kind`, `ir_dist` and `links`: the links
        are pairs (a, b) of a robot here and one in its IR range, two robots here once (a < b).
        Plain lists: numpy's set operations cost more than the whole State at tens of robots."""
        _, _, _, goal, ir_kind, ir_dist, peer_start, peer_ids = self._rows()
        here = set(self._ids)
        links: list[int] = []
        for k, a in enumerate(self._ids):
            for b in peer_ids[peer_start[k] : peer_start[k + 1]]:
                if b > a or b not in here:
                    links += (a, b)
        flat = (tuple(chain.from_iterable(c)) for c in (goal, ir_kind, ir_dist))
        return (tuple(self._ids), *flat, tuple(links))


@dataclass
class StepResult:
    """What one reset() or step() produced."""

    obs: Observations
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
    start: tuple[float, float] = (0.0, 0.0)
    took_part: bool = False
    outcome: Status | None = None
    hit: str = ""
    """`EpisodeRecord.hit` of its last collision."""


class Mover:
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

    Per-robot state that every tick touches (status, pose, goal, tick and path counters) lives
    in numpy arrays indexed by robot id, and bodies are read and written through pymunk's
    batch API: a tick driven by `Commands` has no Python loop over robots.
    """

    @classmethod
    def for_scenario(cls, scenario: Scenario) -> World:
        """The world of `scenario`, drawing from its seed's world stream (`swarm.seeding`)."""
        return cls(scenario, seeding.world(scenario.seed))

    def __init__(self, scenario: Scenario, rng: np.random.Generator) -> None:
        self.scenario = scenario
        self.rng = rng
        self.tick = -1
        self.episode = -1
        self.records: list[EpisodeRecord] = []
        self._robots = [_Robot(spec) for spec in scenario.robots]
        n = len(self._robots)
        self._status = np.full(n, int(Status.ABSENT), dtype=np.int8)
        self._pose = np.zeros((n, 3))
        self._goal = np.zeros((n, 2))
        self._ticks = np.zeros(n, dtype=np.int64)
        self._path = np.zeros(n)
        self._min_sep = np.full(n, np.inf)
        """`EpisodeRecord.min_separation` of each robot's episode so far."""
        self._in_arena = np.zeros(n, dtype=bool)
        self._leaving: list[int] = []
        """Robots that finished at this tick; parked or removed when the next step begins."""
        self._movers = [Mover(m) for m in scenario.moving_obstacles]
        self._discs = np.array(
            [(*o.center, o.radius) for o in scenario.obstacles if isinstance(o, CircleObstacle)],
            dtype=float,
        ).reshape(-1, 3)
        outlines = [outline(o) for o in scenario.obstacles if not isinstance(o, CircleObstacle)]
        self._pieces = [piece for c in outlines for piece in convex_pieces(c)]
        """The convex polygons the boxes, segments and polygons are made of (pymunk's Poly is
        convex)."""
        w, h = scenario.arena.width, scenario.arena.height
        self._walls = [((0, 0), (w, 0)), ((w, 0), (w, h)), ((w, h), (0, h)), ((0, h), (0, 0))]
        # What the IR senses of them: the outlines' edges (a piece's inner edges are not there).
        self._segments = np.concatenate(
            [np.array([(*a, *b) for a, b in self._walls], dtype=float)]
            + [outline_edges(c) for c in outlines]
        )
        self._edges = _off_walls(self._segments, w, h)
        """The segments not along the arena's walls (`world.sensors.observe` measures those as a
        box)."""
        r = scenario.robot
        self._sensor_angles = np.radians(np.asarray(r.sensor_angles_deg, dtype=float))
        self._half_width = math.radians(r.sensor_half_width_deg)
        self._max_turn = r.turn_limit
        self._space = pymunk.Space()
        self._mover_bodies: list[pymunk.Body] = []
        self._robot_of_shape: dict[pymunk.Shape, int] = {}
        self._robot_of_body: dict[int, int] = {}
        """pymunk body id -> robot id, for the batch records."""
        self._body_rows: tuple[bytes, np.ndarray] | None = None
        """The body ids of the last batch read, in pymunk's order, and each robot's record; None
        once bodies were added or removed (a new body may reuse a freed one's id)."""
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
        if robot in self._leaving:
            self._leaving.remove(robot)
            self._retire(robot)
        if self._status[robot] == Status.RUNNING:
            r.outcome = Status.FAILED
        self._status[robot] = Status.FAILED
        if r.body is not None:
            _freeze(r.body)

    def status(self, robot: int) -> Status:
        self._robot(robot)
        return Status(int(self._status[robot]))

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
        frozen = (self._status == _FAILED) & self._in_arena
        self._build_space()
        self._leaving = []
        self._min_sep[:] = np.inf
        for i, (r, (sx, sy, gx, gy, dh)) in enumerate(zip(self._robots, jitter, strict=True)):
            start = (
                float(np.clip(r.spec.start[0] + sx, radius, w - radius)),
                float(np.clip(r.spec.start[1] + sy, radius, h - radius)),
            )
            goal = (
                float(np.clip(r.spec.goal[0] + gx, 0.0, w)),
                float(np.clip(r.spec.goal[1] + gy, 0.0, h)),
            )
            self._goal[i] = goal
            if r.spec.heading_deg is None:
                heading = math.atan2(goal[1] - start[1], goal[0] - start[0])
            else:
                heading = math.radians(r.spec.heading_deg)
            r.took_part = r.joined
            if r.joined:
                self._status[i], r.outcome = Status.RUNNING, None
                r.start, self._ticks[i], self._path[i] = start, 0, 0.0
                self._place(i, (*start, float(wrap_angle(heading + dh))), dynamic=True)
            elif frozen[i]:
                self._place(i, tuple(self._pose[i].tolist()), dynamic=False)
            elif self._status[i] != Status.FAILED:
                self._status[i] = Status.ABSENT
                self._place(i, (*start, float(wrap_angle(heading + dh))), dynamic=False)
        running = (self._status == _RUNNING).nonzero()[0]
        return StepResult(self._observe(running, np.zeros(len(running))), [], False)

    def step(self, commands: Mapping[int, Cmd] | Commands) -> StepResult:
        """Advance one tick: apply the running robots' commands, move, detect contacts and goals."""
        if self._over:
            raise RuntimeError("no episode in progress: call reset() first")
        self.tick += 1
        dt = self.scenario.clock.tick_s
        for i in sorted(self._leaving):
            self._retire(i)
        self._leaving = []
        # `nonzero` rather than np.flatnonzero, a Python wrapper round it: a tick of a few
        # robots is mostly the cost of calls.
        running = (self._status == _RUNNING).nonzero()[0]
        t_next = (self.tick - self._episode_start) * dt
        targets = [m.at(t_next) for m in self._movers]
        for body, target in zip(self._mover_bodies, targets, strict=True):
            body.velocity = tuple((target - np.array(body.position)) / dt)
        self._drive(running, commands, dt)

        self._hits = {}
        for _ in range(SUBSTEPS):
            self._space.step(dt / SUBSTEPS)
        for body, target in zip(self._mover_bodies, targets, strict=True):
            body.position = tuple(target)

        records, row = self._read_bodies()
        near, speed = drive.advance(
            records,
            _READ_COLUMNS,
            row,
            running,
            self._pose,
            self._ticks,
            self._path,
            self._goal,
            self.scenario.episode.goal_tolerance,
        )
        events: list[tuple[int, int, int]] = []
        for i in sorted({*self._hits, *running[near].tolist()}):
            if i in self._hits:
                self._status[i] = Status.COLLISION
                events.append((EVENT_COLLISION, i, self._hits[i]))
            else:
                self._status[i] = Status.REACHED
                events.append((EVENT_REACHED, i, OTHER_REACHED))
            self._robots[i].outcome = Status(int(self._status[i]))
            self._leaving.append(i)

        still = running[self._status[running] == _RUNNING]
        truncated = self.tick - self._episode_start >= self.scenario.episode.max_ticks
        self._over = not len(still) or truncated
        if self._over:
            self._status[still] = Status.TIMEOUT
            for i in still.tolist():
                self._robots[i].outcome = Status.TIMEOUT
        result = StepResult(self._observe(running, speed), events, self._over)
        if self._over:
            self._record()
        return result

    def state(
        self,
        events: list[tuple[int, int, int]],
        sensed: Observations | None = None,
        late: Iterable[int] = (),
    ) -> State:
        """The protocol State of the current tick: robots in the arena, movers, the given events,
        what the robots of `sensed` (this tick's observations) sense, the robots `late`."""
        ids = self._in_arena.nonzero()[0]
        x, y, heading = self._pose[ids].T.tolist()
        return State(
            self.tick,
            self.episode,
            tuple(ids.tolist()),
            tuple(x),
            tuple(y),
            tuple(heading),
            tuple(self._status[ids].tolist()),
            tuple(float(v) for b in self._mover_bodies for v in b.position),
            tuple((int(k), int(a), int(b)) for k, a, b in events),
            *(((),) * 5 if sensed is None else sensed.sensed()),
            tuple(sorted(late)),
        )

    def _record(self) -> None:
        for i, r in enumerate(self._robots):
            if r.took_part:
                self.records.append(
                    EpisodeRecord(
                        episode=self.episode,
                        robot=i,
                        outcome=r.outcome.outcome,
                        ticks=int(self._ticks[i]),
                        path_length=float(self._path[i]),
                        straight_distance=math.dist(r.start, tuple(self._goal[i].tolist())),
                        hit=r.hit if r.outcome == Status.COLLISION else "",
                        min_separation=(
                            0.0 if r.outcome == Status.COLLISION else float(self._min_sep[i])
                        ),
                    )
                )

    # --- physics -----------------------------------------------------------------------------

    def _build_space(self) -> None:
        """A fresh space per episode: static geometry, movers at their first waypoint, handlers."""
        space = new_space(self.scenario)
        static = space.static_body
        shapes: list[pymunk.Shape] = []
        for a, b in self._walls:
            shapes.append(_typed(pymunk.Segment(static, a, b, 0.0), _WALL))
        for corners in self._pieces:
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
        self._robot_of_body = {b.id: -1 for b in self._mover_bodies}
        self._body_rows = None
        self._in_arena[:] = False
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
        self._robot_of_body[body.id] = robot
        self._body_rows = None
        r.body = body
        self._pose[robot] = pose
        self._in_arena[robot] = True

    def _retire(self, robot: int) -> None:
        """A robot that finished leaves the arena ('remove') or stays as an obstacle ('park')."""
        r = self._robots[robot]
        if self.scenario.episode.on_finish == "remove":
            self._space.remove(r.body, *r.body.shapes)
            del self._robot_of_body[r.body.id]
            self._body_rows = None
            self._in_arena[robot] = False
            r.body = None
        else:
            _freeze(r.body)

    def _read_bodies(self) -> tuple[np.ndarray, np.ndarray]:
        """Every body's batch record (`_READ_COLUMNS` are its angle, x, y, vx, vy), and the
        record of each robot in the arena (-1 if none).

        Records come in pymunk's own order (which adding, removing and freezing bodies
        changes), so they are matched to robots by body id whenever the ids differ from the
        last read's.
        """
        buffer = batch.Buffer()
        batch.get_space_bodies(self._space, _READ, buffer)
        ids = bytes(buffer.int_buf())
        records = np.frombuffer(buffer.float_buf()).reshape(len(ids) // _ID_BYTES, -1)
        if self._body_rows is None or self._body_rows[0] != ids:
            read = np.frombuffer(ids, dtype=np.uintp)
            known = np.fromiter(self._robot_of_body, dtype=np.uintp, count=len(self._robot_of_body))
            robots = np.fromiter(self._robot_of_body.values(), dtype=np.intp, count=len(known))
            order = np.argsort(known)
            known, robots = np.append(known[order], 0), np.append(robots[order], -1)
            at = np.searchsorted(known[:-1], read)  # ids not known (the static body): robot -1
            robot = np.where(known[at] == read, robots[at], -1)
            row = np.full(len(self._robots), -1, dtype=np.intp)
            row[robot[robot >= 0]] = np.flatnonzero(robot >= 0)
            self._body_rows = ids, row
        return records, self._body_rows[1]

    def _drive(
        self, running: np.ndarray, commands: Mapping[int, Cmd] | Commands, dt: float
    ) -> None:
        """Unicycle: turn by the clamped rate over the tick, then move along the new heading."""
        speed, turn = np.zeros(len(self._robots)), np.zeros(len(self._robots))
        if isinstance(commands, Commands):
            speed[commands.robots], turn[commands.robots] = commands.speed, commands.turn_rate
        else:
            for i in running.tolist():
                cmd = commands.get(i)
                if cmd is not None and cmd.action != NO_ACTION:
                    speed[i], turn[i] = cmd.speed, cmd.turn_rate
        records, row = self._read_bodies()
        buffer = batch.Buffer()
        buffer.set_float_buf(
            drive.command(
                records,
                _READ_COLUMNS,
                row,
                running,
                speed,
                turn,
                self.scenario.robot.max_speed,
                self._max_turn,
                dt,
                _WRITE_COLUMNS,
                _WRITE_WIDTH,
            )
        )
        batch.set_space_bodies(self._space, _WRITE, buffer)

    def _on_contact(self, arbiter: pymunk.Arbiter, space: pymunk.Space, data: object) -> None:
        """pymunk begin callback: a running robot that touches anything collides (first hit)."""
        a, b = arbiter.shapes
        robot = self._robot_of_shape[a]
        if b.collision_type == _ROBOT:
            other = self._robot_of_shape[b]
            self._hit(robot, other, Hit.ROBOT)
            self._hit(other, robot, Hit.ROBOT)
        else:
            self._hit(robot, _OTHER_OF_TYPE[b.collision_type], _HIT_OF_TYPE[b.collision_type])

    def _hit(self, robot: int, other: int, what: str) -> None:
        if self._status[robot] == Status.RUNNING and robot not in self._hits:
            self._hits[robot] = other
            self._robots[robot].hit = what

    # --- sensing -----------------------------------------------------------------------------

    def _observe(self, ids: np.ndarray, speed: np.ndarray) -> Observations:
        """Observations of robots `ids` (ascending) at the current tick, with exact IR readings."""
        rc = self.scenario.robot
        movers = [
            (*b.position, m.radius) for b, m in zip(self._mover_bodies, self._movers, strict=True)
        ]
        circles, kind, owner = drive.circles(
            self._pose,
            self._in_arena.nonzero()[0],
            ids,
            rc.radius,
            self._discs,
            np.array(movers, dtype=float).reshape(-1, 3) if movers else _NO_DISCS,
        )
        poses = self._pose[ids]
        arena = self.scenario.arena
        kinds, dists, self._min_sep[ids], start, peers = observe(
            poses,
            rc.radius,
            self._sensor_angles,
            self._half_width,
            rc.ir_range,
            rc.link_range,
            circles,
            kind,
            owner,
            self._segments,
            self._edges,
            (arena.width, arena.height),
            self._min_sep[ids],
        )
        return Observations(
            self.tick,
            self.episode,
            ids,
            self._status[ids],
            poses,
            speed,
            self._goal[ids],
            kinds,
            dists,
            (start, ids[peers]),
        )


def _off_walls(segments: np.ndarray, width: float, height: float) -> np.ndarray:
    """The segments that do not lie along a wall of the arena: a point in the arena is never
    nearer to one that does than to the wall itself."""
    x1, y1, x2, y2 = segments.T
    along_x = (x1 == x2) & ((x1 == 0) | (x1 == width))
    along_y = (y1 == y2) & ((y1 == 0) | (y1 == height))
    return segments[~(along_x | along_y)]


def new_space(scenario: Scenario) -> pymunk.Space:
    """An empty pymunk space set up as the world's.

    A spatial hash with cells of 7.5 robot radii steps 10,000 robots in about 2/3 of the time of
    pymunk's default tree (of 4, 5, 7.5 and 10 radii, 7.5 was fastest), and gives the same
    trajectories on the shipped scenarios.
    """
    space = pymunk.Space()
    space.use_spatial_hash(7.5 * scenario.robot.radius, 2 * scenario.n_robots + 100)
    return space


def _typed(shape: pymunk.Shape, collision_type: int) -> pymunk.Shape:
    shape.collision_type = collision_type
    shape.friction = 0.0
    shape.elasticity = 0.0
    return shape


def _freeze(body: pymunk.Body) -> None:
    body.body_type = pymunk.Body.KINEMATIC
    body.velocity = (0.0, 0.0)
