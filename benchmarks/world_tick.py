"""Milliseconds per tick of the world core alone (pymunk, collisions, IR sensing; no zenoh).

Every robot gets the same fixed command; episodes reset as they end. Prints JSON:

    python benchmarks/world_tick.py --robots 4 64 --ticks 1000
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from swarm.config import load_scenario
from swarm.protocol import Action, Cmd
from world.core import World

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"


def ms_per_tick(scenario_file: Path, robots: int | None, ticks: int) -> float:
    scenario = load_scenario(scenario_file, robots=robots)
    world = World(scenario, np.random.default_rng(0))
    for i in range(scenario.n_robots):
        world.join(i)
    result = world.reset()
    start = time.perf_counter()
    for _ in range(ticks):
        if result.episode_over:
            result = world.reset()
            continue
        cmds = {i: Cmd(i, world.tick, int(Action.FOLLOW), 0.25, 0.5) for i in result.obs}
        result = world.step(cmds)
    return (time.perf_counter() - start) / ticks * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[4, 64])
    ap.add_argument("--ticks", type=int, default=1000)
    ns = ap.parse_args()
    results = [
        {
            "scenario": "crossing3",
            "robots": 3,
            "ms_per_tick": round(ms_per_tick(SCENARIOS / "crossing3.toml", None, ns.ticks), 3),
        }
    ]
    for n in ns.robots:
        ms = ms_per_tick(SCENARIOS / "random.toml", n, ns.ticks)
        results.append({"scenario": "random", "robots": n, "ms_per_tick": round(ms, 3)})
    print(json.dumps({"results": results}, indent=2))


if __name__ == "__main__":
    main()
