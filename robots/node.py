"""The robot process: wires robots.learner.Learner to its observation, its IR links and the Q service."""

from __future__ import annotations

import csv
import dataclasses
import json
import logging
import math
import os
import time
from collections import OrderedDict, deque
from pathlib import Path

import zenoh

from robots.learner import Learner, RobotEpisode, RobotStats, listens
from robots.policy import load_policy
from swarm.codec import decode, encode
from swarm.config import Scenario
from swarm.keys import Keys
from swarm.protocol import Delta, Motion, Obs, ProtocolError, Status, Table, Update
from swarm.runtime import (
    STOP,
    LazyPublisher,
    Node,
    fetch_scenario,
    liveliness_put,
    write_json,
    yield_cpu,
)
from swarm.transport import ZenohArgs, few_zenoh_threads, open_session

ACK_WAIT_S = 5.0
"""How long a stopping robot waits for the Q service to acknowledge what it sent."""
DELTA_BACKLOG = 4
"""Realtime: the most deltas a robot keeps unread between its steps. One that sits out its
episode keeps only the newest and pulls the whole table when it acts again, instead of waking
for, and decoding, every delta the Q service publishes meanwhile."""
LOCKSTEP_UNREAD = 16
"""Lockstep: the deltas a robot that waits for none may leave unread before one wakes it (a
robot the world no longer serves would otherwise keep every delta of the run)."""
SNAPSHOT_S = 5.0
"""How often a robot rewrites its counters file, which a restarted robot (`--resume`) continues
(its update counters come exactly from its journal; a rewrite costs some 0.3 ms of CPU)."""
RESUMED = (
    "ticks",
    "episodes",
    "reached",
    "collisions",
    "timeouts",
    "reward_sum",
    "explored",
    "deltas_applied",
    "table_pulls",
    "stale_acts",
    "rejected",
    "obs_out_of_order",
)
"""Counters a restarted robot takes over from its last counters file (the update counters come
exactly from its journal instead)."""

COUNTERS = tuple(f for f in dataclasses.fields(RobotStats) if f.name != "episodes_log")
"""The learner's counters in the counters file (its episodes go to their own file)."""

log = logging.getLogger("robot")


class IRLinks:
    """The robot's IR receivers and transmitter.

    Broadcasts go on a key naming the sender's spatial cell (cells as wide as the link range);
    the robot listens to the cells within `margin` of its own, so every robot in range is heard.
    A margin of 2 keeps a cell subscribed long before a neighbour's broadcast needs it. A robot
    whose state encoder ignores its neighbours does not `listen` at all: receiving broadcasts
    it never reads would cost every robot a message per neighbour per tick. In lockstep, where
    a robot waits for the broadcast of every robot its receivers pick up, broadcasts go with
    congestion control BLOCK: a router that dropped one (as it did now and then when robots
    were its clients) made the robot wait out its deadline, and the run differ.
    """

    def __init__(self, node: RobotNode, margin: int, lazy: bool, listen: bool) -> None:
        self.node = node
        self.range = node.scenario.robot.link_range
        self.margin = margin
        self.lazy = lazy
        self.listen = listen
        self.cell: tuple[int, int] | None = None
        self.subs: dict[tuple[int, int], zenoh.Subscriber] = {}
        self.heard: dict[int, Motion] = {}
        self.pubs: OrderedDict[str, LazyPublisher] = OrderedDict()

    def cell_of(self, x: float, y: float) -> tuple[int, int]:
        return (math.floor(x / self.range), math.floor(y / self.range))

    def move_to(self, x: float, y: float) -> tuple[int, int]:
        """Listen to the cells around (x, y); a move re-declares only the cells it changes."""
        cell = self.cell_of(x, y)
        if cell != self.cell and self.listen:
            cx, cy = cell
            span = range(-self.margin, self.margin + 1)
            wanted = {(cx + dx, cy + dy) for dx in span for dy in span}
            for c in set(self.subs) - wanted:
                self.subs.pop(c).undeclare()
            for c in sorted(wanted - set(self.subs)):
                key = self.node.keys.motion(c, "*")
                self.subs[c] = self.node.session.declare_subscriber(key, self.node.enqueue_ir)
        self.cell = cell
        return cell

    def broadcast(self, obs: Obs) -> None:
        """Send the robot's motion at `obs`, if any robot listens to its cell."""
        robot = self.node.robot
        key = self.node.keys.motion(self.move_to(obs.x, obs.y), robot)
        pub = self.pubs.get(key)
        if pub is None:
            pub = self.pubs[key] = LazyPublisher(
                self.node.session,
                key,
                lazy=self.lazy,
                through=lambda k, deliver: self.node.through("ir", k, deliver),
                reliable=not self.lazy,
            )
            if len(self.pubs) > 4:
                self.pubs.popitem(last=False)[1].undeclare()
        pub.send(lambda: Motion(robot, obs.tick, obs.x, obs.y, obs.heading, obs.speed))

    def hear(self, msg: Motion, key: str) -> str | None:
        """Keep a neighbour's broadcast; or why it is refused."""
        if msg.robot != self.node.keys.robot_of_ir(key):
            return f"broadcast of robot {msg.robot} on the key of another"
        if not 0 <= msg.robot < self.node.scenario.n_robots:
            return f"robot {msg.robot} is not in the scenario"
        if msg.robot != self.node.robot:
            self.heard[msg.robot] = msg
        return None

    def neighbours(self, obs: Obs, exact: bool) -> dict[int, Motion] | None:
        """Broadcasts of robots within range of `obs`.

        `exact` (lockstep, for encoders that use them): this tick's broadcast of every robot the
        IR receivers pick up (`obs.ir_peers`), or None while one is missing. Otherwise the
        latest of the last two ticks.
        """
        self.heard = {r: m for r, m in self.heard.items() if abs(m.tick - obs.tick) <= 2}
        if exact:
            found = {r: self.heard.get(r) for r in obs.ir_peers}
            if any(m is None or m.tick != obs.tick for m in found.values()):
                return None
            return dict(sorted(found.items()))
        return {
            r: m
            for r, m in sorted(self.heard.items())
            if math.hypot(m.x - obs.x, m.y - obs.y) <= self.range
        }

    def close(self) -> None:
        for s in self.subs.values():
            s.undeclare()
        for p in self.pubs.values():
            p.undeclare()


