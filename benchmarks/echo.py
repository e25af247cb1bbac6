"""The transport ceiling of the lockstep benchmark: a bare zenoh echo with the emulator's layout.

A router (`swarm router`), one world and N robots, each a separate OS process, every one but the
router a peer of the router. Per tick the world publishes one ~100-byte message on each robot's
own key and waits until every robot has sent it back; robots do nothing but answer. What the
emulator adds on top of this (physics, sensors, learning, the Q service) is what its ratio to
the echo costs.

`--flow emulator` adds what the emulator's lockstep tick crosses besides: a Q service process,
a Tick from the world to it each tick, an Update from each robot to it with each answer, and a
Delta from it to every robot once all of a tick's Updates are in; a robot answers tick t only
once the Delta of tick t-1 has arrived, as the emulator's robots do. Messages have the sizes
of the emulator's (docs/PERFORMANCE.md, "Bytes on each key"), and still nothing is computed:
this is the ceiling of any implementation of the emulator's message flow on this machine.
`--flow fused` is that flow with the Update inside the Cmd (one publication, which the world
and the Q service both receive).

`--robot-step` has each robot of a flow also run the emulator robot's own Python for its step
(benchmarks/robot_step.py's `RobotStep`: decode and check an Obs, learn and choose, encode the
Cmd and the Update, journal the batch, decode, check and apply a Delta) before it answers, on
zenoh's thread where the echo answers: the flow with the robot's work in it and nothing else
of the emulator's (no physics, sensing or merge). Flow robots send their CPU seconds over the
timed ticks with their last answer, and the world reports its own and theirs per robot-step.

Run alone: `python benchmarks/echo.py --robots 16 --ticks 3000` prints the world's JSON result.
The same file is the world, robot and Q service processes (`--role world|robot|qserver`).
"""

from __future__ import annotations

import argparse
import atexit
import json
import os
import queue
import signal
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh
from common import exit_on_sigterm, free_endpoint, start, stop

from swarm.transport import ZenohArgs, few_zenoh_threads, open_session

MESSAGE = struct.Struct("<iq")
"""Robot id and tick; robots send the whole message back unchanged."""
CPU = struct.Struct("<d")
"""A flow robot's CPU seconds over the timed ticks, after its flag byte in its last timed Cmd
(the only answer of `MESSAGE.size + 1 + CPU.size` bytes: a Cmd has 14, a fused one 30)."""
STEPPED = b"\x01"
"""The first byte after a flow robot's `MESSAGE` when it ran the robot's step (`--robot-step`)."""
PAYLOAD_BYTES = 100
PADDING = bytes(PAYLOAD_BYTES - MESSAGE.size)
FLOWS = ("bare", "emulator", "fused")
"""The message flows the echo can run (module docstring)."""
OBS_BYTES, CMD_BYTES, UPDATE_BYTES, DELTA_BYTES = 61, 14, 16, 67
"""The emulator's messages at 16 robots (benchmarks/bandwidth.py); its Tick is about 8 + N."""
STOP_SIGNALS = {signal.SIGTERM, signal.SIGINT}
QSERVER = "qserver"
"""The Q service's name on the echo's liveliness key."""
START_TIMEOUT_S = 90.0
"""How long the router may take to listen and the robots to join (64 starting on 2 cores)."""
MERGE_TIMEOUT_S = 2.0
"""The flow Q service's merge deadline, the emulator's default (`clock.merge_timeout_s`)."""
REPLY_TIMEOUT_S = 10.0
"""How long a timed tick may wait for its answers before the run counts as failed."""
RESEND_S = 0.5
"""Warm-up only: republish to robots that have not answered, as a robot's subscription may reach
the world a moment after its liveliness token."""


class EchoError(RuntimeError):
    """The echo could not run or finish; the message says which process and why."""


class EchoKeys:
    """The echo's keys, under `bench/<swarm>/`, apart from any emulator swarm's."""

    def __init__(self, swarm: str) -> None:
        self.root = f"bench/{swarm}"

    def obs(self, robot: int | str) -> str:
        return f"{self.root}/robot/{robot}/obs"

    def cmd(self, robot: int | str) -> str:
        return f"{self.root}/robot/{robot}/cmd"

    def alive(self, robot: int | str) -> str:
        return f"{self.root}/alive/{robot}"

    def update(self, robot: int | str) -> str:
        return f"{self.root}/robot/{robot}/update"

    @property
    def tick(self) -> str:
        return f"{self.root}/tick"

    @property
    def delta(self) -> str:
        return f"{self.root}/delta"


