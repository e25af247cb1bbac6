"""The wire protocol's messages and vocabulary: what every process says, field by field.

A message is a MessagePack array `[SCHEMA_VERSION, KIND, field, field, ...]` with its fields in
the order of the dataclass below (docs/PROTOCOL.md lists them). Positional arrays keep the hot
messages small and are trivial to produce from any language. `swarm.codec` packs and checks
them; `swarm.keys` names the key expressions they travel on.
"""

from __future__ import annotations

import struct
import sys
from array import array
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import Annotated, Any, ClassVar

SCHEMA_VERSION = 3
MAX_ARRAY = 1 << 20
"""Largest array a message may hold; larger ones are refused before they are allocated."""
MAX_BIN = 64 << 20
"""Largest binary field (a whole Q-table) in bytes."""
MAX_CONTAINERS = 1 << 18
"""Most arrays and maps one message may hold in all: a nested empty array is one byte on the
wire but some 60 bytes once decoded, so this bounds what a small payload can make a receiver
allocate (the most a real message holds is a Table's acknowledgements, an array per robot)."""
INT_MAX = (1 << 63) - 1
"""Largest integer of any field: receivers may keep them in 64-bit arrays (checkpoints)."""


class ProtocolError(ValueError):
    """A message that cannot be accepted; the text says why."""


class Kind(IntEnum):
    OBS = 1
    CMD = 2
    MOTION = 3
    UPDATE = 4
    DELTA = 5
    TABLE = 6
    TICK = 7
    STATE = 8
    CONFIG = 9
    EPISODE = 10
    QSTATS = 11
    FAULT = 12
    MERGED = 13


class Status(IntEnum):
    """Where a robot is in its episode."""

    RUNNING = 0
    REACHED = 1
    """Terminated: it reached its target (+2)."""
    COLLISION = 2
    """Terminated: it touched a robot, an obstacle or a wall (-5)."""
    TIMEOUT = 3
    """Truncated: the episode ran out of ticks."""
    FAILED = 4
    """Its process vanished; it stands still as an obstacle."""
    ABSENT = 5
    """No process has joined for it yet; it stands still as an obstacle."""

    @property
    def finished(self) -> bool:
        return self is not Status.RUNNING

    @property
    def outcome(self) -> Outcome:
        """How an episode that ended in this status is logged (FAILED for any that did not
        end it by reaching, colliding or timing out)."""
        return _OUTCOME_OF.get(self, Outcome.FAILED)


class Outcome(StrEnum):
    """How a robot's episode ended, as episode logs, summaries and studies name it."""

    REACHED = "reached"
    COLLISION = "collision"
    TIMEOUT = "timeout"
    FAILED = "failed"


_OUTCOME_OF = {
    Status.REACHED: Outcome.REACHED,
    Status.COLLISION: Outcome.COLLISION,
    Status.TIMEOUT: Outcome.TIMEOUT,
}


class Hit(StrEnum):
    """What a collision was with (an episode record's `hit`; '' when there was none)."""

    ROBOT = "robot"
    OBSTACLE = "obstacle"
    MOVING_OBSTACLE = "moving_obstacle"
    WALL = "wall"


class Action(IntEnum):
    """The paper's four actions, then the ones a study may add (`learning.actions`, whose
    order makes the table's columns: a command's `action` is a column, not this value)."""

    IGNORE = 0
    FOLLOW = 1
    TURN_L = 2
    TURN_R = 3
    STOP = 4
    AVOID = 5
    ORCA = 6


IR_FREE, IR_OBSTACLE, IR_ROBOT = 0, 1, 2
"""What an IR sector reads (`Obs.ir_kind`): nothing, an obstacle or wall, another robot."""
EVENT_COLLISION, EVENT_REACHED = 1, 2
"""Kinds of `State.events` entries (kind, robot, other)."""
OTHER_OBSTACLE, OTHER_WALL, OTHER_REACHED = -1, -2, -3
"""`other` of an event when it is not a robot id: an obstacle, a wall, or a reached target."""

NO_ACTION = -1
"""Action of a command that moves nothing (the robot's episode has ended)."""
SHARED_TABLE = -1
"""Table id of the one shared score base; independent tables use the robot id."""


def followed_table(sharing: str, robot: int) -> int:
    """The table robot `robot` acts on, pulls and takes the deltas of (`learning.sharing`)."""
    return robot if sharing == "independent" else SHARED_TABLE


def published_tables(sharing: str, n_robots: int) -> list[int]:
    """The tables the Q service publishes, one per robot or the one shared."""
    return sorted({followed_table(sharing, r) for r in range(n_robots)})


LOCKSTEP_NONE = -1
"""`tick` of a delta merged outside lockstep."""


