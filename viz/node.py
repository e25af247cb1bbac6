"""The viewer process: wires viz.view.SwarmView to zenoh and to rerun's sinks.

It only listens: the world's State (which carries what the robots sense, so the viewer does not
subscribe to every robot's observations), the Q service's deltas, merged batches and counters,
episodes and every process's liveliness token. Its subscriptions are
declared (and its own token announced) before it asks the world for the scenario, so a
launcher that waits for the token knows the viewer will see the run from its first tick.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

import rerun as rr
import zenoh

from swarm.args import VizSink, grpc_url, serve_ports, web_viewer_url
from swarm.codec import decode
from swarm.faults import LINK_ACTIONS, FaultError, check_fault
from swarm.keys import Keys
from swarm.protocol import (
    SHARED_TABLE,
    Delta,
    Episode,
    Fault,
    Merged,
    ProtocolError,
    QStats,
    State,
    Table,
    Tick,
)
from swarm.runtime import STOP, Node, fetch_scenario, liveliness_put, write_json
from swarm.transport import ZenohArgs, open_session
from viz.view import APP_ID, SwarmView, blueprint

FLUSH_S = 0.5
"""How often buffered ticks go to the sinks (the live view lags by about this much)."""
SPAWN_PORT = 9876
"""Port of the native viewer that `--viz spawn` starts (rerun's default)."""
RECORDING = "swarm.rrd"
"""File name of `--viz save` without a file, in the run directory."""
END_WAIT_S = 2.0
"""How long a stopping viewer waits for the Q service's end (an empty Merged) if it heard the
Q service since its last one: `swarm up` stops the Q service first, and its last batches may
still be on the way."""
NICE = 19
"""How much lower the viewer's scheduling priority is than the swarm's: it only watches, and a
lockstep tick is a serial chain of processes that must not wait for a core the viewer holds."""

log = logging.getLogger("viz")


class SinkError(RuntimeError):
    """A sink cannot be opened: the message says which and why."""


class VizNode(Node):
    """Decodes what it hears into the view; pulls a whole table when a delta was missed.

    Zenoh's callbacks stamp each sample with its arrival time and queue it; the main thread
    sleeps until the next flush and then handles the whole batch in arrival order. Waking it for
    every sample (some eight a tick) cost more CPU than handling them (docs/PERFORMANCE.md).
    """

    def __init__(self, session: zenoh.Session, keys: Keys, overhear: bool = True) -> None:
        """`overhear`: the faults on their way to robots and the world's holds too (queryables
        that never answer); not in the secure profile, where the viewer may only listen."""
        super().__init__(session, log)
        self.keys = keys
        self.view: SwarmView | None = None
        self._wake = threading.Event()
        """Set by SIGTERM and SIGINT, so a stop does not wait for the next flush."""
        self.ready_cpu_s = 0.0
        """CPU spent before drawing began (imports, session, scenario): before the world starts,
        when `swarm up` waits for the viewer."""
        self.subscribe(keys.state, "state", self._on_state)
        self.subscribe(keys.merged, "merged", self._on_merged)
        self.subscribe(keys.delta("*"), "delta", self._on_delta)
        self.subscribe(keys.qstats, "qstats", self._on_qstats)
        self.subscribe(keys.episode, "episode", self._on_episode)
        self.watch(f"{keys.root}/alive/**", "alive", self._on_alive)
        faults = ((keys.control("*"), "fault", self._on_fault), (keys.hold, "hold", self._on_hold))
        for key, tag, handler in faults if overhear else ():
            self.serve(key, self._overhear(tag, handler), inline=True)

    def _overhear(
        self, tag: str, handler: Callable[[tuple[str, bytes | None], float], None]
    ) -> Callable[[zenoh.Query], None]:
        """A queryable's callback that queues the query's key and payload and never answers:
        the get still ends when its real queryable answers (docs/VISUALIZATION.md)."""
        queue = self._stamped(tag, handler)
        return lambda q: queue(
            (str(q.key_expr), None if q.payload is None else q.payload.to_bytes())
        )

    def _stamped(self, tag: str, handler: Callable[[Any, float], None]) -> Callable[[Any], None]:
        """Register `handler(item, arrival_wall_time)` for `tag`; returns what queues items."""
        self._handlers[tag] = lambda pair: handler(*pair)
        put = self.inbox.put
        return lambda item: put(tag, (item, time.time()))

    def on(
        self,
        tag: str,
        handler: Callable[[Any, float], None],
        link: str | None = None,
        droppable: bool = True,
        quiet: bool = False,
    ) -> zenoh.handlers.Callback:
        """Like `Node.on` (the viewer has no link faults, and wakes on its own clock, so every
        item is quiet), with the arrival time of each item."""
        return zenoh.handlers.Callback(self._stamped(tag, handler), indirect=False)

    def stop_on_signals(self) -> None:
        def stop(*_: Any) -> None:
            self.inbox.put(STOP)
            self._wake.set()

        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, stop)

    def _on_state(self, sample: zenoh.Sample, wall: float) -> None:
        msg = self.receive(sample, State)
        if msg is None:
            return
        why = self.view.state_fault(msg)
        if why:
            self.reject(str(sample.key_expr), why)
        else:
            self.view.on_state(msg, wall)

    def _on_merged(self, sample: zenoh.Sample, wall: float) -> None:
        msg = self.receive(sample, Merged)
        if msg is None:
            return
        robots = [b[0] for b in msg.batches]
        if robots and max(robots) >= self.view.n:
            self.reject(str(sample.key_expr), f"robot {max(robots)} in a scenario of {self.view.n}")
        else:
            self.view.on_merged(msg, wall)

    def _on_delta(self, sample: zenoh.Sample, wall: float) -> None:
        msg = self.receive(sample, Delta)
        if msg is not None and not self.view.on_delta(msg, wall):
            self.pull_table(msg.table)

    def _on_qstats(self, sample: zenoh.Sample, wall: float) -> None:
        msg = self.receive(sample, QStats)
        if msg is not None:
            self.view.on_qstats(msg, wall)

    def _on_episode(self, sample: zenoh.Sample, wall: float) -> None:
        msg = self.receive(sample, Episode)
        if msg is not None:
            self.view.on_episode(msg, wall)

    def _on_alive(self, sample: zenoh.Sample, wall: float) -> None:
        rest = str(sample.key_expr).removeprefix(f"{self.keys.root}/alive/")
        self.view.on_alive(rest.replace("/", " "), liveliness_put(sample), wall)

    def _on_hold(self, query: tuple[str, bytes | None], wall: float) -> None:
        """The world waits at a tick for its scheduled faults: those act from that tick."""
        key, payload = query
        try:
            if payload is None:
                raise ProtocolError("no tick in the query")
            self.view.on_hold(decode(payload, Tick).tick, wall)
        except ProtocolError as exc:
            self.reject(key, str(exc))

    def _on_fault(self, query: tuple[str, bytes | None], wall: float) -> None:
        """A link fault on its way to a robot (the viewer overhears the query and never
        answers it): shown only if the robot will take it, by the robot's own checks."""
        key, payload = query
        robot = self.keys.robot_of(key)
        try:
            if payload is None:
                raise ProtocolError("no fault in the query")
            fault = decode(payload, Fault)
            check_fault(fault, self.view.n)
        except (ProtocolError, FaultError) as exc:
            self.reject(key, str(exc))
            return
        if fault.target == f"robot:{robot}" and fault.action in LINK_ACTIONS:
            self.view.on_fault(robot, fault, wall)

    def pull_table(self, tid: int) -> None:
        """Fetch a whole table from the Q service (the viewer joined late or missed a delta)."""
        key = self.keys.table(tid if tid != SHARED_TABLE else "shared")
        for reply in self.session.get(key, timeout=2.0):
            if reply.ok is None:
                continue
            try:
                self.view.on_table(decode(reply.ok.payload.to_bytes(), Table))
                return
            except (ProtocolError, ValueError) as exc:
                self.reject(key, str(exc))
        log.warning("no Q service answered on %s: the Q-table view is incomplete", key)

    def run(self) -> None:
        """Every FLUSH_S: handle what arrived, draw; once stopped, what is still queued and, for
        up to END_WAIT_S, what comes until the Q service's end."""
        self.ready_cpu_s = time.process_time()
        next_flush = time.monotonic() + FLUSH_S
        while not self.stopping:
            self._wake.wait(max(0.0, next_flush - time.monotonic()))
            while not self.stopping and (item := self.inbox.get(0)) is not None:
                self.handle(item)
            if time.monotonic() >= next_flush:
                self.view.flush(time.time())
                next_flush = time.monotonic() + FLUSH_S
        deadline = time.monotonic() + END_WAIT_S
        while (item := self.inbox.get(self._end_wait(deadline))) is not None:
            if item[0] != STOP:
                self.handle(item)
        if self.view.qserver_open:
            log.warning("the Q service's end was not heard within %g s", END_WAIT_S)

    def _end_wait(self, deadline: float) -> float:
        """How long to wait for the next item once stopped: until the deadline while the Q
        service has not ended, else not at all."""
        return max(0.0, deadline - time.monotonic()) if self.view.qserver_open else 0.0

    def summary(self, recording_id: str, sinks: list[str]) -> dict:
        counters = vars(self.view.counters) if self.view is not None else {}
        return {
            "pid": os.getpid(),
            "cpu_s": round(time.process_time(), 3),
            "ready_cpu_s": round(self.ready_cpu_s, 3),
            "main_thread_cpu_s": round(time.thread_time(), 3),
            "recording_id": recording_id,
            "sinks": sinks,
            **counters,
            "rejected_by_sender": dict(self.rejections.count),
        }