class RobotNode(Node):
    """Acts on every observation; keeps learning on its replica when the Q service is away."""

    def __init__(
        self,
        scenario: Scenario,
        robot: int,
        session: zenoh.Session,
        keys: Keys,
        files: RobotFiles | None = None,
    ) -> None:
        self.scenario = scenario
        super().__init__(session, log)
        self.robot = robot
        self.keys = keys
        self.learner = Learner.for_robot(scenario, robot)
        self.lockstep = self.learner.lockstep
        self.table_id = self.learner.table_id
        listen = listens(scenario)
        self.exact_links = exact = self.lockstep and listen
        self.links = IRLinks(self, margin=2 if exact else 1, lazy=not exact, listen=listen)
        self.qserver_alive = False
        self.world_alive = False
        self.waiting: tuple[Obs, float] | None = None
        self.last_tick = -1
        self.hold = 0.0
        """Seconds an injected fault holds back the batch leaving now (`lose_update`)."""
        self.superseded = 0
        self.restarts = 0
        self.files = files
        self._snapshot_at = 0.0
        if files is not None and files.resume:
            self.restarts = files.take_over(self) + 1
        self.pub_cmd = self.publisher(
            keys.cmd(robot), express=True, lossless=self.lockstep, link="cmd"
        )
        self.pub_update = self.publisher(keys.update(robot), express=True, lossless=True)
        self.subscribe(keys.obs(robot), "obs", self._on_obs, link="obs")
        self.deltas: deque[zenoh.Sample] = deque(maxlen=None if self.lockstep else DELTA_BACKLOG)
        """Deltas received, read at the robot's next step (lockstep: also as they come while it
        waits for one)."""
        self.wake_on_delta = False
        """Whether a delta wakes the main thread: when it waits for one (lockstep, for the table
        of the tick before; stopping)."""
        self.deltas_skipped = 0
        self._skipped_read = 0
        # In lockstep a lost delta would stall the robot until its deadline and a pull would
        # fetch a table of the moment: q-link loss drops only the robot's own batches there.
        self._on_delta_sample = self.on(
            "delta",
            lambda _: self.read_deltas(),
            link="q",
            droppable=not self.lockstep,
            deliver=self._delta_arrived,
        )
        self._delta_sub: zenoh.Subscriber | None = None
        self.follow_deltas()
        self.enqueue_ir = self.on("ir", self._on_ir, link="ir")
        self.accept_faults(keys.control(robot), scenario.seed, f"robot:{robot}", log)
        self.watch(keys.alive("qserver"), "qserver", self._on_qserver)
        self.watch(keys.alive("world"), "world", self._on_world)
        # Before the world can see it: a restarted robot learns from the acknowledgements which
        # sequence numbers its earlier life used, so none is sent twice. A service that answered
        # is up: its liveliness token, when it is reported, then asks for no second pull.
        self.qserver_alive = self.pull_table(resume=True)
        self.announce(keys.alive("robot", robot))

    def close(self) -> None:
        self.links.close()
        self.unfollow_deltas()
        super().close()

    def follow_deltas(self) -> bool:
        """Subscribe to the followed table's deltas; False if it is subscribed already."""
        if self._delta_sub is not None:
            return False
        key = self.keys.delta(self.table_id)
        self._delta_sub = self.session.declare_subscriber(key, self._on_delta_sample)
        return True

    def follow_again(self) -> None:
        """After sitting out (`unfollow_deltas`): subscribe first, so that no delta between the
        two is missed, then pull the table, which also brings the acknowledgements."""
        if self.follow_deltas():
            self.pull_table()

    def unfollow_deltas(self) -> None:
        """Realtime, once the robot's episode ended: it acts on nothing until its next one, and
        pulls the table then, so each delta meanwhile would only cost it a wake of zenoh's
        thread (at 100 robots most of them sat out most ticks, each receiving every delta)."""
        if self._delta_sub is not None:
            self._delta_sub.undeclare()
            self._delta_sub = None

    # --- the Q service ----------------------------------------------------------------------

    def pull_table(self, resume: bool = False) -> bool:
        """Fetch the whole table (on start, after a missed delta); False if nobody answered."""
        if not self.through("q", self.keys.table(self.table_id), lambda: None):
            return False  # the query is lost to an injected fault
        for reply in self.session.get(self.keys.table(self.table_id), timeout=2.0):
            if reply.ok is None:
                continue
            try:
                self.learner.load_table(decode(reply.ok.payload.to_bytes(), Table), resume)
            except (ProtocolError, ValueError) as exc:
                self.reject(self.keys.table(self.table_id), str(exc))
                continue
            return True
        return False

    def pull_missed(self) -> None:
        """The learner missed a table version: the deltas that follow it are of no use."""
        log.info("missed a table version after %d: pulling the table", self.learner.version)
        self.pull_table()

    def resend_unacked(self) -> None:
        key = self.keys.update(self.robot)
        self.learner.outbox.resend(lambda p: self.through("q", key, lambda: self.pub_update.put(p)))

    def lose_update(self) -> bool:
        """Whether an injected fault on the `q` link loses the batch leaving now (asked only of
        a batch with transitions: an empty lockstep batch just closes the tick); a delay it
        draws instead goes to `hold`."""
        key = self.keys.update(self.robot)
        self.hold = self.link_faults.fate("q", key) if self.link_faults else 0.0
        return self.hold is None

    def send_update(self, update: Update | None, tick: int, dropped: int) -> None:
        """Journal and publish what the learner's batch became (`dropped`: its `updates_dropped`
        before), keeping numbered batches until they are acknowledged: a lost batch is
        journaled and not sent (in lockstep its tick is still closed with an empty batch), a
        held one goes later."""
        delay, self.hold = self.hold, 0.0
        lost = self.learner.stats.updates_dropped - dropped
        if update is None and not lost:
            return
        payload = b"" if update is None else encode(update)
        if self.files is not None and (lost or update.seq):
            sent = b"" if lost else payload
            self.files.journal(self.learner, tick, lost or len(update.states), sent)
        if update is None:
            return
        if update.seq:
            self.learner.outbox.keep(update.seq, payload)
        if delay:
            self.delayer.later(delay, lambda: self.pub_update.put(payload))
        else:
            self.pub_update.put(payload)

    # --- inbox ------------------------------------------------------------------------------

    def reject(self, sender: str, reason: str) -> None:
        self.learner.stats.rejected += 1
        super().reject(sender, reason)

    def _on_obs(self, sample: zenoh.Sample) -> None:
        obs = self.receive(sample, Obs)
        if obs is None:
            return
        why = self.learner.check(obs)
        if why:
            self.reject(str(sample.key_expr), why)
        elif obs.tick != self.last_tick and (
            self.waiting is None or self.waiting[0].tick != obs.tick
        ):
            # `!=`, not `>`: a forged future tick must not stall the robot. The broadcast goes
            # out at once: it depends on nothing, and neighbours may be waiting for it.
            self.links.broadcast(obs)
            if self.waiting is not None:
                self.superseded += 1  # realtime: a newer observation came before it was acted on
            self.waiting = (obs, time.monotonic() + self.scenario.clock.q_wait_s)

    def _delta_arrived(self, sample: zenoh.Sample) -> None:
        """On zenoh's thread: keep the delta for the next step, and wake the main thread only
        if it waits for deltas, or (lockstep) if it has not acted for `LOCKSTEP_UNREAD` of them."""
        if len(self.deltas) == self.deltas.maxlen:
            self.deltas_skipped += 1
        self.deltas.append(sample)
        if self.wake_on_delta or len(self.deltas) >= LOCKSTEP_UNREAD:
            self.inbox.put("delta")

    def read_deltas(self) -> None:
        if self.deltas_skipped != self._skipped_read:
            # It sat out longer than its backlog: the oldest deltas are gone, so the rest are
            # of no use before a pull, which brings every entry and acknowledgement. They are
            # dropped unread too, and counted with those pushed out.
            while self.deltas:
                self.deltas.popleft()
                self.deltas_skipped += 1
            self._skipped_read = self.deltas_skipped
            self.pull_table()
        while self.deltas:
            self._on_delta(self.deltas.popleft())

    def _on_delta(self, sample: zenoh.Sample) -> None:
        delta = self.receive(sample, Delta)
        if delta is not None and (why := self.learner.receive(delta)):
            super().reject(str(sample.key_expr), why)  # the learner counted it

    def _on_ir(self, sample: zenoh.Sample) -> None:
        msg = self.receive(sample, Motion)
        if msg is not None and (why := self.links.hear(msg, str(sample.key_expr))):
            self.reject(str(sample.key_expr), why)

    def _on_qserver(self, sample: zenoh.Sample) -> None:
        was, self.qserver_alive = self.qserver_alive, liveliness_put(sample)
        if self.qserver_alive and not was:
            log.info(
                "Q service up: pulling the table, resending %d unacknowledged batches",
                len(self.learner.outbox.unacked),
            )
            self.pull_table()
            self.resend_unacked()
        elif was and not self.qserver_alive:
            log.warning("Q service gone: learning on the local replica, buffering updates")

    def _on_world(self, sample: zenoh.Sample) -> None:
        self.world_alive = liveliness_put(sample)
        log.info("world %s", "up" if self.world_alive else "gone: waiting for it")
        if not self.world_alive:
            self.learner.world_lost()
            self.waiting = None

    def ready(self, obs: Obs, deadline: float) -> bool:
        """Lockstep: act only on the table merged up to tick t-1-sync_delay and, for encoders
        that use them, with this tick's broadcasts of the robots in IR range; at the deadline,
        act anyway and count it."""
        if not self.lockstep:
            return True
        table = not self.qserver_alive or self.scenario.learning.frozen or self._table_for(obs.tick)
        heard = not self.exact_links or self.links.neighbours(obs, exact=True) is not None
        if table and heard:
            return True
        if time.monotonic() >= deadline:
            self.learner.stats.stale_acts += 1
            log.warning(
                "tick %d: acting without %s",
                obs.tick,
                "the broadcasts of robots in range" if table else "the table of the tick before",
            )
            return True
        return False

    def _table_for(self, tick: int) -> bool:
        """Whether the deltas in hold the table the robot acts on at `tick`; if not, the next
        delta wakes it (deltas that come while it does not wait for one are read as it acts)."""
        self.read_deltas()
        if self.learner.has_table_for(tick):
            return True
        self.wake_on_delta = True
        self.read_deltas()  # one that came before the flag was up
        return self.learner.has_table_for(tick)

    def act(self, obs: Obs) -> None:
        self.begin_run()
        self.last_tick = obs.tick
        self.waiting = None
        self.wake_on_delta = False
        self.follow_again()
        self.read_deltas()
        neighbours = self.links.neighbours(obs, exact=self.exact_links)
        if neighbours is None:  # a broadcast did not come in time (counted as a stale act)
            neighbours = self.links.neighbours(obs, exact=False)
        dropped = self.learner.stats.updates_dropped
        cmd, update = self.learner.act(obs, neighbours, self.pull_missed, self.lose_update)
        self.pub_cmd.put(encode(cmd))  # first: the world waits for it
        self.send_update(update, obs.tick, dropped)
        if not self.lockstep and obs.status != Status.RUNNING:
            self.unfollow_deltas()
        if self.files is not None:
            self.files.episodes(self.learner.stats.episodes_log)
            now = time.monotonic()
            if now >= self._snapshot_at:
                self._snapshot_at = now + SNAPSHOT_S
                self.files.counters(self.summary())

    def run(self) -> None:
        while not self.stopping:
            if self.waiting is not None:
                obs, deadline = self.waiting
                if self.ready(obs, deadline):
                    self.act(obs)
                    continue
                self.handle(self.inbox.get(deadline - time.monotonic()))
            else:
                self.handle(self.inbox.get(None))
            # Take in all that has arrived before acting: a robot that fell behind (a table
            # pull, a busy CPU) acts on its newest observation, not on each one it missed,
            # which would keep it behind (and add to the load that put it there).
            while not self.stopping and (item := self.inbox.get(0)) is not None:
                self.handle(item)

    def drain(self) -> None:
        """On stop: send what is batched and wait (bounded) until the Q service acknowledged it."""
        if self.learner.batch:
            dropped = self.learner.stats.updates_dropped
            update = self.learner.send(self.last_tick, flush=True, lose=self.lose_update)
            self.send_update(update, self.last_tick, dropped)
        self.wake_on_delta = True  # before reading: a delta that comes after wakes it
        self.follow_again()  # the acknowledgements of what it sent before sitting out
        self.read_deltas()
        deadline = time.monotonic() + ACK_WAIT_S
        outbox = self.learner.outbox
        while outbox.unacked and self.qserver_alive and time.monotonic() < deadline:
            item = self.inbox.get(deadline - time.monotonic())
            if item is not None and item[0] not in ("obs", STOP):  # acks and liveliness only
                self.handle(item)
        if outbox.unacked:
            log.warning("%d batches not acknowledged by the Q service at exit", len(outbox.unacked))

    def summary(self) -> dict:
        stats, outbox = self.learner.stats, self.learner.outbox
        s = {f.name: getattr(stats, f.name) for f in COUNTERS}
        return {
            "pid": os.getpid(),
            **self.cpu(),
            **s,
            "seq": outbox.seq,
            "acked": outbox.acked,
            "unacked": len(outbox.unacked),
            "dropped_overflow": outbox.dropped_overflow,
            "obs_superseded": self.superseded,
            "resends": outbox.resends,
            "deltas_skipped": self.deltas_skipped,
            "restarts": self.restarts,
            "table_version": self.learner.version,
            **(self.link_faults.counters() if self.link_faults else {}),
            "delayed_discarded_at_exit": self.delayer.discarded,
        }


