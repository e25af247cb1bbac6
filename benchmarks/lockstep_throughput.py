"""Lockstep robot-steps per second of the full emulator, against a bare zenoh echo as the ceiling.

For each N it runs `swarm up` on the random scenario with N robot processes and reads the
world's counters from summary.json, samples the robots' resident memory while they run, then
runs benchmarks/echo.py with the same process layout three times: the bare echo (the issue's
ceiling), the echo of the emulator's own message flow with nothing computed (`--flow emulator`,
the ceiling of any implementation of that flow), and that flow with each robot running the
emulator robot's own Python for its step (`--robot-step`: what this robot's step alone costs
the flow, with no world or Q service work). Beside them, what a user would pick for speed:
PettingZoo MPE's `simple_spread` (the `mpe2` package, `pip install -e '.[bench]'`) with N agents
taking random actions in this process, in agent-steps/s. Each process's own CPU counter since
its run began (`cpu_run_s` in summary.json: from the world's first tick, a robot's first act,
the Q service's first tick or update) gives the world's, the Q service's and the robots' CPU
per robot-step; what they spent before (start-up) is reported apart. The echoes report their
world's and their robots' CPU per robot-step over their timed ticks. With `--secure`, each N's
emulator run is also made in the secure profile (`swarm up --secure`, credentials from `swarm
keys`), and as plain clients of the router (`--zenoh-mode client`), the three in turn
`--secure-runs` times; the medians give the profile's cost, and how much of it the clients'
routing through the router is. One JSON document goes to stdout (progress to stderr):

    python benchmarks/lockstep_throughput.py --robots 4 16 64 --output bench.json
    python benchmarks/lockstep_throughput.py --robots 4 16 --secure --mpe-steps 0
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path
from typing import Any

from common import (
    BenchmarkError,
    emit,
    exit_on_sigterm,
    free_endpoint,
    machine,
    memory_mb,
    robot_processes,
    start,
    stop,
    swarm_processes,
)
from echo import EchoError, run_echo

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "deploy" / "scenarios" / "random.toml"
EMULATOR_STEPS = 8_000
"""Default emulator ticks are this over N: about 5-20 s per run on 2 cores."""
ECHO_STEPS = 40_000
"""Default echo ticks are this over N; the echo is several times faster."""
MIN_TICKS = 50
QUICK_TICKS = 50
POLL_S = 0.1
"""How often the world's log is checked for the start of the run."""
RSS_EVERY_S = 1.0
"""How often the robots' memory is sampled while the run goes on."""
MPE_STEPS = 20_000
"""Default MPE steps are this over N agents (of 25 steps an episode, simple_spread's default)."""


def _world_running(world_log: Path) -> bool:
    try:
        return " running " in world_log.read_text(encoding="utf-8")
    except FileNotFoundError:
        return False


def _robot_memory_mb(
    up: subprocess.Popen, swarm: str, world_log: Path, deadline: float
) -> dict[str, float] | None:
    """The robots' median memory (`memory_mb`) in the last sample, taken once the world ticks,
    that found all of them (None if the run ended before one)."""
    while not _world_running(world_log):
        if time.monotonic() > deadline:
            raise BenchmarkError(f"the world did not start ticking; see {world_log}")
        try:
            up.wait(timeout=POLL_S)
            return None
        except subprocess.TimeoutExpired:
            pass
    procs = robot_processes(swarm)
    last = None
    while True:
        last = memory_mb(procs) or last
        if time.monotonic() > deadline:
            raise BenchmarkError(f"the emulator run outlived its deadline; see {world_log.parent}")
        try:
            up.wait(timeout=RSS_EVERY_S)
            break
        except subprocess.TimeoutExpired:
            pass
    return last


