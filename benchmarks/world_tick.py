"""Milliseconds per tick of the world core alone (pymunk, collisions, IR sensing; no zenoh).

Robots are driven in-process by a greedy policy read from the observation columns: towards the
goal at follow speed, turning left while a front sector sees something within 0.25 m. Episodes
reset as they end (resets are timed apart from ticks). Above 64 robots the random scenario's
arena grows to keep its density (64 robots in 6 x 6 m), robots start on a jittered lattice and
their goals are the lattice points shuffled (the scenario's rejection sampler is quadratic in
N). Wall and CPU time per tick are measured; the CPU time is split into pymunk's `space.step`
(less the collision callbacks), the collision callbacks, sensing (`world.sensors.observe`: IR
sectors, links and separations in one compiled pass) and the rest. The floor is a bare pymunk space set up as the
world's, with the same bodies and velocities, stepped the same way (its discs are sensors).
Each N runs `--repeat` times; the run with the median wall time is reported. Prints JSON:

    python benchmarks/world_tick.py --robots 4 64 1000 --ticks 200 --repeat 3
    python benchmarks/world_tick.py --robots 10000 --ticks 100 --repeat 3
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pymunk

from swarm.config import RobotSpec, Scenario, load_scenario
from swarm.protocol import IR_FREE
from world import core
from world.core import SUBSTEPS, Commands, Observations, World

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
TARGET_MS = {1000: 5.0, 10000: 50.0}
"""Issue 6's ceilings for one world tick."""
DESIGN_COUNT = 64
"""random.toml's arena is sized for this many robots; larger swarms keep its density."""
AVOID_M = 0.25


def scaled_random(n: int, seed: int = 0) -> Scenario:
    """random.toml with n robots; above DESIGN_COUNT, a larger arena of the same density."""
    if n <= DESIGN_COUNT:
        return load_scenario(SCENARIOS / "random.toml", robots=n)
    base = load_scenario(SCENARIOS / "random.toml", robots=1)
    side = base.arena.width * math.sqrt(n / DESIGN_COUNT)
    pitch = side / math.ceil(math.sqrt(n))
    cells = math.ceil(math.sqrt(n))
    rng = np.random.default_rng(seed)
    lattice = (np.argwhere(np.ones((cells, cells)))[:n] + 0.5) * pitch
    slack = (pitch - base.random.min_separation) / 2
    starts = lattice + rng.uniform(-slack, slack, size=(n, 2))
    goals = lattice[rng.permutation(n)] + rng.uniform(-slack, slack, size=(n, 2))
    arena = dataclasses.replace(base.arena, width=side, height=side)
    robots = tuple(
        RobotSpec(start=(float(a[0]), float(a[1])), goal=(float(b[0]), float(b[1])))
        for a, b in zip(starts, goals, strict=True)
    )
    return dataclasses.replace(base, arena=arena, random=None, robots=robots)


def greedy(obs: Observations, scenario: Scenario) -> Commands:
    """Towards the goal at follow speed; turn left while something is close in front."""
    rc, dt = scenario.robot, scenario.clock.tick_s
    to_goal = obs.goal - obs.pose[:, :2]
    error = np.arctan2(to_goal[:, 1], to_goal[:, 0]) - obs.pose[:, 2]
    turn = np.arctan2(np.sin(error), np.cos(error)) / dt
    front = obs.ir_dist[:, 1:4]
    blocked = ((obs.ir_kind[:, 1:4] != IR_FREE) & (front < AVOID_M)).any(axis=1)
    turn = np.where(blocked, math.radians(rc.turn_rate_deg_s), turn)
    speed = np.full(len(obs), rc.max_speed * rc.follow_speed_factor)
    return Commands(obs.robots, speed, turn)


class Timer:
    """Accumulates the wall and CPU time spent inside wrapped callables."""

    def __init__(self) -> None:
        self.wall = self.cpu = 0.0

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            wall, cpu = time.perf_counter(), time.process_time()
            try:
                return fn(*args, **kwargs)
            finally:
                self.wall += time.perf_counter() - wall
                self.cpu += time.process_time() - cpu

        return timed


