"""ORCA with full knowledge of the world: what a planner reaches in a scene the paper's robots
learn in, with the same bodies, speeds and unicycle kinematics.

    python -m lab.orca deploy/scenarios/dynamic8.toml --episodes 100 --seeds 0 1 2 3 [--sensed]

Each tick every running robot's velocity comes from ORCA (RVO2, through pyrvo) over the true
positions and velocities of every robot and moving obstacle, with the static obstacles and the
walls as polygons. A robot turns towards that velocity as fast as the world lets it (the larger
of `robot.turn_rate_deg_s` and `robot.max_turn_rate_deg_s`) and drives at its projection on the
new heading. Its preferred velocity points at its goal, or at the roadmap's next waypoint to
it, at `robot.max_speed`. It drives the world core in process (lab.loop), and prints
what `swarm eval` puts under "eval" (into RUN_DIR/orca.json as well with --run-dir); with
--seeds, one such block per seed and the median, min and max of each rate.

Static obstacles are in the way of every straight path in dynamic8, and ORCA alone stops in
front of them, hence the roadmap round them (RVO2's roadmap example); `--no-roadmap` heads
straight for the goal instead.

It is an oracle, not a robot: it sees all around, knows the map, and knows every body's motion,
so it bounds what the scene and the kinematics allow, not what five IR sectors allow.
`--sensed` takes some of that away: ORCA then avoids only the robots and moving obstacles
within IR link range (a robot hears its neighbours' motion over its IR links). Static
obstacles and walls are avoided 0.5 s ahead either way (0.25 m at full speed, within IR range),
and the roadmap still knows the whole map.
"""

from __future__ import annotations

import argparse
import heapq
import json
import math
import sys
from dataclasses import asdict

import numpy as np

try:
    import pyrvo
except ModuleNotFoundError:  # an optional dependency: say which install brings it
    raise SystemExit("lab.orca needs pyrvo: pip install -e '.[baselines]'") from None

from lab import loop
from swarm import seeding
from swarm.args import add_scenario_args, non_negative, scenario_from_args
from swarm.config import BoxObstacle, CircleObstacle, ConfigError, Obstacle, Scenario
from swarm.evaluation import FIGURES, outcome_rates
from swarm.geometry import outline, turns, wrap_angle
from swarm.metrics import spread
from swarm.protocol import Cmd, Obs, State
from world.core import Commands, EpisodeRecord, Mover, Observations, StepResult, World

TIME_HORIZON_S = 2.0
"""How far ahead ORCA keeps robots and moving obstacles apart."""
TIME_HORIZON_OBST_S = 0.5
"""How far ahead ORCA keeps robots off static obstacles and walls."""
CIRCLE_SIDES = 16
"""Sides of the polygon a circular obstacle becomes (drawn round the circle, not inside it)."""
MARGIN = 0.08
"""Metres added to every body's radius for ORCA, by default."""
PERTURBATION = 0.01
"""Standard deviation of the noise on each preferred velocity, as a fraction of max_speed."""
SPREAD = ("success_rate", "collision_rate", "timeout_rate", *FIGURES)
"""What --seeds summarises over the seeds: every figure `swarm eval` reports (a study row's
`greedy_*` columns), so a learned policy and ORCA sit side by side."""
ROADMAP_CORNERS = 8
"""At most this many roadmap nodes per obstacle (every other corner of a circle's polygon)."""
PARKED = 1.0e3
"""Where agents wait that have no body in the arena (robots that left it, or never entered)."""


def polygon(obstacle: Obstacle) -> list[tuple[float, float]]:
    """The obstacle as a counter-clockwise polygon that contains it, in metres (RVO2 takes
    non-convex ones too)."""
    if isinstance(obstacle, CircleObstacle):
        cx, cy = obstacle.center
        r = obstacle.radius / math.cos(math.pi / CIRCLE_SIDES)
        angles = [2 * math.pi * k / CIRCLE_SIDES for k in range(CIRCLE_SIDES)]
        return [(cx + r * math.cos(a), cy + r * math.sin(a)) for a in angles]
    return [(float(x), float(y)) for x, y in outline(obstacle)]