def run_emulator(
    robots: int,
    ticks: int,
    timeout_s: float,
    up_flags: tuple[str, ...] = (),
    secure: Path | None = None,
) -> dict[str, Any]:
    """One `swarm up` run in lockstep (in the secure profile with the credentials of
    `secure`); its logs are kept only if it fails."""
    swarm = f"bench-{uuid.uuid4().hex[:12]}"
    run_dir = Path(tempfile.mkdtemp(prefix="bench-"))
    endpoint = free_endpoint()
    if secure is not None:
        endpoint = "tls/" + endpoint.removeprefix("tcp/")
        up_flags = (*up_flags, "--secure", str(secure))
    argv = [sys.executable, "-m", "cli", "up", str(SCENARIO), "--robots", str(robots)]
    argv += ["--ticks", str(ticks), "--swarm", swarm, "--listen", endpoint]
    argv += ["--run-dir", str(run_dir), "--quiet", *up_flags]
    with (run_dir / "up.out").open("wb") as out:
        up = start(argv, cwd=ROOT, stdout=out, stderr=subprocess.STDOUT)
    try:
        memory = _robot_memory_mb(up, swarm, run_dir / "world.log", time.monotonic() + timeout_s)
    except BaseException:
        print(f"emulator run aborted; logs kept in {run_dir}", file=sys.stderr)
        raise
    finally:
        stop([up])
        for p in swarm_processes(swarm):  # what the launcher's own cleanup missed
            p.kill()
    if up.returncode != 0:
        raise BenchmarkError(f"swarm up exited with code {up.returncode}; logs in {run_dir}")
    summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    shutil.rmtree(run_dir)
    world = summary["world"]
    steps = world["robot_steps"]
    processes = {
        "world": [world],
        "qserver": [summary["qserver"]],
        "robot": list(summary["robots"].values()),
    }
    running = {k: sum(p["cpu_run_s"] or 0.0 for p in ps) for k, ps in processes.items()}
    total = {k: sum(p["cpu_s"] for p in ps) for k, ps in processes.items()}
    return {
        "steps_per_s": steps / world["run_s"],
        "ticks": world["ticks"],
        "memory": memory,
        "cpu_us_per_robot_step": {k: round(v / steps * 1e6, 1) for k, v in running.items()},
        "cpu_s_before_run": {k: round(total[k] - running[k], 2) for k in processes},
    }


def run_mpe(agents: int, steps: int) -> dict[str, Any] | str:
    """PettingZoo MPE `simple_spread` with `agents` agents taking random actions for `steps`
    parallel steps (a new episode whenever one ends), in this process: agent-steps/s. A string
    says why not, if `mpe2` is not installed."""
    try:
        from mpe2 import simple_spread_v4
    except ModuleNotFoundError:
        return "mpe2 is not installed: pip install -e '.[bench]'"
    env = simple_spread_v4.parallel_env(N=agents, continuous_actions=False)
    env.reset(seed=0)
    for agent in env.possible_agents:
        env.action_space(agent).seed(0)
    started = time.perf_counter()
    for step in range(steps):
        if not env.agents:
            env.reset(seed=step)
        env.step({a: env.action_space(a).sample() for a in env.agents})
    elapsed = time.perf_counter() - started
    env.close()
    return {"agent_steps_per_s": round(steps * agents / elapsed, 1), "steps": steps}


