"""Packing and checking the wire protocol's messages (swarm.protocol).

`decode` checks the version, the kind, the arity and the type of every field and raises
`ProtocolError` with the reason. What needs no scenario is checked here: floats are finite;
integers (ids, ticks, sequence numbers, versions, counts) are non-negative and fit 64 bits,
except fields marked `AtLeast` (a -1 constant); a message holds at most `MAX_CONTAINERS` arrays
and maps. Range checks that need the scenario (state, action, robot id) are made by the
receiving core.
"""

from __future__ import annotations

import dataclasses
import math
import operator
import reprlib
import typing
from collections.abc import Callable
from typing import Annotated, Any

import msgpack

from swarm.protocol import (
    INT_MAX,
    MAX_ARRAY,
    MAX_BIN,
    MAX_CONTAINERS,
    MESSAGES,
    SCHEMA_VERSION,
    AtLeast,
    Delta,
    ProtocolError,
)


def encode(msg: Any) -> bytes:
    """Pack a message dataclass into its versioned MessagePack array."""
    return _ENCODERS[type(msg)](msg)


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
        msg = _DECODERS[expected](values)
    except _Refused:  # the detailed checks say what is wrong
        msg = expected(
            *[
                check(v, f"{expected.__name__}.{n}")
                for check, v, n in zip(_CHECKS[expected], values, names, strict=True)
            ]
        )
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


def _to_float(v: Any) -> float:
    """A float field's value that is not a finite float: an integer converted, else refused."""
    if type(v) is int:
        return float(v)
    raise _Refused


def _decoder(cls: type) -> Callable[[list[Any]], Any]:
    """The fast check of a whole message (`_fast`'s rules), as one function generated for its
    class: scalar fields are checked inline, in one condition, instead of by a call each (a
    call per field was most of what decoding an Obs cost). Takes the fields, as many as the
    class has; returns the message or raises `_Refused`.

    The message is built by setting its slots, not through the frozen dataclass's `__init__`
    (an `object.__setattr__` per field took half the time again): the fields are checked
    already, and no message class has a `__post_init__` to skip. The source is made from the
    class's own field names and types, never from a message."""
    if hasattr(cls, "__post_init__"):
        raise TypeError(f"{cls.__name__}: a message with __post_init__ needs its __init__")
    env: dict[str, Any] = {
        "_cls": cls,
        "_Refused": _Refused,
        "_float": _to_float,
        "_new": object.__new__,
    }
    args = [f"a{i}" for i in range(len(_FIELDS[cls]))]
    same, converted = [], []
    for i, (a, name) in enumerate(zip(args, _FIELDS[cls], strict=True)):
        hint = _HINTS[cls][name]
        if hint is int or typing.get_origin(hint) is Annotated:
            same.append(f"type({a}) is int and {_lowest(hint)} <= {a} <= {INT_MAX}")
        elif hint is float:  # inf - inf and nan - nan are nan
            converted.append(f"if type({a}) is not float or {a} - {a} != 0.0: {a} = _float({a})")
        elif hint in (bool, str, bytes, dict):
            same.append(f"type({a}) is {hint.__name__}")
        else:
            env[f"_check{i}"] = _FAST[cls][i]
            converted.append(f"{a} = _check{i}({a})")
    body = [f"{', '.join(args)}, = fields"] if args else []
    if same:
        body.append(f"if not ({' and '.join(same)}): raise _Refused")
    body += [*converted, "msg = _new(_cls)"]
    for i, name in enumerate(_FIELDS[cls]):
        env[f"_set{i}"] = cls.__dict__[name].__set__
        body.append(f"_set{i}(msg, a{i})")
    body.append("return msg")
    source = "def fast_decode(fields):\n    " + "\n    ".join(body)
    exec(compile(source, f"<decode {cls.__name__}>", "exec"), env)
    return env["fast_decode"]


def _encoder(cls: type) -> Callable[[Any], bytes]:
    """`encode` for one class: its fields read by one C call (`operator.attrgetter`)."""
    head, packb = (SCHEMA_VERSION, int(cls.KIND)), msgpack.packb
    names = _FIELDS[cls]
    if len(names) <= 1:  # attrgetter of one name returns the value, of none fails
        return lambda msg: packb([*head, *(getattr(msg, n) for n in names)])
    fields = operator.attrgetter(*names)
    return lambda msg: packb([*head, *fields(msg)])


_DECODERS = {cls: _decoder(cls) for cls in MESSAGES.values()}
_ENCODERS = {cls: _encoder(cls) for cls in MESSAGES.values()}
