"""The world process: wires the world core's run (world/run.py) to zenoh and keeps its clock:
it publishes each tick and waits for the commands (lockstep) or for the next period (realtime)."""

from __future__ import annotations

import bisect
import csv
import dataclasses
import logging
import math
import os
import time
from pathlib import Path

import numpy as np
import zenoh

from swarm.codec import decode, encode
from swarm.config import Scenario
from swarm.keys import Keys
from swarm.protocol import (
    NO_ACTION,
    Cmd,
    Config,
    ProtocolError,
    Table,
    Tick,
    followed_table,
)
from swarm.runtime import Node, liveliness_put, write_json
from swarm.transport import ZenohArgs, open_session
from world.core import EpisodeRecord, World
from world.run import EpisodeEnd, Run

HOLD_S = 60.0
"""How long the world waits at a scheduled tick for the launcher to carry out its faults."""

VIEWER_QUERY_S = 2.0
"""How long the world's start waits for the answer to whether a viewer is up."""

LATE_TICK = 0.1
"""Realtime: a tick published more than this fraction of a period after it was due is late."""

log = logging.getLogger("world")


class Durations:
    """A histogram of durations with bins 1 % wide from 10 us to 100 s, so a long run costs no
    memory; its summary is n, p50, p99 and max in milliseconds (p50 and p99 the upper edges of
    their bins, up to 1 % above; max exact)."""

    EDGES = np.geomspace(1e-5, 100.0, 1621).tolist()

    def __init__(self) -> None:
        self.counts = [0] * (len(self.EDGES) + 1)
        self.worst = 0.0

    def add(self, seconds: float) -> None:
        self.counts[bisect.bisect_left(self.EDGES, seconds)] += 1
        self.worst = max(self.worst, seconds)

    def merge(self, other: Durations) -> None:
        self.counts = [a + b for a, b in zip(self.counts, other.counts, strict=True)]
        self.worst = max(self.worst, other.worst)

    def percentile(self, q: float) -> float:
        """Upper edge of the bin holding the q-th percentile, in seconds."""
        cum = np.cumsum(self.counts)
        i = int(np.searchsorted(cum, q / 100.0 * cum[-1]))
        return self.EDGES[min(i, len(self.EDGES) - 1)]

    def summary(self) -> dict[str, float]:
        """n, p50, p99 and max in milliseconds; empty if nothing was added."""
        if not any(self.counts):
            return {}
        return {
            "n": sum(self.counts),
            "p50": round(1000 * self.percentile(50), 3),
            "p99": round(1000 * self.percentile(99), 3),
            "max": round(1000 * self.worst, 3),
        }


class CommandLatency:
    """Per robot: seconds from the world publishing a tick's observations to that robot's
    command for the tick arriving (the robot's whole round trip, injected delays included)."""

    RECENT = 4096
    """Ticks whose send times are kept, for commands that arrive ticks late."""

    def __init__(self, n_robots: int) -> None:
        self.robots = [Durations() for _ in range(n_robots)]
        self._ticks = [-1] * self.RECENT
        self._times = [0.0] * self.RECENT

    def sent(self, tick: int, now: float) -> None:
        self._ticks[tick % self.RECENT] = tick
        self._times[tick % self.RECENT] = now

    def arrived(self, robot: int, tick: int, now: float) -> None:
        """The first command of `robot` for `tick` (later ones for the same tick count too)."""
        i = tick % self.RECENT
        if self._ticks[i] == tick:
            self.add(robot, now - self._times[i])

    def add(self, robot: int, seconds: float) -> None:
        self.robots[robot].add(seconds)

    def summary(self) -> dict[str, dict[str, float]]:
        """Per robot id, and `all` robots together: n, p50, p99 and max in milliseconds."""
        rows = {str(r): row for r, d in enumerate(self.robots) if (row := d.summary())}
        if rows:
            every = Durations()
            for d in self.robots:
                every.merge(d)
            rows["all"] = every.summary()
        return rows


@dataclasses.dataclass
class WorldStats:
    late_commands: int = 0
    stale_commands: int = 0
    rejected: int = 0
    overruns: int = 0
    """Realtime: ticks whose work outlasted a whole period (the schedule then restarts from now)."""
    late_ticks: int = 0
    """Realtime: ticks published more than LATE_TICK of a period after they were due."""
    missed_commands: int = 0
    """Realtime: robot-steps of live robots without a command younger than cmd_max_age_s."""
    failures: int = 0
    joins: int = 0
    robot_steps: int = 0
    """Observations answered by a command in time (lockstep) or sent (realtime)."""
    run_s: float = 0.0
    """Wall-clock seconds from the first tick to the end of the run."""
    holds: int = 0
    """Ticks at which the world waited for the launcher to carry out scheduled faults."""


