"""The Avoid action: a velocity chosen against what the robot knows will be in its way.

A sampling velocity obstacle (van den Berg, Lin & Manocha 2008, "Reciprocal velocity obstacles
for real-time multi-agent navigation", section 5): among candidate velocities, the one that
minimises its distance to the preferred velocity (full speed towards the target) plus
`CONTACT_WEIGHT_M` / its time to contact (within a horizon: 2 s for a heard robot, 0.5 s for a
still point), and a little more for passing on the left. Times to contact come from what the
robot knows without the world's help: the heard robots' broadcasts (their position
extrapolated to this tick, and their velocity), and its own IR readings, each taken as three
still points across the sector's cone at the distance read. A moving obstacle
sends no broadcast, so it is one of these, its motion not estimated: the choice is made anew
every tick, from the new readings.

The ORCA action (`Reciprocal`): optimal reciprocal collision avoidance (van den Berg, Guy, Lin
& Manocha 2011, through RVO2's pyrvo bindings, the library lab/orca.py's oracle uses) from the
same robot-local knowledge: the heard robots as agents that take half of each avoidance, and
each sector's reading as a short wall across its cone that the robot avoids alone.

Pure: no state, no zenoh, so that a robot in another language can do the same (PROTOCOL.md).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING

import numpy as np

from swarm.config import Scenario

if TYPE_CHECKING:
    import pyrvo
from swarm.protocol import IR_FREE, IR_ROBOT, Motion, Obs

HEADINGS = 24
"""Candidate headings, evenly round the robot starting at its own (15 degrees apart)."""
CONTACT_WEIGHT_M = 1.0
"""A contact t seconds ahead costs this / t, in the cost's m/s: at 1 s ahead, more than a
90-degree detour at full speed (0.71 m/s off the preferred velocity)."""
HORIZON_S = 2.0
"""Contacts with heard robots further ahead than this do not count (ORCA's horizon in
lab/orca.py)."""
STILL_HORIZON_S = 0.5
"""Contacts with what the IR sectors read (still points) further ahead than this do not count:
a robot can still turn from a still thing it would touch 0.5 s on, and with a 2 s horizon every
way between two obstacles read 0.4 m off cost more than standing still, so robots froze there
(docs/RESULTS.md, "Avoid and Stop")."""
KEEP_RIGHT = 0.1
"""Of two ways round, the left one costs more by this fraction of its velocity's component
left of the preferred one: several robots meeting go round like a roundabout, not stand off."""
MARGIN_M = 0.05
"""Metres added to every contact distance."""
SPREAD = 0.5
"""A sector's reading stands for three points across the middle `SPREAD` of its cone: its
nearest point may lie anywhere in it, and the cone's edges at the reading's distance would
close gaps the robot can pass."""
ORCA_MARGIN_M = 0.05
"""Metres the ORCA action adds to every body's radius: to its own against the walls it reads,
to both against a heard robot (whose broadcast is a tick or more old)."""
TTC_FLOOR_S = 1e-3
"""A contact now costs `CONTACT_WEIGHT_M` / this: any velocity that does not touch beats it."""


def contact_times(
    offsets: np.ndarray, velocities: np.ndarray, candidates: np.ndarray, reach: np.ndarray
) -> np.ndarray:
    """Seconds until the robot, moving at each of `candidates` (k, 2), comes within `reach` (n,)
    of each body at `offsets` (n, 2) from it moving at `velocities` (n, 2): (k, n), 0 where it
    is already and closing, inf where it never does (or moves off, from within `reach`). The
    first root of |d - (v - u) t| = reach (swarm.encoders.time_to_contact for one pair)."""
    w = candidates[:, None, :] - velocities[None, :, :]  # the robot's velocity relative to the body
    b = np.einsum("kni,ni->kn", w, offsets)  # closing: positive when it heads for the body
    a = np.einsum("kni,kni->kn", w, w)
    c = np.einsum("ni,ni->n", offsets, offsets) - reach**2
    disc = b * b - a * c[None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (b - np.sqrt(np.maximum(disc, 0.0))) / a
    t = np.where((b > 0) & (disc >= 0) & (a > 0), t, np.inf)
    return np.where(c[None, :] <= 0, np.where(b > 0, 0.0, np.inf), t)


class Avoidance:
    """The Avoid action's motion for one robot of `scenario` (its body, sensors and clock)."""

    def __init__(self, scenario: Scenario) -> None:
        cfg = scenario.robot
        self.radius = cfg.radius
        self.angles = np.radians(cfg.sensor_angles_deg)
        self.half_width = math.radians(cfg.sensor_half_width_deg)
        self.tick_s = scenario.clock.tick_s
        self.max_speed = cfg.max_speed
        self.max_rate = math.radians(cfg.max_turn_rate_deg_s)
        turns = np.arange(HEADINGS) * (math.tau / HEADINGS)
        speeds = np.array([cfg.max_speed, cfg.max_speed * cfg.follow_speed_factor])
        self.turns = np.concatenate([np.repeat(turns, speeds.size), [0.0]])
        """Each candidate's heading relative to the robot's, rad (the last one: standing still)."""
        self.speeds = np.concatenate([np.tile(speeds, HEADINGS), [0.0]])
        """Each candidate's speed, m/s."""

    def bodies(
        self, obs: Obs, neighbours: Mapping[int, Motion]
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What may be in the way: offsets from the robot (n, 2), velocities (n, 2), contact
        distances (n,) and horizons (n,: `HORIZON_S` or `STILL_HORIZON_S`). Heard robots at
        their position now; three points per sector that reads an obstacle, or a robot no
        broadcast accounts for."""
        heard, heard_velocities = heard_now(obs, neighbours, self.tick_s)
        offsets = [tuple(p) for p in heard]
        velocities = [tuple(v) for v in heard_velocities]
        reach = [2 * self.radius + MARGIN_M] * len(offsets)
        horizon = [HORIZON_S] * len(offsets)
        for points in self.readings(obs, heard):
            offsets.extend(map(tuple, points))
            velocities.extend([(0.0, 0.0)] * 3)
            reach.extend([self.radius + MARGIN_M] * 3)
            horizon.extend([STILL_HORIZON_S] * 3)
        if not offsets:
            return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0), np.zeros(0)
        return np.array(offsets), np.array(velocities), np.array(reach), np.array(horizon)

    def readings(self, obs: Obs, heard: np.ndarray) -> list[np.ndarray]:
        """Per sector that reads an obstacle, or a robot that no heard robot (`heard`: offsets,
        (n, 2)) within a body's width of the reading accounts for: three points (3, 2) across the
        middle `SPREAD` of its cone at the distance read, offsets from the robot."""
        out = []
        for angle, kind, dist in zip(self.angles, obs.ir_kind, obs.ir_dist, strict=True):
            if kind == IR_FREE:
                continue
            rng = self.radius + dist
            across = (
                obs.heading + angle + SPREAD * np.array([-self.half_width, 0.0, self.half_width])
            )
            points = rng * np.column_stack([np.cos(across), np.sin(across)])
            if kind == IR_ROBOT and heard.size and self._near(heard, points[1]):
                continue
            out.append(points)
        return out

    def _near(self, heard: np.ndarray, point: np.ndarray) -> bool:
        return bool(np.min(np.hypot(*(heard - point).T)) <= 2 * self.radius + MARGIN_M)

    def choose(
        self, obs: Obs, neighbours: Mapping[int, Motion], target: tuple[float, float]
    ) -> int:
        """The index of the candidate velocity of least cost, towards `target` (the goal, or a
        sub-goal on the way to it; a tie: the first, the robot's own heading at full speed).
        Contacts further than the goal at full speed, or than the body's horizon, do not count."""
        headings = obs.heading + self.turns
        candidates = self.speeds[:, None] * np.column_stack([np.cos(headings), np.sin(headings)])
        to_goal = math.atan2(target[1] - obs.y, target[0] - obs.x)
        horizon = min(
            HORIZON_S, math.hypot(obs.goal_x - obs.x, obs.goal_y - obs.y) / self.max_speed
        )
        preferred = self.max_speed * np.array([math.cos(to_goal), math.sin(to_goal)])
        cost = np.hypot(*(candidates - preferred).T)
        left = preferred[0] * candidates[:, 1] - preferred[1] * candidates[:, 0]  # p x v
        cost += KEEP_RIGHT / self.max_speed * np.maximum(0.0, left)
        offsets, velocities, reach, horizons = self.bodies(obs, neighbours)
        if reach.size:
            t = contact_times(offsets, velocities, candidates, reach)
            ttc = np.where(t < np.minimum(horizons, horizon)[None, :], t, np.inf).min(axis=1)
            cost += np.where(np.isfinite(ttc), CONTACT_WEIGHT_M / np.maximum(ttc, TTC_FLOOR_S), 0.0)
        return int(np.argmin(cost))

    def motion(
        self, obs: Obs, neighbours: Mapping[int, Motion], target: tuple[float, float]
    ) -> tuple[float, float]:
        """The unicycle command (speed m/s, turn rate rad/s) for one tick towards the chosen
        velocity (`steer`)."""
        best = self.choose(obs, neighbours, target)
        return steer(float(self.turns[best]), float(self.speeds[best]), self.max_rate, self.tick_s)


def heard_now(
    obs: Obs, neighbours: Mapping[int, Motion], tick_s: float
) -> tuple[np.ndarray, np.ndarray]:
    """The heard robots' offsets from the robot (n, 2), each moved on along its heading from its
    broadcast's tick to the observation's, and their velocities (n, 2)."""
    offsets, velocities = [], []
    for m in neighbours.values():
        ahead = (obs.tick - m.tick) * tick_s * m.speed
        offsets.append(
            (
                m.x - obs.x + ahead * math.cos(m.heading),
                m.y - obs.y + ahead * math.sin(m.heading),
            )
        )
        velocities.append((m.speed * math.cos(m.heading), m.speed * math.sin(m.heading)))
    if not offsets:
        return np.zeros((0, 2)), np.zeros((0, 2))
    return np.array(offsets), np.array(velocities)


def steer(turn: float, speed: float, max_rate: float, tick_s: float) -> tuple[float, float]:
    """The unicycle command for a velocity `turn` rad from the robot's heading at `speed` m/s:
    turn towards it as fast as Ignore may, and drive at its projection on the new heading."""
    turn = math.remainder(turn, math.tau)
    rate = max(-max_rate, min(max_rate, turn / tick_s))
    left = turn - rate * tick_s
    return speed * max(0.0, math.cos(left)), rate


class Reciprocal:
    """The ORCA action's motion for one robot of `scenario`: each tick, a fresh RVO2 simulator
    holds the robot, the robots it hears (`heard_now`) and one wall per sector reading
    (`Avoidance.readings`: from its first point to its last), and RVO2 gives the velocity
    nearest to full speed towards the target that keeps off the robots for `HORIZON_S` and off
    the walls for `STILL_HORIZON_S`."""

    def __init__(self, scenario: Scenario) -> None:
        import pyrvo  # an optional dependency: swarm.config refuses "orca" without it

        self._rvo = pyrvo
        self.sensing = Avoidance(scenario)
        cfg = scenario.robot
        self.body = cfg.radius + ORCA_MARGIN_M
        self.link_range = cfg.link_range
        self.tick_s = scenario.clock.tick_s
        self.max_speed = cfg.max_speed
        self.max_rate = math.radians(cfg.max_turn_rate_deg_s)

    def velocity(
        self, obs: Obs, neighbours: Mapping[int, Motion], target: tuple[float, float]
    ) -> tuple[float, float]:
        """ORCA's new velocity for the robot (m/s, world frame). Heard robots enter by ascending
        id, so that the order they were heard in cannot change it."""
        heard, velocities = heard_now(obs, dict(sorted(neighbours.items())), self.tick_s)
        sim: pyrvo.RVOSimulator = self._rvo.RVOSimulator(
            self.tick_s,
            self.link_range,
            max(1, len(heard)),
            HORIZON_S,
            STILL_HORIZON_S,
            self.body,
            self.max_speed,
        )
        for points in self.sensing.readings(obs, heard):
            sim.add_obstacle([(obs.x + px, obs.y + py) for px, py in points[[0, -1]]])
        sim.process_obstacles()
        gx, gy = target[0] - obs.x, target[1] - obs.y
        far = math.hypot(gx, gy)
        scale = min(self.max_speed, far / self.tick_s) / max(far, 1e-9)
        me = sim.add_agent((obs.x, obs.y))
        sim.set_agent_velocity(
            me, (obs.speed * math.cos(obs.heading), obs.speed * math.sin(obs.heading))
        )
        sim.set_agent_pref_velocity(me, (gx * scale, gy * scale))
        for (dx, dy), (vx, vy) in zip(heard.tolist(), velocities.tolist(), strict=True):
            other = sim.add_agent((obs.x + dx, obs.y + dy))
            sim.set_agent_velocity(other, (vx, vy))
            sim.set_agent_pref_velocity(other, (vx, vy))
        sim.do_step()
        v = sim.get_agent_velocity(me)
        return v.x, v.y

    def motion(
        self, obs: Obs, neighbours: Mapping[int, Motion], target: tuple[float, float]
    ) -> tuple[float, float]:
        """The unicycle command (speed m/s, turn rate rad/s) for one tick towards ORCA's velocity
        (`steer`); standing, if ORCA stands."""
        vx, vy = self.velocity(obs, neighbours, target)
        speed = math.hypot(vx, vy)
        if speed < 1e-9:
            return 0.0, 0.0
        return steer(math.atan2(vy, vx) - obs.heading, speed, self.max_rate, self.tick_s)
