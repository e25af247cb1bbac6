"""Scenario configuration: typed dataclasses loaded from TOML with errors that name the field.

Every number of the method is a default here, so a scenario file only states what it changes.
The same loader rebuilds a scenario from the dict the world serves on its config key, so
robots and the Q service run on exactly the world's configuration.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib.util import find_spec
from pathlib import Path
from typing import Any, Literal

import numpy as np

from swarm import formations, seeding

Vec2 = tuple[float, float]


MAX_POLICY_NEIGHBOURS = 16
"""The most heard robots a policy's observation may hold (`learning.policy_neighbours`)."""
SECTIONS = ("arena", "robot", "learning", "map", "clock", "episode", "run")
"""The scenario's tables of settings (what `--set SECTION.FIELD=VALUE` may change)."""


EncoderName = Literal[
    "paper",
    "goal",
    "bands",
    "kind",
    "kind_bands",
    "kind_side",
    "motion",
    "motion_goal",
    "kind_ttc",
    "tiles",
]
"""The state encoders a scenario may name (`swarm.encoders.ENCODERS` holds one of each)."""
ActionName = Literal["ignore", "follow", "turn_l", "turn_r", "stop", "avoid", "orca"]
"""The actions a learner may be given (`swarm.protocol.Action`; robots/learner.py moves by them)."""
PAPER_ACTIONS: tuple[ActionName, ...] = ("ignore", "follow", "turn_l", "turn_r")
"""The paper's four actions, in the columns the paper's table has."""


class ConfigError(ValueError):
    """A scenario or config value is wrong; the message names the source, the field and why."""


@dataclass(frozen=True)
class ArenaConfig:
    """The rectangular arena, walled on all four sides, with its lower-left corner at (0, 0)."""

    width: float = 4.0
    """Arena width in metres."""
    height: float = 4.0
    """Arena height in metres."""


@dataclass(frozen=True)
class RobotConfig:
    """The robot body, its five IR sensors and how each action moves it (unicycle kinematics)."""

    radius: float = 0.1
    """Body radius in metres."""
    max_speed: float = 0.5
    """Speed of Ignore (full speed towards the goal) in m/s."""
    follow_speed_factor: float = 0.5
    """Follow moves towards the goal at this fraction of max_speed."""
    turn_speed_factor: float = 0.5
    """TurnL/TurnR move at this fraction of max_speed while turning."""
    turn_rate_deg_s: float = 180.0
    """TurnL/TurnR turn rate in degrees per second (relative to the robot's own heading)."""
    max_turn_rate_deg_s: float = 360.0
    """Largest turn rate Ignore and Follow may use to face the goal, in degrees per second."""
    sensor_angles_deg: tuple[float, ...] = (90.0, 45.0, 0.0, -45.0, -90.0)
    """Direction of each IR sector relative to the heading, degrees, counter-clockwise positive."""
    sensor_half_width_deg: float = 22.5
    """Half the opening angle of each IR sector, in degrees."""
    ir_range: float = 0.5
    """IR sensing and link range in metres, measured from the robot's edge."""

    @property
    def turn_limit(self) -> float:
        """The largest turn rate the world carries out, whatever the command, in rad/s."""
        return math.radians(max(self.turn_rate_deg_s, self.max_turn_rate_deg_s))

    @property
    def link_range(self) -> float:
        """Centre-to-centre distance within which two robots' IR links hear each other."""
        return self.ir_range + 2 * self.radius


