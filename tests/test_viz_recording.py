"""`swarm up --viz save` records the whole run: rerun accepts the file, and read back with rerun's
own reader it agrees with the run's summary."""

from __future__ import annotations

import os
import subprocess
import threading
import time
from collections import defaultdict

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from swarm.codec import encode
from swarm.config import load_scenario
from swarm.keys import Keys
from swarm.protocol import IR_FREE, IR_OBSTACLE, IR_ROBOT, Merged, QStats
from swarm.runtime import STOP
from swarm.transport import ZenohArgs, free_endpoint, open_session
from tests.helpers import CROSSING, SCENARIOS, by_tick, read_json, read_rrd
from viz.node import VizNode
from viz.view import LINK_CLEAN, LINK_DELAYED, SwarmView
from world.node import WorldNode

pytestmark = pytest.mark.integration

FAULT_FROM, FAULT_UNTIL = 20, 120
"""Robot 0's IR link is delayed from this tick until this one (healed there)."""
SCHEDULE = f"""
[[fault]]
at = {FAULT_FROM}
action = "latency"
target = "robot:0"
link = "ir"
ms = 40
jitter = 10

[[fault]]
at = {FAULT_UNTIL}
action = "heal"
target = "robot:0"
"""


@pytest.mark.timeout(120)
def test_saved_recording_matches_the_run(procs, tmp_path):
    rrd = tmp_path / "view.rrd"
    schedule = tmp_path / "faults.toml"
    schedule.write_text(SCHEDULE, encoding="utf-8")
    out = procs.run(
        "up",
        str(SCENARIOS / "dynamic8.toml"),
        "--episodes",
        "3",
        *procs.own(tmp_path),
        "--quiet",
        "--viz",
        f"save={rrd}",
        "--faults",
        str(schedule),
        timeout=100,
    )
    assert out.returncode == 0, out.stderr
    # The viewer joins as a client of the router, outside the peers' mesh (viz/command.py).
    [viewer] = [line for line in out.stderr.splitlines() if line.strip().startswith("swarm viz ")]
    assert "--mode client" in viewer, viewer
    summary = read_json(tmp_path / "summary.json")
    assert summary["viz"]["exit_code"] == 0
    verify = subprocess.run(
        ["rerun", "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=60
    )
    assert verify.returncode == 0, verify.stderr

    [recording] = RrdReader(str(rrd)).recordings()
    assert recording.recording_id == summary["viz"]["recording_id"]
    rows = read_rrd(rrd)

    # Robots: one batched entity, a row for every tick the world ran, every robot in it.
    positions = by_tick(rows["/swarm/robots"], "Points2D:positions")
    ticks = summary["world"]["ticks"]
    assert sorted(positions) == list(range(ticks))
    ids = by_tick(rows["/swarm/robots"], "Points2D:class_ids")
    assert set().union(*map(set, ids.values())) == set(range(summary["n_robots"]))
    assert len(positions[0]) == summary["n_robots"]  # all start together
    for tick, xy in positions.items():
        assert len(xy) == len(ids[tick])
        assert all(0 <= x <= 4 and 0 <= y <= 4 for x, y in xy)

    # Obstacles, static: the scenario's three discs and two boxes; moving ones every tick.
    [discs] = rows["/swarm/obstacles/discs"]
    assert len(discs["Points2D:positions"]) == 3
    [boxes] = rows["/swarm/obstacles/boxes"]
    assert len(boxes["LineStrips2D:strips"]) == 2
    movers = by_tick(rows["/swarm/movers"], "Points2D:positions")
    assert sorted(movers) == list(range(ticks)) and all(len(m) == 2 for m in movers.values())

    # IR sectors: five per observed robot, each coloured by what it senses; some see things.
    kinds = by_tick(rows["/swarm/ir"], "LineStrips2D:class_ids")
    strips = by_tick(rows["/swarm/ir"], "LineStrips2D:strips")
    assert len(kinds[0]) == 5 * summary["n_robots"] and len(strips[0]) == len(kinds[0])
    seen = {k for ks in kinds.values() for k in ks}
    assert seen <= {IR_FREE, IR_OBSTACLE, IR_ROBOT} and IR_OBSTACLE in seen

    # Events: as many collision and arrival log lines as the robots counted.
    robots = summary["robots"].values()
    texts = [r["TextLog:text"] for r in rows["/events"] if r.get("TextLog:text")]
    lines = [t for batch in texts for t in batch]
    collided = sum(r["collisions"] for r in robots)
    assert collided > 0
    assert sum(" collided with " in t for t in lines) == collided
    assert sum(t.endswith("reached its target") for t in lines) == sum(r["reached"] for r in robots)
    assert sum(t.startswith("episode ") and " ended after " in t for t in lines) == 3
    assert summary["viz"]["collision_events"] == collided
    markers = by_tick(rows["/swarm/events"], "Points2D:labels")
    assert any(label.startswith("collision") for ls in markers.values() for label in ls)

    # Rewards, from the Q service's reports of what it merged: every batch, once, on time.
    # (A batch reported after its tick's row was sent comes in a row of its own at that tick.)
    rewards = np.array(
        [
            r["Scalars:scalars"]
            for r in rows["/robots/reward"]
            if r.get("Scalars:scalars") is not None
        ]
    )
    # The viewer stopped after the Q service, and heard its end: what it sent last came too.
    assert summary["viz"]["qserver_ends"] == 1
    assert summary["viz"]["merged"] == sum(r["seq"] for r in robots)
    assert summary["viz"]["late"] == 0
    for r, robot in summary["robots"].items():
        assert np.nansum(rewards[:, int(r)]) == pytest.approx(robot["reward_sum"]), r

    # The Q-table heatmap: its last version is the table the Q service saved.
    tables = [r for r in rows["/q/table/shared"] if r.get("Tensor:data")]
    assert tables
    saved = np.load(tmp_path / "qtable.npz")
    assert saved["ids"].tolist() == [-1]  # the one shared table
    last = tables[-1]["Tensor:data"][0]
    assert last["names"] == ["state", "action"]
    assert last["shape"] == list(saved["values"][0].shape)
    np.testing.assert_allclose(np.reshape(last["buffer"], last["shape"]), saved["values"][0])
    versions = by_tick(rows["/q/version/shared"], "Scalars:scalars")
    assert max(v for vs in versions.values() for v in vs) == summary["qserver"]["version"]

    # IR links: robot 0's are styled by the latency injected on it, and plain once healed.
    log = (tmp_path / "faults.csv").read_text(encoding="utf-8")
    assert "robot 0: ir: 40±10 ms, loss 0" in log  # the robot's own answer: the viewer, which
    assert "robot 0: no link faults" in log  # overhears the fault queries, never answers them
    strips = by_tick(rows["/swarm/links"], "LineStrips2D:strips")
    kinds = by_tick(rows["/swarm/links"], "LineStrips2D:class_ids")
    labels = by_tick(rows["/swarm/links"], "LineStrips2D:labels")
    styled = defaultdict(set)  # (robot 0's link?, during the fault?) -> (class, label) seen
    for tick, drawn in strips.items():
        robot_0 = dict(zip(ids[tick], positions[tick], strict=True)).get(0)
        for line, kind, label in zip(drawn, kinds[tick], labels[tick], strict=True):
            of_0 = robot_0 is not None and any(np.allclose(end, robot_0) for end in line)
            styled[of_0, FAULT_FROM <= tick < FAULT_UNTIL].add((kind, label))
    assert styled[True, True] == {(LINK_DELAYED, "+40±10 ms")}
    assert styled[True, False] | styled[False, True] | styled[False, False] == {(LINK_CLEAN, "")}
    injected = lines.index("robot 0: latency: ir: 40±10 ms, loss 0")
    assert lines.index("robot 0: heal: no link faults") > injected


class _Stopping(VizNode):
    """The viewer, with an event set as it begins waiting for the Q service's end once stopped."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.draining = threading.Event()

    def _end_wait(self, deadline: float) -> float:
        self.draining.set()
        return super()._end_wait(deadline)


@pytest.fixture
def linked():
    """Two zenoh peer sessions linked on loopback: a process's and the test's."""
    endpoint = free_endpoint()
    with (
        open_session(ZenohArgs("peer", (), (endpoint,))) as first,
        open_session(ZenohArgs("peer", (endpoint,), ("tcp/127.0.0.1:0",))) as second,
    ):
        yield first, second


@pytest.mark.timeout(60)
def test_a_stopped_viewer_takes_what_the_q_service_sent_until_its_end(linked, tmp_path):
    """`swarm up` stops the viewer right after the Q service: batches still on their way when
    the stop comes are drawn, until the Q service's end (an empty Merged) comes after them."""
    viewer_side, q_side = linked
    scenario = load_scenario(CROSSING)
    keys = Keys(f"vizend{os.getpid()}")
    node = _Stopping(viewer_side, keys, overhear=False)
    rec = rr.RecordingStream("test", recording_id="end")
    rec.set_sinks(rr.FileSink(str(tmp_path / "end.rrd")))
    node.view = SwarmView(scenario, rec, wall_clock=False)
    pubs = {k: q_side.declare_publisher(k) for k in (keys.qstats, keys.merged)}
    matched = {k: threading.Event() for k in pubs}
    listeners = [  # noqa: F841 (kept: a dropped listener stops listening)
        p.declare_matching_listener(lambda st, e=matched[k]: st.matching and e.set())
        for k, p in pubs.items()
    ]
    assert all(e.wait(10.0) for e in matched.values()), "the viewer did not subscribe"
    pubs[keys.qstats].put(encode(QStats(0, 0, 0, 0, 0)))  # the viewer hears the Q service
    heard_by = time.monotonic() + 10.0
    while not node.view.qserver_open and time.monotonic() < heard_by:
        node.handle(node.inbox.get(heard_by - time.monotonic()))
    assert node.view.qserver_open
    node.inbox.put(STOP)
    try:
        late = threading.Thread(target=node.run)
        late.start()
        assert node.draining.wait(10.0), "the stopped viewer did not wait for the end"
        pubs[keys.merged].put(encode(Merged(((1, 3, -5.0, 2, 0),))))
        pubs[keys.merged].put(encode(Merged(())))
        late.join(10.0)
        assert not late.is_alive()
    finally:
        node.close()
    assert node.view.counters.merged == 1 and node.view.counters.qserver_ends == 1
    assert node.view.tally[1].reward == -5.0 and not node.view.qserver_open


@pytest.mark.timeout(60)
def test_a_starting_world_asks_whether_a_viewer_is_up(linked):
    """The world's watch may hand it the viewer's token after the robots' (it could then start
    before the viewer's State subscription matched, and the recording miss the first ticks), so
    its start asks outright."""
    viewer_side, world_side = linked
    scenario = load_scenario(CROSSING)
    keys = Keys(f"vizup{os.getpid()}")
    token = viewer_side.liveliness().declare_token(keys.alive("viz"))
    up = threading.Event()
    seen = world_side.liveliness().declare_subscriber(  # noqa: F841 (kept: it listens)
        keys.alive("viz"), lambda _: up.set(), history=True
    )
    assert up.wait(10.0), "the viewer's token did not reach the world's session"
    world = WorldNode(scenario, world_side, keys, None)
    elsewhere = WorldNode(scenario, world_side, Keys(f"vizup{os.getpid()}b"), None)
    try:
        assert world._viewer_up()
        assert not elsewhere._viewer_up()  # another swarm's world
    finally:
        world.close()
        elsewhere.close()
        token.undeclare()