def peer(endpoint: str, mesh: bool = True) -> ZenohArgs:
    """The emulator's peer layout: connect to the router, listen on an ephemeral loopback port;
    robots (`mesh` off, as the emulator's robots whose encoder hears no broadcasts) link to the
    router and to the peers that connect to them, not to each other."""
    return ZenohArgs("peer", (endpoint,), ("tcp/127.0.0.1:0",), mesh=mesh)


# --- the world process ----------------------------------------------------------------------


def run_world(
    z: ZenohArgs, keys: EchoKeys, robots: int, ticks: int, warmup: int, flow: str = "bare"
) -> dict[str, Any]:
    """Wait for every robot (and the Q service of a flow with one), warm up, then time `ticks`
    lockstep ticks."""
    replies: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
    joins: queue.SimpleQueue[zenoh.Sample] = queue.SimpleQueue()
    block = zenoh.CongestionControl.BLOCK
    padding = PADDING if flow == "bare" else bytes(OBS_BYTES - MESSAGE.size)
    tick_padding = bytes(max(0, 8 + robots - MESSAGE.size))
    with open_session(z) as session:
        pubs = [
            session.declare_publisher(keys.obs(i), congestion_control=block, express=True)
            for i in range(robots)
        ]
        pub_tick = session.declare_publisher(keys.tick, congestion_control=block, express=True)
        decls = [
            session.declare_subscriber(keys.cmd("*"), replies.put),
            session.liveliness().declare_subscriber(keys.alive("*"), joins.put, history=True),
        ]

        latencies: list[float] = []
        stepped = 0  # timed answers after a robot's step
        last: list[bytes] = []  # the answers of the last timed tick

        def tick(t: int, timeout_s: float, resend_s: float | None) -> None:
            nonlocal stepped
            if flow != "bare":
                pub_tick.put(MESSAGE.pack(-1, t) + tick_padding)
            timed = latencies if resend_s is None else None
            answers = last if t == warmup + ticks - 1 else None
            stepped += _tick(pubs, replies, t, timeout_s, resend_s, padding, timed, answers)

        try:
            began = time.monotonic()
            _wait_for_robots(joins, keys, robots + (flow != "bare"))
            joined = time.monotonic()
            for t in range(warmup):
                tick(t, START_TIMEOUT_S, RESEND_S)
            print(
                f"echo world: {robots} robots joined in {joined - began:.1f} s, "
                f"{warmup} warm-up ticks in {time.monotonic() - joined:.1f} s",
                file=sys.stderr,
            )
            started = time.perf_counter()
            cpu_at = time.process_time()
            stepped = 0
            for t in range(warmup, warmup + ticks):
                tick(t, REPLY_TIMEOUT_S, None)
            seconds = time.perf_counter() - started
            world_cpu = time.process_time() - cpu_at
            cuts = statistics.quantiles(latencies, n=100, method="inclusive")
        finally:
            for d in decls:
                d.undeclare()
    return {
        "flow": flow,
        "robots": robots,
        "ticks": ticks,
        "warmup_ticks": warmup,
        "seconds": round(seconds, 4),
        "ticks_per_s": round(ticks / seconds, 1),
        "robot_steps_per_s": round(ticks * robots / seconds, 1),
        "answer_ms": {"p50": ms(cuts[49]), "p99": ms(cuts[98])},
        "answers_after_robot_step": stepped,
        "cpu_us_per_robot_step": _cpu_per_step(world_cpu, last, ticks * robots, flow),
    }


def _cpu_per_step(
    world_s: float, answers: list[bytes], steps: int, flow: str
) -> dict[str, float | None]:
    """The world's and the robots' CPU µs per robot-step over the timed ticks; the robots'
    from the CPU seconds each flow robot sent with its last answer (None unless every one did:
    the bare flow's robots send none)."""
    size = MESSAGE.size + 1 + CPU.size
    robots = [CPU.unpack_from(a, MESSAGE.size + 1)[0] for a in answers if len(a) == size]
    every = flow != "bare" and len(robots) == len(answers)
    return {
        "world": round(world_s / steps * 1e6, 1),
        "robot": round(sum(robots) / steps * 1e6, 1) if every else None,
    }


def ms(seconds: float) -> float:
    return round(1000 * seconds, 3)


def _wait_for_robots(joins: queue.SimpleQueue[zenoh.Sample], keys: EchoKeys, count: int) -> None:
    """Until `count` liveliness tokens (the robots', and the Q service's if it runs) are there."""
    alive: set[str] = set()
    deadline = time.monotonic() + START_TIMEOUT_S
    while len(alive) < count:
        try:
            sample = joins.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            raise EchoError(
                f"only {len(alive)} of {count} processes joined within {START_TIMEOUT_S:g} s"
            ) from None
        robot = str(sample.key_expr).removeprefix(keys.alive(""))
        if sample.kind == zenoh.SampleKind.PUT:
            alive.add(robot)
        else:
            alive.discard(robot)


