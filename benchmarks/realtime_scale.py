"""Realtime at scale: N robot processes against the clock, and how long `swarm up` takes to start.

For each N, runs `swarm up deploy/scenarios/random.toml --robots N` in realtime at `--hz`
(`clock.tick_s` = 1 / hz) for `--seconds` of ticks, and reports, as one JSON document:

- `first_tick_s`: from starting `swarm up` to the first Tick heard on zenoh (every process
  started, every robot joined);
- `on_time`: the fraction of ticks the world published within a tenth of a period of their
  schedule (`late_ticks` in the world's summary), and `tick_lateness_ms`: how long after its
  schedule each was published, p50, p99 and max;
- `latency_ms`: p50, p99 and max over every robot's commands, from the world publishing the
  observations of a tick to the robot's command for it arriving;
- `answered`: the fraction of robot-steps for which the robot's command was fresh (younger than
  `clock.cmd_max_age_s`; `missed_commands` counts the others);
- `robot_rss_mb`, `robot_pss_mb`, `robot_uss_mb`: median memory of the robot processes halfway
  through the run (`echo.memory_mb`);
- `cpu_s` of the world, the Q service and all robots together (and of the robots before the
  first tick: starting), and the robots' CPU per robot-step after the first tick: the budget
  is 2 cores.

With `--repeat K` each N runs K times and `spread` gives the median, min and max of the
figures that vary between runs. The ceilings are the clock (one tick every 1 / hz seconds, each
robot answering within the period) and, for the latency, the bare zenoh echo of
`benchmarks/echo.py` with the same N robot processes, run once per N after the emulator
(`--echo-ticks`): `echo_answer_p99_ms` and `latency_p99_to_echo`. Progress goes to stderr:

    python benchmarks/realtime_scale.py --robots 100 --hz 20
    python benchmarks/realtime_scale.py --robots 25 50 100 --hz 10
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import psutil
from common import (
    BenchmarkError,
    emit,
    exit_on_sigterm,
    finish_up,
    free_endpoint,
    machine,
    memory_mb,
    robot_processes,
    start,
    stop,
)
from echo import EchoError, run_echo

from swarm.codec import decode
from swarm.keys import Keys
from swarm.protocol import Tick
from swarm.transport import TransportError, ZenohArgs, open_session

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "deploy" / "scenarios" / "random.toml"
ROBOTS_PER_M2 = 100 / 36
"""How densely the random scenario places robots: 100 in its 6 x 6 m arena, its most."""


def arena_overrides(robots: int, overrides: list[str]) -> list[str]:
    """A square arena large enough for `robots` at the scenario's density, for more robots than
    its 6 x 6 m hold (200 robots: 8.5 x 8.5 m), unless `overrides` set the arena already."""
    if robots <= 100 or any(kv.startswith("arena.") for kv in overrides):
        return []
    side = math.ceil(2 * math.sqrt(robots / ROBOTS_PER_M2)) / 2
    return [f"arena.width={side}", f"arena.height={side}"]


def robots_cpu_s(swarm: str) -> float:
    """CPU-seconds the robot processes of `swarm` have used so far."""
    total = 0.0
    for p in robot_processes(swarm):
        with contextlib.suppress(psutil.Error):
            t = p.cpu_times()
            total += t.user + t.system
    return total


ROUTER_WAIT_S = 60.0
"""How long the benchmark waits for `swarm up`'s router to take its session."""


def connect(endpoint: str, check: Callable[[str], None]) -> Any:
    """A client session on `swarm up`'s router, which comes up first: tried in attempts of 2 s
    until ROUTER_WAIT_S, each after `check` that swarm up is still running."""
    deadline = time.monotonic() + ROUTER_WAIT_S
    while True:
        check("its router was up")
        try:
            return open_session(ZenohArgs("client", (endpoint,), (), connect_timeout_s=2))
        except TransportError:
            if time.monotonic() >= deadline:
                raise


