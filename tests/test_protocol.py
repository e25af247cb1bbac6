"""Wire protocol: every message round-trips; malformed or foreign bytes are refused with a reason
(random bytes and array bombs: tests/test_fuzz.py)."""

import math
import struct

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.codec import decode, encode
from swarm.keys import Keys
from swarm.protocol import (
    MESSAGES,
    SCHEMA_VERSION,
    SHARED_TABLE,
    Cmd,
    Config,
    Delta,
    Episode,
    Fault,
    Kind,
    Merged,
    Motion,
    Obs,
    ProtocolError,
    QStats,
    State,
    Table,
    Tick,
    Update,
)

SAMPLES = [
    Obs(3, 1, 0, 1.0, 2.0, 0.5, 0.25, 3.0, 3.5, (0, 1, 2, 0, 0), (0.5, 0.1, 0.2, 0.5, 0.5), (4, 7)),
    Cmd(2, 3, 1, 0.25, -1.5),
    Motion(2, 3, 1.0, 2.0, 0.5, 0.25),
    Update.of(2, 7, 3, 11, ((1, 2, -0.1, 3, False), (3, 0, 2.0, 4, True))),
    Delta.of(-1, 10, 12, 3, ((1, 2, -0.04),), ((2, 7),)),
    Table(-1, 12, 3, 32, 4, b"\x00" * (32 * 4 * 8), ((2, 7),)),
    Tick(3, 1, (0, 1, 2)),
    State(
        3,
        1,
        (0, 1),
        (1.0, 2.0),
        (1.0, 2.0),
        (0.0, 1.0),
        (0, 1),
        (0.5, 0.5),
        ((1, 0, 1),),
        (0,),
        (3.0, 3.5),
        (0, 1, 2, 0, 0),
        (0.5, 0.1, 0.2, 0.5, 0.5),
        (0, 1),
        (1,),
    ),
    Config({"name": "x", "robots": [{"start": [1, 1], "goal": [2, 2]}]}),
    Episode(4, 100, 90, 2, 1, 0, 0),
    QStats(10, 9, 1, 0, 5),
    Fault("latency", "robot:3", ("cmd", "q"), 200.0, 50.0, 0.0, ""),
    Merged(((2, 3, -0.1, 1, 0), (0, 3, 2.0, 3, 4))),
]


def test_every_kind_has_a_sample():
    assert {type(m) for m in SAMPLES} == set(MESSAGES.values())


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip(msg):
    assert decode(encode(msg), type(msg)) == msg


def test_wire_layout_is_versioned_array():
    raw = msgpack.unpackb(encode(Cmd(2, 3, 1, 0.25, -1.5)))
    assert raw == [SCHEMA_VERSION, int(Kind.CMD), 2, 3, 1, 0.25, -1.5]


def test_integers_are_accepted_for_floats():
    data = msgpack.packb([SCHEMA_VERSION, int(Kind.CMD), 2, 3, 1, 1, 0])
    assert decode(data, Cmd) == Cmd(2, 3, 1, 1.0, 0.0)


