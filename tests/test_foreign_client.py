"""A robot that is not the project's, written from docs/PROTOCOL.md alone (tests/foreign_robot.py:
zenoh, msgpack and the standard library), joins a lockstep crossing beside two of the project's
robots, learns, and keeps its accounts across a SIGKILL and restart of the Q service. The pure
tests keep the docs, the client and the project in step: the client imports nothing of the
project, the docs' worked encoder examples are what both compute, the client's encoders, its
decisions and transitions are the project's on random observations, and its zenoh config is the
docs' minimal one."""

from __future__ import annotations

import ast
import csv
import dataclasses
import json
import math
import os
import queue
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from robots.learner import Learner
from swarm.config import load_scenario
from swarm.encoders import ENCODERS
from swarm.protocol import Motion, Obs
from tests import foreign_robot as foreign
from tests.helpers import CROSSING, ROOT, Procs, free_endpoint, observer, read_json, wait_for_router

DOC = (ROOT / "docs" / "PROTOCOL.md").read_text(encoding="utf-8")
CLIENT = Path(foreign.__file__)
PROJECT = {"swarm", "robots", "world", "qserver", "launch", "lab", "cli", "viz", "deploy"}
PROJECT |= {"benchmarks", "tests", "zenoh_swarm"}
"""Top-level packages of the project, none of which the client may import."""
FOREIGN_ID = 2


# --- the client is foreign -------------------------------------------------------------------


def test_the_client_imports_only_zenoh_msgpack_and_the_standard_library():
    tree = ast.parse(CLIENT.read_text(encoding="utf-8"))
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"a relative import: from {'.' * node.level}{node.module}"
            imported.add(node.module.split(".")[0])
        elif isinstance(node, ast.Name | ast.Attribute):
            name = node.id if isinstance(node, ast.Name) else node.attr
            assert name not in ("__import__", "import_module"), "the client imports dynamically"
    assert {"zenoh", "msgpack"} <= imported
    assert not imported & PROJECT
    others = imported - {"zenoh", "msgpack", "__future__"} - set(sys.stdlib_module_names)
    assert not others, f"neither zenoh, msgpack nor the standard library: {others}"


def test_the_clients_zenoh_config_is_the_docs_minimal_one():
    blocks = re.findall(r"^```json5\n(.*?)^```", DOC, re.S | re.M)
    assert len(blocks) == 1, "PROTOCOL.md should hold one JSON5 config"
    assert blocks[0].strip() == foreign.ZENOH_CONFIG.strip()
    ours = zenoh.Config.from_json5(foreign.zenoh_config_json5("tcp/127.0.0.1:1"))
    for key, value in {
        "mode": "peer",
        "scouting/multicast/enabled": False,
        "scouting/gossip/autoconnect": {"router": [], "peer": ["router"], "client": ["router"]},
        "listen/endpoints": ["tcp/127.0.0.1:0"],
        "connect/endpoints": ["tcp/127.0.0.1:1"],
    }.items():
        assert json.loads(ours.get_json(key)) == value, key


# --- the docs' encoders, the client's and the project's ----------------------------------------


def worked_examples() -> list[dict]:
    """The rows of PROTOCOL.md's worked encoder examples, their cells parsed."""
    section = DOC.split("## State encoders\n", 1)[1].split("\n## ", 1)[0]
    rows = []
    for line in section.splitlines():
        if not line.startswith("| `") or "` | `[" not in line:
            continue  # the examples' rows only: encoder, then the IR kinds
        cells = [c.strip().strip("`") for c in line.strip().strip("|").split(" | ")]
        name, kinds, dists, pose, goal, heard, digits, state, _how = cells
        rows.append(
            {
                "encoder": name,
                "ir_kind": ast.literal_eval(kinds),
                "ir_dist": ast.literal_eval(dists),
                "pose": ast.literal_eval(pose),
                "goal": ast.literal_eval(goal),
                "heard": ast.literal_eval(heard),
                "digits": ast.literal_eval(digits),
                "state": int(state),
            }
        )
    return rows