def open_sinks(
    rec: rr.RecordingStream, sinks: list[VizSink], run_dir: Path | None, layout
) -> list[str]:
    """Attach every sink to the recording; returns what each one is (a file, an address)."""
    targets: list = []
    shown: list[str] = []
    served: list[tuple[int, int]] = []
    for sink in sinks:
        if sink.kind == "save":
            if sink.target is None and run_dir is None:
                raise SinkError("--viz save: give a file (save=FILE.rrd) or --run-dir")
            path = Path(sink.target) if sink.target else run_dir / RECORDING
            path.parent.mkdir(parents=True, exist_ok=True)
            targets.append(rr.FileSink(str(path)))
            shown.append(f"recording to {path}")
        elif sink.kind == "connect":
            targets.append(rr.GrpcSink(sink.target))
            shown.append(f"streaming to the viewer at {sink.target or grpc_url(SPAWN_PORT)}")
        elif sink.kind == "spawn":
            try:
                rr.spawn(port=SPAWN_PORT, connect=False)
            except Exception as exc:  # rerun raises plain RuntimeErrors for a missing binary
                raise SinkError(f"--viz spawn: cannot start the rerun viewer: {exc}") from None
            targets.append(rr.GrpcSink(grpc_url(SPAWN_PORT)))
            shown.append(f"streaming to a spawned viewer on port {SPAWN_PORT}")
        else:
            web, grpc = serve_ports(sink)
            targets.append(rr.GrpcServerSink(port=grpc))
            served.append((web, grpc))
    try:
        rec.set_sinks(*targets, default_blueprint=layout)
        for web, grpc in served:
            rr.serve_web_viewer(web_port=web, open_browser=False, connect_to=grpc_url(grpc))
            shown.append(f"web viewer at {web_viewer_url(web, grpc)}")
    except Exception as exc:  # a port in use, mostly; rerun's message says which
        raise SinkError(f"--viz: cannot open the sinks: {exc}") from None
    return shown