@dataclass(frozen=True)
class LearningConfig:
    """Watkins Q-learning with the paper's parameters and rewards, and how the table is shared."""

    alpha: float = 0.4
    """Learning rate: the step size of every update (`alpha_schedule = "constant"`, the paper),
    or the first one of each (state, action) (`"visits"`)."""
    alpha_schedule: Literal["constant", "visits"] = "constant"
    """The step size of an update of (s, a): `alpha` always, or, by the visit count n of
    (s, a) in the table before it, max(`alpha_min`, `alpha` * (1 + n) ** -`alpha_decay`), so
    that a value settles on the mean of its returns instead of following the last few. The
    Q service counts a table's visits over every robot that updates it; a robot's local
    update counts its own (swarm/qlearning.py `StepSize`)."""
    alpha_decay: float = 0.6
    """alpha_schedule = "visits": the exponent omega (0.5 < omega <= 1 averages without
    forgetting; smaller forgets sooner)."""
    alpha_min: float = 0.02
    """alpha_schedule = "visits": the smallest step size (a floor, so values still track a
    table that its neighbours' change)."""
    alpha_floor: Literal["table", "robot"] = "table"
    """alpha_schedule = "visits": whom `alpha_min` is for. "table": it bounds every update of
    the Q service's table. "robot": the Q service divides it by the robots whose batches go
    into that table (all of them for a shared table, one for an independent one), so that per
    episode a shared table moves no further than one robot's own would: at the floor a value
    a robot meets once an episode remembers about 1 / alpha_min episodes of all N robots, not
    1 / (N alpha_min). A robot's own updates of its replica count one robot and keep
    `alpha_min`."""
    gamma: float = 0.9
    """Discount factor."""
    epsilon: float = 0.125
    """Exploration ratio of the epsilon-greedy policy."""
    reward_reached: float = 2.0
    """Reward on reaching the target."""
    reward_away: float = -0.1
    """Reward for a step that increases the distance to the target."""
    reward_collision: float = -5.0
    """Reward on a collision."""
    encoder: EncoderName = "paper"
    """State encoder name (swarm.encoders implements each); 'paper' is the 5-bit occupancy
    pattern. "tiles" is not a table but linear Q over tile coding of the distances read and the
    goal bearing (`tilings`, `tile_bins`)."""
    tilings: int = 8
    """encoder = "tiles": overlapping tilings, each offset by 1 / tilings of a tile (1 to 16)."""
    tile_bins: int = 4
    """encoder = "tiles": tiles of one tiling across the IR range (1 to 8); the goal bearing
    gets twice as many round the circle."""
    actions: tuple[ActionName, ...] = PAPER_ACTIONS
    """The table's columns, in order: the actions the learner chooses among (a command's
    `action` is its column). The paper's four, or a study's set: "stop" stands still (a yield),
    "avoid" heads for the goal by the velocity of least cost against what the robot senses and
    hears (robots/avoidance.py; PROTOCOL.md defines it), "orca" by ORCA from the same (RVO2,
    the `baselines` extra); a set of one is that action as a fixed controller."""
    initial_q: float = 0.0
    """Every table entry's value before its first update (0: the paper). With the paper's
    rewards, mostly 0 or below, zeros make every action not tried yet look better than one
    tried: the greedy choice leaves the first column at its first bad outcome. A value below
    what acting earns, such as reward_away / (1 - gamma) = -1 (moving away for ever), keeps
    the first column until the table learns better of another (pessimistic initial values)."""
    sharing: Literal["shared", "independent"] = "shared"
    """One score base for all robots, or one table per robot (the no-sharing baseline)."""
    action_ticks: int = 1
    """Ticks an action is held before the next decision (1: decide every tick, as the paper)."""
    free_space: Literal["learn", "forward"] = "learn"
    """Where no IR sector senses anything: choose by the table like anywhere else ("learn"), or
    take the paper's Forward behaviour (Ignore, no exploration), so that the table decides only
    in situations the sensors recognise ("forward")."""
    epsilon_decay_episodes: int = 0
    """Exploration decays linearly from `epsilon` to `epsilon_final` over this many of the
    robot's episodes (0: constant `epsilon`, as the paper)."""
    epsilon_final: float = 0.0
    """Exploration ratio at the end of the decay."""
    frozen: bool = False
    """Greedy evaluation: epsilon 0, the replica never changes and no transition is sent."""
    policy_neighbours: int = 0
    """How many of the robots it hears over its IR links, nearest first, a policy's observation
    holds besides the robot's own (`--policy` and lab/envs.py; docs/ENVIRONMENTS.md), five
    values each; 0: none. The table's encoder does not read it."""
    merge: Literal["q_learning", "td_delta", "average"] = "q_learning"
    """How the Q service merges: it applies each transition's Q-learning update itself, in
    arrival order (one table updated by all); it adds the TD deltas robots computed on their own,
    possibly stale, replicas (Hogwild-like); or it averages the robots' own tables every
    `average_ticks` (federated)."""
    average_ticks: int = 100
    """merge = "average": ticks between two averagings of the robots' tables."""
    update_loss: float = 0.0
    """Probability that an update batch is lost on its way to the Q service (emulated by the
    robot from a seeded stream of its own, and counted; in lockstep the tick still closes)."""
    local_updates: bool = True
    """Robots also apply their own transitions to their replica at once (the server stays authoritative)."""
    sync_delay_ticks: int = 0
    """Lockstep: a robot acting at tick t uses the table merged up to tick t-1-sync_delay_ticks."""
    sync_jitter_ticks: int = 0
    """Lockstep: each tick's merge reaches a robot a further 0..this many ticks late (uniform,
    from the robot's own seeded stream), in order: a later merge never overtakes an earlier one."""
    batch_ticks: int = 4
    """Realtime: a robot sends its transitions to the Q service every this many ticks, and when
    its episode ends (lockstep: one batch per tick)."""
    publish_hz: float = 20.0
    """Realtime: rate at which the Q service publishes table changes."""
    checkpoint_s: float = 1.0
    """Seconds between checkpoints of the Q service; robots keep their batches for a resend
    until a checkpoint holds them."""
    max_unacked: int = 4096
    """Update batches a robot keeps for resending until the Q service acknowledges them."""

    @property
    def rewards(self) -> frozenset[tuple[float, bool]]:
        """Every (reward, terminal) a transition of the robots' learner can carry: a terminal
        one the collision's or the target's reward, any other the step's (away, or 0)."""
        return frozenset(
            {
                (self.reward_collision, True),
                (self.reward_reached, True),
                (self.reward_away, False),
                (0.0, False),
            }
        )

    @property
    def value_bounds(self) -> tuple[float, float]:
        """Bounds no Q-value of these rewards can leave: reward bounds / (1 - gamma)."""
        low, high = self.reward_bounds
        k = 1.0 / (1.0 - self.gamma)
        return min(0.0, low * k), max(0.0, high * k)

    @property
    def n_actions(self) -> int:
        """Columns of the table: one per action of `actions`."""
        return len(self.actions)

    @property
    def reward_bounds(self) -> tuple[float, float]:
        """The smallest and largest reward of one step (0 included: a step may earn nothing)."""
        rewards = (self.reward_collision, self.reward_away, self.reward_reached, 0.0)
        return min(rewards), max(rewards)


TILE_ROWS_MAX = 1 << 20
"""The most rows `encoder = "tiles"` may make (a Delta numbers rows in 32 bits; each robot
holds the whole table)."""


def tile_sizes(n_sectors: int, tilings: int, bins: int) -> tuple[int, int]:
    """`encoder = "tiles"`: its states and its table's rows for `n_sectors` IR sectors
    (swarm/encoders.py `TileEncoder` says what they are)."""
    levels = bins * tilings
    n_states = levels**n_sectors * 4**n_sectors * 2 * levels
    n_rows = tilings * n_sectors * (bins + 1) * 4 * 2 * bins + 4**n_sectors * 4
    return n_states, n_rows