@dataclass(frozen=True, slots=True)
class AtLeast:
    """Marks an integer field that may go below 0, down to `value` (a -1 constant)."""

    value: int


ActionOrNone = Annotated[int, AtLeast(NO_ACTION)]
TableId = Annotated[int, AtLeast(SHARED_TABLE)]
MergedTick = Annotated[int, AtLeast(LOCKSTEP_NONE)]
EventOther = Annotated[int, AtLeast(min(OTHER_OBSTACLE, OTHER_WALL, OTHER_REACHED))]


# --- messages -----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Obs:
    """World -> robot: what robot `robot/<id>/obs` senses after tick `tick`'s physics."""

    KIND: ClassVar[Kind] = Kind.OBS
    tick: int
    episode: int
    status: int
    x: float
    y: float
    heading: float
    speed: float
    goal_x: float
    goal_y: float
    ir_kind: tuple[int, ...]
    ir_dist: tuple[float, ...]
    ir_peers: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class Cmd:
    """Robot -> world: the command for tick `tick` (unicycle: speed and turn rate)."""

    KIND: ClassVar[Kind] = Kind.CMD
    robot: int
    tick: int
    action: ActionOrNone
    speed: float
    turn_rate: float


@dataclass(frozen=True, slots=True)
class Motion:
    """Robot -> robots in IR range: its motion broadcast."""

    KIND: ClassVar[Kind] = Kind.MOTION
    robot: int
    tick: int
    x: float
    y: float
    heading: float
    speed: float


Transition = tuple[int, int, float, int, bool]
"""(state, action, reward, next_state, terminal)."""


@dataclass(frozen=True, slots=True)
class Update:
    """Robot -> Q service: a batch of transitions with a per-robot sequence number.

    The transitions travel as five columns: a receiver checks and merges a batch in a few passes
    over arrays instead of one small array per transition."""

    KIND: ClassVar[Kind] = Kind.UPDATE
    robot: int
    seq: int
    tick: int
    version: int
    states: tuple[int, ...]
    actions: tuple[int, ...]
    rewards: tuple[float, ...]
    next_states: tuple[int, ...]
    terminal: tuple[bool, ...]
    deltas: tuple[float, ...] = ()
    """merge = "td_delta": alpha * TD error of each transition on the robot's replica; else empty."""

    @classmethod
    def of(
        cls,
        robot: int,
        seq: int,
        tick: int,
        version: int,
        transitions: tuple[Transition, ...] = (),
        deltas: tuple[float, ...] = (),
    ) -> Update:
        """The Update of these (state, action, reward, next_state, terminal) rows."""
        if not transitions:  # most ticks' batch in lockstep
            return cls(robot, seq, tick, version, (), (), (), (), (), deltas)
        return cls(robot, seq, tick, version, *zip(*transitions, strict=True), deltas)

    @property
    def columns(self) -> tuple[tuple[Any, ...], ...]:
        return (self.states, self.actions, self.rewards, self.next_states, self.terminal)

    @property
    def transitions(self) -> tuple[Transition, ...]:
        """The rows; ValueError if the columns differ in length (`QService.check` refuses
        such a batch first)."""
        return tuple(zip(*self.columns, strict=True))


@dataclass(frozen=True, slots=True)
class Delta:
    """Q service -> robots: the table entries changed from `base_version` to `version`.

    The entries travel as three packed little-endian columns (`DELTA_COLUMNS`): every robot
    decodes every delta, and packed columns are checked and applied in a few array passes, not
    one Python tuple per entry (`columns`; `swarm.qlearning.delta_arrays` for numpy)."""

    KIND: ClassVar[Kind] = Kind.DELTA
    table: TableId
    base_version: int
    version: int
    tick: MergedTick
    states: bytes
    """uint32 per entry, ascending (state, action)."""
    actions: bytes
    """uint8 per entry."""
    values: bytes
    """float64 per entry: the entry's value after this delta."""
    acks: tuple[tuple[int, int], ...]

    @classmethod
    def of(
        cls,
        table: int,
        base_version: int,
        version: int,
        tick: int,
        entries: tuple[tuple[int, int, float], ...] = (),
        acks: tuple[tuple[int, int], ...] = (),
    ) -> Delta:
        """The Delta of these (state, action, value) rows."""
        n = len(entries)
        states, actions, values = zip(*entries, strict=True) if n else ((), (), ())
        return cls(
            table,
            base_version,
            version,
            tick,
            struct.pack(f"<{n}I", *states),
            bytes(actions),
            struct.pack(f"<{n}d", *values),
            acks,
        )

    def unpaired(self) -> str | None:
        """Why the columns do not make whole entries, or None (`decode` refuses such a delta)."""
        n = len(self.actions)
        if len(self.states) == 4 * n and len(self.values) == 8 * n:
            return None
        return (
            f"columns of {len(self.states)}, {n} and {len(self.values)} bytes: "
            "expected 4, 1 and 8 bytes per entry"
        )

    def columns(self) -> tuple[array, bytes, array]:
        """The states (uint32), actions (a byte each) and values (float64) in this machine's
        byte order: their checks (min, max) run at C speed, with no numpy call per column."""
        if why := self.unpaired():
            raise ValueError(why)
        states, values = array(_U32, self.states), array("d", self.values)
        if sys.byteorder == "big":
            states.byteswap()
            values.byteswap()
        return states, self.actions, values

    @property
    def entries(self) -> tuple[tuple[int, int, float], ...]:
        """The (state, action, value) rows."""
        return tuple(zip(*self.columns(), strict=True))