def project_obs(kinds, dists, pose, goal, peers=()) -> Obs:
    return Obs(0, 0, 0, *pose, *goal, tuple(kinds), tuple(dists), tuple(peers))


def client_obs(obs: Obs) -> foreign.Obs:
    return foreign.Obs(*dataclasses.astuple(obs))


def client_encoder(name: str, scenario) -> foreign.Encoder:
    return foreign.Encoder(
        name, dataclasses.asdict(scenario.robot), dataclasses.asdict(scenario.learning)
    )


def test_the_docs_worked_examples_are_what_the_project_and_the_client_compute():
    scenario = load_scenario(CROSSING)
    examples = worked_examples()
    assert {e["encoder"] for e in examples} == set(ENCODERS), "an example of every encoder"
    for e in examples:
        obs = project_obs(e["ir_kind"], e["ir_dist"], e["pose"], e["goal"])
        heard = [(r + 10, 0, *m) for r, m in enumerate(e["heard"])]
        theirs = ENCODERS[e["encoder"]](scenario)
        mine = client_encoder(e["encoder"], scenario)
        assert theirs.n_states == mine.n_states
        assert theirs.digits(obs, {m[0]: Motion(*m) for m in heard}) == e["digits"], e
        assert theirs.encode(obs, {m[0]: Motion(*m) for m in heard}) == e["state"], e
        assert mine.digits(client_obs(obs), [foreign.Motion(*m) for m in heard]) == e["digits"]
        assert mine.state(client_obs(obs), [foreign.Motion(*m) for m in heard]) == e["state"], e
    # the table of n_states in the docs
    table = DOC.split("**Sector digits.**", 1)[1].split("**Goal bearing.**", 1)[0]
    for name, make in ENCODERS.items():
        row = re.search(rf"^\| `{name}` \| (\d) \|.*\| ([\d,]+) \|$", table, re.M)
        assert row, f"no row for {name}"
        assert int(row.group(2).replace(",", "")) == make(scenario).n_states


def random_observation(rng: random.Random) -> tuple[Obs, list[tuple]]:
    """An observation of five sectors and up to four neighbours' broadcasts, with the edge cases
    the numbering turns on: free space, distances on the near threshold, goals dead ahead,
    neighbours moving in parallel."""
    kinds = [0] * 5 if rng.random() < 0.2 else [rng.randrange(3) for _ in range(5)]
    dists = [0.5 if k == 0 else rng.choice([0.25, rng.uniform(0.0, 0.5)]) for k in kinds]
    x, y = rng.uniform(0.2, 2.8), rng.uniform(0.2, 2.8)
    heading = rng.choice([0.0, math.pi / 2, rng.uniform(-math.pi, math.pi)])
    speed = rng.choice([0.0, 0.25, rng.uniform(0.0, 0.5)])
    if rng.random() < 0.2:  # straight ahead
        goal = (x + math.cos(heading), y + math.sin(heading))
    else:
        goal = (rng.uniform(0.0, 3.0), rng.uniform(0.0, 3.0))
    heard = []
    for r in range(rng.randrange(5)):
        if rng.random() < 0.3:  # in parallel: closing rate 0
            mh, ms = heading, speed
        else:
            mh, ms = rng.uniform(-math.pi, math.pi), rng.uniform(0.0, 0.5)
        heard.append((r + 10, 0, x + rng.uniform(-0.7, 0.7), y + rng.uniform(-0.7, 0.7), mh, ms))
    return project_obs(kinds, dists, (x, y, heading, speed), goal), heard


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_the_clients_encoders_number_states_as_the_project_does(name):
    scenario = load_scenario(CROSSING)
    theirs = ENCODERS[name](scenario)
    mine = client_encoder(name, scenario)
    rng = random.Random(name)
    seen = set()
    for _ in range(2000):
        obs, heard = random_observation(rng)
        state = theirs.encode(obs, {m[0]: Motion(*m) for m in heard})
        assert mine.state(client_obs(obs), [foreign.Motion(*m) for m in heard]) == state, obs
        if name == "tiles":
            assert mine.tile_rows(state) == theirs.active(state).tolist(), obs
        seen.add(state)
    assert len(seen) > min(theirs.n_states, 2000) / 4  # the observations cover the numbering


