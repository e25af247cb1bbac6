"""The running swarm under bad input, a dead robot, an absent Q service, and in realtime mode."""

from __future__ import annotations

import math
import queue
import signal

import msgpack
import numpy as np
import pytest

from swarm.protocol import SCHEMA_VERSION, Cmd, Keys, Kind, Obs, Tick, Update, decode, encode
from swarm.transport import ZenohArgs, open_session
from tests.conftest import SCENARIOS, free_endpoint, processes_of, read_json

pytestmark = pytest.mark.integration
CROSSING = str(SCENARIOS / "crossing3.toml")


def start_up(procs, run_dir, endpoint, ticks):
    """`swarm up` of the crossing in the background, logging to run_dir/up.out."""
    return procs.start(
        "up", CROSSING, "--ticks", str(ticks), "--swarm", procs.swarm, "--listen", endpoint,
        "--run-dir", str(run_dir), "--quiet", log=run_dir / "up.out",
    )  # fmt: skip


def observer(endpoint):
    return open_session(ZenohArgs("peer", (endpoint,), ("tcp/127.0.0.1:0",), connect_timeout_s=30))


def wait_for_tick(session, keys, tick, timeout=60.0):
    """Block until the world announces `tick` (an event, with a deadline)."""
    q: queue.SimpleQueue = queue.SimpleQueue()
    sub = session.declare_subscriber(
        keys.tick, lambda s: q.put(decode(s.payload.to_bytes(), Tick).tick)
    )
    try:
        while True:
            if q.get(timeout=timeout) >= tick:
                return
    finally:
        sub.undeclare()


def test_garbage_on_every_key_is_dropped_and_counted_while_learning_goes_on(procs, tmp_path):
    endpoint = free_endpoint()
    launcher = start_up(procs, tmp_path, endpoint, ticks=600)
    keys = Keys(procs.swarm)
    bad_cmds = [
        b"\x00\xff garbage",
        msgpack.packb([SCHEMA_VERSION + 5, int(Kind.CMD), 0, 1, 0, 0.5, 0.0]),
        msgpack.packb([SCHEMA_VERSION, int(Kind.CMD), 0, 1, 0, math.nan, 0.0]),
        msgpack.packb({"robot": 0}),
        encode(Cmd(1, 1, 0, 0.5, 0.0)),  # robot 1's command on robot 0's key
    ]
    bad_updates = [
        b"not msgpack at all \xc1",
        msgpack.packb(
            [SCHEMA_VERSION, int(Kind.UPDATE), 0, 1, 1, 0, [[1, 2, math.inf, 3, False]], []]
        ),
        encode(Update.of(0, 10**6, 1, 0, ((10**4, 0, 0.0, 1, False),))),  # state out of range
        encode(Update.of(0, 10**6, 1, 0, ((1, 7, 0.0, 1, False),))),  # action out of range
        encode(Update.of(1, 10**6, 1, 0, ((1, 1, 0.0, 1, False),))),  # robot 1 on robot 0's key
        encode(Update.of(0, 10**6, 1, 0, ((1, 1, 50.0, 1, False),))),  # reward out of bounds
    ]
    bad_robot_inputs = [b"\x93\x01\x01", msgpack.packb([SCHEMA_VERSION, int(Kind.OBS), "x"])]
    bad_obs = [encode(Obs(10**9, 0, 0, 1.0, 1.0, 0.0, 0.0, 2.0, 2.0, (0,) * 7, (0.5,) * 7, ()))]
    bad_ticks = [b"\xc1", encode(Tick(10**12, 0, (0,))), encode(Tick(60, 0, (0, 99)))]
    with observer(endpoint) as s:
        wait_for_tick(s, keys, 50)
        for data in bad_cmds:
            s.put(keys.cmd(0), data)
        for data in bad_updates:
            s.put(keys.update(0), data)
        for data in bad_robot_inputs:
            s.put(keys.obs(0), data)
            s.put(keys.delta("shared"), data)
        for data in bad_obs:
            s.put(keys.obs(0), data)
        for data in bad_ticks:
            s.put(keys.tick, data)
    assert launcher.wait(timeout=180) == 0, (tmp_path / "up.out").read_text()
    summary = read_json(tmp_path / "summary.json")
    assert summary["world"]["rejected"] == len(bad_cmds)
    assert summary["world"]["rejected_by_sender"] == {keys.cmd(0): len(bad_cmds)}
    assert summary["qserver"]["rejected"] == len(bad_updates) + len(bad_ticks)
    assert summary["robots"]["0"]["rejected"] == 2 * len(bad_robot_inputs) + len(bad_obs)
    assert all(summary["robots"][r]["rejected"] == len(bad_robot_inputs) for r in ("1", "2"))
    sent = sum(r["updates_sent"] for r in summary["robots"].values())
    assert sent == summary["qserver"]["updates_applied"] and summary["world"]["ticks"] == 600
    with np.load(tmp_path / "qtable.npz") as z:
        values = z["values"]
    assert (
        np.all(np.isfinite(values))
        and values.min() >= -5 / (1 - 0.9)
        and values.max() <= 2 / (1 - 0.9)
    )
    log = (tmp_path / "world.log").read_text()
    assert log.count("dropped a message from") == 1  # rate-limited: once per sender


