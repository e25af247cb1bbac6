"""The running swarm with a dead robot, an absent Q service, in realtime mode and under Ctrl-C
(bad input: tests/test_fuzz.py)."""

from __future__ import annotations

import contextlib
import os
import signal

import pytest

from swarm.keys import Keys
from swarm.runtime import LOW_PRIORITY
from tests.helpers import (
    CROSSING,
    free_endpoint,
    observer,
    processes_of,
    read_json,
    start_realtime,
    start_up,
    wait_for_tick,
)

pytestmark = pytest.mark.integration


def nice_of_threads(p) -> set[int]:
    """The nice values of a process's threads (one that ends meanwhile is skipped)."""
    found = set()
    for t in p.threads():
        with contextlib.suppress(ProcessLookupError):
            found.add(os.getpriority(os.PRIO_PROCESS, t.id))
    return found


def test_a_killed_robot_is_marked_failed_and_the_swarm_goes_on(procs, tmp_path):
    endpoint = free_endpoint()
    launcher = start_realtime(procs, tmp_path, endpoint, ticks=500)
    with observer(endpoint) as s:
        wait_for_tick(s, Keys(procs.swarm), 20)
        running = processes_of(procs.swarm)
        # Realtime: every thread of every robot at the lowest priority, the world's as it was.
        roles = {p.pid: p.cmdline()[3] for p in running}
        nice = {p.pid: nice_of_threads(p) for p in running}
        base = os.getpriority(os.PRIO_PROCESS, 0)
        robots = [n for pid, n in nice.items() if roles[pid] == "robot"]
        assert len(robots) == 3 and all(n == {LOW_PRIORITY} for n in robots)
        assert [n for pid, n in nice.items() if roles[pid] == "world"] == [{base}]
        (victim,) = [p for p in running if p.cmdline()[3:5] == ["robot", "1"]]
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
    # every tick's lateness against its schedule, the late ones among them
    late, w = s["world"]["tick_lateness_ms"], s["world"]
    assert late["n"] == 100 and late["p99"] >= late["p50"] > 0 and late["max"] > 0
    assert (late["max"] > 0.1 * 50) >= (w["late_ticks"] > 0)  # 50 ms: the default tick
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