@dataclass(frozen=True)
class MapConfig:
    """The robot's own occupancy map, built from its IR readings and its pose, and the way round
    it plans on it (robots/mapping.py). Off by default: the paper's robots head for the goal."""

    memory: Literal["off", "episode", "kept"] = "off"
    """"off": Ignore and Follow head for the goal. "episode": the robot maps what its sensors
    read and heads for a point `lookahead` m along the shortest way to the goal on its map (a
    sub-goal); the map starts empty at each of its episodes. "kept": the same map is kept
    across its episodes, as a real robot remembers a place."""
    cell: float = 0.1
    """Side of a map cell, m."""
    margin: float = 1.5
    """The map covers the box of the episode's start and goal widened by this much on every
    side, m (with "kept", the union of every episode's box)."""
    clearance: float = 0.1
    """The way round keeps the robot's edge this far from every mapped obstacle, m."""
    lookahead: float = 0.4
    """How far along the way round the sub-goal lies, m."""
    hit_arc: float = 1.0
    """The middle fraction of a sector's cone whose cells at the reading's distance gain an
    obstacle's evidence: 1, the whole arc (the sonar model); less, a narrower beam, so that a
    small obstacle read at the cone's width is not mapped that wide (the cone before the reading
    is cleared whole either way)."""
    no_way: Literal["goal", "nearest"] = "goal"
    """What the robot does when no cell near it has a way to the goal on its map (it stands
    within an obstacle widened by its radius and `clearance`, or its goal does, or its map
    walls it in): "goal" heads for the cell of least way plus straight step to it, which is
    the goal's own, straight through what lies between; "nearest" looks for the way again
    without the clearance (the robot's radius only), and if there is still none near it heads
    for the nearest cells that have one (out of the widened obstacle first)."""
    progress: Literal["straight", "path"] = "path"
    """What the away reward measures with a map: the straight distance to the goal (as without
    a map), or the length of the way round on the robot's map, both ends on the current map."""


@dataclass(frozen=True)
class ClockConfig:
    """How simulated time advances: lockstep (barrier per tick) or realtime (fixed rate)."""

    mode: Literal["lockstep", "realtime"] = "lockstep"
    """'lockstep' waits for every live robot each tick; 'realtime' ticks at a fixed rate."""
    tick_s: float = 0.05
    """Simulated seconds per tick; in realtime mode also the wall-clock period (20 Hz)."""
    cmd_timeout_s: float = 2.0
    """Lockstep: how long the world waits for a robot's command before counting it late."""
    cmd_max_age_s: float = 0.25
    """Realtime: a robot whose last command is older than this stops."""
    q_wait_s: float = 2.0
    """Lockstep: how long a robot waits for the table version it must act on."""
    merge_timeout_s: float = 2.0
    """Lockstep: how long the Q service waits for every robot's updates of a tick."""
    start_timeout_s: float = 60.0
    """How long the world waits for all robots and the Q service before the first tick."""
    robot_priority: Literal["auto", "low", "normal"] = "auto"
    """How a robot process shares the host's CPU with the world, the Q service and the router:
    "low" runs it at the lowest priority (nice 19), so that the world's clock waits less
    behind a hundred robots acting at once (docs/PERFORMANCE.md); "normal" as they do;
    "auto": low in realtime, normal in lockstep (where the world waits for every robot anyway,
    and a viewer beside the run would take the robots' CPU)."""

    @property
    def robots_yield(self) -> bool:
        """Whether robot processes run at low priority (`robot_priority`)."""
        if self.robot_priority == "auto":
            return self.mode == "realtime"
        return self.robot_priority == "low"


@dataclass(frozen=True)
class EpisodeConfig:
    """What ends an episode, and how it starts."""

    max_ticks: int = 400
    """Ticks after which unfinished robots are truncated (outcome: timeout)."""
    goal_tolerance: float = 0.1
    """A robot reaches its target when its centre is this close to it, in metres."""
    on_finish: Literal["remove", "park"] = "remove"
    """A robot that reached its target or collided leaves the arena, or parks as an obstacle."""
    start_jitter: float = 0.0
    """Uniform jitter in metres added to starts and goals at each episode (world RNG)."""
    heading_jitter_deg: float = 0.0
    """Uniform jitter in degrees added to the start heading at each episode (world RNG)."""


@dataclass(frozen=True)
class RunConfig:
    """When a run stops (the `swarm up` defaults; 0 means no limit)."""

    episodes: int = 600
    """Stop after this many episodes."""
    ticks: int = 0
    """Stop after this many ticks."""


@dataclass(frozen=True)
class RobotSpec:
    """One robot's start and goal, in metres, and its start heading in degrees."""

    start: Vec2
    """Start position (x, y) in metres."""
    goal: Vec2
    """Target position (x, y) in metres."""
    heading_deg: float | None = None
    """Start heading in degrees; by default the robot faces its goal."""


@dataclass(frozen=True)
class CircleObstacle:
    """A static disc."""

    center: Vec2
    """Centre (x, y) in metres."""
    radius: float
    """Radius in metres."""


@dataclass(frozen=True)
class BoxObstacle:
    """A static rectangle."""

    center: Vec2
    """Centre (x, y) in metres."""
    size: Vec2
    """Width and height in metres."""
    angle_deg: float = 0.0
    """Rotation in degrees, counter-clockwise."""