# --- decisions, transitions and rewards --------------------------------------------------------


def observation_stream(rng: np.random.Generator, episodes: int):
    """Episodes as a world sends them: a RUNNING Obs per tick, then a final one."""
    tick = 0
    for episode in range(episodes):
        x, y, heading = (*rng.uniform(0.5, 2.5, 2).tolist(), float(rng.uniform(-3, 3)))
        goal = tuple(rng.uniform(0.5, 2.5, 2).tolist())
        length = int(rng.integers(2, 40))
        for i in range(length):
            status = int(rng.choice([1, 2, 3])) if i == length - 1 else 0
            kinds = [0] * 5 if rng.random() < 0.4 else rng.integers(0, 3, 5).tolist()
            dists = [0.5 if k == 0 else float(rng.uniform(0.05, 0.5)) for k in kinds]
            speed = 0.0 if i == 0 else float(rng.uniform(0.0, 0.5))
            yield Obs(tick, episode, status, x, y, heading, speed, *goal, tuple(kinds), tuple(dists), ())  # fmt: skip
            tick += 1
            x, y = (v + float(rng.uniform(-0.03, 0.03)) for v in (x, y))
            heading = math.remainder(heading + float(rng.uniform(-0.3, 0.3)), math.tau)


@pytest.mark.parametrize(
    "learning",
    [
        {},  # what crossing3 ships: kind, 6 ticks a decision, Ignore in free space
        # the paper's method
        {
            "encoder": "paper",
            "action_ticks": 1,
            "free_space": "learn",
            "alpha_schedule": "constant",
        },
        {
            "encoder": "kind_side",
            "action_ticks": 3,
            "merge": "td_delta",
            "alpha_schedule": "constant",  # the visit-count schedule takes the server's merge
            "reward_away": -0.3,
        },
    ],
    ids=["shipped", "paper", "td_delta"],
)
def test_the_client_makes_the_project_robots_decisions_and_transitions(learning):
    """Greedy (epsilon 0), so both decide on their replicas alone: the same commands, the same
    transitions (one per decision, its reward from the distances at its two ends), the same
    TD deltas, and in the end the same replica."""
    scenario = load_scenario(CROSSING).replace(learning={**learning, "epsilon": 0.0})
    theirs = Learner(scenario, FOREIGN_ID, np.random.default_rng(0))
    mine = foreign.Brain(scenario.to_dict(drawn=True), random.Random(0))
    transitions = 0
    for obs in observation_stream(np.random.default_rng(len(learning)), episodes=60):
        if obs.tick == 500:  # the world's token vanished and came back
            theirs.world_lost()
            mine.forget()
        cmd, t = theirs.step(obs, {})
        action, speed, turn, t2, delta = mine.step(client_obs(obs))
        assert (action, speed, turn) == (cmd.action, cmd.speed, cmd.turn_rate), obs
        assert (t2 and tuple(t2)) == t, obs
        if learning.get("merge") == "td_delta" and t is not None:
            assert delta == theirs.batch_deltas[-1]
        transitions += t is not None
    assert transitions == len(theirs.batch) > 100
    assert np.array_equal(theirs.replica, np.array(mine.q))
    assert mine.episodes == theirs.stats.episodes


def test_the_clients_exploration_decays_as_the_project_robots():
    scenario = load_scenario(CROSSING).replace(learning={"epsilon": 0.5, "epsilon_final": 0.05})
    theirs = Learner(scenario, 0, np.random.default_rng(0))
    mine = foreign.Brain(scenario.to_dict(drawn=True), random.Random(0))
    for episodes in (1, 2, 100, 450, 451, 1000):
        theirs.stats.episodes = mine.episodes = episodes
        assert mine.epsilon == theirs.epsilon


# --- in a swarm ----------------------------------------------------------------------------------


