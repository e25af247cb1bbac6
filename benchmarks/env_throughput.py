"""Agent-steps per second of lab/envs.py's PettingZoo ParallelEnv with random actions, against
PettingZoo MPE's `simple_spread` with as many agents in the same run (benchmarks/lockstep_
throughput.py's `run_mpe`). One JSON document goes to stdout:

    python benchmarks/env_throughput.py --robots 4 16 64
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

from common import emit, machine
from lockstep_throughput import MPE_STEPS, run_mpe

from lab.envs import parallel_env
from swarm.config import load_scenario

SCENARIO = Path(__file__).resolve().parent.parent / "deploy" / "scenarios" / "random.toml"
ENV_STEPS = 40_000
"""Default agent-steps of the env per N."""


def run_env(robots: int, agent_steps: int) -> dict[str, Any]:
    """Random actions on random.toml with `robots` robots until `agent_steps` agent-steps (a new
    episode whenever every agent has ended)."""
    env = parallel_env(load_scenario(SCENARIO, robots=robots))
    env.reset(seed=0)
    for agent in env.possible_agents:
        env.action_space(agent).seed(0)
    done = 0
    started = time.perf_counter()
    while done < agent_steps:
        if not env.agents:
            env.reset()
        done += len(env.agents)
        env.step({a: env.action_space(a).sample() for a in env.agents})
    elapsed = time.perf_counter() - started
    return {"agent_steps_per_s": round(done / elapsed, 1), "agent_steps": done}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[16], metavar="N")
    ap.add_argument("--agent-steps", type=int, default=ENV_STEPS, metavar="T")
    ap.add_argument("--output", type=Path, help="also write the JSON document here")
    ns = ap.parse_args(argv)
    results = []
    for n in ns.robots:
        env = run_env(n, ns.agent_steps)
        mpe = run_mpe(n, max(50, MPE_STEPS // n))
        row: dict[str, Any] = {"robots": n, "env_agent_steps_per_s": env["agent_steps_per_s"]}
        if isinstance(mpe, dict):
            row["mpe_agent_steps_per_s"] = mpe["agent_steps_per_s"]
            row["env_over_mpe"] = round(env["agent_steps_per_s"] / mpe["agent_steps_per_s"], 3)
        else:
            row["mpe"] = mpe
        results.append(row)
        print(f"N={n}: {row}", file=sys.stderr)
    emit({"machine": machine(), "results": results}, ns.output)
    return 0


if __name__ == "__main__":
    sys.exit(main())
