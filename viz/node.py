"""The viewer process: wires viz.view.SwarmView to zenoh and to rerun's sinks.

It only listens: the world's State and observations, the robots' updates, the Q service's
deltas and counters, episodes and every process's liveliness token. Its subscriptions are
declared (and its own token announced) before it asks the world for the scenario, so a
launcher that waits for the token knows the viewer will see the run from its first tick.
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from pathlib import Path

import rerun as rr
import zenoh

from swarm.cli import VizSink, grpc_url, serve_ports, web_viewer_url
from swarm.protocol import (
    SHARED_TABLE,
    Delta,
    Episode,
    Keys,
    Obs,
    ProtocolError,
    QStats,
    State,
    Table,
    Update,
    decode,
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

log = logging.getLogger("viz")


class SinkError(RuntimeError):
    """A sink cannot be opened: the message says which and why."""


class VizNode(Node):
    """Decodes what it hears into the view; pulls a whole table when a delta was missed."""

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        super().__init__(session, log)
        self.keys = keys
        self.view: SwarmView | None = None
        self.subscribe(keys.state, "state", self._on_state)
        self.subscribe(f"{keys.root}/robot/*/obs", "obs", self._on_obs)
        self.subscribe(keys.update("*"), "update", self._on_update)
        self.subscribe(keys.delta("*"), "delta", self._on_delta)
        self.subscribe(keys.qstats, "qstats", self._on_qstats)
        self.subscribe(keys.episode, "episode", self._on_episode)
        self.watch(f"{keys.root}/alive/**", "alive", self._on_alive)

    def _robot(self, key: str, claimed: int | None = None) -> int | None:
        """The robot id of a key, if it is one of the scenario's (and matches what the
        message claims); else the message is rejected."""
        robot = self.keys.robot_of(key)
        assert self.view is not None
        if robot is None or not 0 <= robot < self.view.n:
            self.reject(key, f"no robot {robot} in a scenario of {self.view.n}")
            return None
        if claimed is not None and claimed != robot:
            self.reject(key, f"message of robot {claimed} on the key of another")
            return None
        return robot

    def _on_state(self, sample: zenoh.Sample) -> None:
        msg = self.receive(sample, State)
        if msg is not None:
            self.view.on_state(msg, time.time())

    def _on_obs(self, sample: zenoh.Sample) -> None:
        msg = self.receive(sample, Obs)
        robot = self._robot(str(sample.key_expr)) if msg is not None else None
        if robot is not None:
            self.view.on_obs(robot, msg, time.time())

    def _on_update(self, sample: zenoh.Sample) -> None:
        msg = self.receive(sample, Update)
        if msg is not None and self._robot(str(sample.key_expr), msg.robot) is not None:
            self.view.on_update(msg, time.time())

    def _on_delta(self, sample: zenoh.Sample) -> None:
        msg = self.receive(sample, Delta)
        if msg is not None and not self.view.on_delta(msg, time.time()):
            self.pull_table(msg.table)

    def _on_qstats(self, sample: zenoh.Sample) -> None:
        msg = self.receive(sample, QStats)
        if msg is not None:
            self.view.on_qstats(msg, time.time())

    def _on_episode(self, sample: zenoh.Sample) -> None:
        msg = self.receive(sample, Episode)
        if msg is not None:
            self.view.on_episode(msg, time.time())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        rest = str(sample.key_expr).removeprefix(f"{self.keys.root}/alive/")
        self.view.on_alive(rest.replace("/", " "), liveliness_put(sample), time.time())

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
        """Draw until stopped, then what is still queued."""
        next_flush = time.monotonic() + FLUSH_S
        while not self.stopping:
            self.handle(self.inbox.get(next_flush - time.monotonic()))
            if time.monotonic() >= next_flush:
                self.view.flush(time.time())
                next_flush = time.monotonic() + FLUSH_S
        while (item := self.inbox.get(0)) is not None:
            if item[0] != STOP:
                self.handle(item)

    def summary(self, recording_id: str, sinks: list[str]) -> dict:
        counters = vars(self.view.counters) if self.view is not None else {}
        return {
            "pid": os.getpid(),
            "cpu_s": round(time.process_time(), 3),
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
    with open_session(z) as session:
        node = VizNode(session, keys)
        node.inbox.stop_on_signals()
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