@pytest.mark.parametrize(
    ("data", "cls", "reason"),
    [
        (b"\xc1garbage", Cmd, "not MessagePack"),
        (msgpack.packb({"v": 1}), Cmd, "expected an array"),
        (
            msgpack.packb([SCHEMA_VERSION + 1, int(Kind.CMD), 2, 3, 1, 0.0, 0.0]),
            Cmd,
            "schema version",
        ),
        (msgpack.packb([SCHEMA_VERSION, int(Kind.OBS), 2, 3, 1, 0.0, 0.0]), Cmd, "kind"),
        (msgpack.packb([SCHEMA_VERSION, int(Kind.CMD), 2, 3, 1, 0.0]), Cmd, "fields"),
        (msgpack.packb([SCHEMA_VERSION, int(Kind.CMD), "2", 3, 1, 0.0, 0.0]), Cmd, "Cmd.robot"),
        (msgpack.packb([SCHEMA_VERSION, int(Kind.CMD), 2, 3, 1, math.nan, 0.0]), Cmd, "finite"),
        (msgpack.packb([SCHEMA_VERSION, int(Kind.CMD), 2, 3, 1, 0.0, math.inf]), Cmd, "finite"),
        (msgpack.packb([SCHEMA_VERSION, int(Kind.CMD), 2, 3, True, 0.0, 0.0]), Cmd, "Cmd.action"),
        (
            msgpack.packb([SCHEMA_VERSION, int(Kind.UPDATE), 1, 1, 1, 1, [1], [2], [0.1], [3], []]),
            Update,
            "Update: 9 fields, expected 10",
        ),
        (
            msgpack.packb(
                [SCHEMA_VERSION, int(Kind.UPDATE), 1, 1, 1, 1, [1], [2], [0.1], [3], [1], []]
            ),
            Update,
            "Update.terminal: expected true/false",
        ),
    ],
)
def test_bad_messages_are_refused_with_a_reason(data, cls, reason):
    with pytest.raises(ProtocolError, match=reason):
        decode(data, cls)


def test_keys_namespace_everything_and_parse_robot_ids():
    k = Keys("t1")
    assert k.obs(3) == "swarm/t1/robot/3/obs"
    assert k.motion((1, -2), 5) == "swarm/t1/ir/1/-2/5"
    assert k.delta(-1) == "swarm/t1/q/delta/shared"
    assert k.table(4) == "swarm/t1/q/table/4"
    assert k.robot_of(k.cmd(12)) == 12
    assert k.robot_of(k.update(7)) == 7
    assert k.robot_of(k.alive("robot", 9)) == 9
    assert k.robot_of(k.tick) is None
    with pytest.raises(ValueError, match="not a valid swarm name"):
        Keys("a/b")


@pytest.mark.parametrize(
    ("msg", "reason"),
    [
        (Cmd(-2, 3, 1, 0.0, 0.0), "Cmd.robot: -2 outside"),
        (Cmd(2, 3, -2, 0.0, 0.0), r"Cmd.action: -2 outside \[-1,"),
        (Update.of(2, -7, 3, 11, ()), "Update.seq"),
        (Update.of(2, 1 << 63, 3, 11, ()), "Update.seq"),
        (Update.of(2, 7, 3, 11, ((1, -2, 0.0, 3, False),)), "Update.actions"),
        (Delta.of(-2, 0, 1, 3, (), ()), "Delta.table"),
        (Delta.of(-1, 0, 1, -2, (), ()), "Delta.tick"),
        (Delta.of(-1, 0, 1, 3, (), ((0, -1),)), "Delta.acks"),
        (Tick(-1, 0, (0,)), "Tick.tick"),
        (Obs(3, -1, 0, 1.0, 2.0, 0.5, 0.25, 3.0, 3.5, (0,) * 5, (0.5,) * 5, ()), "Obs.episode"),
        (
            State(3, 1, (0,), (1.0,), (1.0,), (0.0,), (0,), (), ((1, 0, -4),), *((),) * 6),
            "State.events",
        ),
        (Merged(((2, 3, -0.1, 1, -1),)), "Merged.batches"),
    ],
)
def test_integers_out_of_their_range_are_refused(msg, reason):
    """Ids, ticks, sequence numbers and counts are non-negative 64-bit integers; -1 only where a
    constant needs it (Cmd.action, Delta.table and .tick; the events' `other` down to -3)."""
    with pytest.raises(ProtocolError, match=reason):
        decode(encode(msg), type(msg))


def test_version_and_kind_must_be_integers():
    fields = [2, 3, 1, 0.0, 0.0]
    for head in ([1.0, int(Kind.CMD)], [True, int(Kind.CMD)], [SCHEMA_VERSION, 2.0]):
        with pytest.raises(ProtocolError, match=r"schema version|kind"):
            decode(msgpack.packb([*head, *fields]), Cmd)