class WorldNode(Node):
    """Publishes each tick, collects the commands and hands them to the run of the world core."""

    def __init__(
        self,
        scenario: Scenario,
        session: zenoh.Session,
        keys: Keys,
        run_dir: Path | None,
        hold_at: frozenset[int] = frozenset(),
    ) -> None:
        super().__init__(session, log)
        self.hold_at = hold_at
        self.latency = CommandLatency(scenario.n_robots)
        self.tick_lateness = Durations()
        """Realtime: how long after its schedule each tick was published (0 if on it)."""
        self.scenario = scenario
        self.keys = keys
        self.world = World.for_scenario(scenario)
        self.progress = Run(self.world)
        """The run's ticks and episodes: what each tick does with the world, in both clock modes."""
        self.stats = WorldStats()
        self.alive: set[int] = set()
        self.qserver_alive = False
        self.lockstep = scenario.clock.mode == "lockstep"
        self.pub_obs = [
            self.publisher(keys.obs(i), express=True, lossless=self.lockstep)
            for i in range(scenario.n_robots)
        ]
        self.pub_tick = self.publisher(keys.tick, express=True, lossless=self.lockstep)
        # Reliable: a recording holds every tick (a full queue must not drop one). A change of
        # its match wakes `wait_for_start`, which holds the first tick for a viewer that is up.
        self._handlers["matched"] = lambda _: None
        self.pub_state = self.lazy_publisher(
            keys.state, reliable=True, on_match=lambda: self.inbox.put("matched")
        )
        self.pub_episode = self.publisher(keys.episode, express=True, lossless=self.lockstep)
        config = encode(Config(scenario.to_dict(drawn=True)))
        self.serve(keys.config, lambda q: q.reply(keys.config, config), inline=True)
        # Commands are quiet items, stamped on arrival: a lockstep world wakes once the tick's
        # last one is in, a realtime world only at its tick (`_collect_lockstep`, `_collect_until`).
        put_cmd = self.inbox.put_quiet
        cmds = self.on("cmd", self._on_cmd, deliver=lambda s: put_cmd("cmd", (s, time.monotonic())))
        self._decls.append(self.session.declare_subscriber(keys.cmd("*"), cmds))
        self.watch(keys.alive("robot", "*"), "robot", self._on_robot)
        self.watch(keys.alive("qserver"), "qserver", self._on_qserver)
        self.viz_alive = False
        self.watch(keys.alive("viz"), "viz", self._on_viz)
        self.announce(keys.alive("world"))
        self.cmds: dict[int, tuple[Cmd, float]] = {}
        self.late: set[int] = set()
        """Live robots without a command (in time) for the last step: the next State says so."""
        self.started = time.monotonic()
        """When the run began (its first tick), for the episodes' wall-clock times."""
        self._csv = None
        if run_dir is not None:
            run_dir.mkdir(parents=True, exist_ok=True)
            self._csv_file = (run_dir / "episodes.csv").open("w", newline="", encoding="utf-8")
            fields = [f.name for f in dataclasses.fields(EpisodeRecord)]
            self._csv = csv.DictWriter(self._csv_file, fieldnames=fields)
            self._csv.writeheader()
            self._times_file = (run_dir / "episode-times.csv").open(
                "w", newline="", encoding="utf-8"
            )
            self._times = csv.writer(self._times_file)
            self._times.writerow(["episode", "tick", "wall_s"])

    def close(self) -> None:
        super().close()
        if self._csv is not None:
            self._csv_file.close()
            self._times_file.close()

    def reject(self, sender: str, reason: str) -> None:
        self.stats.rejected += 1
        super().reject(sender, reason)

    # --- inbox ------------------------------------------------------------------------------

    def _on_robot(self, sample: zenoh.Sample) -> None:
        robot = self.keys.robot_of(str(sample.key_expr))
        if robot is None or not 0 <= robot < self.scenario.n_robots:
            log.warning("ignoring liveliness of unknown robot %s", sample.key_expr)
        elif liveliness_put(sample):
            log.info("robot %d joined", robot)
            self.alive.add(robot)
            self.stats.joins += 1
            self.world.join(robot)
        elif robot in self.alive:
            self.fail(robot, "liveliness token vanished")

    def fail(self, robot: int, why: str) -> None:
        log.warning("robot %d failed (%s); it stays as an obstacle", robot, why)
        self.alive.discard(robot)
        self.stats.failures += 1
        self.world.fail(robot)

    def _on_qserver(self, sample: zenoh.Sample) -> None:
        self.qserver_alive = liveliness_put(sample)
        log.info("Q service %s", "up" if self.qserver_alive else "gone")

    def _on_viz(self, sample: zenoh.Sample) -> None:
        self.viz_alive = liveliness_put(sample)

    def _on_cmd(self, arrival: tuple[zenoh.Sample, float]) -> None:
        sample, now = arrival
        key = str(sample.key_expr)
        cmd = self.receive(sample, Cmd)
        if cmd is None:
            return
        if cmd.robot != self.keys.robot_of(key) or not 0 <= cmd.robot < self.scenario.n_robots:
            self.reject(key, f"command of robot {cmd.robot} on the key of another")
            return
        n = self.scenario.learning.n_actions
        if not NO_ACTION <= cmd.action < n:
            self.reject(key, f"action {cmd.action} outside [{NO_ACTION}, {n}) (learning.actions)")
            return
        if cmd.tick > self.world.tick:
            self.reject(key, f"command for tick {cmd.tick}, ahead of the world's {self.world.tick}")
            return
        if self.lockstep and cmd.tick != self.world.tick:
            self.stats.stale_commands += 1
            return
        self.latency.arrived(cmd.robot, cmd.tick, now)
        self.cmds[cmd.robot] = (cmd, now)

    # --- the clock --------------------------------------------------------------------------

    def wait_for_start(self) -> None:
        """Wait until every robot (and in lockstep the Q service) is up, and a viewer that is
        up subscribes to the State (its token can come before its subscription: a recording
        would miss the first ticks), or the start timeout."""
        n = self.scenario.n_robots
        deadline = time.monotonic() + self.scenario.clock.start_timeout_s
        log.info("waiting for %d robot(s)%s", n, " and the Q service" if self.lockstep else "")
        self.viz_alive |= self._viewer_up()
        while not self.stopping and (
            len(self.alive) < n
            or (self.lockstep and not self.qserver_alive)
            or (self.viz_alive and not self.pub_state.matched)
        ):
            left = deadline - time.monotonic()
            if left <= 0:
                log.warning(
                    "starting without robots %s%s%s after %.0f s",
                    sorted(set(range(n)) - self.alive),
                    " and without the Q service" if not self.qserver_alive else "",
                    " (no State subscription of the viewer seen)"
                    if self.viz_alive and not self.pub_state.matched
                    else "",
                    self.scenario.clock.start_timeout_s,
                )
                return
            self.handle(self.inbox.get(left))

    def _viewer_up(self) -> bool:
        """Whether a viewer's token is there now, asked outright: the watch's history of it can
        come after the robots' tokens, and the ticks published before the viewer's State
        subscription matches would be missing from its recording."""
        replies = self.session.liveliness().get(self.keys.alive("viz"), timeout=VIEWER_QUERY_S)
        return any(r.ok is not None for r in replies)

    def continue_ticks(self) -> None:
        """Lockstep: a world that (re)starts while the Q service has merged ticks of an earlier
        world continues after them, so the merge's tick order and the robots' table versions
        stay valid (a restarted world resumes the swarm; its episodes start anew)."""
        table = followed_table(self.scenario.learning.sharing, 0)
        for reply in self.session.get(self.keys.table(table), timeout=2.0):
            if reply.ok is None:
                continue
            try:
                merged = decode(reply.ok.payload.to_bytes(), Table).tick
            except ProtocolError as exc:
                self.reject(self.keys.table(table), str(exc))
                continue
            if merged > self.world.tick:
                log.info("the Q service has merged up to tick %d: continuing after it", merged)
                self.world.tick = merged
            return

    def hold(self) -> None:
        """Wait until the launcher has carried out the faults scheduled for this tick; robots
        it killed fail now, not when their token's loss arrives, so lockstep runs replay."""
        self.stats.holds += 1
        held = Tick(self.world.tick, self.world.episode, ())
        for reply in self.session.get(self.keys.hold, payload=encode(held), timeout=HOLD_S):
            if reply.ok is None:
                continue
            try:
                done = decode(reply.ok.payload.to_bytes(), Tick)
            except ProtocolError as exc:
                self.reject(self.keys.hold, str(exc))
                continue
            for robot in done.robots:
                if robot in self.alive:
                    self.fail(robot, "killed by a scheduled fault")
            return
        log.warning("tick %d: no launcher answered on %s; going on", held.tick, self.keys.hold)

    def publish(self) -> None:
        """The current tick's Tick, each robot's observation and the State (after any hold)."""
        if self.world.tick in self.hold_at:
            self.hold()
        self.pub_tick.put(encode(self.progress.announcement(self.alive)))
        self.latency.sent(self.world.tick, time.monotonic())
        for robot, obs in self.progress.result.obs.items():
            self.pub_obs[robot].put(encode(obs))
        self.pub_state.send(lambda: self.progress.state(self.late))

    def run(self, ticks: int, episodes: int) -> None:
        """Run until `ticks` ticks or `episodes` episodes (0: no limit) or a stop signal."""
        self.progress.start(ticks, episodes)
        self.begin_run()
        self.started = next_tick = time.monotonic()
        try:
            self._loop(next_tick)
        finally:
            self.stats.run_s = round(time.monotonic() - self.started, 3)

    def _loop(self, next_tick: float) -> None:
        clock, run = self.scenario.clock, self.progress
        while not self.stopping:
            if self.lockstep:
                self.cmds.clear()
            else:
                behind = max(0.0, time.monotonic() - next_tick)
                self.tick_lateness.add(behind)
                if behind > LATE_TICK * clock.tick_s:
                    self.stats.late_ticks += 1
            self.publish()
            observed = set(run.result.obs)
            if self.lockstep:
                self.late = self._collect_lockstep(observed, clock.cmd_timeout_s)
                commands = {r: c for r, (c, _) in self.cmds.items()}
                self.stats.robot_steps += len(commands)
            else:
                next_tick += clock.tick_s
                self._collect_until(next_tick)
                now = time.monotonic()
                if now > next_tick + clock.tick_s:
                    self.stats.overruns += 1
                    next_tick = now
                commands = {
                    r: c for r, (c, at) in self.cmds.items() if now - at <= clock.cmd_max_age_s
                }
                self.stats.robot_steps += len(observed)
                self.late = (observed & self.alive) - set(commands)
                self.stats.missed_commands += len(self.late)
            end = run.end_tick()
            if end is not None:
                self._episode_done(end)
            if run.done:
                break
            run.advance(commands)

    def _collect_lockstep(self, awaiting: set[int], timeout_s: float) -> set[int]:
        """Wait for the commands of the live robots of `awaiting`; the robots that sent none."""
        deadline = time.monotonic() + timeout_s
        missing: set[int] = set()
        while not self.stopping:
            missing = (awaiting & self.alive) - set(self.cmds)
            if not missing:
                return missing
            left = deadline - time.monotonic()
            if left <= 0:
                self.stats.late_commands += len(missing)
                log.warning(
                    "tick %d: no command from robots %s in %.1f s",
                    self.world.tick,
                    sorted(missing),
                    timeout_s,
                )
                return missing
            self.inbox.expect(len(missing))
            self.handle(self.inbox.get(left))
        return missing

    def _collect_until(self, until: float) -> None:
        """Realtime: take in what arrives until `until`; commands do not wake the world."""
        self.inbox.expect(math.inf)
        while not self.stopping:
            left = until - time.monotonic()
            if left <= 0:
                break
            self.handle(self.inbox.get(left))
        for item in self.inbox.take_quiet():
            self.handle(item)

    def _episode_done(self, end: EpisodeEnd) -> None:
        self.pub_episode.put(encode(end.message))
        if self._csv is not None:
            for r in end.records:
                self._csv.writerow(dataclasses.asdict(r))
            self._csv_file.flush()
            wall_s = round(time.monotonic() - self.started, 3)
            self._times.writerow([end.message.episode, end.message.tick, wall_s])
            self._times_file.flush()

    def summary(self) -> dict:
        return {
            "pid": os.getpid(),
            **self.cpu(),
            "ticks": self.progress.ticks,
            "episodes": self.progress.episodes,
            **dataclasses.asdict(self.stats),
            "rejected_by_sender": dict(self.rejections.count),
            "command_latency_ms": self.latency.summary(),
            "tick_lateness_ms": self.tick_lateness.summary(),
        }


def main(
    scenario: Scenario,
    z: ZenohArgs,
    swarm: str,
    run_dir: Path | None,
    ticks: int,
    episodes: int,
    hold_at: frozenset[int] = frozenset(),
) -> int:
    keys = Keys(swarm)
    with open_session(z) as session:
        node = WorldNode(scenario, session, keys, run_dir, hold_at)
        node.inbox.stop_on_signals()
        try:
            node.wait_for_start()
            if node.lockstep and node.qserver_alive:
                node.continue_ticks()
            log.info("running %s in %s mode", scenario.name, scenario.clock.mode)
            node.run(ticks, episodes)
            run = node.progress
            log.info("done after %d ticks, %d episodes", run.ticks, run.episodes)
        finally:
            node.close()
            if run_dir is not None:
                write_json(run_dir / "world.json", node.summary())
    return 0