def main(
    z: ZenohArgs,
    swarm: str,
    run_dir: Path | None,
    sinks: list[VizSink],
    recording_id: str | None,
    wait_s: float,
) -> int:
    keys = Keys(swarm)
    recording_id = recording_id or str(uuid.uuid4())
    shown: list[str] = []
    os.nice(NICE)  # before the session and the sinks start their threads, which inherit it
    with open_session(z) as session:
        node = VizNode(session, keys, overhear=z.secure is None)
        node.stop_on_signals()
        rec = None
        try:
            node.announce(keys.alive("viz"))
            scenario = fetch_scenario(session, keys, wait_s, log)
            rec = rr.RecordingStream(APP_ID, recording_id=recording_id)
            try:
                shown = open_sinks(rec, sinks, run_dir, blueprint(scenario))
            except SinkError as exc:
                raise SystemExit(f"error: {exc}") from None
            for line in shown:
                print(f"viz: {line}", flush=True)
            node.view = SwarmView(scenario, rec, wall_clock=scenario.clock.mode == "realtime")
            log.info("drawing %s (recording %s)", scenario.name, recording_id)
            node.run()
        finally:
            node.close()
            if node.view is not None:
                node.view.close(time.time())
            if rec is not None:
                rec.flush()
            if run_dir is not None:
                write_json(run_dir / "viz.json", node.summary(recording_id, shown))
    return 0
