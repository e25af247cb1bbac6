"""Who links to whom: robots that hear no broadcasts link to the router, the world and the Q
service, never to each other; robots whose encoder reads broadcasts are a mesh of peers."""

from __future__ import annotations

import queue

import psutil
import pytest

from swarm.codec import decode
from swarm.keys import Keys
from swarm.protocol import Tick
from swarm.transport import ZenohArgs, open_session
from tests.helpers import SCENARIOS, processes_of

pytestmark = pytest.mark.integration
TICKS_FIRST = 30
"""Ticks the swarm runs before its links are read (gossip introduces peers within the first)."""


def role(p: psutil.Process) -> str:
    """`robot 0`, `world`, ... or the module a helper runs (`launch.forkserver`)."""
    cmd = p.cmdline()
    at = cmd.index("-m") + 1
    if cmd[at] != "cli":
        return cmd[at]
    return " ".join(cmd[at + 1 : at + 3]) if cmd[at + 1] == "robot" else cmd[at + 1]


def links(swarm: str) -> dict[str, set[str]]:
    """Each process of the swarm (by role: `robot 0`, `world`, ...) and those it holds an
    established TCP connection with."""
    procs = {p: role(p) for p in processes_of(swarm)}
    owner, conns = {}, {}
    for p, name in procs.items():
        conns[name] = [c for c in p.net_connections("tcp") if c.status == psutil.CONN_ESTABLISHED]
        owner.update({c.laddr: name for c in conns[name]})
    return {name: {owner[c.raddr] for c in cs if c.raddr in owner} for name, cs in conns.items()}


@pytest.mark.parametrize(("encoder", "meshed"), [("kind", False), ("motion", True)])
def test_robots_link_to_each_other_only_when_they_hear_broadcasts(procs, tmp_path, encoder, meshed):
    own = procs.own(tmp_path)
    endpoint = own[own.index("--listen") + 1]
    up = procs.start(
        "up",
        str(SCENARIOS / "crossing3.toml"),
        "--episodes",
        "1000",
        "--set",
        f'learning.encoder="{encoder}"',
        *own,
        log=tmp_path / "up.out",
    )
    ticks: queue.SimpleQueue[int] = queue.SimpleQueue()
    with open_session(ZenohArgs("client", (endpoint,), (), connect_timeout_s=30)) as s:
        sub = s.declare_subscriber(
            Keys(procs.swarm).tick,
            lambda sample: ticks.put(decode(sample.payload.to_bytes(), Tick).tick),
        )
        while ticks.get(timeout=60) < TICKS_FIRST:
            pass
        held = links(procs.swarm)
        sub.undeclare()
    up.terminate()
    assert up.wait(timeout=60) == 130  # stopped by the signal, every process with it
    robots = [f"robot {i}" for i in range(3)]
    for r in robots:
        assert {"world", "qserver", "router"} <= held[r], (r, held)
        assert (held[r] & set(robots) == set(robots) - {r}) is meshed, (r, held)
