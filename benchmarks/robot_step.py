"""What each part of a robot's step costs in process, against the bare echo robot's answer.

A robot step (robots/node.py) decodes its Obs, checks it, broadcasts its Motion, learns and
chooses (`Learner.step`), encodes and sends its Cmd and its Update, journals the batch, and,
once per tick, decodes and checks a Delta. This runs those parts step after step, in process
and without zenoh (the Obs come from a robot driving along the random scenario; the journal is
the robot's own, `RobotFiles`), and times each with the CPU clock, so the sum is
what the robot's Python does per step; the rest of a robot's CPU per step, measured by
benchmarks/realtime_scale.py, goes to messaging (zenoh's threads, the kernel, thread wake-ups).
The ceiling is the echo robot's work in the same run: decode a payload and put one back on a
zenoh publisher (a session of its own with nobody else on it).

`--turns K` also runs the step in K robot processes taking turns (`turns`: a ring of pipes, no
zenoh), against one process taking its turns alone the same way: what K processes sharing the
cores cost a step, as in a lockstep tick, whose robots all step between two steps of one. Prints
JSON:

    python benchmarks/robot_step.py --steps 5000
    python benchmarks/robot_step.py --steps 5000 --turns 4 16 64
    python benchmarks/robot_step.py --steps 5000 --delta-entries 100 --delta-acks 100
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import signal
import statistics
import sys
import tempfile
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
from common import emit, machine

from robots.learner import Learner
from robots.node import RobotFiles
from swarm.codec import decode, encode
from swarm.config import load_scenario
from swarm.protocol import Delta, Motion, Obs
from swarm.runtime import die_with_parent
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


class RobotStep:
    """One robot's inputs and state (robot 3 of the random scenario at 16 robots), so that the
    same step runs in process (`parts`) and in processes taking turns (`turns`)."""

    def __init__(self, n: int, entries: int, acks: int, run_dir: Path, seed: int = 1) -> None:
        scenario = load_scenario(SCENARIO, robots=16)
        self.learner = Learner(scenario, 3, np.random.default_rng(seed))
        spec = scenario.robots[3]
        sensed = ((0, 0, 1, 0, 0), (0.0, 0.0, 0.3, 0.0, 0.0), ())
        x, y = spec.start
        self.payloads = [
            encode(Obs(t, 0, 0, x + 0.001 * t, y, 0.3, 0.25, *spec.goal, *sensed)) for t in range(n)
        ]
        n_states = self.learner.replica.shape[0]
        cells = [(k * 7 % n_states, k % 4, -0.01 * k) for k in range(entries)]
        acked = tuple((r, 10 + r) for r in range(acks))
        self.deltas = [
            encode(Delta.of(-1, t, t + 1, t, tuple(sorted(cells)), acked)) for t in range(n)
        ]
        self.files = RobotFiles(run_dir, 3, resume=False)  # makes `run_dir`

    def __call__(self, i: int, clock: Callable[[], int]) -> tuple[int, ...]:
        """Step `i`: the clock's reading before the first part and after each (`PARTS`)."""
        learner, files = self.learner, self.files
        t0 = clock()
        obs = decode(self.payloads[i], Obs)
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
        got = decode(self.deltas[i], Delta)
        t9 = clock()
        learner.check_delta(got)
        t10 = clock()
        learner.apply_delta(got)
        t11 = clock()
        return t0, t1, t2, t3, t4, t5, t6, t7, t8, t9, t10, t11

    def close(self) -> None:
        self.files.close()


def parts(n: int, entries: int = 1, acks: int = 0) -> dict[str, float]:
    """CPU µs per step of each part, in the order a robot does them, step after step (so each
    batch holds one tick's transition, as in lockstep), less the clock's own cost; each step's
    Delta holds `entries` changed entries and `acks` acknowledgements."""
    spent = [0] * len(PARTS)
    clock = time.process_time_ns
    with tempfile.TemporaryDirectory() as run_dir:
        step = RobotStep(n, entries, acks, Path(run_dir))
        try:
            for i in range(n):
                times = step(i, clock)
                for j in range(len(PARTS)):
                    spent[j] += times[j + 1] - times[j]
        finally:
            step.close()
    timer = timer_ns(clock, n)
    return {part: round((ns / n - timer) / 1000, 2) for part, ns in zip(PARTS, spent, strict=True)}


TURNS_S_PER_STEP = 2e-3
"""How long a step in turns may take at most, the machine busy, before the run fails."""