def run(
    robots: int, hz: float, seconds: float, timeout_s: float, overrides: list[str]
) -> dict[str, Any]:
    """One realtime `swarm up`; its logs are kept only if it fails."""
    swarm = f"bench-{uuid.uuid4().hex[:12]}"
    endpoint = free_endpoint()
    ticks = max(1, round(seconds * hz))
    run_dir = Path(tempfile.mkdtemp(prefix="bench-rt-"))
    argv = [sys.executable, "-m", "cli", "up", str(SCENARIO), "--robots", str(robots)]
    argv += ["--mode", "realtime", "--ticks", str(ticks), "--set", f"clock.tick_s={1 / hz!r}"]
    argv += ["--swarm", swarm, "--listen", endpoint, "--run-dir", str(run_dir), "--quiet"]
    overrides = [*arena_overrides(robots, overrides), *overrides]
    argv += [arg for kv in overrides for arg in ("--set", kv)]
    first, half = threading.Event(), threading.Event()
    first_at: list[float] = []
    half_at: list[int] = []

    def heard(sample: Any) -> None:
        tick = decode(sample.payload.to_bytes(), Tick).tick
        if not first_at:
            first_at.append(time.monotonic())
            first.set()
        if tick >= ticks // 2:
            half_at.append(tick)
            half.set()

    started = time.monotonic()
    with (run_dir / "up.out").open("wb") as out:
        up = start(argv, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)

    def exited() -> None:
        """`swarm up` ended: nothing more will come, so stop waiting for ticks."""
        up.wait()
        first.set()
        half.set()

    threading.Thread(target=exited, daemon=True).start()

    def check(what: str, heard: bool = False) -> None:
        """Fail if `swarm up` ended before `what` was `heard`."""
        if up.poll() is not None and not heard:
            lines = (run_dir / "up.out").read_text(errors="replace").strip().splitlines()
            last = lines[-1] if lines else "(no output)"
            raise BenchmarkError(
                f"swarm up exited with {up.returncode} before {what}: {last}; logs in {run_dir}"
            )

    try:
        with connect(endpoint, check) as s:
            sub = s.declare_subscriber(Keys(swarm).tick, heard)
            if not first.wait(timeout_s):
                raise BenchmarkError(f"no tick within {timeout_s:g} s; logs in {run_dir}")
            check("the first tick", bool(first_at))
            started_cpu_s = robots_cpu_s(swarm)
            if not half.wait(timeout_s):
                raise BenchmarkError(f"the run stalled; logs in {run_dir}")
            check("half of its ticks", bool(half_at))
            memory = memory_mb(robot_processes(swarm)) or {}
            sub.undeclare()
    except BaseException:
        stop([up])
        raise
    summary = finish_up(up, timeout_s, run_dir)
    shutil.rmtree(run_dir)
    world = summary["world"]
    steps = max(1, world["robot_steps"])
    robots_total = sum(r.get("cpu_s", 0.0) for r in summary["robots"].values())
    return {
        "robots": robots,
        "hz": hz,
        "ticks": world["ticks"],
        "first_tick_s": round(first_at[0] - started, 2),
        "on_time": round(1 - world["late_ticks"] / max(1, world["ticks"]), 4),
        "overruns": world["overruns"],
        "latency_ms": world["command_latency_ms"].get("all", {}),
        "tick_lateness_ms": world["tick_lateness_ms"],
        "answered": round(1 - world["missed_commands"] / steps, 4),
        **{f"robot_{k}": v for k, v in memory.items()},
        "cpu_s": {
            "world": world["cpu_s"],
            "qserver": summary["qserver"].get("cpu_s"),
            "robots": round(robots_total, 2),
            "robots_before_first_tick": round(started_cpu_s, 2),
        },
        "robot_cpu_ms_per_step": round(1000 * (robots_total - started_cpu_s) / steps, 3),
        "load_1min_after": round(os.getloadavg()[0], 2),
    }


SPREAD = {
    "on_time": lambda r: r["on_time"],
    "latency_p99_ms": lambda r: r["latency_ms"].get("p99", float("nan")),
    "answered": lambda r: r["answered"],
    "robot_cpu_ms_per_step": lambda r: r["robot_cpu_ms_per_step"],
}
"""What `spread` summarises over the runs of one N: realtime runs of the same code differ (the
robots learn differently, so the load differs), and one run says little."""


def spread(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per N: the median, min and max over its runs of each figure in SPREAD."""
    out = []
    for n in sorted({r["robots"] for r in results}):
        runs = [r for r in results if r["robots"] == n]
        row: dict[str, Any] = {"robots": n, "runs": len(runs)}
        for name, get in SPREAD.items():
            values = [get(r) for r in runs]
            row[name] = {
                "median": statistics.median(values),
                "min": min(values),
                "max": max(values),
            }
        out.append(row)
    return out


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[100], metavar="N")
    ap.add_argument("--hz", type=float, default=20.0, help="tick rate (default: 20)")
    ap.add_argument("--seconds", type=float, default=30.0, help="of ticks per run (default: 30)")
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per wait (default: 300)")
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        metavar="K",
        help="runs per N (default: 1); with more, `spread` gives their median, min and max",
    )
    ap.add_argument(
        "--echo-ticks",
        type=int,
        default=1000,
        metavar="T",
        help="ticks of the bare echo per N, the latency's ceiling; 0: none (default: 1000)",
    )
    ap.add_argument("--output", type=Path, help="also write the JSON document here")
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a scenario override passed to `swarm up` (repeatable), e.g. learning.publish_hz=10",
    )
    ns = ap.parse_args(argv)
    if min(ns.robots) < 1 or ns.hz <= 0 or ns.seconds <= 0 or ns.repeat < 1 or ns.echo_ticks < 0:
        ap.error(
            "--robots and --repeat must be at least 1, --hz and --seconds above 0, "
            "--echo-ticks at least 0"
        )
    return ns


def main(argv: list[str] | None = None) -> int:
    ns = parse(argv)
    exit_on_sigterm()
    results = []
    try:
        for n in (n for n in ns.robots for _ in range(ns.repeat)):
            r = run(n, ns.hz, ns.seconds, ns.timeout, ns.set)
            results.append(r)
            lat = r["latency_ms"]
            print(
                f"N={n} at {ns.hz:g} Hz: first tick after {r['first_tick_s']:.1f} s, "
                f"{r['on_time']:.1%} of ticks on time, command latency p99 "
                f"{lat.get('p99', float('nan')):.1f} ms, {r['answered']:.1%} answered, "
                f"robot RSS {r.get('robot_rss_mb', 0):.1f} MB (PSS {r.get('robot_pss_mb', 0):.1f})",
                file=sys.stderr,
            )
        for n in dict.fromkeys(ns.robots) if ns.echo_ticks else ():
            print(f"N={n}: bare echo, {ns.echo_ticks} ticks", file=sys.stderr)
            echo = run_echo(n, ns.echo_ticks, max(50, ns.echo_ticks // 5), ns.timeout)
            p99 = echo["answer_ms"]["p99"]
            for r in (r for r in results if r["robots"] == n):
                r["echo_answer_p99_ms"] = p99
                r["latency_p99_to_echo"] = round(r["latency_ms"].get("p99", math.nan) / p99, 2)
    except (BenchmarkError, EchoError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    doc = {
        "benchmark": "realtime_scale",
        "machine": machine(),
        "scenario": SCENARIO.name,
        "seconds": ns.seconds,
        "overrides": ns.set,
        "results": results,
        "spread": spread(results) if ns.repeat > 1 else [],
    }
    emit(doc, ns.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