@dataclass(frozen=True)
class SegmentObstacle:
    """A straight wall: the rectangle `thickness` wide whose midline runs from `start` to `end`,
    its ends cut square at those two points (two walls that share an end leave a notch outside
    their corner: run one on by half a thickness, or make the corner one polygon)."""

    start: Vec2
    """One end of the wall's midline (x, y) in metres."""
    end: Vec2
    """The other end of the midline (x, y) in metres."""
    thickness: float
    """Width of the wall in metres, half of it either side of the midline."""

    @property
    def corners(self) -> tuple[Vec2, Vec2, Vec2, Vec2]:
        """The wall's rectangle, counter-clockwise from the right of `start` (facing `end`).

        Here and not in swarm.geometry (which imports this module), for the arena check."""
        (x0, y0), (x1, y1) = self.start, self.end
        length = math.hypot(x1 - x0, y1 - y0)
        nx, ny = (y0 - y1) / length * self.thickness / 2, (x1 - x0) / length * self.thickness / 2
        return (x0 - nx, y0 - ny), (x1 - nx, y1 - ny), (x1 + nx, y1 + ny), (x0 + nx, y0 + ny)


@dataclass(frozen=True)
class PolygonObstacle:
    """A static simple polygon, convex or not: no two edges meet but neighbours, at their shared
    point (the world splits a non-convex one into triangles; sensing and ORCA take its outline)."""

    points: tuple[Vec2, ...]
    """Its vertices (x, y) in metres, in order round it, either way round; at least 3."""

    @property
    def area(self) -> float:
        """Its signed area in square metres: positive if `points` go counter-clockwise."""
        p = np.asarray(self.points, dtype=float).reshape(-1, 2)
        q = np.roll(p, -1, axis=0)
        return float(np.sum(p[:, 0] * q[:, 1] - q[:, 0] * p[:, 1]) / 2)


Obstacle = CircleObstacle | BoxObstacle | SegmentObstacle | PolygonObstacle
"""A static obstacle of a scenario (its `[[obstacles]]`)."""

OBSTACLE_KINDS: dict[str, type[Obstacle]] = {
    "circle": CircleObstacle,
    "box": BoxObstacle,
    "segment": SegmentObstacle,
    "polygon": PolygonObstacle,
}
"""Each `kind` an `[[obstacles]]` table may name, and what it makes."""

MIN_POLYGON_AREA = 1e-6
"""A polygon must enclose at least this many square metres (1 mm²): less is a line or a point."""


@dataclass(frozen=True)
class MovingObstacle:
    """A disc that moves back and forth along its waypoints at constant speed (kinematic)."""

    radius: float
    """Radius in metres."""
    waypoints: tuple[Vec2, ...]
    """Points (x, y) in metres visited in order, then in reverse."""
    speed: float
    """Speed in m/s."""


@dataclass(frozen=True)
class RandomRobots:
    """N robots with random starts and goals, drawn from the scenario seed."""

    count: int
    """Number of robots."""
    min_separation: float = 0.4
    """Smallest distance between any two starts (and any two goals) in metres."""
    min_travel: float = 1.0
    """Smallest distance between a robot's start and its goal in metres."""


@dataclass(frozen=True)
class Scenario:
    """A complete swarm: arena, robots, obstacles, learning, clock and episode rules."""

    name: str
    """Short name, used in run directory names."""
    description: str = ""
    """What the scenario reproduces."""
    seed: int = 0
    """Seed of every random generator of the run (world, robots)."""
    arena: ArenaConfig = field(default_factory=ArenaConfig)
    """The arena."""
    robot: RobotConfig = field(default_factory=RobotConfig)
    """The robot model shared by all robots."""
    learning: LearningConfig = field(default_factory=LearningConfig)
    """Learning parameters."""
    map: MapConfig = field(default_factory=MapConfig)
    """The robot's internal map and way round (off by default)."""
    clock: ClockConfig = field(default_factory=ClockConfig)
    """Clock mode and timeouts."""
    episode: EpisodeConfig = field(default_factory=EpisodeConfig)
    """Episode rules."""
    run: RunConfig = field(default_factory=RunConfig)
    """Default stop condition."""
    robots: tuple[RobotSpec, ...] = ()
    """The robots, indexed from 0 in this order: the file's `[[robots]]`, then the robots of its
    `[[formations]]` (swarm/formations.py), which loading expands and does not keep."""
    random: RandomRobots | None = None
    """If set, robots are generated at random instead (and `robots` must be empty)."""
    obstacles: tuple[Obstacle, ...] = ()
    """Static obstacles."""
    moving_obstacles: tuple[MovingObstacle, ...] = ()
    """Moving obstacles (the paper's dynamic environment)."""

    @property
    def n_robots(self) -> int:
        return len(self.robots)

    def to_dict(self, drawn: bool = False) -> dict[str, Any]:
        """A plain dict (lists, no None) that `scenario_from_dict` turns back into this scenario.

        A random scenario's robots are left out (drawn again from the seed, identically), unless
        `drawn`: then they stay, for `scenario_from_dict(..., drawn=True)` to take as they are.
        """
        d = _strip_none(dataclasses.asdict(self))
        d["obstacles"] = [
            {
                "kind": next(k for k, cls in OBSTACLE_KINDS.items() if isinstance(o, cls)),
                **_strip_none(dataclasses.asdict(o)),
            }
            for o in self.obstacles
        ]
        if self.random is not None and not drawn:
            del d["robots"]
        return d

    def with_robots(self, n: int) -> Scenario:
        """Copy with its first `n` robots, or `n` random ones (`--robots`), validated again."""
        source = f"--robots {n}"
        return scenario_from_dict(_with_robot_count(self.to_dict(), n, source), source=source)

    def replace(self, source: str = "override", **sections: Any) -> Scenario:
        """Copy with some top-level fields or section fields changed, validated again."""
        d = self.to_dict()
        for key, value in sections.items():
            if isinstance(value, dict):
                d.setdefault(key, {}).update(value)
            else:
                d[key] = value
        return scenario_from_dict(d, source=source)


