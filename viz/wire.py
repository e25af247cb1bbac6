"""A cheaper checked decode of the four messages the viewer gets every tick.

`swarm.protocol.decode` checks every field with a chain of per-element closures; at some eight
messages a tick it was most of the viewer's own CPU (docs/PERFORMANCE.md). This decoder makes
the same checks (version, kind, arity, each field's type, finite floats, integer bounds) with
flat loops, and returns the same message classes, so the view cannot tell the difference. A
payload larger than `MAX_CONTAINERS` bytes (which alone could hold more arrays than the protocol
allows) goes to the full decode, which counts them; a smaller one cannot exceed the bound.
"""

from __future__ import annotations

import math
import reprlib
from typing import Any

import msgpack

from swarm.protocol import (
    INT_MAX,
    LOCKSTEP_NONE,
    MAX_CONTAINERS,
    OTHER_OBSTACLE,
    OTHER_REACHED,
    OTHER_WALL,
    SCHEMA_VERSION,
    SHARED_TABLE,
    Delta,
    Obs,
    ProtocolError,
    State,
    Update,
    decode,
)

_EVENT_OTHER_MIN = min(OTHER_OBSTACLE, OTHER_WALL, OTHER_REACHED)
_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxlist, _REPR.maxstring = 2, 4, 30


def _show(v: Any) -> str:
    """A short repr, cheap even for a huge value."""
    return _REPR.repr(v)


def _int(v: Any, where: str, low: int = 0) -> int:
    if type(v) is not int or not low <= v <= INT_MAX:
        raise ProtocolError(f"{where}: expected an integer in [{low}, 2**63), got {_show(v)}")
    return v


def _float(v: Any, where: str) -> float:
    if (type(v) is not float and type(v) is not int) or not math.isfinite(v):
        raise ProtocolError(f"{where}: expected a finite number, got {_show(v)}")
    return float(v)


def _list(v: Any, where: str) -> list:
    if type(v) is not list:
        raise ProtocolError(f"{where}: expected an array, got {_show(v)}")
    return v


_INT = {int}
_NUMBER = {int, float}


def _ints(v: Any, where: str) -> tuple[int, ...]:
    """Checked with C-level built-ins (map, set, min, max): a loop in Python cost twice as much."""
    if _list(v, where) and (not set(map(type, v)) <= _INT or min(v) < 0 or max(v) > INT_MAX):
        raise ProtocolError(f"{where}: expected integers in [0, 2**63), got {_show(v)}")
    return tuple(v)


def _floats(v: Any, where: str) -> tuple[float, ...]:
    if not set(map(type, _list(v, where))) <= _NUMBER or not all(map(math.isfinite, v)):
        raise ProtocolError(f"{where}: expected finite numbers, got {_show(v)}")
    return tuple(map(float, v))


def _rows(v: Any, where: str, n: int) -> list[list]:
    rows = _list(v, where)
    for row in rows:
        if type(row) is not list or len(row) != n:
            raise ProtocolError(f"{where}: expected arrays of {n}, got {_show(row)}")
    return rows


def _fields(data: bytes, cls: type, n: int) -> list | None:
    """The message's fields, or None when the payload is large enough for the full decode."""
    if len(data) > MAX_CONTAINERS:
        return None
    try:
        raw = msgpack.unpackb(data, raw=False, strict_map_key=False, max_str_len=1 << 20)
    except Exception as exc:  # msgpack raises several unrelated types for garbage
        raise ProtocolError(f"not MessagePack: {type(exc).__name__}: {exc}") from None
    if type(raw) is not list or len(raw) < 2:
        raise ProtocolError("expected an array [schema_version, kind, ...]")
    if type(raw[0]) is not int or raw[0] != SCHEMA_VERSION:
        raise ProtocolError(f"schema version {_show(raw[0])}, this build speaks {SCHEMA_VERSION}")
    if type(raw[1]) is not int or raw[1] != cls.KIND:
        raise ProtocolError(f"kind {_show(raw[1])}, expected {int(cls.KIND)} ({cls.__name__})")
    if len(raw) != n + 2:
        raise ProtocolError(f"{cls.__name__}: {len(raw) - 2} fields, expected {n}")
    return raw


def state(data: bytes) -> State:
    raw = _fields(data, State, 9)
    if raw is None:
        return decode(data, State)
    events = _rows(raw[10], "State.events", 3)
    for kind, robot, other in events:
        _int(kind, "State.events")
        _int(robot, "State.events")
        _int(other, "State.events", _EVENT_OTHER_MIN)
    return State(
        *_ints(raw[2:4], "State"),
        _ints(raw[4], "State.ids"),
        _floats(raw[5], "State.x"),
        _floats(raw[6], "State.y"),
        _floats(raw[7], "State.heading"),
        _ints(raw[8], "State.status"),
        _floats(raw[9], "State.movers"),
        tuple(map(tuple, events)),
    )


def obs(data: bytes) -> Obs:
    raw = _fields(data, Obs, 12)
    if raw is None:
        return decode(data, Obs)
    return Obs(
        *_ints(raw[2:5], "Obs"),
        *_floats(raw[5:11], "Obs"),
        _ints(raw[11], "Obs.ir_kind"),
        _floats(raw[12], "Obs.ir_dist"),
        _ints(raw[13], "Obs.ir_peers"),
    )


def update(data: bytes) -> Update:
    raw = _fields(data, Update, 6)
    if raw is None:
        return decode(data, Update)
    transitions = []
    for s, a, r, s2, terminal in _rows(raw[6], "Update.transitions", 5):
        _ints([s, a, s2], "Update.transitions")
        if type(terminal) is not bool:
            raise ProtocolError(f"Update.transitions: expected true/false, got {_show(terminal)}")
        transitions.append((s, a, _float(r, "Update.transitions"), s2, terminal))
    return Update(
        *_ints(raw[2:6], "Update"),
        tuple(transitions),
        _floats(raw[7], "Update.deltas"),
    )


def delta(data: bytes) -> Delta:
    raw = _fields(data, Delta, 6)
    if raw is None:
        return decode(data, Delta)
    entries = _rows(raw[6], "Delta.entries", 3)
    for s, a, value in entries:
        _int(s, "Delta.entries")
        _int(a, "Delta.entries")
        _float(value, "Delta.entries")
    acks = _rows(raw[7], "Delta.acks", 2)
    for robot, seq in acks:
        _int(robot, "Delta.acks")
        _int(seq, "Delta.acks")
    return Delta(
        _int(raw[2], "Delta.table", SHARED_TABLE),
        _int(raw[3], "Delta.base_version"),
        _int(raw[4], "Delta.version"),
        _int(raw[5], "Delta.tick", LOCKSTEP_NONE),
        tuple((s, a, float(v)) for s, a, v in entries),
        tuple(map(tuple, acks)),
    )