class RobotFiles:
    """What a robot keeps in the run directory while it runs, so that a killed robot loses
    nothing already sent and a restarted one (`resume`) continues its counters:

    - `robot-<id>.json`: its counters, rewritten every `SNAPSHOT_S` and on exit;
    - `robot-<id>-episodes.csv`: one row per finished episode, appended as it ends;
    - `robot-<id>-updates.csv`: one row per batch sent or lost, with the running totals
      (appended and flushed before the batch leaves, so the totals are exact after a kill).
    """

    EPISODE_FIELDS = tuple(fd.name for fd in dataclasses.fields(RobotEpisode))
    JOURNAL_FIELDS = (
        "seq",
        "tick",
        "transitions",
        "lost",
        "updates_sent",
        "updates_dropped",
        "payload",
    )

    def __init__(self, run_dir: Path, robot: int, resume: bool) -> None:
        run_dir.mkdir(parents=True, exist_ok=True)
        self.counters_path = run_dir / f"robot-{robot}.json"
        self.resume = resume
        mode = "a" if resume else "w"
        self._episodes_f = (run_dir / f"robot-{robot}-episodes.csv").open(
            mode, newline="", encoding="utf-8"
        )
        self._journal_path = run_dir / f"robot-{robot}-updates.csv"
        self._old_journal = self._read_journal() if resume else []
        self._journal_f = self._journal_path.open(mode, newline="", encoding="utf-8")
        self._episodes = csv.DictWriter(self._episodes_f, fieldnames=self.EPISODE_FIELDS)
        self._journal = csv.writer(self._journal_f)
        if self._episodes_f.tell() == 0:
            self._episodes.writeheader()
        if self._journal_f.tell() == 0:
            self._journal.writerow(self.JOURNAL_FIELDS)
        self._written = 0

    def _read_journal(self) -> list[dict[str, str]]:
        try:
            with self._journal_path.open(encoding="utf-8") as f:
                return list(csv.DictReader(f))
        except FileNotFoundError:
            return []

    def take_over(self, node: RobotNode) -> int:
        """Load the counters of the robot's earlier life into `node`; its restart count."""
        try:
            old = json.loads(self.counters_path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            old = {}
        except ValueError as exc:
            raise SystemExit(f"error: {self.counters_path}: not a counters file: {exc}") from None
        stats = node.learner.stats
        for name in RESUMED:
            if name in old:
                setattr(stats, name, type(getattr(stats, name))(old[name]))
        seq = 0
        if self._old_journal:
            last = self._old_journal[-1]
            stats.updates_sent = int(last["updates_sent"])
            stats.updates_dropped = int(last["updates_dropped"])
            seq = int(last["seq"] or 0)
        # The batches of the earlier life, kept for a resend until the Q service acknowledges
        # them (the table pulled next trims what it already holds): a robot killed with
        # unacknowledged batches in memory loses none of them.
        outbox = node.learner.outbox
        batches = [
            (int(row["seq"]), bytes.fromhex(row["payload"]))
            for row in self._old_journal[-outbox.max_unacked :]
            if row.get("payload")
        ]
        resends, overflow = int(old.get("resends", 0)), int(old.get("dropped_overflow", 0))
        outbox.resume(seq, batches, resends, overflow)
        self._old_journal = []
        return int(old.get("restarts", 0))

    def journal(self, learner: Learner, tick: int, transitions: int, payload: bytes) -> None:
        """One batch, before it leaves: `payload` (the encoded Update) if sent, empty if lost."""
        s, seq = learner.stats, learner.outbox.seq
        row = [seq, tick, transitions, int(not payload), s.updates_sent, s.updates_dropped]
        self._journal.writerow([*row, payload.hex()])
        self._journal_f.flush()

    def episodes(self, log: list[RobotEpisode]) -> None:
        if len(log) > self._written:
            self._episodes.writerows(dataclasses.asdict(e) for e in log[self._written :])
            self._written = len(log)
            self._episodes_f.flush()

    def counters(self, summary: dict) -> None:
        write_json(self.counters_path, summary)

    def close(self) -> None:
        self._episodes_f.close()
        self._journal_f.close()


def _session(z: ZenohArgs, keys: Keys, wait_s: float) -> tuple[zenoh.Session, Scenario]:
    """The scenario, and a session linked to the other robots only if its encoder hears their
    broadcasts: otherwise the world, the Q service and the router are all a robot talks to, and
    a full mesh of robots would cost each one a link (buffers, keep-alives) per robot."""
    session = open_session(dataclasses.replace(z, mesh=False))
    try:
        scenario = fetch_scenario(session, keys, wait_s, log)
    except BaseException:
        session.close()
        raise
    if not listens(scenario):
        return session, scenario
    session.close()
    return open_session(z), scenario


def main(
    robot: int,
    z: ZenohArgs,
    swarm: str,
    run_dir: Path | None,
    wait_s: float,
    resume: bool = False,
    policy: str | None = None,
) -> int:
    keys = Keys(swarm)
    few_zenoh_threads()
    session, scenario = _session(z, keys, wait_s)
    if scenario.clock.robots_yield:
        yield_cpu()
    with session:
        if not 0 <= robot < scenario.n_robots:
            raise SystemExit(
                f"error: robot id {robot}: scenario {scenario.name!r} has robots 0..{scenario.n_robots - 1}"
            )
        act_by = None if policy is None else load_policy(policy, scenario)
        files = None if run_dir is None else RobotFiles(run_dir, robot, resume)
        node = RobotNode(scenario, robot, session, keys, files)
        node.learner.policy = act_by
        node.inbox.stop_on_signals()
        try:
            log.info(
                "robot %d of %s (%s mode%s)%s",
                robot,
                scenario.name,
                scenario.clock.mode,
                f", nice {os.getpriority(os.PRIO_PROCESS, 0)}"
                if scenario.clock.robots_yield
                else "",
                f", restart {node.restarts}" if node.restarts else "",
            )
            node.run()
            node.drain()
        finally:
            node.close()
            if files is not None:
                files.episodes(node.learner.stats.episodes_log)
                files.counters(node.summary())
                files.close()
    return 0
