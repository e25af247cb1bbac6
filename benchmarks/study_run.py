"""CPU per robot-step of what a study cell runs: in-process lockstep training of the shipped scenes.

A study's run time is its cells' training and greedy episodes in `lab.inprocess.run_lockstep`:
the world core, every robot's `Learner.act` and the Q service's merge in one process, no
zenoh. This times that loop on a few scenes, split into those three parts (CPU time of the
wrapped calls), against pymunk stepping the same scene's bodies alone (`world_tick`'s floor),
measured in the same run. With `--against DIR` (another checkout of this repository, e.g. a
`git worktree` of an older commit) each scene also runs with that checkout's code, in turns,
and the JSON gives the ratio of CPU per robot-step and whether both gave the same records and
tables, bit for bit (a speed-up must not change what is learnt). Prints JSON:

    python benchmarks/study_run.py --episodes 12 --repeat 3
    python benchmarks/study_run.py --scenes crossing3 --set 'map.memory="episode"'
    git worktree add /tmp/before HEAD~1
    python benchmarks/study_run.py --against /tmp/before
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
SCENES = ("lanes:8", "crossing3", "random:8", "random:16")
"""Scenes as NAME[:ROBOTS] of deploy/scenarios: many static segments, a few robots meeting,
and swarms of robots sensing each other."""


def measure(scene: str, episodes: int, sets: list[str]) -> dict[str, Any]:
    """Train `episodes` episodes of `scene` (changed by `sets`, `--set` flags) in process; CPU
    per tick and per part, and a hash of its records and tables."""
    import numpy as np

    from lab import inprocess
    from qserver.merge import LockstepMerger, QService
    from robots.learner import Learner
    from swarm.args import override
    from swarm.config import load_scenario
    from world.core import World

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from world_tick import Timer, bare_space_step, rounded

    name, _, robots = scene.partition(":")
    scenario = load_scenario(
        ROOT / "deploy" / "scenarios" / f"{name}.toml", int(robots or 0) or None
    )
    changes: dict[str, dict[str, object]] = {}
    for section, field, value, _ in map(override, sets):
        changes.setdefault(section, {})[field] = value
    scenario = scenario.replace(**changes, source="--set") if changes else scenario
    world, robot, merge = Timer(), Timer(), Timer()
    patched = [
        (World, "step", world),
        (World, "reset", world),
        (Learner, "act", robot),
        (Learner, "receive", merge),
        (LockstepMerger, "on_update", merge),
        (LockstepMerger, "merge_next", merge),
        (QService, "take_deltas", merge),
    ]
    originals = [(cls, attr, getattr(cls, attr)) for cls, attr, _ in patched]
    for cls, attr, timer in patched:
        setattr(cls, attr, timer.wrap(getattr(cls, attr)))
    try:
        start = time.process_time()
        run = inprocess.run_lockstep(scenario, episodes=episodes)
        cpu = time.process_time() - start
    finally:
        for cls, attr, fn in originals:
            setattr(cls, attr, fn)
    digest = hashlib.sha256()
    for record in run.records:
        digest.update(repr(sorted(asdict(record).items())).encode())
    for table in sorted(run.service.tables):
        digest.update(np.ascontiguousarray(run.service.tables[table]).tobytes())
    first = World.for_scenario(scenario)
    for i in range(scenario.n_robots):
        first.join(i)
    floor_ms = bare_space_step(scenario, first.reset().obs, 200)
    steps = sum(r.ticks for r in run.records)
    us = 1e6 / steps
    return rounded(
        {
            "scene": scene,
            "ticks": run.ticks,
            "robot_steps": steps,
            "cpu_us_per_robot_step": cpu * us,
            "parts_cpu_us_per_robot_step": {
                "world": world.cpu * us,
                "robots": robot.cpu * us,
                "merge": merge.cpu * us,
                "rest": (cpu - world.cpu - robot.cpu - merge.cpu) * us,
            },
            "pymunk_floor_cpu_us_per_robot_step": floor_ms * 1e3 * run.ticks / steps,
            "result_sha256": digest.hexdigest()[:16],
        }
    )


def measure_with(code: Path | None, scene: str, episodes: int, sets: list[str]) -> dict[str, Any]:
    """`measure` in a fresh interpreter whose imports come from checkout `code` (this one if
    None): every side starts cold, the same way."""
    env = dict(os.environ, PYTHONPATH=str(code or ROOT))
    argv = [sys.executable, __file__, "--one", scene, "--episodes", str(episodes)]
    argv += [arg for text in sets for arg in ("--set", text)]
    out = subprocess.run(argv, env=env, capture_output=True, text=True, check=False)
    if out.returncode != 0:
        sys.exit(f"{scene} with the code of {code or ROOT} failed:\n{out.stderr}")
    return json.loads(out.stdout)


def best(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The run with the least CPU per robot-step (the one least disturbed by other work), with
    every run's figure."""
    low = min(runs, key=lambda r: r["cpu_us_per_robot_step"])
    return low | {"runs_cpu_us_per_robot_step": [r["cpu_us_per_robot_step"] for r in runs]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), metavar="NAME[:ROBOTS]")
    ap.add_argument("--episodes", type=int, default=12, help="training episodes per run")
    ap.add_argument("--repeat", type=int, default=3, help="runs per scene and side (least CPU)")
    ap.add_argument("--against", type=Path, help="another checkout to compare, in turns")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="change every scene as `swarm up --set` does (e.g. 'map.memory=\"episode\"')",
    )
    ap.add_argument("--one", help=argparse.SUPPRESS)
    ap.add_argument("--output", type=Path)
    ns = ap.parse_args()
    if ns.one:
        print(json.dumps(measure(ns.one, ns.episodes, ns.set)))
        return
    if ns.episodes < 1 or ns.repeat < 1:
        ap.error("--episodes and --repeat must be at least 1")
    if ns.against is not None and not (ns.against / "world" / "core.py").is_file():
        ap.error(f"--against {ns.against}: not a checkout of this repository (no world/core.py)")
    scenes = []
    for scene in ns.scenes:
        mine, theirs = [], []
        for _ in range(ns.repeat):
            mine.append(measure_with(None, scene, ns.episodes, ns.set))
            if ns.against is not None:
                theirs.append(measure_with(ns.against, scene, ns.episodes, ns.set))
        doc = {"this": best(mine)}
        if theirs:
            doc["against"] = best(theirs)
            doc["cpu_ratio_this_over_against"] = round(
                doc["this"]["cpu_us_per_robot_step"] / doc["against"]["cpu_us_per_robot_step"], 3
            )
            doc["same_results"] = doc["this"]["result_sha256"] == doc["against"]["result_sha256"]
        scenes.append({"scene": scene} | doc)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from common import emit, machine

    emit(
        {
            "benchmark": "study_run",
            "episodes": ns.episodes,
            "repeat": ns.repeat,
            "against": None if ns.against is None else str(ns.against),
            "set": ns.set,
            "machine": machine(),
            "scenes": scenes,
        },
        ns.output,
    )


if __name__ == "__main__":
    main()