def test_huge_values_are_shown_short():
    with pytest.raises(ProtocolError) as err:
        decode(msgpack.packb([SCHEMA_VERSION, int(Kind.CMD), [0] * 100_000, 3, 1, 0.0, 0.0]), Cmd)
    assert len(str(err.value)) < 100


@pytest.mark.parametrize("chunk", ["07", "-1", "+1", "1.0", "²", "٣", "9" * 5000, "x", ""])
def test_only_the_canonical_spelling_of_an_id_names_a_robot(chunk):
    k = Keys("t1")
    assert k.robot_of(k.cmd(chunk)) is None
    assert k.robot_of(k.alive("robot", chunk)) is None
    assert k.table_of(k.table(chunk)) is None


def test_ids_are_parsed_after_the_swarm_name():
    k = Keys("robot")
    assert k.robot_of(k.cmd(3)) == 3 and k.robot_of(k.tick) is None
    assert k.table_of(k.table("shared")) == SHARED_TABLE and k.table_of(k.delta(4)) == 4


SCALARS = (
    st.none()
    | st.booleans()
    | st.integers(min_value=-(2**64), max_value=2**64)
    | st.floats(allow_nan=True, allow_infinity=True)
    | st.text(max_size=3)
    | st.binary(max_size=3)
)
WIRE_VALUES = (
    SCALARS
    | st.lists(SCALARS, max_size=9)
    | st.lists(st.lists(SCALARS, max_size=6) | SCALARS, max_size=9)
    | st.dictionaries(st.text(max_size=2), SCALARS, max_size=2)
)
"""Anything MessagePack may carry, in the shapes of real fields (numbers, lists, rows)."""


@settings(max_examples=600, deadline=None)
@given(st.data())
def test_fast_checks_accept_exactly_what_the_detailed_checks_accept(data):
    """decode checks a message with a fast function generated for its class and names faults
    with the detailed checks: they must agree on every value of every field, and convert it
    the same way."""
    from swarm import codec

    sample = data.draw(st.sampled_from(SAMPLES))
    cls = type(sample)
    values = msgpack.unpackb(encode(sample), strict_map_key=False)[2:]
    i = data.draw(st.integers(0, len(values) - 1))
    values[i] = data.draw(WIRE_VALUES)
    try:
        fast = codec._DECODERS[cls](list(values))
    except codec._Refused:
        fast = None
    try:
        slow = cls(*(c(v, "x") for c, v in zip(codec._CHECKS[cls], values, strict=True)))
    except ProtocolError:
        slow = None
    assert fast == slow and repr(fast) == repr(slow)


@pytest.mark.parametrize("rows", [1, 5, 6, 40])
def test_rows_decode_alike_whether_few_or_many(rows):
    """Arrays of rows are checked row by row when short and column by column when long."""
    msg = Delta.of(-1, 0, 1, 3, ((1, 2, 0.5),), tuple((i, 3 * i) for i in range(rows)))
    assert decode(encode(msg), Delta) == msg
    bad = msgpack.unpackb(encode(msg))
    bad[-1][-1][1] = -1
    with pytest.raises(ProtocolError, match=r"Delta\.acks: -1 outside"):
        decode(msgpack.packb(bad), Delta)


def test_delta_entries_travel_as_packed_columns():
    """A Delta's entries are three little-endian columns; columns that do not pair up are refused."""
    entries = ((3, 1, -0.25), (7, 0, 1.5))
    msg = Delta.of(-1, 4, 5, 2, entries, ())
    assert msg.states == bytes([3, 0, 0, 0, 7, 0, 0, 0]) and msg.actions == bytes([1, 0])
    assert msg.values == struct.pack("<2d", -0.25, 1.5)
    assert decode(encode(msg), Delta).entries == entries
    raw = msgpack.unpackb(encode(msg))
    raw[8] = raw[8][:8]  # one value for two entries
    with pytest.raises(ProtocolError, match=r"Delta: columns of 8, 2 and 8 bytes"):
        decode(msgpack.packb(raw), Delta)