def _strip_none(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _strip_none(v) for k, v in value.items() if v is not None}
    if isinstance(value, (list, tuple)):
        return [_strip_none(v) for v in value]
    return value


# --- loading ------------------------------------------------------------------------------------


def load_scenario(path: str | Path, robots: int | None = None) -> Scenario:
    """Read and validate a scenario TOML file; `robots` picks the first N robots (or N random ones)."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    raw.setdefault("name", path.stem)
    if robots is not None and "formations" in raw:
        # A formation's robots exist once it is expanded: the first N of the loaded scenario.
        return scenario_from_dict(raw, source=str(path)).with_robots(robots)
    if robots is not None:
        raw = _with_robot_count(raw, robots, str(path))
    return scenario_from_dict(raw, source=str(path))


def _with_robot_count(raw: dict[str, Any], n: int, source: str) -> dict[str, Any]:
    if n < 1:
        raise ConfigError(f"{source}: --robots must be at least 1, got {n}")
    raw = dict(raw)
    if "random" in raw:
        raw["random"] = {**raw["random"], "count": n}
        return raw
    listed = raw.get("robots", [])
    if n > len(listed):
        raise ConfigError(
            f"{source}: --robots {n} asks for more robots than the {len(listed)} the scenario "
            "lists (use a scenario with a [random] section for any N)"
        )
    raw["robots"] = listed[:n]
    return raw


def scenario_from_dict(raw: dict[str, Any], source: str, drawn: bool = False) -> Scenario:
    """Build and validate a Scenario from plain data; errors name `source` and the field.

    `drawn`: the robots of a random scenario are given (`Scenario.to_dict(drawn=True)`, as the
    world serves its config), not drawn again: with 100 robots a draw costs every process that
    fetches the config 0.05-0.25 CPU-s, all at once while the swarm starts.
    """
    if not isinstance(raw, dict):
        raise ConfigError(
            f"{source}: expected a table of scenario fields, got {type(raw).__name__}"
        )
    raw = dict(raw)
    obstacles = raw.pop("obstacles", [])
    laid_out = raw.pop("formations", [])
    scenario = build_dataclass(Scenario, {**raw, "obstacles": []}, source, "")
    parsed = tuple(
        _obstacle(o, source, f"obstacles[{i}]")
        for i, o in enumerate(_list(obstacles, source, "obstacles"))
    )
    scenario = dataclasses.replace(scenario, obstacles=parsed)
    if laid_out:
        scenario = _with_formations(scenario, laid_out, source)
    if scenario.random is not None:
        if drawn:
            if len(scenario.robots) != scenario.random.count:
                raise ConfigError(
                    f"{source}: robots: expected the {scenario.random.count} robots drawn for "
                    f"[random], got {len(scenario.robots)}"
                )
        elif scenario.robots:
            raise ConfigError(f"{source}: give either [[robots]] or [random], not both")
        else:
            rng = seeding.random_robots(scenario.seed)
            scenario = dataclasses.replace(
                scenario,
                robots=random_robots(scenario.random, scenario.arena, scenario.robot, rng, source),
            )
    _validate(scenario, source)
    return scenario


def _list(value: Any, source: str, where: str) -> list[Any]:
    if not isinstance(value, (list, tuple)):
        raise ConfigError(f"{source}: {where}: expected an array, got {_show(value)}")
    return list(value)


def _with_formations(scenario: Scenario, raw: Any, source: str) -> Scenario:
    """The scenario with the robots of its `[[formations]]` after its own, checked on its arena."""
    if scenario.random is not None:
        raise ConfigError(f"{source}: give either [[formations]] or [random], not both")
    parsed = []
    for i, f in enumerate(_list(raw, source, "formations")):
        where = f"formations[{i}]"
        if not isinstance(f, dict):
            raise ConfigError(f"{source}: {where}: expected a table, got {_show(f)}")
        f = dict(f)
        kind = f.pop("kind", None)
        if not isinstance(kind, str) or kind not in formations.KINDS:
            raise ConfigError(
                f"{source}: {where}.kind: expected one of "
                f"{', '.join(repr(k) for k in formations.KINDS)}, got {_show(kind)}"
            )
        parsed.append(build_dataclass(formations.KINDS[kind], f, source, where))
    try:
        placed = formations.expand(
            parsed,
            width=scenario.arena.width,
            height=scenario.arena.height,
            radius=scenario.robot.radius,
            seed=scenario.seed,
            given=[(r.start, r.goal) for r in scenario.robots],
        )
    except formations.FormationError as exc:
        raise ConfigError(f"{source}: {exc}") from None
    robots = tuple(RobotSpec(start=start, goal=goal) for start, goal in placed)
    return dataclasses.replace(scenario, robots=scenario.robots + robots)


def _obstacle(raw: Any, source: str, where: str) -> Obstacle:
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: {where}: expected a table, got {_show(raw)}")
    raw = dict(raw)
    kind = raw.pop("kind", None)
    if not isinstance(kind, str) or kind not in OBSTACLE_KINDS:
        raise ConfigError(
            f"{source}: {where}.kind: expected one of "
            f"{', '.join(repr(k) for k in OBSTACLE_KINDS)}, got {_show(kind)}"
        )
    return build_dataclass(OBSTACLE_KINDS[kind], raw, source, where)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def build_dataclass(cls: type, raw: Any, source: str, where: str) -> Any:
    """Instantiate dataclass `cls` from `raw`, checking names and types of every field."""
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: {where or cls.__name__}: expected a table, got {_show(raw)}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - names)
    if unknown:
        raise ConfigError(
            f"{source}: {_join(where, unknown[0])}: unknown field (expected one of: {', '.join(sorted(names))})"
        )
    kwargs = {}
    for f in dataclasses.fields(cls):
        path = _join(where, f.name)
        if f.name in raw:
            kwargs[f.name] = _convert(hints[f.name], raw[f.name], source, path)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{source}: {path}: required field is missing")
    return cls(**kwargs)


def _join(where: str, name: str) -> str:
    return f"{where}.{name}" if where else name


def _convert(hint: Any, value: Any, source: str, path: str) -> Any:
    origin = typing.get_origin(hint)
    args = typing.get_args(hint)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in (a for a in args if a is not type(None)):
            try:
                return _convert(arg, value, source, path)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0])
    if origin is Literal:
        if value not in args:
            raise ConfigError(
                f"{source}: {path}: expected one of {', '.join(repr(a) for a in args)}, got {_show(value)}"
            )
        return value
    if origin is tuple:
        items = _list(value, source, path)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, source, f"{path}[{i}]") for i, v in enumerate(items))
        if len(items) != len(args):
            raise ConfigError(f"{source}: {path}: expected {len(args)} numbers, got {_show(value)}")
        return tuple(
            _convert(a, v, source, f"{path}[{i}]")
            for i, (a, v) in enumerate(zip(args, items, strict=True))
        )
    if dataclasses.is_dataclass(hint):
        return build_dataclass(hint, value, source, path)
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{source}: {path}: expected true or false, got {_show(value)}")
        return value
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{source}: {path}: expected an integer, got {_show(value)}")
        return value
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{source}: {path}: expected a number, got {_show(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{source}: {path}: expected a finite number, got {_show(value)}")
        return float(value)
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{source}: {path}: expected a string, got {_show(value)}")
        return value
    raise ConfigError(f"{source}: {path}: unsupported field type {hint}")  # pragma: no cover


# --- semantic checks ----------------------------------------------------------------------------


def _validate(s: Scenario, source: str) -> None:
    def check(ok: bool, path: str, expected: str, value: Any) -> None:
        if not ok:
            raise ConfigError(f"{source}: {path}: expected {expected}, got {_show(value)}")

    check(bool(s.name) and "/" not in s.name, "name", "a non-empty name without '/'", s.name)
    for sec, names in (
        ("arena", ("width", "height")),
        ("robot", ("radius", "max_speed", "ir_range", "turn_rate_deg_s", "max_turn_rate_deg_s")),
        (
            "clock",
            (
                "tick_s",
                "cmd_timeout_s",
                "cmd_max_age_s",
                "q_wait_s",
                "merge_timeout_s",
                "start_timeout_s",
            ),
        ),
        ("episode", ("goal_tolerance",)),
        ("learning", ("publish_hz", "checkpoint_s")),
        ("map", ("cell", "margin", "lookahead")),
    ):
        for n in names:
            v = getattr(getattr(s, sec), n)
            check(v > 0, f"{sec}.{n}", "a positive number", v)
    r, lrn, ep = s.robot, s.learning, s.episode
    for n in ("follow_speed_factor", "turn_speed_factor"):
        v = getattr(r, n)
        check(0 < v <= 1, f"robot.{n}", "a fraction in (0, 1]", v)
    check(
        len(r.sensor_angles_deg) >= 1,
        "robot.sensor_angles_deg",
        "at least one sensor",
        r.sensor_angles_deg,
    )
    check(
        0 < r.sensor_half_width_deg <= 90,
        "robot.sensor_half_width_deg",
        "a number in (0, 90]",
        r.sensor_half_width_deg,
    )
    check(
        bool(lrn.actions) and len(set(lrn.actions)) == len(lrn.actions),
        "learning.actions",
        "at least one action, none twice",
        list(lrn.actions),
    )
    check(
        "orca" not in lrn.actions or find_spec("pyrvo") is not None,
        "learning.actions",
        "no \"orca\" here: it needs RVO2's bindings, pyrvo (pip install -e '.[baselines]')",
        list(lrn.actions),
    )
    check(1 <= lrn.tilings <= 16, "learning.tilings", "an integer in [1, 16]", lrn.tilings)
    check(1 <= lrn.tile_bins <= 8, "learning.tile_bins", "an integer in [1, 8]", lrn.tile_bins)
    if lrn.encoder == "tiles":
        n_states, n_rows = tile_sizes(len(r.sensor_angles_deg), lrn.tilings, lrn.tile_bins)
        check(
            n_states < 2**63 and n_rows <= TILE_ROWS_MAX,
            "learning.encoder",
            f"an encoder whose states fit 63 bits and whose rows are at most {TILE_ROWS_MAX} "
            f'("tiles" with {len(r.sensor_angles_deg)} sensors, tilings = {lrn.tilings} and '
            f"tile_bins = {lrn.tile_bins} makes {n_states} states and {n_rows} rows)",
            lrn.encoder,
        )
    check(0 < lrn.alpha <= 1, "learning.alpha", "a number in (0, 1]", lrn.alpha)
    check(0 <= lrn.alpha_decay <= 1, "learning.alpha_decay", "a number in [0, 1]", lrn.alpha_decay)
    if lrn.alpha_schedule == "visits":
        check(
            0 <= lrn.alpha_min <= lrn.alpha,
            "learning.alpha_min",
            f"a number in [0, learning.alpha = {lrn.alpha:g}]",
            lrn.alpha_min,
        )
        check(
            lrn.merge != "td_delta",
            "learning.alpha_schedule",
            '"constant" with merge = "td_delta" (the robots compute those steps, and no one '
            "counts a shared table's visits)",
            lrn.alpha_schedule,
        )
    check(s.map.clearance >= 0, "map.clearance", "a number >= 0", s.map.clearance)
    check(0 <= s.map.hit_arc <= 1, "map.hit_arc", "a number in [0, 1]", s.map.hit_arc)
    check(0 <= lrn.gamma < 1, "learning.gamma", "a number in [0, 1)", lrn.gamma)
    low, high = lrn.value_bounds
    check(
        low <= lrn.initial_q <= high,
        "learning.initial_q",
        f"a value in [{low:g}, {high:g}] (the rewards' bounds / (1 - gamma))",
        lrn.initial_q,
    )
    check(0 <= lrn.epsilon <= 1, "learning.epsilon", "a probability in [0, 1]", lrn.epsilon)
    check(
        0 <= lrn.epsilon_final <= 1,
        "learning.epsilon_final",
        "a probability in [0, 1]",
        lrn.epsilon_final,
    )
    check(
        lrn.epsilon_decay_episodes >= 0,
        "learning.epsilon_decay_episodes",
        "a non-negative integer",
        lrn.epsilon_decay_episodes,
    )
    check(
        lrn.sync_delay_ticks >= 0,
        "learning.sync_delay_ticks",
        "a non-negative integer",
        lrn.sync_delay_ticks,
    )
    check(
        lrn.sync_jitter_ticks >= 0,
        "learning.sync_jitter_ticks",
        "a non-negative integer",
        lrn.sync_jitter_ticks,
    )
    check(lrn.batch_ticks >= 1, "learning.batch_ticks", "a positive integer", lrn.batch_ticks)
    check(lrn.action_ticks >= 1, "learning.action_ticks", "a positive integer", lrn.action_ticks)
    check(
        0 <= lrn.policy_neighbours <= MAX_POLICY_NEIGHBOURS,
        "learning.policy_neighbours",
        f"an integer in [0, {MAX_POLICY_NEIGHBOURS}]",
        lrn.policy_neighbours,
    )
    check(
        0 <= lrn.update_loss <= 1,
        "learning.update_loss",
        "a probability in [0, 1]",
        lrn.update_loss,
    )
    check(lrn.average_ticks >= 1, "learning.average_ticks", "a positive integer", lrn.average_ticks)
    check(
        lrn.sharing == "shared" or lrn.merge == "q_learning",
        "learning.merge",
        "'q_learning' with independent tables (the other merges share)",
        lrn.merge,
    )
    check(
        lrn.merge != "average" or lrn.local_updates,
        "learning.local_updates",
        "true with merge = 'average' (robots learn on their own tables)",
        lrn.local_updates,
    )
    check(lrn.max_unacked >= 1, "learning.max_unacked", "a positive integer", lrn.max_unacked)
    check(ep.max_ticks >= 1, "episode.max_ticks", "a positive integer", ep.max_ticks)
    check(ep.start_jitter >= 0, "episode.start_jitter", "a non-negative number", ep.start_jitter)
    check(
        ep.heading_jitter_deg >= 0,
        "episode.heading_jitter_deg",
        "a non-negative number",
        ep.heading_jitter_deg,
    )
    check(s.run.episodes >= 0, "run.episodes", "a non-negative integer", s.run.episodes)
    check(s.run.ticks >= 0, "run.ticks", "a non-negative integer", s.run.ticks)
    check(
        s.n_robots >= 1, "robots", "at least one [[robots]] entry or a [random] section", s.robots
    )
    w, h = s.arena.width, s.arena.height
    inside = lambda p, m: m <= p[0] <= w - m and m <= p[1] <= h - m  # noqa: E731
    for i, spec in enumerate(s.robots):
        check(
            inside(spec.start, r.radius),
            f"robots[{i}].start",
            f"a point at least one radius inside the {w} x {h} arena",
            spec.start,
        )
        check(
            inside(spec.goal, 0.0),
            f"robots[{i}].goal",
            f"a point inside the {w} x {h} arena",
            spec.goal,
        )
    for i, o in enumerate(s.obstacles):
        where = f"obstacles[{i}]"
        if isinstance(o, CircleObstacle):
            check(o.radius > 0, f"{where}.radius", "a positive number", o.radius)
        elif isinstance(o, BoxObstacle):
            check(o.size[0] > 0 and o.size[1] > 0, f"{where}.size", "two positive numbers", o.size)
        elif isinstance(o, SegmentObstacle):
            check(o.thickness > 0, f"{where}.thickness", "a positive number", o.thickness)
            check(o.end != o.start, f"{where}.end", "a point other than start", o.end)
            for end, corner in zip(("start", "end", "end", "start"), o.corners, strict=True):
                check(
                    inside(corner, 0.0),
                    f"{where}.{end}",
                    f"an end whose wall (half the thickness either side) lies inside the {w} x {h} "
                    "arena",
                    getattr(o, end),
                )
        else:
            _check_polygon(o, source, where, lambda p: inside(p, 0.0), f"the {w} x {h} arena")
    for i, m in enumerate(s.moving_obstacles):
        check(m.radius > 0, f"moving_obstacles[{i}].radius", "a positive number", m.radius)
        check(m.speed >= 0, f"moving_obstacles[{i}].speed", "a non-negative number", m.speed)
        check(
            len(m.waypoints) >= 1,
            f"moving_obstacles[{i}].waypoints",
            "at least one point",
            m.waypoints,
        )
        for j, p in enumerate(m.waypoints):
            check(
                inside(p, m.radius),
                f"moving_obstacles[{i}].waypoints[{j}]",
                "a point inside the arena",
                p,
            )


def _check_polygon(
    o: PolygonObstacle, source: str, where: str, inside: Callable[[Vec2], bool], arena: str
) -> None:
    """A polygon's checks: enough points, inside the arena, no repeated point, simple, an area."""

    def fail(path: str, what: str) -> typing.NoReturn:
        raise ConfigError(f"{source}: {where}.{path}: {what}")

    n = len(o.points)
    if n < 3:
        fail("points", f"expected at least 3 points, got {_show(o.points)}")
    for j, p in enumerate(o.points):
        if not inside(p):
            fail(f"points[{j}]", f"expected a point inside {arena}, got {_show(p)}")
        if j and p == o.points[j - 1]:
            fail(f"points[{j}]", f"expected a point other than points[{j - 1}], got {_show(p)}")
    if o.points[-1] == o.points[0]:
        fail(
            f"points[{n - 1}]",
            f"expected a point other than points[0] (the last point joins the first by itself), "
            f"got {_show(o.points[-1])}",
        )
    crossing = _edges_meeting(o.points)
    if crossing is not None:
        i, j = crossing
        fail(
            "points",
            f"expected a simple polygon, but its edge points[{i}]-points[{(i + 1) % n}] meets "
            f"its edge points[{j}]-points[{(j + 1) % n}]",
        )
    if abs(o.area) < MIN_POLYGON_AREA:
        fail(
            "points",
            f"expected a polygon enclosing at least {MIN_POLYGON_AREA} m², got {abs(o.area):g} m²",
        )


