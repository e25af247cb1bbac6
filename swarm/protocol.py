"""The wire protocol: key expressions and MessagePack messages, each carrying the schema version.

A message is a MessagePack array `[SCHEMA_VERSION, KIND, field, field, ...]` with its fields in
the order of the dataclass below (docs/PROTOCOL.md lists them). Positional arrays keep the hot
messages small and are trivial to produce from any language. `decode` checks the version, the
kind, the arity and the type of every field and raises `ProtocolError` with the reason. What
needs no scenario is checked here: floats are finite; integers (ids, ticks, sequence numbers,
versions, counts) are non-negative and fit 64 bits, except fields marked `AtLeast` (a -1
constant); a message holds at most `MAX_CONTAINERS` arrays and maps. Range checks that need the
scenario (state, action, robot id) are made by the receiving core.
"""

from __future__ import annotations

import dataclasses
import math
import reprlib
import struct
import sys
import typing
from array import array
from dataclasses import dataclass
from enum import IntEnum, StrEnum
from typing import Annotated, Any, ClassVar

import msgpack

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
    """The paper's four actions."""

    IGNORE = 0
    FOLLOW = 1
    TURN_L = 2
    TURN_R = 3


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
        columns = tuple(zip(*transitions, strict=True)) or ((),) * 5
        return cls(robot, seq, tick, version, *columns, deltas)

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


# --- codec --------------------------------------------------------------------------------------


def encode(msg: Any) -> bytes:
    """Pack a message dataclass into its versioned MessagePack array."""
    return msgpack.packb(
        [SCHEMA_VERSION, int(msg.KIND), *(getattr(msg, n) for n in _FIELDS[type(msg)])]
    )


def decode(data: bytes | bytearray | memoryview, expected: type[Any]) -> Any:
    """Unpack and check one message of class `expected`; raise ProtocolError saying what is wrong."""
    data = bytes(data)
    # Every array or map takes at least a byte, so only a long payload can exceed the budget:
    # short ones (every hot message) skip the per-container hook.
    hooks = {}
    if len(data) > MAX_CONTAINERS:
        budget = _Budget()
        hooks = {"list_hook": budget, "object_hook": budget}
    try:
        raw = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=False,
            max_array_len=MAX_ARRAY,
            max_map_len=MAX_ARRAY,
            max_bin_len=MAX_BIN,
            max_str_len=1 << 20,
            **hooks,
        )
    except ProtocolError:
        raise
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise ProtocolError(f"not MessagePack: {type(exc).__name__}: {exc}") from None
    if not isinstance(raw, list) or len(raw) < 2:
        raise ProtocolError("expected an array [schema_version, kind, ...]")
    version, kind = raw[0], raw[1]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise ProtocolError(f"schema version {_show(version)}, this build speaks {SCHEMA_VERSION}")
    if type(kind) is not int or kind != expected.KIND:
        raise ProtocolError(
            f"kind {_show(kind)}, expected {int(expected.KIND)} ({expected.__name__})"
        )
    names = _FIELDS[expected]
    values = raw[2:]
    if len(values) != len(names):
        raise ProtocolError(f"{expected.__name__}: {len(values)} fields, expected {len(names)}")
    try:
        checked = [fast(v) for fast, v in zip(_FAST[expected], values, strict=True)]
    except _Refused:  # the detailed checks say what is wrong
        checked = [
            check(v, f"{expected.__name__}.{n}")
            for check, v, n in zip(_CHECKS[expected], values, names, strict=True)
        ]
    msg = expected(*checked)
    if expected is Delta and (why := msg.unpaired()):
        raise ProtocolError(f"Delta: {why}")
    return msg


class _Budget:
    """Counts the arrays and maps msgpack builds (its hooks see each one) and stops at
    MAX_CONTAINERS."""

    def __init__(self) -> None:
        self.left = MAX_CONTAINERS

    def __call__(self, obj: Any) -> Any:
        self.left -= 1
        if self.left < 0:
            raise ProtocolError(f"more than {MAX_CONTAINERS} arrays and maps in one message")
        return obj


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxdict, _REPR.maxstring = 2, 4, 4, 40


def _show(value: Any) -> str:
    """A short repr, cheap even for a huge value."""
    text = _REPR.repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def _lowest(hint: Any) -> int:
    """The smallest value of an integer field: 0, or its `AtLeast` mark."""
    return next((m.value for m in typing.get_args(hint)[1:] if isinstance(m, AtLeast)), 0)