def _tick(
    pubs: list[zenoh.Publisher],
    replies: queue.SimpleQueue[zenoh.Sample],
    tick: int,
    timeout_s: float,
    resend_s: float | None,
    padding: bytes = PADDING,
    latencies: list[float] | None = None,
    answers: list[bytes] | None = None,
) -> int:
    """Publish one message per robot and wait until every robot has answered this tick; append
    to `latencies` the seconds from the first publication to each robot's answer (what the
    world's `command_latency_ms` measures in the emulator), and to `answers` each robot's
    answer. Returns how many of the answers say that their robot ran the robot's step for them
    (`STEPPED`)."""
    messages = [MESSAGE.pack(i, tick) + padding for i in range(len(pubs))]
    sent = time.monotonic()
    for pub, message in zip(pubs, messages, strict=True):
        pub.put(message)
    missing = set(range(len(pubs)))
    now = time.monotonic()
    deadline = now + timeout_s
    resend_at = now + resend_s if resend_s is not None else deadline
    stepped = 0
    while missing:
        now = time.monotonic()
        if now >= deadline:
            raise EchoError(
                f"tick {tick}: no answer from robots {sorted(missing)} in {timeout_s} s"
            )
        if resend_s is not None and now >= resend_at:
            for i in missing:
                pubs[i].put(messages[i])
            resend_at = now + resend_s
        try:
            sample = replies.get(timeout=min(deadline, resend_at) - now)
        except queue.Empty:
            continue
        answer = sample.payload.to_bytes()
        robot, answered = MESSAGE.unpack_from(answer)
        if answered == tick and robot in missing:
            missing.discard(robot)
            stepped += answer[MESSAGE.size : MESSAGE.size + 1] == STEPPED
            if answers is not None:
                answers.append(answer)
            if latencies is not None:
                latencies.append(time.monotonic() - sent)
    return stepped


# --- a robot process ------------------------------------------------------------------------


def _serve_until_stopped(
    session: zenoh.Session,
    keys: EchoKeys,
    name: int | str,
    subs: list,
    every: Callable[[], None] | None = None,
) -> None:
    """Announce `name` and serve from zenoh's callback threads until SIGTERM or SIGINT, calling
    `every` each `MERGE_TIMEOUT_S / 4` meanwhile."""
    # Declared last: once the world sees the token, the subscriptions are on their way too.
    token = session.liveliness().declare_token(keys.alive(name))
    if every is None:
        signal.sigwait(STOP_SIGNALS)
    else:
        while signal.sigtimedwait(STOP_SIGNALS, MERGE_TIMEOUT_S / 4) is None:
            every()
    token.undeclare()
    for sub in subs:
        sub.undeclare()


def block_stop_signals() -> None:
    """Before zenoh starts its threads, which inherit the mask: otherwise the kernel may hand
    SIGTERM to a zenoh thread and a main thread blocked on a queue never runs the handler (seen
    here: 1 robot in 64 never stopped). `_serve_until_stopped`'s sigwait takes it instead."""
    signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)


def run_robot(z: ZenohArgs, keys: EchoKeys, robot: int) -> None:
    """Answer every message on the robot's key, from zenoh's callback thread, until SIGTERM."""
    block_stop_signals()
    block = zenoh.CongestionControl.BLOCK
    with open_session(z) as session:
        pub = session.declare_publisher(keys.cmd(robot), congestion_control=block, express=True)
        sub = session.declare_subscriber(keys.obs(robot), lambda sample: pub.put(sample.payload))
        _serve_until_stopped(session, keys, robot, [sub])


