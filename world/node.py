"""The world process: wires world.core.World to zenoh and runs the clock (lockstep or realtime)."""

from __future__ import annotations

import csv
import dataclasses
import logging
import os
import time
from pathlib import Path

import numpy as np
import zenoh

from swarm.config import Scenario
from swarm.protocol import NO_ACTION, Action, Cmd, Config, Episode, Keys, Tick, encode
from swarm.runtime import Node, liveliness_put, write_json
from swarm.transport import ZenohArgs, open_session
from world.core import EpisodeRecord, StepResult, World

WORLD_STREAM = 1
"""Spawn key of the world's random stream (robots use 2, with their id)."""

log = logging.getLogger("world")


@dataclasses.dataclass
class WorldStats:
    ticks: int = 0
    episodes: int = 0
    late_commands: int = 0
    stale_commands: int = 0
    rejected: int = 0
    overruns: int = 0
    failures: int = 0
    joins: int = 0
    robot_steps: int = 0
    """Observations answered by a command in time (lockstep) or sent (realtime)."""
    run_s: float = 0.0
    """Wall-clock seconds from the first tick to the end of the run."""


class WorldNode(Node):
    """Publishes observations, collects commands and steps the world core."""

    def __init__(
        self, scenario: Scenario, session: zenoh.Session, keys: Keys, run_dir: Path | None
    ) -> None:
        super().__init__(session, log)
        self.scenario = scenario
        self.keys = keys
        self.world = World(scenario, np.random.default_rng([scenario.seed, WORLD_STREAM]))
        self.stats = WorldStats()
        self.alive: set[int] = set()
        self.qserver_alive = False
        self.lockstep = scenario.clock.mode == "lockstep"
        self.pub_obs = [
            self.publisher(keys.obs(i), lockstep=True) for i in range(scenario.n_robots)
        ]
        self.pub_tick = self.publisher(keys.tick, lockstep=True)
        # Reliable: a recording holds every tick (a full queue must not drop one).
        self.pub_state = self.lazy_publisher(keys.state, reliable=True)
        self.pub_episode = self.publisher(keys.episode, lockstep=True)
        config = encode(Config(scenario.to_dict()))
        self.serve(keys.config, lambda q: q.reply(keys.config, config), inline=True)
        self.subscribe(keys.cmd("*"), "cmd", self._on_cmd)
        self.watch(keys.alive("robot", "*"), "robot", self._on_robot)
        self.watch(keys.alive("qserver"), "qserver", self._on_qserver)
        self.announce(keys.alive("world"))
        self.cmds: dict[int, tuple[Cmd, float]] = {}
        self._csv = None
        if run_dir is not None:
            run_dir.mkdir(parents=True, exist_ok=True)
            self._csv_file = (run_dir / "episodes.csv").open("w", newline="", encoding="utf-8")
            fields = [f.name for f in dataclasses.fields(EpisodeRecord)]
            self._csv = csv.DictWriter(self._csv_file, fieldnames=fields)
            self._csv.writeheader()

    def close(self) -> None:
        super().close()
        if self._csv is not None:
            self._csv_file.close()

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
            log.warning(
                "robot %d failed (liveliness token vanished); it stays as an obstacle", robot
            )
            self.alive.discard(robot)
            self.stats.failures += 1
            self.world.fail(robot)

    def _on_qserver(self, sample: zenoh.Sample) -> None:
        self.qserver_alive = liveliness_put(sample)
        log.info("Q service %s", "up" if self.qserver_alive else "gone")

    def _on_cmd(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        cmd = self.receive(sample, Cmd)
        if cmd is None:
            return
        if cmd.robot != self.keys.robot_of(key) or not 0 <= cmd.robot < self.scenario.n_robots:
            self.reject(key, f"command of robot {cmd.robot} on the key of another")
            return
        if not NO_ACTION <= cmd.action < len(Action):
            self.reject(key, f"action {cmd.action} outside [{NO_ACTION}, {len(Action)})")
            return
        if self.lockstep and cmd.tick != self.world.tick:
            self.stats.stale_commands += 1
            return
        self.cmds[cmd.robot] = (cmd, time.monotonic())

    # --- the clock --------------------------------------------------------------------------

    def wait_for_start(self) -> None:
        """Wait until every robot (and in lockstep the Q service) is up, or the start timeout."""
        n = self.scenario.n_robots
        deadline = time.monotonic() + self.scenario.clock.start_timeout_s
        log.info("waiting for %d robot(s)%s", n, " and the Q service" if self.lockstep else "")
        while not self.stopping and (
            len(self.alive) < n or (self.lockstep and not self.qserver_alive)
        ):
            left = deadline - time.monotonic()
            if left <= 0:
                log.warning(
                    "starting without robots %s%s after %.0f s",
                    sorted(set(range(n)) - self.alive),
                    " and without the Q service" if not self.qserver_alive else "",
                    self.scenario.clock.start_timeout_s,
                )
                return
            self.handle(self.inbox.get(left))

    def publish(self, result: StepResult) -> None:
        world = self.world
        self.pub_tick.put(encode(Tick(world.tick, world.episode, tuple(sorted(result.obs)))))
        for robot, obs in result.obs.items():
            self.pub_obs[robot].put(encode(obs))
        self.pub_state.send(lambda: world.state(result.events))

    def run(self, ticks: int, episodes: int) -> None:
        """Run until `ticks` ticks or `episodes` episodes (0: no limit) or a stop signal."""
        result = self.world.reset()
        started = next_tick = time.monotonic()
        try:
            self._loop(result, ticks, episodes, next_tick)
        finally:
            self.stats.run_s = round(time.monotonic() - started, 3)

    def _loop(self, result: StepResult, ticks: int, episodes: int, next_tick: float) -> None:
        clock = self.scenario.clock
        while not self.stopping:
            if self.lockstep:
                self.cmds.clear()
            self.publish(result)
            if self.lockstep:
                self._collect_lockstep(set(result.obs), clock.cmd_timeout_s)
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
                self.stats.robot_steps += len(result.obs)
            self.stats.ticks += 1
            if result.episode_over:
                self._episode_done()
                if episodes and self.stats.episodes >= episodes:
                    break
            if ticks and self.stats.ticks >= ticks:
                break
            result = self.world.reset() if result.episode_over else self.world.step(commands)

    def _collect_lockstep(self, awaiting: set[int], timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while not self.stopping:
            missing = (awaiting & self.alive) - set(self.cmds)
            if not missing:
                return
            left = deadline - time.monotonic()
            if left <= 0:
                self.stats.late_commands += len(missing)
                log.warning(
                    "tick %d: no command from robots %s in %.1f s",
                    self.world.tick,
                    sorted(missing),
                    timeout_s,
                )
                return
            self.handle(self.inbox.get(left))

    def _collect_until(self, until: float) -> None:
        while not self.stopping:
            left = until - time.monotonic()
            if left <= 0:
                return
            self.handle(self.inbox.get(left))

    def _episode_done(self) -> None:
        self.stats.episodes += 1
        records = [r for r in self.world.records if r.episode == self.world.episode]
        counts = {
            o: sum(r.outcome == o for r in records)
            for o in ("reached", "collision", "timeout", "failed")
        }
        ticks = max((r.ticks for r in records), default=0)
        self.pub_episode.put(
            encode(
                Episode(
                    self.world.episode,
                    self.world.tick,
                    ticks,
                    counts["reached"],
                    counts["collision"],
                    counts["timeout"],
                    counts["failed"],
                )
            )
        )
        if self._csv is not None:
            for r in records:
                self._csv.writerow(dataclasses.asdict(r))
            self._csv_file.flush()

    def summary(self) -> dict:
        return {
            "pid": os.getpid(),
            "cpu_s": round(time.process_time(), 3),
            **dataclasses.asdict(self.stats),
            "rejected_by_sender": dict(self.rejections.count),
        }


def main(
    scenario: Scenario, z: ZenohArgs, swarm: str, run_dir: Path | None, ticks: int, episodes: int
) -> int:
    keys = Keys(swarm)
    with open_session(z) as session:
        node = WorldNode(scenario, session, keys, run_dir)
        node.inbox.stop_on_signals()
        try:
            node.wait_for_start()
            log.info("running %s in %s mode", scenario.name, scenario.clock.mode)
            node.run(ticks, episodes)
            log.info("done after %d ticks, %d episodes", node.stats.ticks, node.stats.episodes)
        finally:
            node.close()
            if run_dir is not None:
                write_json(run_dir / "world.json", node.summary())
    return 0
