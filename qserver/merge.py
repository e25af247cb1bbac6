"""Merging robots' update batches into the table(s): exactly once per (robot, seq), counted.

Pure: no zenoh. `QService` applies batches; `LockstepMerger` decides when, so that in lockstep
the updates of tick t are merged together in robot-id order before robots act at t+1.
"""

from __future__ import annotations

import dataclasses
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from swarm.config import Scenario
from swarm.encoders import make_encoder
from swarm.protocol import LOCKSTEP_NONE, SHARED_TABLE, Delta, Table, Update, published_tables
from swarm.qlearning import (
    StepSize,
    TileQ,
    check_transitions,
    delta_columns,
    initial_table,
    make_q,
    q_update_rows,
)


class SeqTracker:
    """Which sequence numbers of one robot were applied: a contiguous watermark plus the gaps above it."""

    def __init__(self, watermark: int = 0) -> None:
        self.watermark = watermark
        self.above: set[int] = set()

    def seen(self, seq: int) -> bool:
        return seq <= self.watermark or seq in self.above

    def add(self, seq: int) -> None:
        self.above.add(seq)
        while self.watermark + 1 in self.above:
            self.watermark += 1
            self.above.discard(self.watermark)


@dataclass
class RobotCounters:
    """Per-robot accounting; transitions, not batches, except `batches`."""

    batches: int = 0
    updates_received: int = 0
    updates_applied: int = 0
    duplicates: int = 0
    rejected: int = 0
    staleness: dict[int, int] = field(default_factory=lambda: defaultdict(int))
    """Histogram: table version at apply minus the version the robot acted on -> transitions."""


class Applied(NamedTuple):
    """One batch the service applied: its `Merged` row (robot, tick, reward, action, staleness)
    for observers, then what the run directory's batch log adds."""

    robot: int
    tick: int
    reward: float
    action: int
    staleness: int
    transitions: int
    seq: int

    @property
    def merged(self) -> tuple[int, int, float, int, int]:
        return (self.robot, self.tick, self.reward, self.action, self.staleness)


