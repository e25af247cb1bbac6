"""What each part of a robot's step costs in process, against the bare echo robot's answer.

A robot step (robots/node.py) decodes its Obs, checks it, broadcasts its Motion, learns and
chooses (`Learner.step`), encodes and sends its Cmd and its Update, journals the batch, and,
once per tick, decodes and checks a Delta. This runs those parts step after step, in process
and without zenoh (the Obs come from a robot driving along the random scenario; the journal is
the robot's own, `RobotFiles`), and times each with the CPU clock, so the sum is
what the robot's Python does per step; the rest of a robot's CPU per step, measured by
benchmarks/realtime_scale.py, goes to messaging (zenoh's threads, the kernel, thread wake-ups).
The ceiling is the echo robot's work in the same run: decode a payload and put one back on a
zenoh publisher (a session of its own with nobody else on it). Prints JSON:

    python benchmarks/robot_step.py --steps 5000
    python benchmarks/robot_step.py --steps 5000 --delta-entries 100 --delta-acks 100
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
from common import emit, machine

from robots.learner import Learner
from robots.node import RobotFiles
from swarm.codec import decode, encode
from swarm.config import load_scenario
from swarm.protocol import Delta, Motion, Obs
from swarm.transport import ZenohArgs, open_session

SCENARIO = Path(__file__).resolve().parent.parent / "deploy" / "scenarios" / "random.toml"
PARTS = (
    "decode_obs",
    "check_obs",
    "motion",
    "learner_step",
    "encode_cmd",
    "outgoing",
    "encode_update",
    "journal",
    "decode_delta",
    "check_delta",
    "apply_delta",
)
"""The parts of a step, in the order a robot does them (robots/node.py)."""


def per_call_us(fn: Callable[[int], object], n: int) -> float:
    start = time.process_time()
    for i in range(n):
        fn(i)
    return round((time.process_time() - start) / n * 1e6, 2)


def parts(n: int, entries: int = 1, acks: int = 0) -> dict[str, float]:
    """CPU µs per step of each part, in the order a robot does them, step after step (so each
    batch holds one tick's transition, as in lockstep), less the clock's own cost; each step's
    Delta holds `entries` changed entries and `acks` acknowledgements."""
    scenario = load_scenario(SCENARIO, robots=16)
    learner = Learner(scenario, 3, np.random.default_rng(1))
    spec = scenario.robots[3]
    sensed = ((0, 0, 1, 0, 0), (0.0, 0.0, 0.3, 0.0, 0.0), ())
    x, y = spec.start
    payloads = [
        encode(Obs(t, 0, 0, x + 0.001 * t, y, 0.3, 0.25, *spec.goal, *sensed)) for t in range(n)
    ]
    n_states = learner.replica.shape[0]
    cells = [(k * 7 % n_states, k % 4, -0.01 * k) for k in range(entries)]
    acked = tuple((r, 10 + r) for r in range(acks))
    deltas = [encode(Delta.of(-1, t, t + 1, t, tuple(sorted(cells)), acked)) for t in range(n)]
    spent = dict.fromkeys(PARTS, 0)
    clock = time.process_time_ns
    with tempfile.TemporaryDirectory() as run_dir:
        files = RobotFiles(Path(run_dir), 3, resume=False)
        try:
            for i in range(n):
                t0 = clock()
                obs = decode(payloads[i], Obs)
                t1 = clock()
                learner.check(obs)
                t2 = clock()
                Motion(3, obs.tick, obs.x, obs.y, obs.heading, obs.speed)
                t3 = clock()
                cmd, _ = learner.step(obs, {})
                t4 = clock()
                encode(cmd)
                t5 = clock()
                update = learner.outgoing(obs.tick, lockstep=True, flush=False)
                t6 = clock()
                payload = encode(update)
                t7 = clock()
                files.journal(learner, obs.tick, len(update.states), payload)
                t8 = clock()
                got = decode(deltas[i], Delta)
                t9 = clock()
                learner.check_delta(got)
                t10 = clock()
                learner.apply_delta(got)
                t11 = clock()
                for part, dt in zip(
                    PARTS, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4, t6 - t5, t7 - t6,
                            t8 - t7, t9 - t8, t10 - t9, t11 - t10), strict=True
                ):  # fmt: skip
                    spent[part] += dt
        finally:
            files.close()
    timer = timer_ns(clock, n)
    return {part: round((ns / n - timer) / 1000, 2) for part, ns in spent.items()}


def timer_ns(clock: Callable[[], int], n: int) -> float:
    """What one reading of `clock` adds to an interval, in ns (subtracted from every part)."""
    total = 0
    for _ in range(n):
        a = clock()
        total += clock() - a
    return total / n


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
    ap.add_argument(
        "--delta-entries",
        type=int,
        default=1,
        metavar="E",
        help="entries in each step's Delta (default: 1; with 100 robots some 100 change a tick)",
    )
    ap.add_argument(
        "--delta-acks",
        type=int,
        default=0,
        metavar="A",
        help="acknowledgements in each step's Delta (default: 0; one per robot after a checkpoint)",
    )
    ap.add_argument("--output", type=Path, help="also write the JSON document here")
    ns = ap.parse_args(argv)
    if ns.steps < 1 or ns.delta_entries < 0 or ns.delta_acks < 0:
        print("error: --steps must be at least 1, --delta-entries and --delta-acks at least 0",
              file=sys.stderr)  # fmt: skip
        return 2
    costs = parts(ns.steps, ns.delta_entries, ns.delta_acks)
    total = round(sum(costs.values()), 1)
    echo = echo_answer_us(ns.steps)
    emit(
        {
            "machine": machine(),
            "steps": ns.steps,
            "delta_entries": ns.delta_entries,
            "delta_acks": ns.delta_acks,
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