def run(scenario: Scenario, ticks: int) -> dict[str, Any]:
    """Time `ticks` world steps, split into parts (CPU time); resets and Obs objects apart."""
    world = World(scenario, np.random.default_rng(0))
    steps, physics, contacts, sensing, resets = Timer(), Timer(), Timer(), Timer(), Timer()
    world._on_contact = contacts.wrap(world._on_contact)  # bound into each episode's handlers
    observe = core.observe
    core.observe = sensing.wrap(observe)
    for i in range(scenario.n_robots):
        world.join(i)

    def reset() -> core.StepResult:
        in_steps = sensing.cpu
        result = resets.wrap(world.reset)()
        sensing.cpu = in_steps
        world._space.step = physics.wrap(world._space.step)  # a new space each episode
        return result

    running, episodes = [], 1
    try:
        first = result = reset()
        while len(running) < ticks:
            if result.episode_over:
                result, episodes = reset(), episodes + 1
                continue
            result = steps.wrap(world.step)(greedy(result.obs, scenario))
            running.append(len(result.obs))
    finally:
        core.observe = observe
    start = time.process_time()
    dict(first.obs)
    obs_objects = time.process_time() - start
    ms = 1e3 / ticks
    return {
        "ms_per_tick": steps.wall * ms,
        "cpu_ms_per_tick": steps.cpu * ms,
        "parts_cpu_ms": {
            "physics": (physics.cpu - contacts.cpu) * ms,
            "collisions": contacts.cpu * ms,
            "sensing": sensing.cpu * ms,
            "rest": (steps.cpu - physics.cpu - sensing.cpu) * ms,
        },
        "bare_space_step_cpu_ms": bare_space_step(scenario, first.obs, ticks),
        "running_robots_mean": statistics.fmean(running),
        "episodes": episodes,
        "reset_cpu_ms": resets.cpu * 1e3 / episodes,
        "obs_objects_cpu_ms": obs_objects * 1e3,
    }


def bare_space_step(scenario: Scenario, obs: Observations, ticks: int) -> float:
    """CPU ms per tick of pymunk alone: the world's space, walls, discs and velocities.

    No collision callbacks, and the discs are sensors (contacts found, never resolved): in the
    world a robot that touches anything leaves, so robots never pile up as they would here.
    """
    space = core.new_space(scenario)
    w, h = scenario.arena.width, scenario.arena.height
    corners = [(0, 0), (w, 0), (w, h), (0, h)]
    walls = zip(corners, corners[1:] + corners[:1], strict=True)
    space.add(*(pymunk.Segment(space.static_body, a, b, 0.0) for a, b in walls))
    speed = scenario.robot.max_speed * scenario.robot.follow_speed_factor
    for x, y, heading in obs.pose.tolist():
        body = pymunk.Body(1.0, float("inf"))
        body.position = (x, y)
        body.velocity = (speed * math.cos(heading), speed * math.sin(heading))
        disc = pymunk.Circle(body, scenario.robot.radius)
        disc.sensor = True
        space.add(body, disc)
    dt = scenario.clock.tick_s / SUBSTEPS
    start = time.process_time()
    for _ in range(ticks * SUBSTEPS):
        space.step(dt)
    return (time.process_time() - start) * 1e3 / ticks


def measure(name: str, scenario: Scenario, ticks: int, repeat: int) -> dict[str, Any]:
    """The run with the median ms per tick of `repeat` runs, and every run's figure."""
    runs = sorted((run(scenario, ticks) for _ in range(repeat)), key=lambda r: r["ms_per_tick"])
    cpu = sorted(r["cpu_ms_per_tick"] for r in runs)
    median = runs[len(runs) // 2]
    target = TARGET_MS.get(scenario.n_robots)
    return {
        "scenario": name,
        "robots": scenario.n_robots,
        "arena_m": [round(scenario.arena.width, 2), round(scenario.arena.height, 2)],
        **rounded(median),
        "runs_ms_per_tick": [round(r["ms_per_tick"], 3) for r in runs],
        "median_cpu_ms_per_tick": round(cpu[len(cpu) // 2], 3),
        "target_ms": target,
        "meets_target": None if target is None else median["ms_per_tick"] <= target,
    }


def rounded(value: Any) -> Any:
    """A JSON document's floats to 3 decimals, in nested dicts too."""
    if isinstance(value, dict):
        return {k: rounded(v) for k, v in value.items()}
    return round(value, 3) if isinstance(value, float) else value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[4, 64, 1000, 10000])
    ap.add_argument("--ticks", type=int, default=200)
    ap.add_argument("--repeat", type=int, default=3)
    ns = ap.parse_args()
    load_before = os.getloadavg()
    crossing = load_scenario(SCENARIOS / "crossing3.toml")
    results = [measure("crossing3", crossing, ns.ticks, ns.repeat)]
    results += [measure("random", scaled_random(n), ns.ticks, ns.repeat) for n in ns.robots]
    machine = {
        "cpus": os.cpu_count(),
        "load_avg_before": [round(x, 2) for x in load_before],
        "load_avg_after": [round(x, 2) for x in os.getloadavg()],
    }
    print(json.dumps({"machine": machine, "ticks": ns.ticks, "results": results}, indent=2))


if __name__ == "__main__":
    main()