def _checker(hint: Any) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is int or origin is Annotated:
        low = _lowest(hint)

        def check_int(v: Any, where: str) -> int:
            if type(v) is not int:
                raise ProtocolError(f"{where}: expected an integer, got {_show(v)}")
            if not low <= v <= INT_MAX:
                raise ProtocolError(f"{where}: {v} outside [{low}, 2**63)")
            return v

        return check_int
    if hint is float:

        def check_float(v: Any, where: str) -> float:
            if type(v) not in (float, int):
                raise ProtocolError(f"{where}: expected a number, got {_show(v)}")
            if not math.isfinite(v):
                raise ProtocolError(f"{where}: expected a finite number, got {v}")
            return float(v)

        return check_float
    if hint is bool:

        def check_bool(v: Any, where: str) -> bool:
            if type(v) is not bool:
                raise ProtocolError(f"{where}: expected true/false, got {_show(v)}")
            return v

        return check_bool
    if hint is str:

        def check_str(v: Any, where: str) -> str:
            if type(v) is not str:
                raise ProtocolError(f"{where}: expected a string, got {_show(v)}")
            return v

        return check_str
    if hint is bytes:

        def check_bytes(v: Any, where: str) -> bytes:
            if type(v) is not bytes:
                raise ProtocolError(f"{where}: expected binary, got {type(v).__name__}")
            return v

        return check_bytes
    if hint is dict:

        def check_dict(v: Any, where: str) -> dict:
            if type(v) is not dict:
                raise ProtocolError(f"{where}: expected a map, got {type(v).__name__}")
            return v

        return check_dict
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        item = _checker(args[0])

        def check_seq(v: Any, where: str) -> tuple:
            if type(v) is not list:
                raise ProtocolError(f"{where}: expected an array, got {_show(v)}")
            return tuple([item(x, where) for x in v])

        return check_seq
    if origin is tuple:
        items = [_checker(a) for a in args]
        n = len(items)

        def check_tuple(v: Any, where: str) -> tuple:
            if type(v) is not list or len(v) != n:
                raise ProtocolError(f"{where}: expected an array of {n}, got {_show(v)}")
            return tuple([c(x, where) for c, x in zip(items, v, strict=True)])

        return check_tuple
    raise TypeError(f"no wire type for {hint}")  # pragma: no cover


class _Refused(Exception):
    """A fast check failed; the detailed one (`_checker`) finds and names the fault."""


_NUMBER = {float, int}
_FEW_ROWS = 6
"""Arrays of rows shorter than this are checked row by row; longer ones column by column."""


def _fast_column(hint: Any) -> Any:
    """Checks a whole column (a list of values of one type) at C speed; returns it converted."""
    if hint is int or typing.get_origin(hint) is Annotated:
        low = _lowest(hint)

        def ints(col: list) -> Any:
            if col and (set(map(type, col)) != {int} or min(col) < low or max(col) > INT_MAX):
                raise _Refused
            return col

        return ints
    if hint is float:

        def floats(col: list) -> Any:
            kinds = set(map(type, col))
            if not kinds <= _NUMBER or not all(map(math.isfinite, col)):
                raise _Refused
            return list(map(float, col)) if int in kinds else col

        return floats
    if hint is bool:

        def bools(col: list) -> Any:
            if col and set(map(type, col)) != {bool}:
                raise _Refused
            return col

        return bools
    return None


def _fast(hint: Any) -> Any:
    """The fast check of one field: the same rules as `_checker`, without the reasons."""
    if hint is int or typing.get_origin(hint) is Annotated:
        low = _lowest(hint)

        def one_int(v: Any) -> int:
            if type(v) is int and low <= v <= INT_MAX:
                return v
            raise _Refused

        return one_int
    if hint is float:

        def one_float(v: Any) -> float:
            if type(v) is float and v - v == 0.0:  # inf - inf and nan - nan are nan
                return v
            if type(v) is int:
                return float(v)
            raise _Refused

        return one_float
    if hint in (bool, str, bytes, dict):

        def exact(v: Any) -> Any:
            if type(v) is not hint:
                raise _Refused
            return v

        return exact
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        column = _fast_column(args[0])
        if column is not None:

            def seq(v: Any) -> tuple:
                if type(v) is not list:
                    raise _Refused
                return tuple(column(v))

            return seq
        row_args = typing.get_args(args[0])
        columns = [_fast_column(a) for a in row_args]
        if typing.get_origin(args[0]) is tuple and None not in columns:
            n = len(columns)
            cells = [_fast(a) for a in row_args]

            def rows(v: Any) -> tuple:
                if type(v) is not list or any(type(r) is not list or len(r) != n for r in v):
                    raise _Refused
                if len(v) < _FEW_ROWS:
                    return tuple([tuple([c(x) for c, x in zip(cells, r, strict=True)]) for r in v])
                cols = zip(columns, zip(*v, strict=True), strict=True)
                return tuple(zip(*(c(list(col)) for c, col in cols), strict=True))

            return rows
    check = _checker(hint)

    def detailed(v: Any) -> Any:
        try:
            return check(v, "")
        except ProtocolError:
            raise _Refused from None

    return detailed