def _edges_meeting(points: tuple[Vec2, ...]) -> tuple[int, int] | None:
    """The first two edges (i < j; edge k runs from point k to the next) of the closed polygon
    that meet other than at the point two neighbours share, or None if it is simple.

    Exact orientation tests on every pair at once: edges that are not neighbours must not touch
    at all, neighbours must not fold back over each other (collinear and pointing apart).
    """
    a = np.asarray(points, dtype=float)
    b = np.roll(a, -1, axis=0)
    e, n = b - a, len(a)
    lo, hi = np.minimum(a, b)[:, None, :], np.maximum(a, b)[:, None, :]

    def side(q: np.ndarray) -> np.ndarray:
        """[i, j]: cross(e_i, q_j - a_i), the side of edge i's line that point q_j is on."""
        d = q[None, :, :] - a[:, None, :]
        return e[:, None, 0] * d[..., 1] - e[:, None, 1] * d[..., 0]

    def on_edge(q: np.ndarray, s: np.ndarray) -> np.ndarray:
        """[i, j]: point q_j lies on edge i (on its line, within its bounding box)."""
        return (s == 0) & np.all((lo <= q[None]) & (q[None] <= hi), axis=-1)

    s_a, s_b = side(a), side(b)
    meet = (s_a * s_b < 0) & (s_a.T * s_b.T < 0)  # proper crossings
    touch = on_edge(a, s_a) | on_edge(b, s_b)
    meet |= touch | touch.T
    gap = (np.arange(n)[None, :] - np.arange(n)[:, None]) % n
    pairs = [tuple(ij) for ij in np.argwhere(meet & (gap > 1) & (gap < n - 1)) if ij[0] < ij[1]]
    e_next = np.roll(e, -1, axis=0)
    folds = (e[:, 0] * e_next[:, 1] == e[:, 1] * e_next[:, 0]) & (np.sum(e * e_next, axis=1) < 0)
    pairs += [tuple(sorted((i, (i + 1) % n))) for i in np.flatnonzero(folds)]
    return tuple(int(k) for k in min(pairs)) if pairs else None


