"""The Q service process: wires qserver.merge to zenoh, publishes deltas, serves and saves the table."""

from __future__ import annotations

import csv
import logging
import math
import os
import queue
import threading
import time
from pathlib import Path
from typing import TextIO

import numpy as np
import zenoh

from qserver import snapshots, store
from qserver.merge import LockstepMerger, QService
from swarm.codec import encode
from swarm.config import Scenario
from swarm.keys import Keys
from swarm.protocol import Episode, Merged, QStats, Tick, Update
from swarm.runtime import Node, fetch_scenario, liveliness_put, write_json
from swarm.transport import ZenohArgs, open_session

log = logging.getLogger("qserver")
STATS_PERIOD_S = 1.0


class SnapshotWriter:
    """Writes the snapshot files of a run directory on a thread of its own, in order, each
    atomically (`store.write`), so a slow disk never holds up the merge; `close` waits for the
    last one to be on disk."""

    def __init__(self, directory: Path) -> None:
        self.directory = directory
        self.written: list[int] = []
        """The boundaries whose files are on disk."""
        self.failed = 0
        self._queue: queue.SimpleQueue[tuple[int, dict[str, np.ndarray]] | None] = (
            queue.SimpleQueue()
        )
        self._thread = threading.Thread(target=self._run, name="snapshots", daemon=True)
        self._thread.start()

    def put(self, episode: int, arrays: dict[str, np.ndarray]) -> None:
        self._queue.put((episode, arrays))

    def _run(self) -> None:
        while (item := self._queue.get()) is not None:
            episode, arrays = item
            try:
                store.write(arrays, self.directory / snapshots.file_name(episode))
            except OSError as exc:
                self.failed += 1
                log.error("snapshot of episode %d not written: %s", episode, exc)
            else:
                self.written.append(episode)

    def close(self) -> None:
        """Wait until every snapshot put is written (or failed)."""
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()


