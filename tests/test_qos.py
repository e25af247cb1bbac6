"""What each process publishes with: congestion BLOCK where a run must not lose a message (every
key a lockstep run waits for, and the update batches, whose accounting must hold), DROP for the
rest in realtime, so that a router never holds one host's messages behind a slow link to another
(docs/FAULTS.md, "Between hosts, emulated"; tests/test_hosts.py measures it)."""

import pytest
import zenoh

from qserver.node import QNode
from robots.node import RobotNode
from swarm.config import load_scenario
from swarm.keys import Keys
from swarm.transport import ZenohArgs, free_endpoint, open_session
from tests.helpers import CROSSING
from world.node import WorldNode

BLOCK, DROP = zenoh.CongestionControl.BLOCK, zenoh.CongestionControl.DROP


@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_only_lockstep_traffic_and_the_update_batches_wait_for_a_full_queue(mode):
    scenario = load_scenario(CROSSING).replace(clock={"mode": mode})
    waits = BLOCK if mode == "lockstep" else DROP
    keys = Keys("qos")
    with open_session(ZenohArgs("peer", (), (free_endpoint(),))) as session:
        world = WorldNode(scenario, session, keys, None)
        robot = RobotNode(scenario, 0, session, keys)
        q = QNode(scenario, session, keys, None)
        try:
            assert all(p.congestion_control == waits for p in world.pub_obs)
            assert world.pub_tick.congestion_control == waits
            assert world.pub_episode.congestion_control == waits
            assert robot.pub_cmd.pub.congestion_control == waits
            assert all(p.congestion_control == waits for p in q.pub_delta.values())
            assert robot.pub_update.congestion_control == BLOCK
        finally:
            for node in (world, robot, q):
                node.close()