def run_flow_robot(
    z: ZenohArgs,
    keys: EchoKeys,
    robot: int,
    warmup: int,
    ticks: int,
    flow: str,
    step: Callable[[int], object] | None = None,
) -> None:
    """Answer tick t's message with a Cmd and an Update (`fused`: one Cmd carrying both) once
    the Delta of tick t-1 has come, after `step(t)` if given; during the warm-up without
    waiting for the Delta (a subscription may reach its publisher a moment after the token).
    The last timed tick's Cmd also carries the process's CPU seconds over the timed ticks
    (`CPU`)."""
    block_stop_signals()
    block = zenoh.CongestionControl.BLOCK
    lock = threading.Lock()
    merged = -1
    waiting: int | None = None
    fused = flow == "fused"
    cmd_padding = bytes(CMD_BYTES + UPDATE_BYTES * fused - MESSAGE.size)
    if step is not None:
        cmd_padding = STEPPED + cmd_padding[1:]
    update_padding = bytes(UPDATE_BYTES - MESSAGE.size)
    with open_session(z) as session:
        pub_cmd = session.declare_publisher(keys.cmd(robot), congestion_control=block, express=True)
        pub_update = session.declare_publisher(
            keys.update(robot), congestion_control=block, express=True
        )

        cpu_at = 0.0  # when the first timed tick came

        def answer(tick: int) -> None:
            nonlocal cpu_at
            if tick == warmup:
                cpu_at = time.process_time()
            if step is not None:
                step(tick)
            message = MESSAGE.pack(robot, tick) + cmd_padding
            if tick == warmup + ticks - 1:
                message = message[: MESSAGE.size + 1] + CPU.pack(time.process_time() - cpu_at)
            pub_cmd.put(message)
            if not fused:
                pub_update.put(MESSAGE.pack(robot, tick) + update_padding)

        def on_obs(sample: zenoh.Sample) -> None:
            nonlocal waiting
            _, tick = MESSAGE.unpack_from(sample.payload.to_bytes())
            with lock:
                ready = tick < warmup or merged >= tick - 1
                if not ready:
                    waiting = tick
            if ready:
                answer(tick)

        def on_delta(sample: zenoh.Sample) -> None:
            nonlocal merged, waiting
            _, tick = MESSAGE.unpack_from(sample.payload.to_bytes())
            with lock:
                merged = max(merged, tick)
                due = waiting if waiting is not None and merged >= waiting - 1 else None
                if due is not None:
                    waiting = None
            if due is not None:
                answer(due)

        subs = [
            session.declare_subscriber(keys.obs(robot), on_obs),
            session.declare_subscriber(keys.delta, on_delta),
        ]
        _serve_until_stopped(session, keys, robot, subs)


def run_flow_qserver(z: ZenohArgs, keys: EchoKeys, robots: int, flow: str) -> None:
    """Publish the Delta of a tick once every robot's Update for it is in, or `MERGE_TIMEOUT_S`
    after its first one, as the emulator's Q service does; take the world's Ticks too. (The
    timeout: in a warm-up tick a robot's Update may go out before its route to this service is
    there, and without it every robot would wait for that tick's Delta for ever.)"""
    block_stop_signals()
    block = zenoh.CongestionControl.BLOCK
    lock = threading.Lock()
    arrived: dict[int, tuple[set[int], float]] = {}
    padding = bytes(DELTA_BYTES - MESSAGE.size)
    with open_session(z) as session:
        pub = session.declare_publisher(keys.delta, congestion_control=block, express=True)

        def merged(tick: int) -> None:
            """Under `lock`: forget `tick` and the ticks before it."""
            for t in [t for t in arrived if t <= tick]:
                del arrived[t]

        def on_update(sample: zenoh.Sample) -> None:
            robot, tick = MESSAGE.unpack_from(sample.payload.to_bytes())
            with lock:
                got, _ = arrived.setdefault(tick, (set(), time.monotonic()))
                got.add(robot)
                done = len(got) == robots
                if done:
                    merged(tick)
            if done:
                pub.put(MESSAGE.pack(-1, tick) + padding)

        def overdue() -> None:
            now = time.monotonic()
            with lock:
                late = [t for t, (_, first) in arrived.items() if now - first > MERGE_TIMEOUT_S]
                if late:
                    merged(max(late))
            if late:
                pub.put(MESSAGE.pack(-1, max(late)) + padding)

        updates = keys.cmd("*") if flow == "fused" else keys.update("*")
        subs = [
            session.declare_subscriber(updates, on_update),
            session.declare_subscriber(keys.tick, lambda sample: sample.payload.to_bytes()),
        ]
        _serve_until_stopped(session, keys, QSERVER, subs, every=overdue)


def robot_step(robot: int, ticks: int) -> Callable[[int], object]:
    """The emulator robot's step for ticks 0 to `ticks` - 1 (`--robot-step`), with no clock in
    it, each tick's once (a warm-up resend is answered again, not stepped again); its journal
    in a directory removed at exit. Its Deltas hold one entry, where the emulator's hold one
    for each robot that updated the table in that tick."""
    from robot_step import RobotStep  # the robot's code, imported only by robots that run it

    run_dir = tempfile.TemporaryDirectory(prefix=f"echo-robot-{robot}-")
    atexit.register(run_dir.cleanup)
    step = RobotStep(ticks, 1, 0, Path(run_dir.name), seed=robot)
    atexit.register(step.close)
    done = -1

    def once(tick: int) -> None:
        nonlocal done
        if tick > done:
            done = tick
            step(tick, int)

    return once