def fields(sample: zenoh.Sample) -> list:
    """A message's fields (after the schema version and the kind), read with msgpack alone."""
    return msgpack.unpackb(sample.payload.to_bytes(), raw=False)[2:]


class Watch:
    """What the test sees of the running swarm, on the keys PROTOCOL.md names: the world's
    ticks, the foreign robot's sequence numbers in its Updates and their acknowledgements in the
    Deltas, the Q service's token. Every wait is on these events, with a deadline."""

    def __init__(self, session: zenoh.Session, root: str) -> None:
        self.events: queue.SimpleQueue = queue.SimpleQueue()
        self.tick, self.seq, self.ack, self.qserver = -1, 0, 0, False
        put = self.events.put

        def on_delta(sample: zenoh.Sample) -> None:
            acks = fields(sample)[7]  # Delta: table, base_version, version, tick, 3 columns, acks
            put(("ack", max((s for r, s in acks if r == FOREIGN_ID), default=0)))

        self.decls = [
            session.declare_subscriber(f"{root}/world/tick", lambda s: put(("tick", fields(s)[0]))),
            session.declare_subscriber(f"{root}/q/delta/shared", on_delta),
            session.declare_subscriber(
                f"{root}/q/update/{FOREIGN_ID}", lambda s: put(("seq", fields(s)[1]))
            ),
            session.liveliness().declare_subscriber(
                f"{root}/alive/qserver",
                lambda s: put(("qserver", s.kind == zenoh.SampleKind.PUT)),
                history=True,
            ),
        ]

    def until(self, holds, what: str, timeout: float = 60.0) -> None:
        deadline = time.monotonic() + timeout
        while not holds(self):
            try:
                kind, value = self.events.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                pytest.fail(f"no {what} within {timeout:g} s (tick {self.tick}, ack {self.ack})")
            if kind == "tick":
                self.tick = max(self.tick, value)
            elif kind == "ack":
                self.ack = max(self.ack, value)
            elif kind == "seq":
                self.seq = max(self.seq, value)
            else:
                self.qserver = value

    def close(self) -> None:
        for d in self.decls:
            d.undeclare()


def start_foreign(procs: Procs, tmp_path: Path, endpoint: str, out: Path) -> subprocess.Popen:
    """The client as robot 2: a fresh interpreter in isolated mode, outside the project's tree,
    in its own process group (which the procs fixture kills if the test fails)."""
    log = (tmp_path / "foreign.out").open("wb")
    p = subprocess.Popen(
        [sys.executable, "-I", str(CLIENT), str(FOREIGN_ID), "--swarm", procs.swarm,
         "--connect", endpoint, "--out", str(out)],
        cwd=tmp_path, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
        start_new_session=True,
    )  # fmt: skip
    log.close()
    procs.started.append(p)
    return p


def stop(p: subprocess.Popen, name: str, timeout: float = 30.0) -> None:
    p.send_signal(signal.SIGTERM)
    assert p.wait(timeout=timeout) == 0, f"{name} exited with {p.returncode}"


