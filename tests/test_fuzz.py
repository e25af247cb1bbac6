"""Hostile and broken input: thousands of random and mutated messages on every key the swarm
listens on while it learns; nothing crashes, nothing invalid is applied, everything is counted.

Each message is decidably refused, so the test knows which counter of which receiver it lands in:

- Garbage, refused by `decode` and counted in `rejected` by each process that listens (world
  and Q service also by key, in `rejected_by_sender`): random bytes; MessagePack of the wrong
  shape; a wrong schema version, kind, arity or field type; NaN and infinities; negative or
  beyond-64-bit integers; huge arrays (lying headers, over the limit, nested-array bombs, a bad
  item at the end of a long array); real messages with flipped bits, cut short, a byte more or
  less.
- Valid MessagePack that the receiver refuses by what it knows, counted in `rejected`: commands
  and batches of a robot on a key naming another (or naming none: `99`, `x`, `01`, `١`, `²`);
  actions, states and rewards out of range; a sequence number that does not fit the batch's
  size; TD deltas the merge does not use; Tick announcements of unknown robots, of a merged
  tick or of one too far ahead; observations no world sends (IR arrays, kinds, statuses).
- A valid batch of robot r with a forged sequence number already acknowledged to r: the Q
  service's `duplicates` of r, never applied.
- A valid command for a tick the world has passed: `stale_commands` (lockstep); for one it has
  not reached yet: `rejected`.
- Anything on the launcher's keys (episode, Q stats): it only displays, counts nothing, and
  must survive.

A valid message the receiver cannot tell from a real one (a plausible observation, Tick, Delta or
broadcast, a batch with the next sequence number) is not sent: nothing on the wire says who sent
a message, so such forgeries are for zenoh access control to stop. Beside the messages come
liveliness tokens of robots that do not exist (`01` would alias robot 1) and table queries for
ids that name no table, which must get an error reply.

Before the random messages go a few picked by hand (`hand_picked`), among them a burst of bad
commands on one key, which the world's log reports once (it rate-limits by sender). The decoder
itself meets random bytes here too, without a swarm (`test_random_bytes_...`, hypothesis), and
the array bombs that must be refused before they are allocated.

`--fuzz-mode realtime` fuzzes a swarm on the wall clock, where the receivers differ:

- The ticks the messages are made relative to (passed, coming, far ahead) are the world's, from
  its State messages (which nothing here forges): the Q service's deltas carry no tick there.
- Nobody counts what comes on the Tick key (the Q service does not merge per tick, so it does
  not listen; the launcher keeps the latest and decodes it only to log a fault): it must survive.
- A command for a tick the world has passed is the robot's latest command (a late one, as a real
  robot's can be): not told from a real one, so not sent; one for a tick not reached is refused.
- A robot listens to the IR cells next to its own only, so an IR message goes to a cell picked
  where it is sent, one that each robot has been decidedly in or out of for the last ticks and
  stays so a while (its start, where an episode's reset puts it, too); the States around each
  send say afterwards which robots might have been on the edge after all (`settle_ir`).
- A robot reads the deltas it was sent only when it acts, keeping the latest `DELTA_BACKLOG`:
  one pushed out before it is read, or still kept when it then pulls the table instead, is
  counted in `deltas_skipped`, whoever sent it
  (`test_a_realtime_robot_counts_every_delta_it_drops`). So in realtime what the robots count
  in `rejected` is bounded, not exact (`check_run`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import operator
import re
import signal
import threading
import typing
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from subprocess import Popen
from typing import Annotated, Any

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from robots.node import DELTA_BACKLOG, RobotNode
from swarm.codec import decode, encode
from swarm.config import PAPER_ACTIONS, Scenario, scenario_from_dict
from swarm.encoders import make_encoder
from swarm.keys import Keys
from swarm.protocol import (
    INT_MAX,
    MAX_ARRAY,
    MAX_CONTAINERS,
    MESSAGES,
    SCHEMA_VERSION,
    SHARED_TABLE,
    AtLeast,
    Cmd,
    Delta,
    Episode,
    Fault,
    Kind,
    Motion,
    Obs,
    ProtocolError,
    QStats,
    State,
    Status,
    Tick,
    Update,
)
from swarm.transport import ZenohArgs, open_session
from tests.helpers import (
    SCENARIOS,
    free_endpoint,
    observer,
    processes_of,
    read_json,
    swarm_name,
)

ROUND = 250
"""Messages sent between two waits for the swarm to merge one more tick (realtime: for the world
to tick and the Q service to apply a batch): the fuzz runs while the swarm learns, and no
receiver is buried under a backlog."""
WAIT_S = 60.0
ODD_IDS = ("99", "x", "01", "١", "²")
"""Key chunks where `*` subscriptions take a robot id: out of range, not a number, robot 1
spelt otherwise (with a zero, in Arabic-Indic digits), a digit `int()` does not take."""
BLOCK = {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.DATA}
"""Nothing sent is dropped by zenoh, and the closing queries queue behind the messages."""


@dataclass(frozen=True)
class Target:
    """A key the swarm listens on, the message it expects there and who counts what it refuses."""

    key: str
    cls: type
    robot: int | None = None
    """The robot whose key it is, if its id is canonical and in range."""
    world: bool = False
    qserver: bool = False
    robots: tuple[int, ...] = ()


@dataclass
class Expected:
    """What the run directory must say once the fuzz is over."""

    world: Counter[str] = field(default_factory=Counter)
    qserver: Counter[str] = field(default_factory=Counter)
    robots: Counter[int] = field(default_factory=Counter)
    duplicates: Counter[int] = field(default_factory=Counter)
    """Forged-sequence transitions, by robot."""
    out_of_order: Counter[int] = field(default_factory=Counter)
    """Observations of an episode or tick that cannot follow the robot's last, by robot."""
    stale_commands: int = 0
    sent: Counter[str] = field(default_factory=Counter)
    """Messages by family."""
    on_key: Counter[str] = field(default_factory=Counter)
    """Messages by key (the hand-picked ones too)."""
    ir_unsure: Counter[int] = field(default_factory=Counter)
    """Realtime: IR messages counted in `robots` that a robot near the edge of the cells it
    listens to may have missed, by robot (`settle_ir`)."""
    ir_maybe: Counter[int] = field(default_factory=Counter)
    """Realtime: IR messages not counted in `robots` that such a robot may have heard."""

    def refused(self, t: Target) -> None:
        if t.world:
            self.world[t.key] += 1
        if t.qserver:
            self.qserver[t.key] += 1
        for r in t.robots:
            self.robots[r] += 1


