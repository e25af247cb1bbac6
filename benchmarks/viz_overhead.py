"""What the viewer costs a lockstep run: robot-steps per second with and without
`--viz save=FILE.rrd`, runs alternated so both see the same machine. One JSON document goes to
stdout (progress to stderr); the ceiling is the run without the viewer. Other load skews the
figures, so each run records the load average before it, and the viewer's CPU-seconds (less
sensitive to load): all of them, those before the world started (imports, session) and those
of its main thread (decoding, drawing; the rest is zenoh's receiving threads):

    python benchmarks/viz_overhead.py [--scenario deploy/scenarios/random.toml] [--robots 4]
                                      [--ticks 3000] [--repeat 3] [--output viz.json]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import uuid
from importlib.metadata import version
from pathlib import Path
from typing import Any

from common import BenchmarkError, emit, exit_on_sigterm, finish_up, free_endpoint, machine, start

ROOT = Path(__file__).resolve().parent.parent


def run(scenario: Path, robots: int, ticks: int, viz: bool, timeout_s: float) -> dict[str, Any]:
    """One `swarm up` in lockstep; its logs are kept only if it fails."""
    swarm = f"bench-{uuid.uuid4().hex[:12]}"
    run_dir = Path(tempfile.mkdtemp(prefix="bench-viz-"))
    argv = [sys.executable, "-m", "cli", "up", str(scenario), "--robots", str(robots)]
    argv += ["--mode", "lockstep", "--ticks", str(ticks), "--swarm", swarm]
    argv += ["--listen", free_endpoint(), "--run-dir", str(run_dir), "--quiet"]
    if viz:
        argv += ["--viz", f"save={run_dir / 'swarm.rrd'}"]
    load = os.getloadavg()[0]
    with (run_dir / "up.out").open("wb") as out:
        up = start(argv, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    summary = finish_up(up, timeout_s, run_dir)
    world = summary["world"]
    result = {
        "steps_per_s": world["robot_steps"] / world["run_s"],
        "ticks": world["ticks"],
        "load_1min": round(load, 2),
    }
    if viz:
        v = summary["viz"]
        if v["ticks"] != world["ticks"]:
            raise BenchmarkError(
                f"the viewer drew {v['ticks']} of {world['ticks']} ticks; logs in {run_dir}"
            )
        result["viz_cpu_s"] = v["cpu_s"]
        result["viz_cpu_s_before_start"] = v["ready_cpu_s"]
        result["viz_main_thread_cpu_s"] = v["main_thread_cpu_s"]
        result["rrd_mb"] = round((run_dir / "swarm.rrd").stat().st_size / 2**20, 2)
    shutil.rmtree(run_dir)
    return result


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "deploy/scenarios/random.toml")
    ap.add_argument("--robots", type=int, default=4)
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3, help="pairs of runs (default: 3)")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per run")
    ap.add_argument("--output", type=Path, help="also write the JSON document here")
    ns = ap.parse_args(argv)
    if ns.robots < 1 or ns.ticks < 1 or ns.repeat < 1:
        ap.error("--robots, --ticks and --repeat must be at least 1")
    return ns


def main(argv: list[str] | None = None) -> int:
    ns = parse(argv)
    exit_on_sigterm()
    runs: dict[str, list[dict[str, Any]]] = {"without": [], "with": []}
    try:
        for i in range(ns.repeat):
            for label in ("without", "with"):
                r = run(ns.scenario, ns.robots, ns.ticks, label == "with", ns.timeout)
                runs[label].append(r)
                cpu = (
                    f", viewer {r['viz_cpu_s']:.2f} CPU-s ({r['viz_cpu_s_before_start']:.2f} "
                    f"before the start, main thread {r['viz_main_thread_cpu_s']:.2f})"
                    if "viz_cpu_s" in r
                    else ""
                )
                print(
                    f"pair {i + 1}, {label} viz: {r['steps_per_s']:,.0f} robot-steps/s, "
                    f"load {r['load_1min']:.2f}{cpu}",
                    file=sys.stderr,
                )
    except BenchmarkError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    median = {k: statistics.median(r["steps_per_s"] for r in v) for k, v in runs.items()}
    doc = {
        "machine": {**machine(), "rerun": version("rerun-sdk")},
        "scenario": ns.scenario.name,
        "robots": ns.robots,
        "ticks": ns.ticks,
        "runs": runs,
        "median_steps_per_s": {k: round(v, 1) for k, v in median.items()},
        "slowdown": round(1 - median["with"] / median["without"], 4),
        "median_viz_cpu_s": statistics.median(r["viz_cpu_s"] for r in runs["with"]),
        "load_1min": [r["load_1min"] for label in ("without", "with") for r in runs[label]],
    }
    emit(doc, ns.output)
    print(
        f"slowdown {doc['slowdown']:.1%} (median {median['with']:,.0f} with, "
        f"{median['without']:,.0f} without); viewer median {doc['median_viz_cpu_s']:.2f} CPU-s; "
        f"load averages {min(doc['load_1min']):.2f}-{max(doc['load_1min']):.2f}",
        file=sys.stderr,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