@pytest.mark.integration
def test_a_foreign_robot_learns_beside_the_project_robots_across_a_qserver_restart(procs, tmp_path):
    endpoint = free_endpoint()
    run = tmp_path / "run"
    common = ["--swarm", procs.swarm, "--connect", endpoint, "--run-dir", str(run)]
    router = procs.start("router", "--swarm", procs.swarm, "--listen", endpoint)
    wait_for_router(endpoint)
    out = tmp_path / "foreign.json"
    with observer(endpoint) as session:
        watch = Watch(session, f"swarm/{procs.swarm}")
        try:
            # no tick limit: the test stops the world once it has seen what it waits for
            world = procs.start("world", CROSSING, "--ticks", "0", *common, log=tmp_path / "w.out")
            q = procs.start("qserver", *common, log=tmp_path / "q1.out")
            robots = [procs.start("robot", str(i), *common, log=tmp_path / f"r{i}.out") for i in (0, 1)]  # fmt: skip
            client = start_foreign(procs, tmp_path, endpoint, out)

            # A checkpoint holds some of the foreign robot's batches; a few ticks later the Q
            # service dies with batches applied after it, and batches still coming.
            watch.until(lambda w: w.ack >= 3, "acknowledgement of the foreign robot's batches", 90)
            kill_at = watch.tick + 20
            watch.until(lambda w: w.tick >= kill_at, f"tick {kill_at}")
            os.killpg(q.pid, signal.SIGKILL)
            assert q.wait(timeout=30) == -signal.SIGKILL
            watch.until(lambda w: not w.qserver, "end of the Q service's token")
            acked_before, numbered = watch.ack, watch.seq
            alone_until = watch.tick + 60
            watch.until(
                lambda w: w.tick >= alone_until and w.seq >= numbered + 3,
                "batches of the foreign robot while the Q service is away",
            )

            # The same run directory: it resumes from its checkpoint, robots resend the rest.
            q = procs.start("qserver", *common, log=tmp_path / "q2.out")
            watch.until(lambda w: w.qserver, "the restarted Q service's token")
            back_at = watch.tick
            watch.until(lambda w: w.ack > acked_before and w.tick >= back_at + 150, "resends acknowledged")  # fmt: skip

            stop(world, "world")
            last = {"robot 0": robots[0], "robot 1": robots[1], "foreign robot": client}
            for p in last.values():  # together: each waits for its acknowledgements
                p.send_signal(signal.SIGTERM)
            for name, p in last.items():
                assert p.wait(timeout=30) == 0, f"{name} exited with {p.returncode}"
            stop(q, "qserver")
        finally:
            watch.close()
    stop(router, "router")

    mine = json.loads(out.read_text())
    qs = read_json(run / "qserver.json")
    print(f"\nforeign robot: {json.dumps({k: v for k, v in mine.items() if k not in ('batches', 'modules')})}")  # fmt: skip
    print(f"Q service, robot {FOREIGN_ID}: {qs['robots'][str(FOREIGN_ID)]}")
    assert not set(mine["modules"]) & PROJECT, "the client loaded a module of the project"
    assert "resumed from" in (run / "qserver.log").read_text()

    # its sequence numbers: 1, 2, 3, ... one per decision, in tick order, every one acknowledged
    seqs = [seq for seq, _, _ in mine["batches"]]
    ticks = [tick for _, tick, _ in mine["batches"]]
    assert seqs == list(range(1, mine["seq"] + 1)) and ticks == sorted(ticks)
    assert mine["sent"] == mine["seq"] > 20
    assert mine["unacked"] == 0 and mine["acked"] == mine["seq"]
    assert mine["resends"] >= 3, "it numbered 3 batches while the Q service was away"
    assert mine["rejected"] == 0 and mine["dropped_overflow"] == 0
    assert mine["n_states"] == 243 and mine["nonzero_entries"] > 0 and mine["episodes"] >= 1

    # the Q service applied each of its transitions once, refused none
    r2 = qs["robots"][str(FOREIGN_ID)]
    assert r2["updates_applied"] == mine["sent"], (r2, mine["sent"])
    assert r2["updates_received"] == r2["updates_applied"] + r2["duplicates"]
    assert r2["rejected"] == 0
    assert not [k for k in qs["rejected_by_sender"] if k.endswith(f"/{FOREIGN_ID}")]
    with (run / "qserver-batches.csv").open() as f:
        applied = [row for row in csv.DictReader(f) if row["robot"] == str(FOREIGN_ID)]
    assert {int(row["seq"]) for row in applied} == set(seqs)
    # a batch applied after the last checkpoint before the kill is applied again after it
    assert len(applied) >= len(seqs)

    # and the world took its commands; the project's robots kept their accounts too
    world_json = read_json(run / "world.json")
    assert not [k for k in world_json["rejected_by_sender"] if f"/robot/{FOREIGN_ID}/" in k]
    for i in (0, 1):
        r = read_json(run / f"robot-{i}.json")
        assert r["updates_sent"] == qs["robots"][str(i)]["updates_applied"] and r["unacked"] == 0