def turns(
    k: int, n: int, entries: int = 1, acks: int = 0, make: Callable[..., RobotStep] = RobotStep
) -> list[float]:
    """CPU µs per step of each of `k` robot processes taking turns, in a ring: each waits for a
    byte on its pipe, steps (each with a step of its own, `make`; as `parts` does, but timed
    whole, with no clock inside) and passes the byte on. One runs at a time, and between two
    steps of one process the other k - 1 ran theirs, as in a lockstep tick: what switching
    among k processes costs a step, with no zenoh and nothing else running. The first fifth of
    the steps is a warm-up, not counted. RuntimeError if a process fails (the ring then ends)
    or the whole takes longer than `TURNS_S_PER_STEP` a step; no process is left running."""
    timeout_s = max(60.0, TURNS_S_PER_STEP * k * n)
    pids: list[int] = []
    fds: set[int] = set()
    with tempfile.TemporaryDirectory() as run_dir:
        try:
            rings = [os.pipe() for _ in range(k)]
            results_r, results_w = os.pipe()
            fds = {fd for pair in rings for fd in pair} | {results_r, results_w}
            for me in range(k):
                pid = os.fork()
                if pid == 0:  # a robot: it keeps its own read end and the next one's write end
                    status = 1
                    try:
                        inbox, outbox = rings[me][0], rings[(me + 1) % k][1]
                        for fd in fds - {inbox, outbox, results_w}:
                            os.close(fd)
                        die_with_parent()
                        step = make(n, entries, acks, Path(run_dir) / str(me), seed=me)
                        status = _take_turns(me, k, step, inbox, outbox, results_w, n)
                    except BaseException:
                        traceback.print_exc()
                    finally:
                        os._exit(status)
                pids.append(pid)
            os.write(rings[0][1], b"t")  # the first turn
            for fd in fds - {results_r}:
                os.close(fd)  # the robots' alone: one that ends ends the ring
            fds = {results_r}
            report = _read_all(results_r, time.monotonic() + timeout_s, timeout_s)
        finally:
            for fd in fds:
                with contextlib.suppress(OSError):  # closed before a failure
                    os.close(fd)
            for pid in pids:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(pid, signal.SIGKILL)
                os.waitpid(pid, 0)
    us = [float(v) for v in report.split()]
    if len(us) != k:
        raise RuntimeError(f"{len(us)} of the {k} processes taking turns reported")
    return us


def _take_turns(
    me: int, k: int, step: RobotStep, inbox: int, outbox: int, results: int, n: int
) -> int:
    """Process `me` of `k` in `turns`: its steps, then its CPU µs per counted step on `results`."""
    clock = time.thread_time_ns
    spent = 0
    try:
        for i in range(n):
            if not os.read(inbox, 1):
                return 1  # the ring broke: another process ended
            began = clock()
            step(i, int)  # no clock inside the step
            if i >= n // 5:
                spent += clock() - began
            if i < n - 1 or me < k - 1:  # the first process has taken its last turn
                os.write(outbox, b"t")
    finally:
        step.close()
    os.write(results, f"{spent / (n - n // 5) / 1000:.2f}\n".encode())
    return 0


def _read_all(fd: int, deadline: float, timeout_s: float) -> str:
    """Everything written on `fd` until its last writer closed it, or RuntimeError at `deadline`."""
    chunks = []
    while True:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            raise RuntimeError(f"the processes taking turns did not end in {timeout_s:g} s")
        chunk = os.read(fd, 65536)
        if not chunk:
            return b"".join(chunks).decode()
        chunks.append(chunk)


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
    ap.add_argument(
        "--turns",
        type=int,
        nargs="+",
        default=[],
        metavar="K",
        help="also run the step in K processes taking turns, for each K (`turns`), and alone in "
        "one process the same way, which the figures are compared with",
    )
    ap.add_argument("--output", type=Path, help="also write the JSON document here")
    ns = ap.parse_args(argv)
    if ns.steps < 5 or ns.delta_entries < 0 or ns.delta_acks < 0 or min(ns.turns, default=1) < 1:
        print("error: --steps must be at least 5, --turns at least 1, --delta-entries and "
              "--delta-acks at least 0", file=sys.stderr)  # fmt: skip
        return 2
    costs = parts(ns.steps, ns.delta_entries, ns.delta_acks)
    total = round(sum(costs.values()), 1)
    taking_turns: dict[str, Any] = {}  # before any zenoh session: the robots are forked
    if ns.turns:
        (alone,) = turns(1, ns.steps, ns.delta_entries, ns.delta_acks)
        processes = {}
        for k in ns.turns:
            us = turns(k, ns.steps, ns.delta_entries, ns.delta_acks)
            mid = statistics.median(us)
            processes[str(k)] = {
                "median_us": round(mid, 1),
                "min_us": round(min(us), 1),
                "max_us": round(max(us), 1),
                "over_alone": round(mid / alone, 2),
            }
        taking_turns = {"alone_us": round(alone, 1), "processes": processes}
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
            **({"turns": taking_turns} if taking_turns else {}),
        },
        ns.output,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