class QService:
    """The score base: one Q-table shared by all robots, or one per robot (`independent`).

    Merges batch by batch, in the order it is given them, by `learning.merge`: the Q-learning
    update of each transition (`q_learning`), the robots' own TD deltas (`td_delta`), or into
    each robot's own table, averaged into the shared one every `average_ticks` (`average`).
    Values are in reward units; versions count applied batches (averagings, for `average`).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        encoder = make_encoder(scenario)
        self.n_states = encoder.n_states
        """The states a transition may name."""
        self.shape = (encoder.n_rows, scenario.learning.n_actions)
        """Every table's (rows, actions): a row per state, or per tile (`encoder = "tiles"`)."""
        self.q = make_q(encoder, scenario.learning.value_bounds)
        self.independent = scenario.learning.sharing == "independent"
        lrn = scenario.learning
        self.merge = lrn.merge
        self.alpha, self.gamma = lrn.alpha, lrn.gamma
        self.reward_bounds = lrn.reward_bounds
        self.rewards = lrn.rewards
        self.window = lrn.max_unacked
        """How far past a robot's last contiguous batch its sequence numbers may be: an honest
        robot numbers no batch beyond `max_unacked` unacknowledged ones."""
        robots = list(range(scenario.n_robots))
        self.published = published_tables(lrn.sharing, scenario.n_robots)
        """The tables robots follow (deltas, queries); `average` also keeps one per robot."""
        ids = self.published + (robots if self.merge == "average" else [])
        self.tables = {t: initial_table(lrn, encoder) for t in ids}
        self.versions = dict.fromkeys(ids, 0)
        self.steps = {
            t: StepSize.of(lrn, sum(self.table_of(r) == t for r in robots) or 1) for t in ids
        }
        """Per table, its step size, whose floor may count the robots writing it
        (`learning.alpha_floor`)."""
        self.visits = {t: np.zeros(self.shape, dtype=np.int64) for t in ids}
        """Per table, the updates each (state, action) had, which set the step size of the next
        one (counted under `learning.alpha_schedule = "visits"` only)."""
        self.seqs: dict[int, SeqTracker] = {}
        self.robots: dict[int, RobotCounters] = defaultdict(RobotCounters)
        self.rejected_messages = 0
        self.durable: dict[int, int] | None = None
        """Per robot, the sequence watermark of the last checkpoint, once the service keeps
        checkpoints: acknowledgements then say only what a crash cannot lose."""
        self.merged_tick = LOCKSTEP_NONE
        self.applied: list[Applied] | None = None
        """When a list (the Q node's): each batch applied since it was last emptied."""
        self._changed: dict[int, set[tuple[int, int]]] = {t: set() for t in ids}
        self._published = dict(self.versions)
        self._acks_published: dict[int, dict[int, int]] = {t: {} for t in ids}
        """Per table, the acknowledgements its deltas carried last: a delta carries only those
        that moved (a robot that misses one pulls the table, which carries them all)."""

    def restore(
        self,
        tables: dict[int, np.ndarray],
        versions: dict[int, int],
        watermarks: dict[int, int],
        above: list[tuple[int, int]],
        counters: dict[int, dict] | None = None,
    ) -> None:
        """Start from saved tables (and, when resuming the same run, what each robot had applied
        and the counters that go with it)."""
        for tid, values in tables.items():
            self.tables[tid][:] = values
            self.versions[tid] = versions[tid]
        self._published = dict(self.versions)
        self.seqs = {r: SeqTracker(m) for r, m in watermarks.items()}
        for r, seq in above:
            self.seqs[r].above.add(seq)
        for r, c in (counters or {}).items():
            staleness = defaultdict(int, {int(k): v for k, v in c.pop("staleness", {}).items()})
            self.robots[r] = RobotCounters(**c, staleness=staleness)

    def counters(self) -> dict[int, dict]:
        """Per-robot counters as plain data (for checkpoints)."""
        return {
            r: {
                **{f.name: getattr(c, f.name) for f in dataclasses.fields(c)},
                "staleness": {str(k): v for k, v in c.staleness.items()},
            }
            for r, c in self.robots.items()
        }

    def mark_durable(self) -> None:
        """What is applied now is checkpointed: acknowledge it."""
        self.durable = {r: t.watermark for r, t in self.seqs.items()}

    def table_of(self, robot: int) -> int:
        """The table a robot's batches go into."""
        return robot if self.independent or self.merge == "average" else SHARED_TABLE

    def check(self, upd: Update) -> str | None:
        """Why this batch is refused as a whole, or None."""
        if not 0 <= upd.robot < self.scenario.n_robots:
            return f"robot id {upd.robot} outside [0, {self.scenario.n_robots})"
        lengths = {len(c) for c in upd.columns}
        if len(lengths) != 1:
            return f"transition columns of {sorted(lengths)} values"
        n = len(upd.states)
        if upd.seq < 0 or (upd.seq == 0) != (n == 0):
            return f"sequence number {upd.seq} with {n} transitions"
        if not n and not upd.deltas:
            return None  # an empty lockstep marker, most ticks' batch: nothing more to check
        tracker = self.seqs.get(upd.robot)
        watermark = tracker.watermark if tracker is not None else 0
        if upd.seq > watermark + self.window:  # the watermark only grows: true at apply too
            return (
                f"sequence number {upd.seq} is more than {self.window} (learning.max_unacked) "
                f"past robot {upd.robot}'s last contiguous batch, {watermark}"
            )
        why = check_transitions(upd.columns, (self.n_states, self.shape[1]), self.reward_bounds)
        if why:
            return why
        _, _, rewards, _, terminals = upd.columns
        wrong = set(zip(rewards, map(bool, terminals), strict=True)) - self.rewards
        if wrong:
            r, t = min(wrong)
            kind = "a terminal" if t else "a non-terminal"
            return f"reward {r:g} on {kind} transition, which the scenario's rewards never give"
        if self.merge == "td_delta":
            if len(upd.deltas) != n:
                return f"{len(upd.deltas)} TD deltas for {n} transitions"
            bound = self.alpha * (self.reward_bounds[1] - self.reward_bounds[0]) / (1 - self.gamma)
            if any(abs(d) > bound for d in upd.deltas):
                return f"a TD delta beyond the largest possible, {bound:g}"
        elif upd.deltas:
            return f"TD deltas with merge = {self.merge!r}"
        return None

    def apply(self, upd: Update, checked: bool = False) -> str | None:
        """Apply one batch exactly once; returns why it was refused (or None). Counts everything.

        `checked`: `check` passed when the batch was held for its tick's merge. Nothing it
        tests can change while a batch is held (the sequence watermark only grows), so the
        merge does not test it twice."""
        why = None if checked else self.check(upd)
        if why:
            self.rejected_messages += 1
            if 0 <= upd.robot < self.scenario.n_robots:
                self.robots[upd.robot].rejected += max(map(len, upd.columns))
            return why
        if upd.seq == 0:
            return None  # an empty lockstep marker: nothing to apply
        c = self.robots[upd.robot]
        n = len(upd.states)
        tracker = self.seqs.setdefault(upd.robot, SeqTracker())
        c.batches += 1
        c.updates_received += n
        if tracker.seen(upd.seq):
            c.duplicates += n
            return None
        tracker.add(upd.seq)
        tid = self.table_of(upd.robot)
        if isinstance(self.q, TileQ):
            self._apply_tiles(upd, tid)
        else:
            self._apply_table(upd, tid)
        c.updates_applied += n
        if self.merge == "average":  # staleness in averagings the robot had not seen
            stale = max(0, self.versions[SHARED_TABLE] - upd.version)
        else:
            stale = max(0, self.versions[tid] - upd.version)
            self.versions[tid] += 1
        c.staleness[stale] += n
        if self.applied is not None:
            self.applied.append(
                Applied(upd.robot, upd.tick, sum(upd.rewards), upd.actions[-1], stale, n, upd.seq)
            )
        return None

    def _apply_table(self, upd: Update, tid: int) -> None:
        """A checked batch into table `tid` whose rows are the states."""
        table = self.tables[tid]
        n = len(upd.states)
        # The rows the batch reads, as lists: five times faster per transition than numpy
        # scalars, the same float64 arithmetic; written back once.
        whole = 8 * n >= len(table)  # a big batch: the whole table at once is cheaper
        if whole:
            rows = table.tolist()
        else:
            rows = {s: table[s].tolist() for s in (*upd.states, *upd.next_states)}
        if self.merge == "td_delta":
            for s, a, d in zip(upd.states, upd.actions, upd.deltas, strict=True):
                rows[s][a] += d
        else:
            q_update_rows(
                rows, zip(*upd.columns, strict=True), self.steps[tid], self.gamma, self.visits[tid]
            )
        if whole:
            table[:] = rows
        else:
            for s in set(upd.states):
                table[s] = rows[s]
        self._changed[tid].update(zip(upd.states, upd.actions, strict=True))

    def _apply_tiles(self, upd: Update, tid: int) -> None:
        """A checked batch into table `tid` of tiles (`TileQ`), transition by transition."""
        q, table, changed = self.q, self.tables[tid], self._changed[tid]
        assert isinstance(q, TileQ)
        if self.merge == "td_delta":
            for s, a, d in zip(upd.states, upd.actions, upd.deltas, strict=True):
                q.add(table, s, a, d)
                changed.update((int(row), a) for row in q.rows(s))
            return
        for t in zip(*upd.columns, strict=True):
            q.update(table, t, self.steps[tid], self.gamma, self.visits[tid])
            changed.update((int(row), t[1]) for row in q.rows(t[0]))

    def average(self) -> None:
        """Federated step: the shared table becomes the mean of the robots' tables, and so do they."""
        robots = [t for t in self.tables if t != SHARED_TABLE]
        mean = np.mean([self.tables[r] for r in robots], axis=0)
        for t in self.tables:
            self.tables[t][:] = mean
        self.versions[SHARED_TABLE] += 1
        # Every entry: robots' replicas drifted apart from the mean everywhere they learnt.
        self._changed[SHARED_TABLE] = {
            (s, a) for s in range(self.shape[0]) for a in range(self.shape[1])
        }

    def due_average(self, tick: int) -> bool:
        """Lockstep: average after merging tick `tick` every `average_ticks` ticks."""
        return self.merge == "average" and (tick + 1) % self.scenario.learning.average_ticks == 0

    def acks(self, robots: Iterable[int] | None = None) -> tuple[tuple[int, int], ...]:
        """(robot, watermark): what robots may stop keeping for a resend (durable, if the
        service keeps checkpoints)."""
        marks = (
            {r: t.watermark for r, t in self.seqs.items()} if self.durable is None else self.durable
        )
        ids = sorted(marks) if robots is None else sorted(r for r in robots if r in marks)
        return tuple((r, marks[r]) for r in ids)

    def take_deltas(self) -> list[Delta]:
        """The changes since the last call, one delta per followed table (empty ones too)."""
        out = []
        for tid in self.published:
            changed = self._changed[tid]
            table = self.tables[tid]
            robots = None if tid == SHARED_TABLE else [tid]
            sent = self._acks_published[tid]
            acks = tuple((r, seq) for r, seq in self.acks(robots) if sent.get(r) != seq)
            sent.update(acks)
            out.append(
                Delta(
                    tid,
                    self._published[tid],
                    self.versions[tid],
                    self.merged_tick,
                    *delta_columns(table, changed),
                    acks,
                )
            )
            self._published[tid] = self.versions[tid]
            changed.clear()
        for tid, changed in self._changed.items():  # robots' own tables under `average`
            if tid not in self.published:
                changed.clear()
        return out

    def snapshot(self, tid: int) -> Table:
        table = self.tables[tid]
        robots = None if tid == SHARED_TABLE else [tid]
        return Table(
            tid,
            self.versions[tid],
            self.merged_tick,
            *self.shape,
            table.astype("<f8").tobytes(),
            self.acks(robots),
        )

    def totals(self) -> dict[str, int]:
        return {
            "updates_received": sum(c.updates_received for c in self.robots.values()),
            "updates_applied": sum(c.updates_applied for c in self.robots.values()),
            "duplicates": sum(c.duplicates for c in self.robots.values()),
            "rejected": self.rejected_messages,
            "version": sum(self.versions.values()),
            "nonzero_entries": int(sum(np.count_nonzero(t) for t in self.tables.values())),
        }


