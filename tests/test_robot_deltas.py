"""How a realtime robot takes in the Q service's deltas: at its next step, from a bounded backlog,
pulling the whole table once it had to drop one; over real zenoh sessions on loopback."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from robots.node import DELTA_BACKLOG, RobotNode
from swarm.codec import encode
from swarm.config import scenario_from_dict
from swarm.keys import Keys
from swarm.protocol import SHARED_TABLE, Delta, Table
from swarm.transport import ZenohArgs, open_session
from tests.helpers import free_endpoint

pytestmark = pytest.mark.integration

SCENARIO = scenario_from_dict(
    {
        "name": "deltas",
        "clock": {"mode": "realtime"},
        "robots": [{"start": [1, 1], "goal": [3, 1]}],
    },
    source="test",
)
N_STATES = 32  # the paper's encoder


def delta(version: int) -> Delta:
    """The Q service's delta from `version - 1` to `version`: entry (version, 1) set to version/10."""
    return Delta.of(SHARED_TABLE, version - 1, version, -1, ((version, 1, version / 10),), ())


@pytest.fixture
def sessions():
    """The robot's session and the test's (in the Q service's place), linked on loopback."""
    endpoint = free_endpoint()
    robot = open_session(ZenohArgs("peer", (), (endpoint,)))
    other = open_session(ZenohArgs("peer", (endpoint,), ("tcp/127.0.0.1:0",), connect_timeout_s=30))
    try:
        yield robot, other
    finally:
        other.close()
        robot.close()


def wait_for_deltas(node: RobotNode, n: int) -> None:
    """Wait for `n` deltas to wake the robot's inbox (`wake_on_delta`, as when it stops); the
    robot handles whatever else comes meanwhile (the Q service's token)."""
    while n:
        item = node.inbox.get(10.0)
        assert item is not None, "no delta within 10 s"
        if item[0] == "delta":
            n -= 1
        else:
            node.handle(item)


def test_a_robot_that_sat_out_keeps_the_newest_deltas_and_pulls_the_table(sessions):
    robot_session, other = sessions
    keys = Keys("test-deltas")
    table = np.zeros((N_STATES, 4))
    table[3, 1] = 0.3
    pulls = []

    def serve_table(query):
        pulls.append(1)
        msg = Table(SHARED_TABLE, 4, -1, N_STATES, 4, table.astype("<f8").tobytes(), ((0, 0),))
        query.reply(query.key_expr, encode(msg))

    queryable = other.declare_queryable(keys.table(SHARED_TABLE), serve_table)
    # Declarations travel in order: once the robot's session has the token, it has the queryable.
    token = other.liveliness().declare_token(keys.alive("qserver"))
    up = threading.Event()
    watch = robot_session.liveliness().declare_subscriber(
        keys.alive("qserver"), lambda _: up.set(), history=True
    )
    assert up.wait(10.0), "the test's token did not reach the robot's session"
    pub = other.declare_publisher(keys.delta(SHARED_TABLE))
    matched = threading.Event()
    listener = pub.declare_matching_listener(lambda st: st.matching and matched.set())
    node = RobotNode(SCENARIO, 0, robot_session, keys)
    try:
        assert matched.wait(10.0), "the robot's delta subscriber did not reach the test's session"
        assert node.learner.version == 4 and len(pulls) == 1  # on start
        assert not node.wake_on_delta  # realtime: deltas do not wake the robot
        node.wake_on_delta = True  # only so that the test can wait for them to arrive
        for v in range(5, 5 + DELTA_BACKLOG + 2):
            pub.put(encode(delta(v)))
        wait_for_deltas(node, DELTA_BACKLOG + 2)
        assert len(node.deltas) == DELTA_BACKLOG and node.deltas_skipped == 2
        assert node.learner.replica[5, 1] == 0.0  # nothing read yet

        # Its next step: the oldest two are gone, so it pulls (the table is still at version
        # 4 here) and drops the rest, which the pull supersedes.
        node.read_deltas()
        assert len(pulls) == 2 and not node.deltas and node.learner.pending == []
        assert node.learner.version == 4 and node.learner.replica[3, 1] == 0.3

        # Deltas that follow the version held are read and applied at the step after.
        pub.put(encode(delta(5)))
        pub.put(encode(delta(6)))
        wait_for_deltas(node, 2)
        node.read_deltas()
        assert node.learner.sync(None)  # what its step does next (realtime: whatever the tick)
        assert len(pulls) == 2 and node.learner.version == 6
        assert node.learner.replica[5, 1] == 0.5 and node.learner.replica[6, 1] == 0.6
        assert node.summary()["deltas_skipped"] == 2 + DELTA_BACKLOG  # pushed out, dropped unread
    finally:
        node.close()
        for entity in (listener, pub, watch, token, queryable):
            entity.undeclare()