_U32 = next(code for code in "IL" if array(code).itemsize == 4)
"""The array typecode of a 32-bit unsigned integer on this machine."""

DELTA_COLUMNS = (("states", "<u4"), ("actions", "u1"), ("values", "<f8"))
"""Delta's packed columns and their element types (numpy notation)."""


@dataclass(frozen=True, slots=True)
class Table:
    """Q service -> a querier: the whole table (float64, little-endian, row-major)."""

    KIND: ClassVar[Kind] = Kind.TABLE
    table: TableId
    version: int
    tick: MergedTick
    n_states: int
    n_actions: int
    values: bytes
    acks: tuple[tuple[int, int], ...]


@dataclass(frozen=True, slots=True)
class Tick:
    """World -> Q service and observers: tick `tick` has begun; these robots were sent an obs."""

    KIND: ClassVar[Kind] = Kind.TICK
    tick: int
    episode: int
    robots: tuple[int, ...]


@dataclass(frozen=True, slots=True)
class State:
    """World -> observers: the whole swarm after a tick, one column per field."""

    KIND: ClassVar[Kind] = Kind.STATE
    tick: int
    episode: int
    ids: tuple[int, ...]
    x: tuple[float, ...]
    y: tuple[float, ...]
    heading: tuple[float, ...]
    status: tuple[int, ...]
    movers: tuple[float, ...]
    events: tuple[tuple[int, int, EventOther], ...]
    sensed: tuple[int, ...]
    """Robots sent an Obs this tick (ids order): what they sense follows, flat, in this order."""
    goal: tuple[float, ...]
    """Per sensed robot its target, x then y."""
    ir_kind: tuple[int, ...]
    """Per sensed robot its sectors' `Obs.ir_kind`."""
    ir_dist: tuple[float, ...]
    """Per sensed robot its sectors' `Obs.ir_dist`."""
    links: tuple[int, ...]
    """Pairs (a, b) of a sensed robot a and a robot b within its IR range, flat; each pair once."""
    late: tuple[int, ...]
    """Live robots whose command for the step before this tick did not come in time."""


@dataclass(frozen=True, slots=True)
class Config:
    """World -> a querier: the scenario as a map (see swarm.config.Scenario.to_dict)."""

    KIND: ClassVar[Kind] = Kind.CONFIG
    scenario: dict


@dataclass(frozen=True, slots=True)
class Episode:
    """World -> observers: an episode ended; how its robots fared."""

    KIND: ClassVar[Kind] = Kind.EPISODE
    episode: int
    tick: int
    ticks: int
    reached: int
    collisions: int
    timeouts: int
    failed: int


@dataclass(frozen=True, slots=True)
class QStats:
    """Q service -> observers, once a second: its counters."""

    KIND: ClassVar[Kind] = Kind.QSTATS
    updates_received: int
    updates_applied: int
    duplicates: int
    rejected: int
    version: int


@dataclass(frozen=True, slots=True)
class Merged:
    """Q service -> observers: the batches it applied since its last Merged, one row each."""

    KIND: ClassVar[Kind] = Kind.MERGED
    batches: tuple[tuple[int, int, float, ActionOrNone, int], ...]
    """(robot, tick, reward sum, action of the last transition, staleness in table versions)."""


@dataclass(frozen=True, slots=True)
class Fault:
    """`swarm inject` -> launcher, launcher -> a robot's control key: one fault to inject
    (swarm/faults.py says what each action does; unused fields are 0 or empty)."""

    KIND: ClassVar[Kind] = Kind.FAULT
    action: str
    target: str
    links: tuple[str, ...]
    delay_ms: float
    jitter_ms: float
    loss: float
    peer: str


MESSAGES: dict[Kind, type] = {
    cls.KIND: cls
    for cls in (
        Obs,
        Cmd,
        Motion,
        Update,
        Delta,
        Table,
        Tick,
        State,
        Config,
        Episode,
        QStats,
        Fault,
        Merged,
    )
}