DRAW_BLOCK = 256
"""Candidate starts and goals drawn per call while placing random robots."""


def random_robots(
    spec: RandomRobots,
    arena: ArenaConfig,
    robot: RobotConfig,
    rng: np.random.Generator,
    source: str,
) -> tuple[RobotSpec, ...]:
    """Draw starts and goals by rejection sampling; fails clearly when the arena is too crowded."""
    if spec.count < 1:
        raise ConfigError(f"{source}: random.count: expected a positive integer, got {spec.count}")
    margin = robot.radius * 2
    lo, hi = np.array([margin, margin]), np.array([arena.width - margin, arena.height - margin])
    if np.any(hi <= lo):
        raise ConfigError(f"{source}: arena: too small for robots of radius {robot.radius}")
    starts = np.empty((spec.count, 2))
    goals = np.empty((spec.count, 2))
    placed = misses = 0
    while placed < spec.count and misses < 2000:  # a crowded arena fails fast
        # Candidates a block at a time: the same stream as one (start, goal) draw per try.
        for a, b in rng.uniform(lo, hi, size=(DRAW_BLOCK, 2, 2)):
            if np.hypot(*(a - b)) < spec.min_travel or (
                placed
                and (
                    np.hypot(*(starts[:placed] - a).T).min() < spec.min_separation
                    or np.hypot(*(goals[:placed] - b).T).min() < spec.min_separation
                )
            ):
                misses += 1
                if misses >= 2000:
                    break
                continue
            misses = 0
            starts[placed], goals[placed] = a, b
            placed += 1
            if placed == spec.count:
                break
    if placed < spec.count:
        raise ConfigError(
            f"{source}: random: cannot place {spec.count} robots {spec.min_separation} m apart in a "
            f"{arena.width} x {arena.height} arena (enlarge the arena or lower random.min_separation)"
        )
    return tuple(
        RobotSpec(
            start=(round(float(a[0]), 4), round(float(a[1]), 4)),
            goal=(round(float(b[0]), 4), round(float(b[1]), 4)),
        )
        for a, b in zip(starts, goals, strict=True)
    )