# --- the layout: starting and stopping the processes ----------------------------------------


def _wait_until_listening(router: subprocess.Popen, timeout_s: float) -> None:
    """Block until the router logs that it listens (its stderr is drained from then on)."""
    lines: list[str] = []
    ready = threading.Event()

    def drain() -> None:
        for line in router.stderr:
            lines.append(line)
            if "listening" in line:
                ready.set()
        ready.set()

    threading.Thread(target=drain, daemon=True).start()
    ready.wait(timeout_s)
    if not any("listening" in line for line in lines):
        raise EchoError("the router did not start:\n" + "".join(lines))


def run_echo(
    robots: int,
    ticks: int,
    warmup: int,
    timeout_s: float = 600.0,
    flow: str = "bare",
    step: bool = False,
) -> dict[str, Any]:
    """Run router, world, `robots` robots (and the Q service of a flow with one) as separate
    processes; the world's result. `step`: the robots run the emulator robot's step too."""
    swarm = f"bench-{uuid.uuid4().hex[:12]}"
    endpoint = free_endpoint()
    me = [sys.executable, os.path.abspath(__file__)]
    common = ["--swarm", swarm, "--connect", endpoint]
    router_argv = [sys.executable, "-m", "cli", "router", "--swarm", swarm, "--listen", endpoint]
    router = start(router_argv, stderr=subprocess.PIPE, text=True)
    others: list[subprocess.Popen] = []
    try:
        _wait_until_listening(router, START_TIMEOUT_S)
        common += ["--flow", flow, "--robots", str(robots), "--warmup", str(warmup)]
        common += ["--ticks", str(ticks)]  # robots that run the robot's step need it too
        world_argv = [*me, "--role", "world", *common]
        world = start(world_argv, stdout=subprocess.PIPE, text=True)
        others.append(world)
        if flow != "bare":
            others.append(start([*me, "--role", "qserver", *common]))
        robot_argv = [*me, "--role", "robot", *common, *(["--robot-step"] if step else [])]
        others += [start([*robot_argv, "--id", str(i)]) for i in range(robots)]
        try:
            out, _ = world.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise EchoError(f"the echo world did not finish within {timeout_s:g} s") from None
        if world.returncode != 0:
            raise EchoError(f"the echo world exited with code {world.returncode}")
        return {**json.loads(out), "robot_step": step}
    finally:
        stop(others)
        stop([router])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--role", choices=("run", "world", "robot", "qserver"), default="run")
    ap.add_argument("--flow", choices=FLOWS, default="bare", help="message flow (module docstring)")
    ap.add_argument("--robots", type=int, default=4, metavar="N", help="robot processes")
    ap.add_argument("--ticks", type=int, default=5000, help="timed ticks (default: %(default)s)")
    ap.add_argument("--warmup", type=int, default=200, help="untimed first ticks")
    ap.add_argument(
        "--robot-step",
        action="store_true",
        help="robots of a flow also run the emulator robot's step (module docstring)",
    )
    ap.add_argument("--id", type=int, default=0, help="robot id (--role robot)")
    ap.add_argument("--swarm", help="echo swarm name (--role world|robot)")
    ap.add_argument("--connect", help="router endpoint (--role world|robot)")
    ns = ap.parse_args(argv)
    if ns.role == "robot":
        few_zenoh_threads()  # zenoh's threads as in the emulator's robots, for an honest ceiling
    try:
        keys = EchoKeys(ns.swarm)
        if ns.role == "run":
            exit_on_sigterm()
            if ns.robot_step and ns.flow == "bare":
                ap.error("--robot-step needs --flow emulator or fused")
            result = run_echo(ns.robots, ns.ticks, ns.warmup, flow=ns.flow, step=ns.robot_step)
        elif ns.role == "world":
            exit_on_sigterm()
            result = run_world(peer(ns.connect), keys, ns.robots, ns.ticks, ns.warmup, ns.flow)
        elif ns.role == "qserver":
            run_flow_qserver(peer(ns.connect), keys, ns.robots, ns.flow)
            return 0
        elif ns.flow == "bare":
            run_robot(peer(ns.connect, mesh=False), keys, ns.id)
            return 0
        else:
            step = robot_step(ns.id, ns.warmup + ns.ticks) if ns.robot_step else None
            run_flow_robot(
                peer(ns.connect, mesh=False), keys, ns.id, ns.warmup, ns.ticks, ns.flow, step
            )
            return 0
    except EchoError as exc:
        print(f"echo: error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