def per_robots(values: list[int] | None, robots: list[int], total: int, flag: str) -> list[int]:
    """Ticks for each N: one value for all, one per N, or `total` robot-steps over N."""
    if values is None:
        return [max(MIN_TICKS, total // n) for n in robots]
    if len(values) == 1:
        return values * len(robots)
    if len(values) != len(robots):
        raise SystemExit(f"error: {flag}: give one value or one per --robots value")
    return values


def parse(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, nargs="+", metavar="N", help="default: 4 16 64")
    ap.add_argument(
        "--emulator-ticks", type=int, nargs="+", metavar="T", help=f"default: {EMULATOR_STEPS}/N"
    )
    ap.add_argument(
        "--echo-ticks", type=int, nargs="+", metavar="T", help=f"default: {ECHO_STEPS}/N"
    )
    ap.add_argument(
        "--mpe-steps",
        type=int,
        nargs="+",
        metavar="T",
        help=f"MPE simple_spread steps; 0: no MPE (default: {MPE_STEPS}/N)",
    )
    ap.add_argument("--quick", action="store_true", help=f"2 robots, {QUICK_TICKS} ticks each")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per run (default: 600)")
    ap.add_argument("--output", type=Path, help="also write the JSON document here")
    ap.add_argument(
        "--exec-robots",
        action="store_true",
        help="pass --exec-robots to swarm up (robots as new interpreters, not forked)",
    )
    ap.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="pass to swarm up, e.g. 'map.memory=\"episode\"' (a robot's own map)",
    )
    ap.add_argument(
        "--secure",
        action="store_true",
        help="also run the emulator in the secure profile (swarm up --secure): its cost",
    )
    ap.add_argument(
        "--secure-runs",
        type=int,
        default=3,
        metavar="K",
        help="with --secure: plain, client and secure emulator runs per N, in turn (default: 3)",
    )
    ns = ap.parse_args(argv)
    if ns.secure_runs < 1:
        raise SystemExit("error: --secure-runs: expected a number >= 1")
    if ns.quick:
        ns.robots = ns.robots or [2]
        ns.emulator_ticks = ns.emulator_ticks or [QUICK_TICKS]
        ns.echo_ticks = ns.echo_ticks or [QUICK_TICKS]
        ns.mpe_steps = ns.mpe_steps or [QUICK_TICKS]
    ns.robots = ns.robots or [4, 16, 64]
    ns.emulator_ticks = per_robots(ns.emulator_ticks, ns.robots, EMULATOR_STEPS, "--emulator-ticks")
    ns.echo_ticks = per_robots(ns.echo_ticks, ns.robots, ECHO_STEPS, "--echo-ticks")
    ns.mpe_steps = per_robots(ns.mpe_steps, ns.robots, MPE_STEPS, "--mpe-steps")
    return ns


def echo_warmup(ticks: int) -> int:
    """Untimed first ticks: with 64 peers, the first ~30 ticks wait for gossip to mesh them."""
    return max(50, ticks // 5)


def ratio(a: float, b: float) -> float:
    return float(f"{a / b:.4g}")


def make_credentials(robots: int) -> Path:
    """A `swarm keys` directory for robots 0 to `robots` - 1 (the caller removes it)."""
    directory = Path(tempfile.mkdtemp(prefix="bench-keys-")) / "keys"
    argv = [sys.executable, "-m", "cli", "keys", str(directory), "--robots", str(robots)]
    made = subprocess.run(argv, cwd=ROOT, capture_output=True, text=True, check=False)
    if made.returncode != 0:
        raise BenchmarkError(f"swarm keys failed: {made.stderr.strip()}")
    return directory


def secure_cost(
    robots: int, ticks: int, timeout_s: float, up_flags: tuple[str, ...], keys: Path, runs: int
) -> tuple[dict[str, Any], dict[str, Any]]:
    """Plain, plain-client and secure emulator runs, in turn `runs` times (so all meet the same
    load on a shared machine): the plain run of median rate, and the secure profile's rates and
    cost, with the part of it that is the clients' routing through the router (`--zenoh-mode
    client` without TLS or access control)."""
    kinds = {
        "plain": lambda: run_emulator(robots, ticks, timeout_s, up_flags),
        "client": lambda: run_emulator(
            robots, ticks, timeout_s, (*up_flags, "--zenoh-mode", "client")
        ),
        "secure": lambda: run_emulator(robots, ticks, timeout_s, up_flags, keys),
    }
    done: dict[str, list[dict[str, Any]]] = {kind: [] for kind in kinds}
    for i in range(runs):
        for kind, run in kinds.items():
            done[kind].append(run())
        rates = ", ".join(f"{r[-1]['steps_per_s']:,.0f} {k}" for k, r in done.items())
        print(f"N={robots}: run {i + 1}/{runs}: {rates} robot-steps/s", file=sys.stderr)
    for results in done.values():
        results.sort(key=lambda r: r["steps_per_s"])
    rate = {k: statistics.median(r["steps_per_s"] for r in v) for k, v in done.items()}
    return done["plain"][(runs - 1) // 2], {
        "steps_per_s": round(rate["secure"], 1),
        "plain_steps_per_s": round(rate["plain"], 1),
        "client_steps_per_s": round(rate["client"], 1),
        "cost": round(1 - rate["secure"] / rate["plain"], 3),
        "cost_over_client": round(1 - rate["secure"] / rate["client"], 3),
        **{f"{k}_runs": [round(r["steps_per_s"], 1) for r in v] for k, v in done.items()},
        "cpu_us_per_robot_step": done["secure"][(runs - 1) // 2]["cpu_us_per_robot_step"],
    }


def measure(
    robots: int,
    emulator_ticks: int,
    echo_ticks: int,
    mpe_steps: int,
    timeout_s: float,
    up_flags: tuple[str, ...],
    keys: Path | None = None,
    secure_runs: int = 1,
) -> dict[str, Any]:
    print(f"N={robots}: emulator, {emulator_ticks} ticks", file=sys.stderr)
    secure: dict[str, Any] = {}
    if keys is None:
        emu = run_emulator(robots, emulator_ticks, timeout_s, up_flags)
    else:
        emu, profile = secure_cost(robots, emulator_ticks, timeout_s, up_flags, keys, secure_runs)
        secure = {"secure": profile}
    print(f"N={robots}: {emu['steps_per_s']:,.0f} robot-steps/s; echo", file=sys.stderr)
    echo = run_echo(robots, echo_ticks, echo_warmup(echo_ticks), timeout_s)
    print(f"N={robots}: echo {echo['robot_steps_per_s']:,.0f} robot-steps/s", file=sys.stderr)
    flow = run_echo(robots, echo_ticks, echo_warmup(echo_ticks), timeout_s, flow="emulator")
    print(f"N={robots}: flow echo {flow['robot_steps_per_s']:,.0f} robot-steps/s", file=sys.stderr)
    stepped = run_echo(
        robots, echo_ticks, echo_warmup(echo_ticks), timeout_s, flow="emulator", step=True
    )
    print(
        f"N={robots}: flow echo with the robot's step {stepped['robot_steps_per_s']:,.0f} "
        "robot-steps/s",
        file=sys.stderr,
    )
    mpe = run_mpe(robots, mpe_steps) if mpe_steps else "not run (--mpe-steps 0)"
    if isinstance(mpe, dict):
        print(f"N={robots}: MPE {mpe['agent_steps_per_s']:,.0f} agent-steps/s", file=sys.stderr)
        versus_mpe: dict[str, Any] = {
            "mpe_agent_steps_per_s": mpe["agent_steps_per_s"],
            "ratio_to_mpe": ratio(emu["steps_per_s"], mpe["agent_steps_per_s"]),
        }
    else:
        versus_mpe = {"mpe_agent_steps_per_s": None, "mpe": mpe}
    return {
        "robots": robots,
        "emulator_steps_per_s": round(emu["steps_per_s"], 1),
        "echo_steps_per_s": echo["robot_steps_per_s"],
        "ratio": ratio(emu["steps_per_s"], echo["robot_steps_per_s"]),
        "flow_echo_steps_per_s": flow["robot_steps_per_s"],
        "flow_echo_ratio": ratio(flow["robot_steps_per_s"], echo["robot_steps_per_s"]),
        "ratio_to_flow_echo": ratio(emu["steps_per_s"], flow["robot_steps_per_s"]),
        "flow_echo_answers_after_robot_step": flow["answers_after_robot_step"],
        "flow_echo_cpu_us_per_robot_step": flow["cpu_us_per_robot_step"],
        "flow_step_echo_steps_per_s": stepped["robot_steps_per_s"],
        "flow_step_echo_answers_after_robot_step": stepped["answers_after_robot_step"],
        "flow_step_echo_cpu_us_per_robot_step": stepped["cpu_us_per_robot_step"],
        "flow_step_echo_ratio_to_flow_echo": ratio(
            stepped["robot_steps_per_s"], flow["robot_steps_per_s"]
        ),
        "ratio_to_flow_step_echo": ratio(emu["steps_per_s"], stepped["robot_steps_per_s"]),
        **versus_mpe,
        "cpu_us_per_robot_step": emu["cpu_us_per_robot_step"],
        "cpu_s_before_run": emu["cpu_s_before_run"],
        "emulator_ticks": emu["ticks"],
        "echo_ticks": echo["ticks"],
        **{f"robot_{k}": v for k, v in (emu["memory"] or {}).items()},
        **secure,
    }


def main(argv: list[str] | None = None) -> int:
    ns = parse(argv)
    exit_on_sigterm()
    keys = None
    try:
        flags = ("--exec-robots",) if ns.exec_robots else ()
        flags += tuple(arg for text in ns.set for arg in ("--set", text))
        sizes = zip(ns.robots, ns.emulator_ticks, ns.echo_ticks, ns.mpe_steps, strict=True)
        keys = make_credentials(max(ns.robots)) if ns.secure else None
        results = [
            measure(n, emu, echo, mpe, ns.timeout, flags, keys, ns.secure_runs)
            for n, emu, echo, mpe in sizes
        ]
    except (BenchmarkError, EchoError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        if keys is not None:
            shutil.rmtree(keys.parent)
    doc = {
        "machine": machine(),
        "exec_robots": ns.exec_robots,
        "set": ns.set,
        "secure_runs": ns.secure_runs if ns.secure else 0,
        "results": results,
    }
    emit(doc, ns.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