_FIELDS: dict[type, tuple[str, ...]] = {
    cls: tuple(f.name for f in dataclasses.fields(cls)) for cls in MESSAGES.values()
}
_HINTS: dict[type, dict[str, Any]] = {
    cls: typing.get_type_hints(cls, include_extras=True) for cls in MESSAGES.values()
}
"""Each message's field types, resolved once (each call compiles every annotation of the class:
per field, that was most of the import time every process pays)."""
_CHECKS: dict[type, list[Any]] = {
    cls: [_checker(_HINTS[cls][n]) for n in _FIELDS[cls]] for cls in MESSAGES.values()
}
_FAST: dict[type, list[Any]] = {
    cls: [_fast(_HINTS[cls][n]) for n in _FIELDS[cls]] for cls in MESSAGES.values()
}


# --- key expressions ----------------------------------------------------------------------------


class Keys:
    """Every key expression of one swarm, all under `swarm/<name>/`."""

    def __init__(self, swarm: str) -> None:
        if not swarm or any(c in swarm for c in "/*$?#"):
            raise ValueError(
                f"--swarm: {swarm!r} is not a valid swarm name (no '/', '*', '$', '?', '#')"
            )
        self.swarm = swarm
        self.root = f"swarm/{swarm}"

    def obs(self, robot: int) -> str:
        return f"{self.root}/robot/{robot}/obs"

    def cmd(self, robot: int | str) -> str:
        return f"{self.root}/robot/{robot}/cmd"

    def motion(self, cell: tuple[int, int] | None, robot: int | str) -> str:
        """IR broadcast key; `cell` is the sender's spatial cell, so receivers subscribe nearby."""
        cx, cy = ("*", "*") if cell is None else cell
        return f"{self.root}/ir/{cx}/{cy}/{robot}"

    def update(self, robot: int | str) -> str:
        return f"{self.root}/q/update/{robot}"

    def delta(self, table: int | str) -> str:
        return f"{self.root}/q/delta/{_table_chunk(table)}"

    def table(self, table: int | str) -> str:
        return f"{self.root}/q/table/{_table_chunk(table)}"

    @property
    def tick(self) -> str:
        return f"{self.root}/world/tick"

    @property
    def state(self) -> str:
        return f"{self.root}/world/state"

    @property
    def config(self) -> str:
        return f"{self.root}/world/config"

    @property
    def episode(self) -> str:
        return f"{self.root}/world/episode"

    @property
    def qstats(self) -> str:
        return f"{self.root}/q/stats"

    @property
    def merged(self) -> str:
        return f"{self.root}/q/merged"

    def control(self, robot: int | str) -> str:
        """A robot's fault-injection queryable (link faults act in its own transport stage)."""
        return f"{self.root}/control/robot/{robot}"

    @property
    def launcher(self) -> str:
        """The queryable of the `swarm up` launcher that owns the processes (`swarm inject`)."""
        return f"{self.root}/control/launcher"

    @property
    def hold(self) -> str:
        """The launcher's queryable where the world waits at a tick with scheduled faults."""
        return f"{self.root}/control/hold"

    def alive(self, role: str, robot: int | str | None = None) -> str:
        """Liveliness token of a process: `alive/world`, `alive/qserver`, `alive/robot/<id>`."""
        return f"{self.root}/alive/{role}" + ("" if robot is None else f"/{robot}")

    def robot_of(self, key: str) -> int | None:
        """The robot id in a `.../robot/<id>/...`, `.../update/<id>` or `alive/robot/<id>` key."""
        parts = str(key).removeprefix(self.root + "/").split("/")
        for i, p in enumerate(parts[:-1]):
            if p in ("robot", "update"):
                return parse_id(parts[i + 1])
        return None

    def robot_of_ir(self, key: str) -> int | None:
        """The sender id of an IR broadcast key `ir/<cx>/<cy>/<id>`."""
        return parse_id(str(key).rsplit("/", 1)[-1])

    def table_of(self, key: str) -> int | None:
        """The table id of a `q/table/<chunk>` or `q/delta/<chunk>` key."""
        chunk = str(key).rsplit("/", 1)[-1]
        return SHARED_TABLE if chunk == "shared" else parse_id(chunk)


def parse_id(chunk: str) -> int | None:
    """The id a key chunk spells, or None. Only the canonical spelling (ASCII digits, no leading
    zero, at most 19) counts, so one id has one key: `07`, a Unicode digit or a 5000-digit
    chunk (beyond what `int()` converts) names no robot."""
    if len(chunk) <= 19 and chunk.isascii() and chunk.isdigit() and chunk == str(int(chunk)):
        return int(chunk)
    return None


def _table_chunk(table: int | str) -> str:
    return "shared" if table in (SHARED_TABLE, "shared") else str(table)
