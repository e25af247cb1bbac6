"""What each part of a robot's step costs in process, against the bare echo robot's answer.

A robot step (robots/node.py) decodes its Obs, checks it, broadcasts its Motion, learns and
chooses (`Learner.step`), encodes and sends its Cmd and its Update, journals the batch, and,
once per tick, decodes and checks a Delta. This times each part on its own, in process and
without zenoh (the Obs come from a robot driving along the random scenario), so the sum is
what the robot's Python does per step; the rest of a robot's CPU per step, measured by
benchmarks/realtime_scale.py, goes to messaging (zenoh's threads, the kernel, thread wake-ups).
The ceiling is the echo robot's work in the same run: decode a payload and put one back on a
zenoh publisher (a session of its own with nobody else on it). Prints JSON:

    python benchmarks/robot_step.py --steps 5000
"""

from __future__ import annotations

import argparse
import csv
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
from echo import emit, machine

from robots.learner import Learner
from swarm.config import load_scenario
from swarm.protocol import Delta, Motion, Obs, Update, decode, encode
from swarm.transport import ZenohArgs, open_session

SCENARIO = Path(__file__).resolve().parent.parent / "deploy" / "scenarios" / "random.toml"


def per_call_us(fn: Callable[[int], object], n: int) -> float:
    start = time.process_time()
    for i in range(n):
        fn(i)
    return round((time.process_time() - start) / n * 1e6, 2)


def parts(n: int) -> dict[str, float]:
    scenario = load_scenario(SCENARIO, robots=16)
    learner = Learner(scenario, 3, np.random.default_rng(1))
    spec = scenario.robots[3]
    sensed = ((0, 0, 1, 0, 0), (0.0, 0.0, 0.3, 0.0, 0.0), ())
    x, y = spec.start
    payloads = [
        encode(Obs(t, 0, 0, x + 0.001 * t, y, 0.3, 0.25, *spec.goal, *sensed)) for t in range(n)
    ]
    obs = [decode(p, Obs) for p in payloads]
    cmds, updates = [], []

    def step(i: int) -> None:
        cmds.append(learner.step(obs[i], {})[0])

    def outgoing(i: int) -> None:
        updates.append(learner.outgoing(i, lockstep=True, flush=False))

    delta = encode(Delta(-1, 1, 2, 1, ((1, 2, 0.5),), ()))
    decoded = decode(delta, Delta)
    update = encode(Update.of(3, 1, 1, 1, ((1, 2, -0.1, 3, False),)))
    with tempfile.TemporaryFile("w", newline="") as f:
        journal = csv.writer(f)

        def write(i: int) -> None:
            journal.writerow([i, i, 1, 0, i, 0, update.hex()])
            f.flush()

        return {
            "decode_obs": per_call_us(lambda i: decode(payloads[i], Obs), n),
            "check_obs": per_call_us(lambda i: learner.check(obs[i]), n),
            "motion": per_call_us(lambda i: Motion(3, i, 1.0, 1.0, 0.3, 0.25), n),
            "learner_step": per_call_us(step, n),
            "encode_cmd": per_call_us(lambda i: encode(cmds[i]), n),
            "outgoing": per_call_us(outgoing, n),
            "encode_update": per_call_us(lambda i: encode(updates[i] or Update.of(3, 0, i, 0)), n),
            "journal": per_call_us(write, n),
            "decode_delta": per_call_us(lambda i: decode(delta, Delta), n),
            "check_delta": per_call_us(lambda i: learner.check_delta(decoded), n),
        }


def echo_answer_us(n: int) -> float:
    """The echo robot's work per step: decode what came, put an answer on a publisher."""
    payload = msgpack.packb([1, 2])
    with open_session(ZenohArgs("peer", (), ("tcp/127.0.0.1:0",))) as session:
        pub = session.declare_publisher("bench/robot_step/answer")
        try:
            return per_call_us(lambda i: pub.put(msgpack.packb(msgpack.unpackb(payload))), n)
        finally:
            pub.undeclare()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=5000, help="calls per part (default: 5000)")
    ap.add_argument("--output", type=Path, help="also write the JSON document here")
    ns = ap.parse_args(argv)
    if ns.steps < 1:
        print("error: --steps must be at least 1", file=sys.stderr)
        return 2
    costs = parts(ns.steps)
    total = round(sum(costs.values()), 1)
    echo = echo_answer_us(ns.steps)
    emit(
        {
            "machine": machine(),
            "steps": ns.steps,
            "cpu_us": costs,
            "robot_python_us_per_step": total,
            "echo_answer_us": echo,
            "ratio": round(total / echo, 1),
        },
        ns.output,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