class QNode(Node):
    """Merges updates in arrival order (realtime) or per tick in robot-id order (lockstep)."""

    def __init__(
        self,
        scenario: Scenario,
        session: zenoh.Session,
        keys: Keys,
        checkpoint: Path | None,
        batches: TextIO | None = None,
        snapshot_every: int = 0,
        snapshot_dir: Path | None = None,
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
            tid: self.publisher(keys.delta(tid), express=True, lossless=self.merger is not None)
            for tid in self.service.tables
        }
        self.pub_stats = self.publisher(keys.qstats)
        # Reliable: a recording holds every batch's reward (a full queue must not drop one).
        self.pub_merged = self.lazy_publisher(keys.merged, reliable=True)
        # Batches are quiet items: a lockstep service wakes once a tick's last one is in, a
        # realtime one when it publishes (`run`).
        self.subscribe(keys.update("*"), "update", self._on_update, quiet=True)
        self.serve(f"{keys.root}/q/table/*", self._answer)
        self.watch(keys.alive("robot", "*"), "robot", self._on_robot)
        self.boundaries: snapshots.Boundaries | None = None
        """With `snapshot_every`: the episode boundaries the tables are copied at."""
        self.snapshots: SnapshotWriter | None = None
        if snapshot_every:
            if snapshot_dir is None:
                raise ValueError("snapshots need a directory")
            self.boundaries = snapshots.Boundaries(
                snapshot_every, scenario.n_robots, scenario.episode.max_ticks
            )
            self.snapshots = SnapshotWriter(snapshot_dir)
            self.subscribe(keys.episode, "episode", self._on_episode)
            if self.merger is not None:
                self.merger.before_merge = lambda _tick, episode: self._cross(episode)
        if self.merger is not None or self.boundaries is not None:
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
        self.begin_run()
        if self.merger is not None:
            why = self.merger.check_tick(tick.tick, tick.robots, self.scenario.n_robots)
            if why:
                self.reject(str(sample.key_expr), why)
                return
        episode = None
        if self.boundaries is not None:
            heard = self.boundaries.heard(tick.tick, tick.episode)
            if heard.refuted:
                self.reject(self.keys.episode, heard.refuted)
            episode = heard.episode
        if self.merger is not None:
            self.merger.on_tick(tick.tick, tick.robots, time.monotonic(), episode)
        elif episode is not None:
            self._cross(episode)  # realtime: the boundary is known now, with what has arrived

    def _on_episode(self, sample: zenoh.Sample) -> None:
        msg = self.receive(sample, Episode)
        if msg is None:
            return
        why = self.boundaries.on_episode(msg)
        if why:
            self.reject(str(sample.key_expr), why)

    def _cross(self, episode: int) -> None:
        """A tick of `episode` merges next (lockstep) or was announced (realtime)."""
        boundary = self.boundaries.cross(episode)
        if boundary is not None:
            self.snapshot(boundary)

    def snapshot(self, boundary: int) -> None:
        """Copy the tables now as boundary `boundary`'s snapshot; written on the writer's thread.
        A file that is there already stays: a restarted service (resumed from its checkpoint)
        must not write its tables over the snapshot its first life took of that boundary."""
        if (self.snapshots.directory / snapshots.file_name(boundary)).exists():
            log.warning("snapshot of episode %d is there already: kept", boundary)
            return
        arrays = store.snapshot(self.service)
        arrays["episode"] = np.array(boundary, dtype=np.int64)
        self.snapshots.put(boundary, arrays)
        log.info("snapshot at episode %d (%d transitions)", boundary, self._applied())

    def _applied(self) -> int:
        return sum(c.updates_applied for c in self.service.robots.values())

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
        self.begin_run()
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
            self.inbox.expect(math.inf if self.merger is None else self.merger.awaited())
            self.handle(self.inbox.get(wake - time.monotonic()))
            for item in self.inbox.take_quiet():
                self.handle(item)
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
        """Merge what is still pending, publish it (robots wait for their acks), save; last, an
        empty Merged: observers that stop after the Q service wait for it, which comes after
        everything it published on the same path (docs/PROTOCOL.md)."""
        if self.merger is not None:
            while self.merger.merge_next(math.inf) is not None:
                self.publish_deltas()
            self.merger.apply_held()
        if self.boundaries is not None and (boundary := self.boundaries.final()) is not None:
            self.snapshot(boundary)  # after the last episode
        self.close_snapshots()
        self.save(wait=True)  # publishes the last deltas, with every batch acknowledged
        self.publish_stats()
        self.pub_merged.send(lambda: Merged(()))

    def close_snapshots(self) -> None:
        """Wait until every snapshot is on disk."""
        if self.snapshots is not None:
            self.snapshots.close()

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
        if self.boundaries is not None and self.snapshots is not None:
            extra["snapshots"] = {
                "every": self.boundaries.every,
                "written": sorted(self.snapshots.written),
                "failed": self.snapshots.failed,
                "ignored_ticks": self.boundaries.ignored_ticks,
            }
        return {
            "pid": os.getpid(),
            **self.cpu(),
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
    snapshot_every: int = 0,
) -> int:
    keys = Keys(swarm)
    with open_session(z) as session:
        if scenario is None:
            scenario = fetch_scenario(session, keys, wait_s, log)
        return _serve(scenario, session, keys, run_dir, table, snapshot_every)


def _serve(
    scenario: Scenario,
    session: zenoh.Session,
    keys: Keys,
    run_dir: Path | None,
    table: Path | None,
    snapshot_every: int = 0,
) -> int:
    checkpoint = run_dir / "qtable.npz" if run_dir is not None else None
    batches = None
    if run_dir is not None:  # appended to when the service restarts within the run
        batches = (run_dir / "qserver-batches.csv").open("a", newline="", encoding="utf-8")
        if batches.tell() == 0:
            batches.write("robot,seq,tick,transitions,staleness\n")
    snapshot_dir = run_dir / snapshots.DIRECTORY if run_dir is not None else None
    node = QNode(scenario, session, keys, checkpoint, batches, snapshot_every, snapshot_dir)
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
            "serving %s table(s) of %d rows x %d actions",
            scenario.learning.sharing,
            *node.service.shape,
        )
        node.run()
        node.finish()
    finally:
        node.close_snapshots()
        node.close()
        if batches is not None:
            batches.close()
        if run_dir is not None:
            write_json(run_dir / "qserver.json", node.summary())
    return 0