def targets(keys: Keys, scenario: Scenario) -> list[Target]:
    """Every key some process of this swarm subscribes to, with a concrete key matching each `*`
    (realtime: IR keys with a `*` cell, which `Fuzzer.place` picks for each message)."""
    n = scenario.n_robots
    ids = [(str(i), i) for i in range(n)] + [(c, None) for c in ODD_IDS]
    everyone = tuple(range(n))
    lockstep = scenario.clock.mode == "lockstep"
    cell = ir_cell(scenario) if lockstep else None
    return [
        *(Target(keys.cmd(c), Cmd, r, world=True) for c, r in ids),
        *(Target(keys.update(c), Update, r, qserver=True) for c, r in ids),
        Target(keys.tick, Tick, qserver=lockstep),  # realtime: the Q service does not listen
        *(Target(keys.obs(i), Obs, i, robots=(i,)) for i in range(n)),
        Target(keys.delta(SHARED_TABLE), Delta, robots=everyone),
        *(Target(keys.motion(cell, c), Motion, r, robots=everyone) for c, r in ids),
        Target(keys.episode, Episode),
        Target(keys.qstats, QStats),
    ]


def ir_cell(scenario: Scenario) -> tuple[int, int]:
    """The IR cell every robot listens to wherever it is: the arena's centre cell, when the
    cells around it (two either way, as robots whose encoder reads broadcasts listen to in
    lockstep) cover the arena."""
    size = scenario.robot.link_range
    w, h = scenario.arena.width, scenario.arena.height
    cx, cy = math.floor(w / 2 / size), math.floor(h / 2 / size)
    assert max(cx, math.floor(w / size) - cx, cy, math.floor(h / size) - cy) <= 2
    return cx, cy


IR_PAST = 10
"""Realtime: the world's ticks before an IR message's in which each robot must have been surely
in, or surely out of, the cells that hear it: a robot listens around the last observation it
acted on, which may be a few ticks old, and a cell it began to listen to must have had time to
be known where the message is sent from."""
IR_AFTER = 4
"""Realtime: the world's ticks after an IR message's in which `settle_ir` looks for robots that
crossed into or out of the cells that hear it while it was on its way."""
IR_MARGIN = 0.1
"""Realtime, metres: how far inside or outside those cells a robot must be, so that it stays
there while the message is on its way (0.2 s at the crossing's top speed of 0.5 m/s)."""


class IRCells:
    """Realtime: which robots surely hear an IR message on a cell. A robot listens to the cells
    next to its own (`IRLinks` of robots/node.py, margin 1 where it does not wait for its
    neighbours), so to the cells of a box three cells wide around the cell."""

    FAR = (-99, -99)
    """A cell so far off the arena that no robot ever listens to it."""

    def __init__(self, scenario: Scenario) -> None:
        self.size = size = scenario.robot.link_range
        self.n_robots = scenario.n_robots
        w, h = scenario.arena.width, scenario.arena.height
        self.cells = [
            (cx, cy)
            for cx in range(-1, math.floor(w / size) + 2)
            for cy in range(-1, math.floor(h / size) + 2)
        ]
        j = scenario.episode.start_jitter + IR_MARGIN
        self.starts = [(r.start[0] - j, r.start[1] - j, r.start[0] + j, r.start[1] + j)
                       for r in scenario.robots]  # fmt: skip
        """Where a reset may put each robot (its start, jittered), and the margin."""
        self.arena = (0.0, 0.0, w, h)

    def heard_from(self, cell: tuple[int, int]) -> tuple[float, float, float, float]:
        """The box of the positions from which a robot listens to `cell` (right and top open)."""
        cx, cy = cell
        return (
            (cx - 1) * self.size,
            (cy - 1) * self.size,
            (cx + 2) * self.size,
            (cy + 2) * self.size,
        )

    def sure(
        self, cell: tuple[int, int], seen: list[dict[int, tuple[float, float]]]
    ) -> tuple[int, ...] | None:
        """The robots that surely listen to `cell`, if every other one surely does not (by the
        positions `seen`, give or take IR_MARGIN, and by its start); else None."""
        x0, y0, x1, y1 = self.heard_from(cell)
        heard = []
        for r in range(self.n_robots):
            been = [p[r] for p in seen if r in p]
            if been:
                xs, ys = zip(*been, strict=True)
                m = IR_MARGIN
                box = (min(xs) - m, min(ys) - m, max(xs) + m, max(ys) + m)
            else:
                box = self.arena
            inside = [b[0] >= x0 and b[1] >= y0 and b[2] < x1 and b[3] < y1
                      for b in (box, self.starts[r])]  # fmt: skip
            outside = [b[2] < x0 or b[3] < y0 or b[0] >= x1 or b[1] >= y1
                       for b in (box, self.starts[r])]  # fmt: skip
            if all(inside):
                heard.append(r)
            elif not all(outside):
                return None
        return tuple(heard) or None

    def listens(self, cell: tuple[int, int], at: tuple[float, float]) -> bool:
        """Whether a robot that acted at `at` listens to `cell`, as robots/node.py reckons it."""
        mine = (math.floor(at[0] / self.size), math.floor(at[1] / self.size))
        return max(abs(mine[0] - cell[0]), abs(mine[1] - cell[1])) <= 1