def corner_nodes(obstacle: Obstacle, clearance: float) -> list[tuple[float, float]]:
    """Where the roadmap passes the obstacle's corners, `clearance` out from them.

    A circle's and a box's corners go out from its centre (a circle's every other one, at most
    ROADMAP_CORNERS). A segment's and a polygon's convex corners go out along the corner's
    bisector, which leaves each node `clearance` from the body whatever the corner's angle; out
    from a centroid need not (a non-convex polygon's may even lie outside it). Reflex corners
    are never on a shortest way round.
    """
    poly = polygon(obstacle)
    if isinstance(obstacle, (CircleObstacle, BoxObstacle)):
        cx = sum(x for x, _ in poly) / len(poly)
        cy = sum(y for _, y in poly) / len(poly)
        nodes = []
        for x, y in poly[:: max(1, len(poly) // ROADMAP_CORNERS)]:
            d = math.hypot(x - cx, y - cy)
            nodes.append((x + (x - cx) / d * clearance, y + (y - cy) / d * clearance))
        return nodes
    corners = np.asarray(poly)

    def outward(e: np.ndarray) -> np.ndarray:
        """Unit outward normals of a counter-clockwise outline's edges: each turned right."""
        return np.column_stack([e[:, 1], -e[:, 0]]) / np.hypot(e[:, 0], e[:, 1])[:, None]

    bisector = outward(corners - np.roll(corners, 1, axis=0))
    bisector += outward(np.roll(corners, -1, axis=0) - corners)
    nodes = corners + clearance * bisector / np.hypot(bisector[:, 0], bisector[:, 1])[:, None]
    return [(float(x), float(y)) for x, y in nodes[turns(corners) > 0]]


def walls(width: float, height: float, thickness: float = 1.0) -> list[list[tuple[float, float]]]:
    """The arena's four walls as boxes just outside it, counter-clockwise."""
    t = thickness
    boxes = [(-t, -t, width + t, 0.0), (-t, height, width + t, height + t)]
    boxes += [(-t, 0.0, 0.0, height), (width, 0.0, width + t, height)]
    return [[(x0, y0), (x1, y0), (x1, y1), (x0, y1)] for x0, y0, x1, y1 in boxes]


class Roadmap:
    """Shortest paths round the static obstacles, as in RVO2's roadmap example: nodes just
    outside each obstacle's corners (`corner_nodes`), edges where a robot passes between them,
    and per goal each node's distance to it (Dijkstra). ORCA alone stops in front of an obstacle
    between a robot and its goal; the roadmap gives it the way round."""

    def __init__(
        self,
        sim: pyrvo.RVOSimulator,
        obstacles: tuple[Obstacle, ...],
        radius: float,
        clearance: float,
        bounds: tuple[float, float],
    ) -> None:
        self.sim, self.radius = sim, radius
        self.nodes = [
            node
            for obstacle in obstacles
            for node in corner_nodes(obstacle, clearance)
            if radius <= node[0] <= bounds[0] - radius and radius <= node[1] <= bounds[1] - radius
        ]
        self.edges = [
            [(j, math.dist(a, b)) for j, b in enumerate(self.nodes) if j != i and self.sees(a, b)]
            for i, a in enumerate(self.nodes)
        ]

    def sees(self, a: tuple[float, float], b: tuple[float, float]) -> bool:
        return self.sim.query_visibility(a, b, self.radius)

    def to_goal(self, goal: tuple[float, float]) -> list[float]:
        """Each node's path length to `goal` (inf where there is none)."""
        dist = [math.inf] * len(self.nodes)
        heap = [(math.dist(n, goal), i) for i, n in enumerate(self.nodes) if self.sees(n, goal)]
        heapq.heapify(heap)
        while heap:
            d, i = heapq.heappop(heap)
            if d >= dist[i]:
                continue
            dist[i] = d
            for j, w in self.edges[i]:
                if d + w < dist[j]:
                    heapq.heappush(heap, (d + w, j))
        return dist

    def waypoint(
        self, at: tuple[float, float], goal: tuple[float, float], dist: list[float]
    ) -> tuple[float, float]:
        """Where to head from `at`: the goal if in sight, else the visible node on the
        shortest way to it (the goal itself when no node is in sight)."""
        if self.sees(at, goal):
            return goal
        best, target = math.inf, goal
        for node, d in zip(self.nodes, dist, strict=True):
            via = math.dist(at, node) + d
            if via < best and self.sees(at, node):
                best, target = via, node
        return target


class OrcaDriver:
    """Commands for every running robot from one ORCA step over the world's true state.

    One RVO2 agent per robot, then one per moving obstacle. Every tick each agent is put where
    its body is: a running robot with its velocity and the way to its goal, a robot that stands
    in the arena (parked, failed, absent) still, a moving obstacle with the velocity that takes
    it to its next position. What ORCA would have a moving obstacle do is thrown away; ORCA
    still expects it to take half of each avoidance, so `margin` (metres) widens every body to
    make up for that and for the unicycle's lag behind ORCA's velocity.
    """

    def __init__(
        self,
        scenario: Scenario,
        rng: np.random.Generator,
        sensed: bool = False,
        margin: float = MARGIN,
        roadmap: bool = True,
    ) -> None:
        rc = scenario.robot
        self.dt = scenario.clock.tick_s
        self.max_speed = rc.max_speed
        self.max_turn = rc.turn_limit
        self.rng = rng
        self.n_robots = scenario.n_robots
        self.movers = [Mover(m) for m in scenario.moving_obstacles]
        width, height = scenario.arena.width, scenario.arena.height
        self.sim = pyrvo.RVOSimulator(
            self.dt,
            rc.link_range if sensed else math.hypot(width, height),
            self.n_robots + len(self.movers),  # every agent may be a neighbour
            TIME_HORIZON_S,
            TIME_HORIZON_OBST_S,
            rc.radius + margin,
            rc.max_speed,
        )
        polygons = [polygon(obstacle) for obstacle in scenario.obstacles]
        for poly in [*polygons, *walls(width, height)]:
            self.sim.add_obstacle(poly)
        self.sim.process_obstacles()
        body = rc.radius + margin
        self.roadmap = (
            Roadmap(self.sim, scenario.obstacles, body, 2 * body, (width, height))
            if roadmap
            else None
        )
        self._to_goal: dict[tuple[float, float], list[float]] = {}
        for i in range(self.n_robots):
            self.sim.add_agent(parked(i))
        for k, mover in enumerate(scenario.moving_obstacles):
            agent = self.sim.add_agent(parked(self.n_robots + k))
            self.sim.set_agent_radius(agent, mover.radius + margin)
            self.sim.set_agent_max_speed(agent, mover.speed)
        self._ticks = 0

    def reset(self) -> None:
        """A new episode: the moving obstacles are back at their first waypoint."""
        self._ticks = 0

    def commands(self, state: State, obs: Observations) -> Commands:
        """Commands for the robots of `obs`, given the State of the same tick."""
        t = self._ticks * self.dt
        self._ticks += 1
        for k, mover in enumerate(self.movers):
            now, then = mover.at(t), mover.at(t + self.dt)
            velocity = tuple((then - now) / self.dt)
            self.set_agent(self.n_robots + k, tuple(now), velocity, velocity)
        standing = dict(zip(state.ids, zip(state.x, state.y, strict=True), strict=True))
        for i in range(self.n_robots):
            if i not in obs:
                self.set_agent(i, standing.get(i, parked(i)), (0.0, 0.0), (0.0, 0.0))
        robots = sorted(obs)
        for i in robots:
            o = obs[i]
            velocity = (o.speed * math.cos(o.heading), o.speed * math.sin(o.heading))
            self.set_agent(i, (o.x, o.y), velocity, self.preferred(o))
        self.sim.do_step()
        speed, turn = np.zeros(len(robots)), np.zeros(len(robots))
        for row, i in enumerate(robots):
            v = self.sim.get_agent_velocity(i)
            size = math.hypot(v.x, v.y)
            if size < 1e-9:  # stopped: keep the heading
                continue
            error = float(wrap_angle(math.atan2(v.y, v.x) - obs[i].heading))
            turn[row] = max(-self.max_turn, min(self.max_turn, error / self.dt))
            speed[row] = size * max(0.0, math.cos(error - turn[row] * self.dt))
        return Commands(np.asarray(robots, dtype=np.intp), speed, turn)

    def preferred(self, o: Obs) -> tuple[float, float]:
        """Towards the goal, or the roadmap's next waypoint to it, at full speed or less."""
        goal = (o.goal_x, o.goal_y)
        wx, wy = goal
        if self.roadmap is not None:
            if goal not in self._to_goal:
                self._to_goal[goal] = self.roadmap.to_goal(goal)
            wx, wy = self.roadmap.waypoint((o.x, o.y), goal, self._to_goal[goal])
        gx, gy = wx - o.x, wy - o.y
        distance = math.hypot(gx, gy)
        scale = min(self.max_speed, distance / self.dt) / max(distance, 1e-9)
        # A little noise breaks the perfect symmetry of robots that meet head on.
        nx, ny = self.rng.normal(0.0, PERTURBATION * self.max_speed, 2)
        return gx * scale + nx, gy * scale + ny

    def set_agent(
        self,
        agent: int,
        position: tuple[float, float],
        velocity: tuple[float, float],
        preferred: tuple[float, float],
    ) -> None:
        self.sim.set_agent_position(agent, position)
        self.sim.set_agent_velocity(agent, velocity)
        self.sim.set_agent_pref_velocity(agent, preferred)


def parked(agent: int) -> tuple[float, float]:
    """Where an agent waits that has no body in the arena, far from the arena and each other."""
    return (PARKED + 3 * agent, PARKED)


def run(
    scenario: Scenario,
    episodes: int,
    sensed: bool = False,
    margin: float = MARGIN,
    roadmap: bool = True,
) -> list[EpisodeRecord]:
    """`episodes` episodes of the scenario driven by ORCA; the world's records of them."""
    world = World.for_scenario(scenario)
    for i in range(scenario.n_robots):
        world.join(i)
    driver = OrcaDriver(scenario, seeding.orca(scenario.seed), sensed, margin, roadmap)

    def drive(result: StepResult) -> Commands | dict[int, Cmd]:
        # An episode's last tick needs no commands (a reset follows), so no ORCA step draws noise.
        if result.episode_over:
            return {}
        return driver.commands(world.state([]), result.obs)

    loop.run(world, drive, episodes=episodes, on_episode=driver.reset)
    return world.records


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lab.orca",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_scenario_args(parser, ("--clock",))
    parser.add_argument(
        "--seeds",
        type=non_negative,
        nargs="+",
        metavar="S",
        help="one run per seed, then the median, min and max of each rate over them",
    )
    parser.add_argument(
        "--sensed", action="store_true", help="only what is within IR range of each robot"
    )
    parser.add_argument(
        "--margin",
        type=float,
        default=MARGIN,
        help=f"metres added to every body's radius for ORCA (default {MARGIN})",
    )
    parser.add_argument(
        "--no-roadmap",
        dest="roadmap",
        action="store_false",
        help="head straight for the goal (ORCA alone, no way round static obstacles)",
    )
    ns = parser.parse_args(argv)
    if ns.ticks:
        parser.error("--ticks: ORCA runs whole episodes; give --episodes")
    if ns.clock:
        parser.error("--clock: ORCA drives the world core in process, tick by tick")
    if ns.seeds and ns.seed is not None:
        parser.error("give --seed or --seeds, not both")
    if not (math.isfinite(ns.margin) and ns.margin >= 0):
        parser.error(f"--margin: expected metres >= 0, got {ns.margin}")
    if ns.episodes == 0:
        parser.error("--episodes: ORCA needs at least 1 (default 100)")
    try:
        scenario = scenario_from_args(ns)
    except ConfigError as e:
        parser.error(str(e))
    runs = []
    for seed in ns.seeds or [scenario.seed]:
        seeded = scenario.replace(seed=seed)
        records = run(seeded, ns.episodes or 100, ns.sensed, ns.margin, ns.roadmap)
        runs.append({"seed": seed, **outcome_rates([asdict(r) for r in records], seeded)})
    out: dict = {
        "scenario": scenario.name,
        "sensed": ns.sensed,
        "margin": ns.margin,
        "roadmap": ns.roadmap,
    }
    if ns.seeds:
        out["runs"] = runs
        out["spread"] = {k: spread(r[k] for r in runs) for k in SPREAD}
    else:
        out |= runs[0]
    text = json.dumps(out, indent=2)
    print(text)
    if ns.run_dir:
        ns.run_dir.mkdir(parents=True, exist_ok=True)
        (ns.run_dir / "orca.json").write_text(text + "\n", encoding="utf-8")
    return 0


if __name__ == "__main__":
    sys.exit(main())