MAX_TICK_GAP = 1000
"""Ticks a Tick announcement may skip ahead (a lost announcement is merged without waiting)."""


class LockstepMerger:
    """Holds each tick's batches until every robot the world served at that tick has sent its own.

    Then merges them in robot-id order (deterministic), or when the deadline passes. Batches of
    ticks already merged (late) are applied at once, and so are those of a tick further ahead
    than any announcement may skip to (early: the tick of a forged observation), which would
    otherwise be held forever and stall the robot's acknowledgements.
    """

    def __init__(self, service: QService, timeout_s: float) -> None:
        self.service = service
        self.timeout_s = timeout_s
        self.expected: dict[int, set[int]] = {}
        self.deadline: dict[int, float] = {}
        self.pending: dict[int, dict[int, list[Update]]] = defaultdict(lambda: defaultdict(list))
        self.next_tick: int | None = None
        self.late_batches = 0
        self.early_batches = 0
        """Batches of a tick no announcement reached: too far ahead, or still held at exit."""
        self.incomplete_ticks = 0
        self.episodes: dict[int, int] = {}
        """The episode of each announced tick not merged yet, where the announcement gave one."""
        self.before_merge: Callable[[int, int], None] | None = None
        """Called with (tick, episode) just before a tick of a known episode is merged, after
        every earlier tick: where the Q service copies its tables at episode boundaries."""

    def check_tick(self, tick: int, robots: Iterable[int], n_robots: int) -> str | None:
        """Why a Tick announcement cannot be true (so a forged one cannot stall or flood the merge)."""
        if any(not 0 <= r < n_robots for r in robots):
            return f"tick {tick} names robots outside [0, {n_robots})"
        if self.next_tick is not None and not 0 <= tick - self.next_tick <= MAX_TICK_GAP:
            return f"tick {tick} is not within {MAX_TICK_GAP} ticks after {self.next_tick}"
        return None

    def on_tick(
        self, tick: int, robots: Iterable[int], now: float, episode: int | None = None
    ) -> None:
        if self.next_tick is None:
            # The first announcement heard: batches held for ticks just before it (whose Tick
            # went by before this service's subscription reached the world) are merged first.
            held = [t for t in self.pending if tick - MAX_TICK_GAP <= t < tick]
            self.next_tick = min([tick, *held])
            for old in sorted(t for t in self.pending if t < self.next_tick):
                for robot in sorted(self.pending[old]):
                    for upd in self.pending[old][robot]:
                        self.late_batches += 1
                        self.service.apply(upd, checked=True)
                del self.pending[old]
        for missing in range(self.next_tick, tick):  # a lost Tick: merge what came, without waiting
            self.expected.setdefault(missing, set())
            self.deadline.setdefault(missing, now)
        if tick >= self.next_tick:
            self.expected[tick] = set(robots)
            self.deadline[tick] = now + self.timeout_s
            if episode is not None:
                self.episodes[tick] = episode

    def on_update(self, upd: Update) -> str | None:
        """Hold a batch for its tick's merge (also before any announcement: the first Tick may
        come after the first batches), or apply it now if its tick is merged already or
        further ahead than an announcement may skip to."""
        if self.next_tick is not None and upd.tick < self.next_tick:
            self.late_batches += 1
            return self.service.apply(upd)
        if self.next_tick is not None and upd.tick - self.next_tick > MAX_TICK_GAP:
            self.early_batches += 1
            return self.service.apply(upd)
        why = self.service.check(upd)
        if why:
            return self.service.apply(upd)  # counts the rejection
        self.pending[upd.tick][upd.robot].append(upd)
        return None

    def on_robot_lost(self, robot: int) -> None:
        for robots in self.expected.values():
            robots.discard(robot)

    def merge_next(self, now: float) -> int | None:
        """Merge the next tick if it is complete or overdue; returns it, or None.

        One tick at a time, so that every merged tick gets its own delta: robots acting with a
        sync delay then see exactly the ticks they are due, whatever the timing.
        """
        t = self.next_tick
        if t is None or t not in self.expected:
            return None
        batches = self.pending.get(t, {})
        complete = self.expected[t] <= set(batches)
        if not complete and now < self.deadline[t]:
            return None
        self.incomplete_ticks += not complete
        episode = self.episodes.pop(t, None)
        if self.before_merge is not None and episode is not None:
            self.before_merge(t, episode)
        for robot in sorted(batches):
            for upd in batches[robot]:
                self.service.apply(upd, checked=True)
        self.pending.pop(t, None)
        del self.expected[t], self.deadline[t]
        if self.service.due_average(t):
            self.service.average()
        self.service.merged_tick = t
        self.next_tick = t + 1
        return t

    def apply_held(self) -> None:
        """At exit, after the last merge: apply the batches of ticks never announced, in tick and
        robot order, so that every batch received is counted (applied, duplicate or rejected)."""
        for tick in sorted(self.pending):
            for robot in sorted(self.pending[tick]):
                for upd in self.pending[tick][robot]:
                    self.service.apply(upd, checked=True)
                    self.early_batches += 1
        self.pending.clear()

    def next_deadline(self) -> float | None:
        return self.deadline.get(self.next_tick) if self.next_tick is not None else None

    def awaited(self) -> int:
        """How many messages the next merge still waits for: the batches of the robots its
        announcement names that are not in, or 1 (the announcement) if it has not come."""
        t = self.next_tick
        if t is None or t not in self.expected:
            return 1
        return len(self.expected[t] - set(self.pending.get(t, ())))