class View:
    """What the test sees of the swarm: the Q service's deltas and stats, the world's episodes
    and States, and (until `fuzz_begins`) real messages of every kind, to mutate. Every wait ends
    as soon as `swarm up` exits (a process crashed), saying which one."""

    def __init__(
        self, session: zenoh.Session, keys: Keys, launcher: Popen, run_dir: Path, lockstep: bool
    ) -> None:
        self.cond = threading.Condition()
        self.run_dir = run_dir
        self.lockstep = lockstep
        self.launcher_exited = False
        threading.Thread(target=self._watch, args=(launcher,), daemon=True).start()
        self.merged_tick = -1
        """Lockstep: the last tick the Q service merged (realtime deltas carry LOCKSTEP_NONE)."""
        self.world_tick = -1
        """The world's last tick, from its States (nothing sends any on their key but the world)."""
        self.version = 0
        """The shared table's version: how many batches the Q service has applied."""
        self.positions: dict[int, dict[int, tuple[float, float]]] = {}
        """Per world tick, where each robot was last seen (one that left the arena: where it left)."""
        self._last_seen: dict[int, tuple[float, float]] = {}
        self.acks: dict[int, int] = {}
        self.stats: QStats | None = None
        self.episodes = 0
        self.real: dict[type, list[bytes]] = {}
        root = keys.root
        self._subs = [
            session.declare_subscriber(keys.delta(SHARED_TABLE), self._handler(Delta)),
            session.declare_subscriber(keys.qstats, self._handler(QStats)),
            session.declare_subscriber(keys.episode, self._handler(Episode)),
            session.declare_subscriber(keys.state, self._handler(State)),
        ]
        self._capture = [
            session.declare_subscriber(key, self._handler(cls))
            for key, cls in (
                (keys.cmd("*"), Cmd),
                (keys.update("*"), Update),
                (keys.tick, Tick),
                (keys.obs("*"), Obs),
                (f"{root}/ir/**", Motion),
            )
        ]

    def _handler(self, cls: type) -> Callable[[zenoh.Sample], None]:
        def on_sample(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            try:
                msg = decode(data, cls)
            except ProtocolError:
                return  # our own fuzz
            with self.cond:
                if self._capture and len(self.real.setdefault(cls, [])) < 64:
                    self.real[cls].append(data)
                if cls is Delta:
                    self.merged_tick = max(self.merged_tick, msg.tick)
                    self.version = max(self.version, msg.version)
                    self.acks.update(msg.acks)
                elif cls is State:
                    self.world_tick = max(self.world_tick, msg.tick)
                    self._last_seen.update(
                        zip(msg.ids, zip(msg.x, msg.y, strict=True), strict=True)
                    )
                    self.positions[msg.tick] = dict(self._last_seen)
                elif cls is QStats:
                    self.stats = msg
                elif cls is Episode:
                    self.episodes += 1
                self.cond.notify_all()

        return on_sample

    @property
    def tick(self) -> int:
        """The tick the fuzz makes its messages relative to: the last tick the Q service merged
        (lockstep: the world has announced it, and every tick before it has passed), or the
        world's last (realtime)."""
        return self.merged_tick if self.lockstep else self.world_tick

    def progress(self) -> tuple[int, ...]:
        """What grows while the swarm learns: the merged tick (lockstep), or the world's tick
        and the table's version (realtime: the world ticks and robots' batches are applied)."""
        return (self.merged_tick,) if self.lockstep else (self.world_tick, self.version)

    def where(self, first: int, last: int) -> list[dict[int, tuple[float, float]]]:
        """The robots' positions at the world's ticks `first`..`last` (those seen)."""
        with self.cond:
            return [p for t in range(first, last + 1) if (p := self.positions.get(t)) is not None]

    def fuzz_begins(self) -> None:
        """Stop capturing: from now on our own messages would be captured too."""
        for s in self._capture:
            s.undeclare()
        with self.cond:
            self._capture = []

    def _watch(self, launcher: Popen) -> None:
        launcher.wait()
        with self.cond:
            self.launcher_exited = True
            self.cond.notify_all()

    def wait(self, what: str, ready: Callable[[], bool], timeout: float = WAIT_S) -> None:
        with self.cond:
            done = self.cond.wait_for(lambda: self.launcher_exited or ready(), timeout)
            stopped = self.launcher_exited
        assert done and not stopped, (
            f"{'the swarm stopped' if stopped else 'timed out'} waiting for {what}"
            + crashes(self.run_dir)
        )

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()


class Fuzzer:
    """Makes the messages: each comes with the verdict its receivers must reach."""

    def __init__(
        self,
        rng: np.random.Generator,
        scenario: Scenario,
        keys: Keys,
        view: View,
        expected: Expected,
    ) -> None:
        self.rng = rng
        self.keys = keys
        self.lockstep = scenario.clock.mode == "lockstep"
        self.n_robots = scenario.n_robots
        self.n_sensors = len(scenario.robot.sensor_angles_deg)
        self.n_states = make_encoder(scenario).n_states
        self.bounds = scenario.learning.reward_bounds
        self.rewards = sorted(scenario.learning.rewards)
        self.view = view
        self.expected = expected
        self.ir = IRCells(scenario)
        self.ir_sent: list[tuple[tuple[int, int], tuple[int, ...], int]] = []
        """Realtime: each IR message's cell, the robots expected to hear it, the world's tick."""
        Family = tuple[str, float, Callable[[Target], bytes | None]]
        garbage: list[Family] = [
            ("random bytes", 12, self.random_bytes),
            ("wrong shape", 8, self.wrong_shape),
            ("wrong version", 7, self.wrong_version),
            ("wrong kind", 6, self.wrong_kind),
            ("wrong arity", 6, self.wrong_arity),
            ("wrong type", 7, self.wrong_type),
            ("NaN/inf", 8, self.non_finite),
            ("integer out of range", 8, self.int_out_of_range),
            ("huge", 1, self.huge),
            ("mutated real message", 12, self.mutant),
        ]
        valid: list[Family] = [
            ("out of range", 14, self.out_of_range),
            ("forged sequence number", 6, self.forged_seq),
            ("out-of-order observation", 4, self.out_of_order_obs),
            ("stale command", 4, self.stale_command),
        ]
        self.families = garbage + valid
        self.n_garbage = len(garbage)
        """The first families, which `decode` refuses: garbage for any key."""
        self.weights = np.array([w for _, w, _ in self.families], dtype=float)

    def send(self, session: zenoh.Session, target: Target) -> None:
        """One message to `target`, of a family that applies to it, and what it must count as."""
        if target.cls is Motion and not self.lockstep:
            target = self.place(target)
        name, payload = self.make(target, len(self.families))
        session.put(target.key, payload, **BLOCK)
        self.expected.sent[name] += 1
        self.expected.on_key[target.key] += 1

    def place(self, t: Target) -> Target:
        """Realtime: the IR target `t` on a cell that each robot surely listens to, or surely
        not, by where it has been in the last `IR_PAST` ticks and where a reset would put it,
        with the robots that listen; on none (a cell far off the arena) if no cell is sure."""
        tick = self.view.world_tick
        seen = self.view.where(tick - IR_PAST, tick)
        choices = [(c, heard) for c in self.ir.cells if (heard := self.ir.sure(c, seen))]
        cell, heard = self.pick(choices) if choices else (IRCells.FAR, ())
        self.ir_sent.append((cell, heard, tick))
        chunk = t.key.rsplit("/", 1)[-1]
        return dataclasses.replace(t, key=self.keys.motion(cell, chunk), robots=heard)

    def make(self, target: Target, families: int) -> tuple[str, bytes]:
        """A message of one of the first `families` families that applies to `target`."""
        p = self.weights[:families] / self.weights[:families].sum()
        while True:
            name, _, make = self.families[self.rng.choice(families, p=p)]
            payload = make(target)
            if payload is not None:
                return name, payload

    # --- garbage: refused by `decode` itself ----------------------------------------------------

    def garbage(self, target: Target, payload: bytes) -> bytes | None:
        """`payload` if `decode` refuses it (then every receiver counts it), else None."""
        try:
            decode(payload, target.cls)
        except ProtocolError:
            self.expected.refused(target)
            return payload
        return None

    def random_bytes(self, t: Target) -> bytes | None:
        return self.garbage(t, self.rng.bytes(int(self.rng.choice([0, 1, 2, 8, 64, 1024]))))

    def wrong_shape(self, t: Target) -> bytes | None:
        return self.garbage(t, msgpack.packb(self.junk(0)))

    def wrong_version(self, t: Target) -> bytes | None:
        raw = self.valid_raw(t.cls)
        raw[0] = self.pick([0, 2, 255, -1, 2**32, 1.0, True, "1", None, [1]])
        return self.garbage(t, msgpack.packb(raw))

    def wrong_kind(self, t: Target) -> bytes | None:
        other = self.pick([c for c in MESSAGES.values() if c is not t.cls])
        return self.garbage(t, msgpack.packb(self.valid_raw(other)))

    def wrong_arity(self, t: Target) -> bytes | None:
        raw = self.valid_raw(t.cls)
        if self.rng.random() < 0.5 and len(raw) > 2:
            del raw[int(self.rng.integers(2, len(raw)))]
        else:
            raw.append(self.junk(1))
        return self.garbage(t, msgpack.packb(raw))

    def wrong_type(self, t: Target) -> bytes | None:
        raw = self.valid_raw(t.cls)
        path, hint = self.pick(list(nodes(t.cls, raw)) or [((2,), None)])
        wrong = (
            [None, "7", b"\x07", [], {}, True, 0.5]
            if low_of(hint) is not None
            else [None, "x", [1], {}]
        )
        set_at(raw, path, self.pick(wrong))
        return self.garbage(t, msgpack.packb(raw))

    def non_finite(self, t: Target) -> bytes | None:
        raw = self.valid_raw(t.cls)
        floats = [p for p, hint in nodes(t.cls, raw) if hint is float]
        if not floats:
            return None
        set_at(raw, self.pick(floats), self.pick([math.nan, math.inf, -math.inf]))
        return self.garbage(t, msgpack.packb(raw))

    def int_out_of_range(self, t: Target) -> bytes | None:
        raw = self.valid_raw(t.cls)
        ints = [(p, low_of(h)) for p, h in nodes(t.cls, raw) if low_of(h) is not None]
        if not ints:
            return None
        path, low = self.pick(ints)
        k = int(self.rng.integers(1, 1000))
        set_at(raw, path, self.pick([low - k, -(2**63), INT_MAX + k, 2**64 - 1]))
        return self.garbage(t, msgpack.packb(raw))

    def huge(self, t: Target) -> bytes | None:
        """Lying array headers, arrays over the limit, nested-array bombs, and long arrays whose
        last item is wrong (all of it is decoded before it is refused)."""
        raw = self.valid_raw(t.cls)
        head = msgpack.packb(raw[:2])[1:]  # [version, kind] without the outer array header
        kind = self.pick(["header"] * 3 + ["over"] * 2 + ["bomb"] + ["tail"] * 2)
        if kind == "header":
            return self.garbage(t, b"\x93" + head + b"\xdd\xff\xff\xff\xff" + b"\x00" * 16)
        if kind == "over":
            return self.garbage(t, msgpack.packb([*raw[:2], [0] * (MAX_ARRAY + 1)]))
        if kind == "bomb":
            bomb = b"\xdd" + MAX_CONTAINERS.to_bytes(4, "big") + b"\x90" * MAX_CONTAINERS
            return self.garbage(t, b"\x93" + head + bomb)
        arrays = [(p, h) for p, h in nodes(t.cls, raw) if item_of(h) is not None]
        if not arrays:
            raw.append(list(range(50_000)))  # wrong arity, and long
        else:
            path, hint = self.pick(arrays)
            item = self.value(item_of(hint))
            set_at(raw, path, [item] * 20_000 + [None])
        return self.garbage(t, msgpack.packb(raw))

    def mutant(self, t: Target) -> bytes | None:
        real = self.view.real.get(t.cls) or [msgpack.packb(self.valid_raw(t.cls))]
        data = bytearray(self.pick(real))
        op = self.pick(["flip", "flip", "cut", "insert", "delete"])
        i = int(self.rng.integers(len(data)))
        if op == "flip":
            for j in self.rng.integers(len(data), size=int(self.rng.integers(1, 4))):
                data[j] ^= 1 << int(self.rng.integers(8))
        elif op == "cut":
            del data[i:]
        elif op == "insert":
            data.insert(i, int(self.rng.integers(256)))
        else:
            del data[i]
        return self.garbage(t, bytes(data))

    # --- valid MessagePack the receiver refuses by what it knows ---------------------------------

    def out_of_range(self, t: Target) -> bytes | None:
        make = {Cmd: self.bad_cmd, Update: self.bad_update, Tick: self.bad_tick, Obs: self.bad_obs}
        if t.cls not in make:
            return None
        msg = make[t.cls](t)
        decode(encode(msg), t.cls)  # valid on the wire: only the receiver can refuse it
        self.expected.refused(t)
        return encode(msg)

    def bad_cmd(self, t: Target) -> Cmd:
        robot, action = self.other_robot(t.robot), self.action()
        if t.robot is not None and self.rng.random() < 0.5:
            robot, action = t.robot, int(self.rng.integers(len(PAPER_ACTIONS), 2**40))
        return Cmd(robot, self.tick(), action, 0.1, 0.0)

    def bad_update(self, t: Target) -> Update:
        transitions = self.transitions()
        if t.robot is None or self.rng.random() < 0.25:
            return Update.of(self.other_robot(t.robot), 1, self.tick(), 0, transitions)
        case = self.pick(
            [
                "state",
                "next",
                "action",
                "reward",
                "reward kind",
                "seq0",
                "far seq",
                "empty",
                "deltas",
            ]
        )
        s, a, r, s2, done = transitions[0]
        seq = int(self.rng.integers(1, 2**40))
        big = int(self.rng.integers(self.n_states, 2**40))
        bad = {
            "state": (big, a, r, s2, done),
            "next": (s, a, r, big, done),
            "action": (s, int(self.rng.integers(len(PAPER_ACTIONS), 2**40)), r, s2, done),
            "reward": (
                s,
                a,
                self.pick([self.bounds[0] - 1e-6, self.bounds[1] + 0.5, 1e300]),
                s2,
                done,
            ),
        }
        if case == "reward kind":  # within the bounds, but a reward no transition carries
            r, done = self.pick([(r / 2 or 0.5, done), (-5.0, False), (-0.1, True), (0.0, True)])
            bad[case] = (s, a, r, s2, done)
        if case in bad:
            transitions = (*transitions[1:], bad[case])
        elif case == "far seq":  # valid transitions, numbered where no honest robot gets to
            return Update.of(
                t.robot, int(self.rng.integers(10**9, 2**40)), self.tick(), 0, transitions
            )
        elif case == "seq0":
            seq = 0
        elif case == "empty":
            transitions = ()
        deltas = (0.0,) * len(transitions) if case == "deltas" else ()  # merge = "q_learning"
        return Update.of(t.robot, seq, self.tick(), 0, transitions, deltas)

    def bad_tick(self, t: Target) -> Tick:
        robots = list(self.rng.choice(self.n_robots, size=int(self.rng.integers(1, 4))))
        case = self.pick(["robots", "merged", "ahead"])
        merged = self.view.tick
        if case == "robots":
            robots.append(int(self.rng.integers(self.n_robots, 2**40)))
        tick = {
            "robots": self.tick(),
            "merged": int(self.rng.integers(0, merged + 1)),
            "ahead": merged + int(self.rng.integers(10**6, 2**40)),
        }[case]
        return Tick(tick, 0, tuple(int(r) for r in robots))

    def bad_obs(self, t: Target) -> Obs:
        n = self.n_sensors
        kinds, dists, status = [0] * n, [0.5] * n, int(Status.RUNNING)
        case = self.pick(["kinds", "dists", "kind", "status"])
        if case == "kinds":
            kinds = [0] * self.pick([0, n - 1, n + 1, 10_000])
        elif case == "dists":
            dists = [0.5] * self.pick([0, n + 1])
        elif case == "kind":
            kinds[int(self.rng.integers(n))] = int(self.rng.integers(3, 2**40))
        else:
            status = self.pick([int(Status.FAILED), int(Status.ABSENT), 6, 2**40])
        return Obs(
            self.tick(), 0, status, 1.0, 1.0, 0.0, 0.0, 2.0, 2.0, tuple(kinds), tuple(dists), ()
        )

    # --- valid messages of a robot, counted as what they are -------------------------------------

    def forged_seq(self, t: Target) -> bytes | None:
        """A batch of robot r with a sequence number the Q service already acknowledged to r."""
        mark = self.view.acks.get(t.robot, 0) if t.cls is Update else 0
        if mark < 1:
            return None
        transitions = self.transitions()
        seq = int(self.rng.integers(1, mark + 1))
        upd = Update.of(t.robot, seq, self.tick(), int(self.rng.integers(0, 2**40)), transitions)
        self.expected.duplicates[t.robot] += len(transitions)
        return encode(upd)

    def out_of_order_obs(self, t: Target) -> bytes | None:
        """A valid observation of robot r that cannot follow the last one r acted on: an
        episode far ahead of the tick (more episodes than ticks), or a tick more than an
        episode ahead. Random enough that no three follow each other (robots/order.py)."""
        if t.cls is not Obs:
            return None
        merged = max(0, self.view.tick)
        if self.pick([True, False]):
            episode, tick = int(self.rng.integers(10**9, 2**40)), merged + 1
        else:
            episode, tick = self.view.episodes, merged + int(self.rng.integers(10**6, 2**40))
        obs = Obs(tick, episode, int(Status.RUNNING), 1.0, 1.0, 0.0, 0.0, 2.0, 2.0,
                  (0,) * self.n_sensors, (0.5,) * self.n_sensors, ())  # fmt: skip
        self.expected.refused(t)
        self.expected.out_of_order[t.robot] += 1
        return encode(obs)

    def stale_command(self, t: Target) -> bytes | None:
        """A valid command of robot r for a tick the world has passed (it has announced every
        tick the Q service merged): stale; or for one it has not reached: refused. Realtime
        takes one for a passed tick as the robot's latest command, as it takes a late real one:
        only the refused kind is sent there."""
        if t.cls is not Cmd or t.robot is None or self.view.tick < 1:
            return None
        if self.pick([True, False]) and self.lockstep:
            tick = int(self.rng.integers(0, self.view.tick))
            self.expected.stale_commands += 1
        else:
            tick = self.view.tick + int(self.rng.integers(10**6, 2**40))
            self.expected.refused(t)
        return encode(Cmd(t.robot, tick, self.action(), 0.1, 0.0))

    # --- helpers -------------------------------------------------------------------------------

    def pick(self, options: list) -> Any:
        return options[int(self.rng.integers(len(options)))]

    def tick(self) -> int:
        """A tick already merged, coming soon, or too far ahead to be announced."""
        merged = max(0, self.view.tick)
        return self.pick(
            [
                int(self.rng.integers(0, merged + 1)),
                merged + int(self.rng.integers(1, 50)),
                merged + int(self.rng.integers(10**6, 2**40)),
            ]
        )

    def action(self) -> int:
        return int(self.rng.integers(-1, len(PAPER_ACTIONS)))

    def other_robot(self, robot: int | None) -> int:
        """A robot id that is not `robot`: another robot, or one that does not exist."""
        choices = [r for r in range(self.n_robots) if r != robot] + [self.n_robots, 2**40]
        return self.pick(choices)

    def transitions(self) -> tuple:
        """Transitions a robot of this scenario could send: a (reward, terminal) it gives."""
        out = []
        for _ in range(int(self.rng.integers(1, 5))):
            reward, terminal = self.rewards[int(self.rng.integers(len(self.rewards)))]
            s, s2 = (int(x) for x in self.rng.integers(self.n_states, size=2))
            out.append((s, int(self.rng.integers(len(PAPER_ACTIONS))), reward, s2, terminal))
        return tuple(out)

    def junk(self, depth: int) -> Any:
        """A random MessagePack value (nested up to depth 3)."""
        kind = int(self.rng.integers(8 if depth < 3 else 6))
        size = int(self.rng.integers(0, 5))
        return [
            lambda: None,
            lambda: bool(self.rng.integers(2)),
            lambda: self.pick([0, 1, -1, 2**31, -(2**63), 2**64 - 1, int(self.rng.integers(1000))]),
            lambda: self.pick([0.0, -1.5, math.nan, math.inf, 1e308, float(self.rng.normal())]),
            lambda: "".join(chr(int(c)) for c in self.rng.integers(32, 0x2FF, size=size)),
            lambda: self.rng.bytes(size),
            lambda: [self.junk(depth + 1) for _ in range(size)],
            lambda: {self.junk(3): self.junk(depth + 1) for _ in range(size)},
        ][kind]()

    def valid_raw(self, cls: type) -> list:
        """A random message of `cls` that `decode` accepts, as the MessagePack array it is sent as."""
        hints = typing.get_type_hints(cls, include_extras=True)
        return [
            SCHEMA_VERSION,
            int(cls.KIND),
            *(self.value(hints[f.name]) for f in dataclasses.fields(cls)),
        ]

    def value(self, hint: Any) -> Any:
        origin, args = typing.get_origin(hint), typing.get_args(hint)
        if hint is int or origin is Annotated:
            return int(self.rng.integers(low_of(hint), 1000))
        if hint is float:
            return float(self.rng.normal(0.0, 2.0))
        if hint is bool:
            return bool(self.rng.integers(2))
        if hint is str:
            return "fuzz"
        if hint is bytes:
            return self.rng.bytes(int(self.rng.integers(0, 32)))
        if hint is dict:
            return {"name": "fuzz"}
        if item_of(hint) is not None:
            return [self.value(args[0]) for _ in range(int(self.rng.integers(0, 4)))]
        return [self.value(a) for a in args]


def low_of(hint: Any) -> int | None:
    """The smallest value an integer field takes, or None for other types."""
    if hint is int:
        return 0
    if typing.get_origin(hint) is Annotated:
        return next(m.value for m in typing.get_args(hint)[1:] if isinstance(m, AtLeast))
    return None


def item_of(hint: Any) -> Any:
    """The item type of a variable-length array field, or None."""
    args = typing.get_args(hint)
    return args[0] if typing.get_origin(hint) is tuple and args[-1] is Ellipsis else None


def nodes(cls: type, raw: list) -> Iterator[tuple[tuple, Any]]:
    """(path into `raw`, type hint) of every field of a message and of every item in it."""
    hints = typing.get_type_hints(cls, include_extras=True)

    def walk(hint: Any, value: Any, path: tuple) -> Iterator[tuple[tuple, Any]]:
        yield path, hint
        if typing.get_origin(hint) is tuple:
            items = item_of(hint)
            args = typing.get_args(hint) if items is None else (items,) * len(value)
            for i, (h, v) in enumerate(zip(args, value, strict=True)):
                yield from walk(h, v, (*path, i))

    for i, f in enumerate(dataclasses.fields(cls)):
        yield from walk(hints[f.name], raw[i + 2], (i + 2,))


def crashes(run_dir: Path) -> str:
    """The end of every process log that holds a traceback."""
    logs = [p for p in sorted(run_dir.glob("*.out")) if "Traceback" in p.read_text()]
    return "".join(f"\n--- {p.name}:\n" + p.read_text()[-3000:] for p in logs)


def set_at(raw: list, path: tuple, value: Any) -> None:
    for i in path[:-1]:
        raw = raw[i]
    raw[path[-1]] = value


def hand_picked(keys: Keys, every: list[Target]) -> list[tuple[Target, bytes]]:
    """Bad messages picked by hand, sent once each before the random ones. The first `BURST`
    are bad commands on robot 0's key in a row: the world logs that sender once for them."""
    at = {t.key: t for t in every}
    cmd, update, obs, delta, tick = (
        at[k]
        for k in (keys.cmd(0), keys.update(0), keys.obs(0), keys.delta(SHARED_TABLE), keys.tick)
    )
    bad_cmds = [
        b"\x00\xff garbage",
        msgpack.packb([SCHEMA_VERSION + 5, int(Kind.CMD), 0, 1, 0, 0.5, 0.0]),
        msgpack.packb([SCHEMA_VERSION, int(Kind.CMD), 0, 1, 0, math.nan, 0.0]),
        msgpack.packb({"robot": 0}),
        encode(Cmd(1, 1, 0, 0.5, 0.0)),  # robot 1's command on robot 0's key
    ]
    assert len(bad_cmds) == BURST
    bad_updates = [
        b"not msgpack at all \xc1",
        msgpack.packb(
            [SCHEMA_VERSION, int(Kind.UPDATE), 0, 1, 1, 0, [[1, 2, math.inf, 3, False]], []]
        ),
        encode(Update.of(0, 10**6, 1, 0, ((10**4, 0, 0.0, 1, False),))),  # state out of range
        encode(Update.of(0, 10**6, 1, 0, ((1, 7, 0.0, 1, False),))),  # action out of range
        encode(Update.of(1, 10**6, 1, 0, ((1, 1, 0.0, 1, False),))),  # robot 1 on robot 0's key
        encode(Update.of(0, 10**6, 1, 0, ((1, 1, 50.0, 1, False),))),  # reward out of bounds
    ]
    bad_robot_inputs = [b"\x93\x01\x01", msgpack.packb([SCHEMA_VERSION, int(Kind.OBS), "x"])]
    # 7 IR readings where the crossing's robots have 5
    bad_obs = [encode(Obs(10**9, 0, 0, 1.0, 1.0, 0.0, 0.0, 2.0, 2.0, (0,) * 7, (0.5,) * 7, ()))]
    bad_ticks = [b"\xc1", encode(Tick(10**12, 0, (0,))), encode(Tick(60, 0, (0, 99)))]
    return [
        *((cmd, d) for d in bad_cmds),
        *((update, d) for d in bad_updates),
        *((t, d) for d in bad_robot_inputs for t in (obs, delta)),
        *((obs, d) for d in bad_obs),
        *((tick, d) for d in bad_ticks),
    ]


BURST = 5
"""The bad commands `hand_picked` sends in a row on robot 0's key."""
DROPPED = re.compile(r"dropped a message from (\S+) \((\d+) so far\)")


@pytest.mark.integration
def test_fuzz_every_key_while_the_swarm_learns(
    procs, tmp_path, fuzz_messages, fuzz_seed, fuzz_mode
):
    endpoint = free_endpoint()
    launcher = procs.start(
        "up", str(SCENARIOS / "crossing3.toml"), "--ticks", "0", "--set", 'learning.encoder="motion"',
        "--mode", fuzz_mode,
        "--swarm", procs.swarm, "--listen", endpoint, "--run-dir", str(tmp_path), "--quiet",
        log=tmp_path / "up.out",
    )  # fmt: skip
    keys = Keys(procs.swarm)
    expected = Expected()
    with observer(endpoint) as session:
        view = View(session, keys, launcher, tmp_path, lockstep=fuzz_mode == "lockstep")
        view.wait("the Q service", lambda: view.stats is not None)  # so scenario.json is written
        scenario = scenario_from_dict(read_json(tmp_path / "scenario.json"), source="scenario.json")
        view.wait("a batch of every robot", lambda: len(view.acks) == scenario.n_robots)
        view.fuzz_begins()
        fuzzer = Fuzzer(np.random.default_rng(fuzz_seed), scenario, keys, view, expected)
        every = targets(keys, scenario)
        for target, data in hand_picked(keys, every):
            session.put(target.key, data, **BLOCK)
            expected.refused(target)
            expected.on_key[target.key] += 1
        progress = "the swarm to merge a tick" if view.lockstep else "ticks and an applied batch"
        for start in range(0, fuzz_messages, ROUND):
            mark = view.progress()
            for i in range(start, min(start + ROUND, fuzz_messages)):
                fuzzer.send(session, every[i % len(every)])
            view.wait(progress, lambda m=mark: all(map(operator.gt, view.progress(), m)))
        forge_ids_and_ask(session, keys, fuzzer, scenario.n_robots)
        (reply,) = session.get(keys.config, timeout=10, **BLOCK)
        assert reply.ok is not None  # answered on our link: all we sent is in the world's inbox
        applied, episodes, tick = view.stats.updates_applied, view.episodes, view.tick
        acks = dict(view.acks)
        want = expected.qserver.total()
        view.wait(f"{want} rejections by the Q service", lambda: view.stats.rejected >= want)
        # Realtime: as many ticks as settle_ir looks at after the last IR message.
        later = tick + (3 if view.lockstep else IR_AFTER)
        view.wait(
            "learning after the fuzz: ticks (robots act on later observations than our "
            "messages, so their inboxes are read), an episode, applied updates, and a batch "
            "of every robot acknowledged",
            lambda: (
                view.tick >= later
                and view.episodes > episodes
                and view.stats.updates_applied > applied
                and all(view.acks[r] > acks[r] for r in acks)
            ),
        )
        view.close()
        (world,) = [p for p in processes_of(procs.swarm) if p.cmdline()[3] == "world"]
        world.send_signal(signal.SIGTERM)  # ends the run; the launcher stops the others
        code = launcher.wait(timeout=120)
        assert code == 0, (tmp_path / "up.out").read_text() + crashes(tmp_path)
    print(f"fuzz: {expected.sent.total()} messages, seed {fuzz_seed}: {dict(expected.sent)}")
    assert expected.sent.total() == fuzz_messages
    if not view.lockstep:
        settle_ir(view, fuzzer, expected)
        heard = Counter(r for _, robots, _ in fuzzer.ir_sent for r in robots)
        on_delta = expected.on_key[keys.delta(SHARED_TABLE)]
        print(f"robots: {dict(expected.robots)} to refuse, of them {on_delta} deltas each and of "
              f"{len(fuzzer.ir_sent)} IR messages {dict(heard)}; IR messages robots near an edge "
              f"may have heard {dict(expected.ir_maybe)} or not {dict(expected.ir_unsure)}")  # fmt: skip
    check_run(tmp_path, scenario, expected, keys)
    check_world_log(tmp_path, keys, expected)


def forge_ids_and_ask(session: zenoh.Session, keys: Keys, fuzzer: Fuzzer, n_robots: int) -> None:
    """Liveliness of robots that do not exist comes and goes. Table queries for ids that name no
    table, and garbage to the fault-injection queryables (every robot's, the launcher's): each
    gets exactly one reply, an error."""
    tokens = [session.liveliness().declare_token(keys.alive("robot", c)) for c in ODD_IDS]
    asks = [(keys.table(c), None) for c in (*ODD_IDS, "-1", "٣", "9" * 5000, "0", "shared-")]
    control = [*((keys.control(i), Fault) for i in range(n_robots)), (keys.launcher, Fault)]
    for key, cls in [*control, (keys.hold, Tick)]:
        asks += [(key, fuzzer.make(Target(key, cls), fuzzer.n_garbage)[1]) for _ in range(20)]
    pending = [(key, session.get(key, payload=data, timeout=10, **BLOCK)) for key, data in asks]
    for key, replies in pending:
        got = list(replies)
        assert len(got) == 1 and got[0].ok is None, key
    for t in tokens:
        t.undeclare()


def settle_ir(view: View, fuzzer: Fuzzer, expected: Expected) -> None:
    """Realtime: the robots that, by the States from `IR_PAST` ticks before an IR message to
    `IR_AFTER` after it, crossed into or out of the cells that hear it, and so may or may not
    have heard it after all, counted in `ir_unsure` (expected to hear it) and `ir_maybe`."""
    for cell, heard, tick in fuzzer.ir_sent:
        seen = view.where(tick - IR_PAST, tick + IR_AFTER)
        for r in range(fuzzer.n_robots):
            if {fuzzer.ir.listens(cell, p[r]) for p in seen if r in p} != {r in heard}:
                (expected.ir_unsure if r in heard else expected.ir_maybe)[r] += 1


def check_run(run_dir: Path, scenario: Scenario, expected: Expected, keys: Keys) -> None:
    """Nothing crashed, every message is counted where it belongs, the table is sound."""
    s = read_json(run_dir / "summary.json")
    w, q, robots = s["world"], s["qserver"], s["robots"]
    n = scenario.n_robots
    lockstep = scenario.clock.mode == "lockstep"
    assert [w["exit_code"], q["exit_code"], s["router"]["exit_code"]] == [0, 0, 0]
    assert all(r["exit_code"] == 0 for r in robots.values())
    assert w["rejected_by_sender"] == dict(expected.world)
    assert w["rejected"] == expected.world.total()
    stale = expected.stale_commands
    if lockstep:
        assert stale <= w["stale_commands"] <= stale + w["late_commands"]  # late: real, then stale
    else:  # realtime takes a command for a passed tick as the robot's latest; none was sent
        assert stale == w["stale_commands"] == 0
    assert w["joins"] == n and w["failures"] == 0  # no forged id passed for one
    assert q["rejected_by_sender"] == dict(expected.qserver)
    assert q["rejected"] == expected.qserver.total()
    rejected = {int(r): robots[r]["rejected"] for r in robots}
    if lockstep:
        assert rejected == {r: expected.robots[r] for r in range(n)}
        assert all(r["deltas_skipped"] == 0 for r in robots.values())  # lockstep reads them all
    else:
        # Realtime, timing-dependent: a robot near the edge of the IR cells it listens to may
        # have heard a message or not (`settle_ir`), and a delta pushed out of a robot's backlog
        # before it acts, or dropped unread with the rest of its backlog when it then pulls the
        # table, is counted in `deltas_skipped`, not `rejected`, with the real ones it drops
        # (test_a_realtime_robot_counts_every_delta_it_drops). Our deltas it did not read: at
        # most those, and at most all we sent.
        on_delta = expected.on_key[keys.delta(SHARED_TABLE)]
        assert set(rejected) == set(range(n))
        for r in range(n):
            c = robots[str(r)]
            unread = min(on_delta, c["deltas_skipped"])
            least = expected.robots[r] - expected.ir_unsure[r] - unread
            most = expected.robots[r] + expected.ir_maybe[r]
            assert least <= rejected[r] <= most, (r, least, rejected[r], most)
    assert {int(r): robots[r]["obs_out_of_order"] for r in robots} == {
        r: expected.out_of_order[r] for r in range(n)
    }
    sent = sum(r["updates_sent"] for r in robots.values())
    assert q["updates_applied"] == sent  # every real batch once, no forged one
    assert q["duplicates"] == expected.duplicates.total()
    assert q["updates_received"] == sent + expected.duplicates.total()
    for r, c in q["per_robot"].items():
        assert c["duplicates"] == expected.duplicates[int(r)]
        assert c["updates_applied"] == robots[r]["updates_sent"]
    assert all(r["unacked"] == 0 and r["dropped_overflow"] == 0 for r in robots.values())
    lo, hi = scenario.learning.reward_bounds
    gamma = scenario.learning.gamma
    with np.load(run_dir / "qtable.npz") as z:
        values = z["values"]
    assert np.all(np.isfinite(values))
    assert values.min() >= lo / (1 - gamma) and values.max() <= hi / (1 - gamma)
    assert np.count_nonzero(values) > 0


def check_world_log(run_dir: Path, keys: Keys, expected: Expected) -> None:
    """The world logs each sender whose messages it drops, at once and then rate-limited: the
    burst of bad commands on robot 0's key once, and fewer lines than drops in all."""
    logged: dict[str, list[int]] = {}
    for sender, so_far in DROPPED.findall((run_dir / "world.log").read_text(encoding="utf-8")):
        logged.setdefault(sender, []).append(int(so_far))
    assert set(logged) == set(expected.world)
    assert all(counts[0] == 1 for counts in logged.values()), logged
    assert all(n > BURST for n in logged[keys.cmd(0)][1:]), logged[keys.cmd(0)]
    assert sum(map(len, logged.values())) < expected.world.total()


# --- a realtime robot alone -----------------------------------------------------------------------


@pytest.mark.integration
def test_a_realtime_robot_counts_every_delta_it_drops():
    """Every message on its delta key that a realtime robot takes in is counted: in `rejected`
    when it reads it at its next step, or in `deltas_skipped` when it drops it unread."""
    scenario = scenario_from_dict(
        {
            "name": "deltas",
            "clock": {"mode": "realtime"},
            "robots": [{"start": [1, 1], "goal": [3, 1]}],
        },
        source="test",
    )
    keys = Keys(swarm_name())
    endpoint = free_endpoint()
    with (
        open_session(ZenohArgs("peer", (), (endpoint,))) as robot_session,
        open_session(
            ZenohArgs("peer", (endpoint,), ("tcp/127.0.0.1:0",), connect_timeout_s=30)
        ) as other,
    ):
        pub = other.declare_publisher(keys.delta(SHARED_TABLE))
        matched = threading.Event()
        listener = pub.declare_matching_listener(lambda st: st.matching and matched.set())
        node = RobotNode(scenario, 0, robot_session, keys)
        try:
            assert matched.wait(10.0), "the robot's delta subscriber did not reach our session"
            node.wake_on_delta = True  # only so that the test can wait for them to arrive
            sent = DELTA_BACKLOG + 2  # between two of its steps
            for _ in range(sent):
                pub.put(b"\xc1 not a delta")
            arrived = 0
            while arrived < sent:
                item = node.inbox.get(10.0)
                assert item is not None, "no delta within 10 s"
                if item[0] == "delta":
                    arrived += 1
                else:
                    node.handle(item)
            node.read_deltas()  # its next step
            rejected, skipped = node.learner.stats.rejected, node.deltas_skipped
            assert rejected + skipped == sent, (
                f"{sent} sent: {rejected} rejected, {skipped} skipped"
            )
        finally:
            node.close()
            listener.undeclare()
            pub.undeclare()


# --- the decoder alone ---------------------------------------------------------------------------


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_escape_as_another_exception(data):
    for cls in MESSAGES.values():
        with contextlib.suppress(ProtocolError):
            decode(data, cls)


def test_huge_arrays_are_refused_before_allocation():
    data = b"\x92\x01\xdd\xff\xff\xff\xff"  # [1, array32 of 4 billion]
    with pytest.raises(ProtocolError):
        decode(data, Update)


def test_nested_empty_arrays_cannot_claim_unbounded_memory():
    """One byte per empty array on the wire: the count of arrays is bounded, not only each length."""
    data = b"\x92\x01" + b"\xdd" + MAX_CONTAINERS.to_bytes(4, "big") + b"\x90" * MAX_CONTAINERS
    with pytest.raises(ProtocolError, match=f"more than {MAX_CONTAINERS} arrays"):
        decode(data, Update)
