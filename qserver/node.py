"""The Q service process: wires qserver.merge to zenoh, publishes deltas, serves and saves the table."""

from __future__ import annotations

import csv
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import TextIO

import zenoh

from qserver import store
from qserver.merge import LockstepMerger, QService
from swarm.codec import encode
from swarm.config import Scenario
from swarm.keys import Keys
from swarm.protocol import Merged, QStats, Tick, Update
from swarm.runtime import Node, fetch_scenario, liveliness_put, write_json
from swarm.transport import ZenohArgs, open_session

log = logging.getLogger("qserver")
STATS_PERIOD_S = 1.0


class QNode(Node):
    """Merges updates in arrival order (realtime) or per tick in robot-id order (lockstep)."""

    def __init__(
        self,
        scenario: Scenario,
        session: zenoh.Session,
        keys: Keys,
        checkpoint: Path | None,
        batches: TextIO | None = None,
    ) -> None:
        super().__init__(session, log)
        self.batches = batches
        """Where every batch applied goes as a CSV row (robot, seq, tick, transitions, staleness)."""
        self.scenario = scenario
        self.keys = keys
        self.checkpoint = checkpoint
        self.service = QService(scenario)
        self.service.applied = []
        self._writing: threading.Thread | None = None
        self._handlers["saved"] = self._on_saved
        self.merger = (
            LockstepMerger(self.service, scenario.clock.merge_timeout_s)
            if scenario.clock.mode == "lockstep"
            else None
        )
        self.pub_delta = {
            tid: self.publisher(keys.delta(tid), lockstep=True) for tid in self.service.tables
        }
        self.pub_stats = self.publisher(keys.qstats)
        # Reliable: a recording holds every batch's reward (a full queue must not drop one).
        self.pub_merged = self.lazy_publisher(keys.merged, reliable=True)
        self.subscribe(keys.update("*"), "update", self._on_update)
        self.serve(f"{keys.root}/q/table/*", self._answer)
        self.watch(keys.alive("robot", "*"), "robot", self._on_robot)
        if self.merger is not None:
            self.subscribe(keys.tick, "tick", self._on_tick)

    def start(self) -> None:
        """Announce the service only once the table is loaded, so robots pull the right one."""
        self.announce(self.keys.alive("qserver"))

    def reject(self, sender: str, reason: str) -> None:
        self.service.rejected_messages += 1
        super().reject(sender, reason)

    def _on_tick(self, sample: zenoh.Sample) -> None:
        tick = self.receive(sample, Tick)
        if tick is None:
            return
        why = self.merger.check_tick(tick.tick, tick.robots, self.scenario.n_robots)
        if why:
            self.reject(str(sample.key_expr), why)
        else:
            self.merger.on_tick(tick.tick, tick.robots, time.monotonic())

    def _on_robot(self, sample: zenoh.Sample) -> None:
        robot = self.keys.robot_of(str(sample.key_expr))
        if robot is None or liveliness_put(sample):
            return
        log.warning("robot %d gone (liveliness token vanished)", robot)
        if self.merger is not None:
            self.merger.on_robot_lost(robot)

    def _on_update(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        upd = self.receive(sample, Update)
        if upd is None:
            return
        if upd.robot != self.keys.robot_of(key):
            self.reject(key, f"update of robot {upd.robot} on the key of another")
            return
        why = self.merger.on_update(upd) if self.merger is not None else self.service.apply(upd)
        if why:
            super().reject(key, why)  # counted by the service

    def _answer(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        tid = self.keys.table_of(key)
        if tid in self.service.tables:
            query.reply(self.keys.table(tid), encode(self.service.snapshot(tid)))
        else:
            query.reply_err(
                f"no table at {key!r}: this service holds {sorted(self.service.tables)}".encode()
            )

    def publish_deltas(self) -> None:
        """The deltas, and to observers (if one listens) the batches merged since the last."""
        for delta in self.service.take_deltas():
            self.pub_delta[delta.table].put(encode(delta))
        if batches := self.service.applied:
            self.pub_merged.send(lambda: Merged(tuple(b.merged for b in batches)))
            if self.batches is not None:
                csv.writer(self.batches).writerows(
                    (b.robot, b.seq, b.tick, b.transitions, b.staleness) for b in batches
                )
                self.batches.flush()
            batches.clear()

    def publish_stats(self) -> None:
        t = self.service.totals()
        self.pub_stats.put(
            encode(
                QStats(
                    t["updates_received"],
                    t["updates_applied"],
                    t["duplicates"],
                    t["rejected"],
                    t["version"],
                )
            )
        )

    def save(self, wait: bool = False) -> None:
        """Checkpoint, then acknowledge what the checkpoint holds (robots keep the rest).

        The file is written (and fsynced) on a thread of its own, so a slow disk never holds up
        the merge; the acknowledgements follow when it is on disk. One write at a time.
        """
        if self.checkpoint is None or (self._writing is not None and not wait):
            return
        if self._writing is not None:
            self._writing.join()
        arrays = store.snapshot(self.service)
        marks = {r: t.watermark for r, t in self.service.seqs.items()}
        path = self.checkpoint

        def write() -> None:
            store.write(arrays, path)
            self.inbox.put("saved", (thread, marks))

        thread = threading.Thread(target=write, name="checkpoint", daemon=True)
        self._writing = thread
        thread.start()
        if wait:
            thread.join()
            self._on_saved((thread, marks))

    def _on_saved(self, done: tuple[threading.Thread, dict[int, int]]) -> None:
        thread, marks = done
        if thread is self._writing:
            self._writing = None
        durable = self.service.durable or {}
        self.service.durable = {r: max(m, durable.get(r, 0)) for r, m in marks.items()}
        self.publish_deltas()

    def run(self) -> None:
        lrn = self.scenario.learning
        now = time.monotonic()
        next_delta = now + 1.0 / lrn.publish_hz
        next_stats = now + STATS_PERIOD_S
        next_save = now + lrn.checkpoint_s
        average_s = lrn.average_ticks * self.scenario.clock.tick_s
        next_average = now + average_s if self.service.merge == "average" else math.inf
        while not self.stopping:
            wake = min(next_stats, next_save, next_delta if self.merger is None else math.inf)
            if self.merger is not None and (d := self.merger.next_deadline()) is not None:
                wake = min(wake, d)
            self.handle(self.inbox.get(wake - time.monotonic()))
            now = time.monotonic()
            if self.merger is not None:
                while self.merger.merge_next(now) is not None:
                    self.publish_deltas()
            elif now >= next_delta:
                if now >= next_average:
                    self.service.average()
                    next_average = now + average_s
                self.publish_deltas()
                next_delta = now + 1.0 / lrn.publish_hz
            if now >= next_stats:
                self.publish_stats()
                next_stats = now + STATS_PERIOD_S
            if now >= next_save:
                self.save()
                next_save = now + lrn.checkpoint_s

    def finish(self) -> None:
        """Merge what is still pending, publish it (robots wait for their acks), save."""
        if self.merger is not None:
            while self.merger.merge_next(math.inf) is not None:
                self.publish_deltas()
            self.merger.apply_held()
        self.save(wait=True)  # publishes the last deltas, with every batch acknowledged
        self.publish_stats()

    def summary(self) -> dict:
        t = self.service.totals()
        robots = {
            str(r): {
                "updates_received": c.updates_received,
                "updates_applied": c.updates_applied,
                "duplicates": c.duplicates,
                "rejected": c.rejected,
                "staleness": {str(k): v for k, v in sorted(c.staleness.items())},
            }
            for r, c in sorted(self.service.robots.items())
        }
        extra = {}
        if self.merger is not None:
            extra = {
                "late_batches": self.merger.late_batches,
                "early_batches": self.merger.early_batches,
                "incomplete_ticks": self.merger.incomplete_ticks,
            }
        return {
            "pid": os.getpid(),
            "cpu_s": round(time.process_time(), 3),
            **t,
            **extra,
            "rejected_by_sender": dict(self.rejections.count),
            "robots": robots,
        }


def main(
    z: ZenohArgs,
    swarm: str,
    run_dir: Path | None,
    table: Path | None,
    scenario: Scenario | None,
    wait_s: float,
) -> int:
    keys = Keys(swarm)
    with open_session(z) as session:
        if scenario is None:
            scenario = fetch_scenario(session, keys, wait_s, log)
        return _serve(scenario, session, keys, run_dir, table)


def _serve(
    scenario: Scenario, session: zenoh.Session, keys: Keys, run_dir: Path | None, table: Path | None
) -> int:
    checkpoint = run_dir / "qtable.npz" if run_dir is not None else None
    batches = None
    if run_dir is not None:  # appended to when the service restarts within the run
        batches = (run_dir / "qserver-batches.csv").open("a", newline="", encoding="utf-8")
        if batches.tell() == 0:
            batches.write("robot,seq,tick,transitions,staleness\n")
    node = QNode(scenario, session, keys, checkpoint, batches)
    node.inbox.stop_on_signals()
    try:
        if checkpoint is not None and checkpoint.exists():
            store.load(node.service, checkpoint, resume=True)
            log.info("resumed from %s (version %d)", checkpoint, node.service.totals()["version"])
        elif table is not None:
            store.load(node.service, table, resume=False)
            log.info("starting from table %s", table)
        if checkpoint is not None:
            node.service.mark_durable()  # what was loaded, or nothing yet
        node.start()
        log.info(
            "serving %s table(s) of %d states", scenario.learning.sharing, node.service.n_states
        )
        node.run()
        node.finish()
    finally:
        node.close()
        if batches is not None:
            batches.close()
        if run_dir is not None:
            write_json(run_dir / "qserver.json", node.summary())
    return 0