def test_a_killed_robot_is_marked_failed_and_the_swarm_goes_on(procs, tmp_path):
    endpoint = free_endpoint()
    launcher = start_up(procs, tmp_path, endpoint, ticks=500)
    with observer(endpoint) as s:
        wait_for_tick(s, Keys(procs.swarm), 20)
        (victim,) = [p for p in processes_of(procs.swarm) if p.cmdline()[3:5] == ["robot", "1"]]
        victim.send_signal(signal.SIGKILL)
    assert launcher.wait(timeout=180) == 1  # a process failed: the launcher says so
    summary = read_json(tmp_path / "summary.json")
    assert summary["world"]["failures"] == 1 and summary["world"]["ticks"] == 500
    assert summary["robots"]["1"]["exit_code"] == -signal.SIGKILL
    assert "robot-1 exited unexpectedly" in (tmp_path / "up.out").read_text()
    assert "robot 1 failed" in (tmp_path / "world.log").read_text()
    for r in ("0", "2"):
        assert summary["robots"][r]["ticks"] > 0 and summary["robots"][r]["unacked"] == 0


def test_robots_learn_without_the_q_service_and_resend_when_it_comes(procs, tmp_path):
    endpoint = free_endpoint()
    common = ["--swarm", procs.swarm, "--connect", endpoint, "--run-dir", str(tmp_path)]
    router = procs.start("router", "--swarm", procs.swarm, "--listen", endpoint)
    world = procs.start(
        "world",
        CROSSING,
        "--clock",
        "realtime",
        "--ticks",
        "160",
        *common,
        log=tmp_path / "world.out",
    )
    robots = [procs.start("robot", str(i), *common, log=tmp_path / f"r{i}.out") for i in range(3)]
    keys = Keys(procs.swarm)
    with observer(endpoint) as s:
        wait_for_tick(s, keys, 60)  # the robots have acted for 60 ticks with no Q service
        q = procs.start("qserver", *common, log=tmp_path / "q.out")
        assert world.wait(timeout=60) == 0
    for p in [*robots, q, router]:
        p.terminate()
        assert p.wait(timeout=30) == 0
    stats = [read_json(tmp_path / f"robot-{i}.json") for i in range(3)]
    qs = read_json(tmp_path / "qserver.json")
    sent = sum(r["updates_sent"] for r in stats)
    assert sent > 0 and sum(r["resends"] for r in stats) > 0
    # exactly once: a batch sent live just before its resend is dropped as a duplicate
    # (realtime batches, every learning.batch_ticks ticks)
    assert sent == qs["updates_applied"]
    assert qs["duplicates"] <= sum(r["resends"] for r in stats)
    assert all(r["unacked"] == 0 for r in stats)


def test_realtime_swarm_up_balances_its_accounts(procs, tmp_path):
    result = procs.run(
        "up",
        CROSSING,
        "--mode",
        "realtime",
        "--ticks",
        "100",
        *procs.own(tmp_path),
        "--quiet",
    )
    assert result.returncode == 0, result.stderr
    s = read_json(tmp_path / "summary.json")
    assert s["mode"] == "realtime" and s["world"]["ticks"] == 100
    sent = sum(r["updates_sent"] for r in s["robots"].values())
    assert sent > 0 and sent == s["qserver"]["updates_applied"]


def test_realtime_robots_send_their_batch_when_their_episode_ends(procs, tmp_path):
    """However long `learning.batch_ticks`, a robot's episode's transitions (its last one, the
    outcome, above all) go to the Q service when the episode ends for it, not at its next one."""
    result = procs.run(
        "up", CROSSING, "--mode", "realtime", "--ticks", "240",
        "--set", "clock.tick_s=0.02", "--set", "episode.max_ticks=60",
        "--set", "learning.batch_ticks=100000", *procs.own(tmp_path), "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    s = read_json(tmp_path / "summary.json")
    with (tmp_path / "qserver-batches.csv").open() as f:
        batches = [r.split(",") for r in f.read().splitlines()[1:]]
    for robot, r in s["robots"].items():
        finished = r["reached"] + r["collisions"] + r["timeouts"]
        sent = [b for b in batches if b[0] == robot]
        # one batch per finished episode, and the rest of the last one at the stop
        assert finished >= 3 and finished <= len(sent) <= finished + 1, (robot, finished, sent)
    sent = sum(r["updates_sent"] for r in s["robots"].values())
    assert sent == s["qserver"]["updates_applied"]


def test_ctrl_c_stops_the_whole_swarm_cleanly(procs, tmp_path):
    endpoint = free_endpoint()
    launcher = start_up(procs, tmp_path, endpoint, ticks=100000)
    with observer(endpoint) as s:
        wait_for_tick(s, Keys(procs.swarm), 30)
    launcher.send_signal(signal.SIGINT)
    assert launcher.wait(timeout=60) == 130
    summary = read_json(tmp_path / "summary.json")
    assert 30 <= summary["world"]["ticks"] < 100000
    assert all(summary[p]["exit_code"] == 0 for p in ("world", "qserver", "router"))
    assert all(r["exit_code"] == 0 and r["unacked"] == 0 for r in summary["robots"].values())
    sent = sum(r["updates_sent"] for r in summary["robots"].values())
    assert sent == summary["qserver"]["updates_applied"]
    assert processes_of(procs.swarm) == []
