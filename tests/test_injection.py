"""Fault injection: the link stage and schedules as pure code, then `swarm inject` and
`--faults` on real swarms (real signals, real zenoh)."""

from __future__ import annotations

import csv
import threading

import numpy as np
import pytest

from launch.injector import load_schedule
from swarm.config import ConfigError
from swarm.faults import Delayer, FaultError, LinkFaults, check_fault, make_fault
from swarm.keys import Keys
from tests.helpers import (
    CROSSING,
    SCENARIOS,
    free_endpoint,
    observer,
    processes_of,
    read_json,
    start_realtime,
    start_up,
    wait_for_tick,
)

# --- the link stage ----------------------------------------------------------------------------


def test_link_faults_combine_and_heal():
    f = LinkFaults(seed=1)
    f.apply(make_fault("latency", "robot:0", ("cmd",), delay_ms=50, jitter_ms=10))
    f.apply(make_fault("loss", "robot:0", ("cmd", "q"), loss=0.25))
    assert f.describe() == "cmd: 50±10 ms, loss 0.25; q: 0±0 ms, loss 0.25"
    f.apply(make_fault("partition", "robot:0", peer="world"))
    assert f.faults["obs"].loss == 1.0 and f.faults["cmd"].loss == 1.0
    assert f.faults["cmd"].delay_ms == 50
    f.apply(make_fault("heal", "robot:0"))
    assert f.faults == {} and f.fate("cmd", "k") == 0.0


def test_fates_depend_only_on_seed_key_and_number():
    def fates(seed):
        f = LinkFaults(seed)
        f.apply(make_fault("loss", "robot:0", ("q",), loss=0.3))
        f.apply(make_fault("latency", "robot:0", ("q",), delay_ms=20, jitter_ms=5))
        return [f.fate("q", "a") for _ in range(2000)]

    a, b = fates(3), fates(3)
    assert a == b and a != fates(4)
    lost = sum(x is None for x in a) / len(a)
    assert 0.25 < lost < 0.35
    delays = [x for x in a if x is not None]
    assert min(delays) >= 0.015 and max(delays) <= 0.025


def test_an_undroppable_message_is_only_delayed():
    f = LinkFaults(0)
    f.apply(make_fault("loss", "robot:0", ("q",), loss=1.0))
    assert all(f.fate("q", "k", droppable=False) == 0.0 for _ in range(100))
    assert all(f.fate("q", "k") is None for _ in range(100))
    assert f.dropped["q"] == 100


def test_the_delayer_runs_in_due_order_and_discards_at_close():
    d = Delayer()
    out: list[int] = []
    done = threading.Event()
    d.later(0.04, lambda: (out.append(2), done.set()))
    d.later(0.01, lambda: out.append(1))
    d.later(60.0, lambda: out.append(3))
    assert done.wait(5.0)
    d.close()
    assert out == [1, 2] and d.discarded == 1


@pytest.mark.parametrize(
    ("kwargs", "n_robots", "says"),
    [
        ({"action": "explode", "target": "robot:0"}, 3, "action 'explode'"),
        ({"action": "kill", "target": "robot:x"}, 3, "robot:<id>"),
        ({"action": "kill", "target": "robot:7"}, 3, "no such robot"),
        ({"action": "kill", "target": "robot:²"}, 3, "robot:<id>"),
        ({"action": "kill", "target": "robot:01"}, 3, "robot:<id>"),
        ({"action": "latency", "target": "robot:0", "delay_ms": -5}, 3, "--ms -5"),
        ({"action": "latency", "target": "robot:0", "jitter_ms": -1}, 3, "--jitter -1"),
        ({"action": "loss", "target": "robot:0", "loss": 1.5}, 3, "--p 1.5"),
        ({"action": "loss", "target": "qserver", "loss": 0.5}, 3, "not qserver"),
        ({"action": "partition", "target": "robot:0", "peer": "moon"}, 3, "--from 'moon'"),
        ({"action": "latency", "target": "robot:0", "links": ("wifi",)}, 3, "link 'wifi'"),
    ],
)
def test_bad_faults_are_refused_with_what_is_wrong(kwargs, n_robots, says):
    with pytest.raises(FaultError, match=says.replace("(", r"\(")):
        check_fault(make_fault(**kwargs), n_robots)


def test_bad_schedules_name_the_entry_and_field(tmp_path):
    path = tmp_path / "f.toml"
    cases = {
        '[[fault]]\naction = "kill"\ntarget = "robot:0"\n': "exactly one of at",
        '[[fault]]\nat = -1\naction = "kill"\ntarget = "robot:0"\n': "fault[0].at",
        '[[fault]]\nat = 5\naction = "kill"\ntarget = "robot:0"\nspeed = 3\n': "'speed'",
        '[[fault]]\nat = 5\naction = "kill"\ntarget = "robot:0"\n'
        '[[fault]]\nat = 6\naction = "kill"\ntarget = "robot:9"\n': "fault[1]: target",
        "[[fault]\n": "not valid TOML",
    }
    for text, says in cases.items():
        path.write_text(text)
        with pytest.raises(ConfigError, match=says.replace("[", r"\[").replace("]", r"\]")):
            load_schedule(path, 3)
    path.write_text('[[fault]]\nat_s = 2\naction = "loss"\ntarget = "robot:1"\nlink = "q"\n')
    (entry,) = load_schedule(path, 3)
    assert entry.at_s == 2.0 and entry.fault.loss == 1.0 and entry.fault.links == ("q",)


def test_the_shipped_fault_schedules_load():
    paths = sorted((SCENARIOS.parent / "faults").glob("*.toml"))
    assert paths
    for path in paths:
        assert load_schedule(path, 3)


# --- on a running swarm ------------------------------------------------------------------------

SCHEDULE = """
[[fault]]
at = 20
action = "latency"
target = "robot:1"
link = "cmd"
ms = 15
[[fault]]
at = 30
action = "loss"
target = "robot:0"
link = "q"
p = 0.5
[[fault]]
at = 60
action = "kill"
target = "robot:2"
"""


def assert_balanced(summary):
    """For every robot: sent = applied + counted drops, and nothing left unacknowledged."""
    per_robot = summary["qserver"]["per_robot"]
    for rid, r in summary["robots"].items():
        applied = per_robot.get(rid, {}).get("updates_applied", 0)
        assert r["updates_sent"] == applied + r["updates_dropped"], rid
        assert r["dropped_overflow"] == 0, rid
        if r["exit_code"] == 0:  # a killed robot's last counters may predate its last acks
            assert r["unacked"] == 0, rid
    assert summary["qserver"]["duplicates"] == 0


def assert_only_robot_1_held_back_commands(summary):
    """Robot 1's latency fault held back its commands, and no other robot's (by the robots'
    own counts: how much later the others' commands come depends on the machine's load)."""
    delayed = {r: s.get("delayed_by_link", {}).get("cmd", 0) for r, s in summary["robots"].items()}
    assert delayed.pop("1") > 0 and set(delayed.values()) == {0}, delayed


@pytest.mark.integration
def test_a_fault_schedule_replays_identically_in_lockstep(procs, tmp_path):
    schedule = tmp_path / "faults.toml"
    schedule.write_text(SCHEDULE)
    runs = []
    for name in ("a", "b"):
        run = tmp_path / name
        result = procs.run(
            "up", CROSSING, "--ticks", "150", "--seed", "5", "--faults", str(schedule),
            "--swarm", procs.swarm, "--listen", free_endpoint(), "--run-dir", str(run), "--quiet",
        )  # fmt: skip
        assert result.returncode == 0, result.stderr
        runs.append(run)
    sums = [read_json(r / "summary.json") for r in runs]
    for s in sums:
        assert_balanced(s)
        assert s["world"]["holds"] == 3 and s["world"]["failures"] == 1
        assert s["robots"]["0"]["updates_dropped"] > 0
        assert s["robots"]["2"]["exit_code"] == -9
    ticks = [
        [line.split(",")[1] for line in (r / "faults.csv").read_text().splitlines()[1:]]
        for r in runs
    ]
    assert ticks[0] == ticks[1] == ["20", "30", "60"]
    with np.load(runs[0] / "qtable.npz") as a, np.load(runs[1] / "qtable.npz") as b:
        assert np.array_equal(a["values"], b["values"])
    assert (runs[0] / "episodes.csv").read_text() == (runs[1] / "episodes.csv").read_text()
    lat = sums[0]["world"]["command_latency_ms"]
    assert lat["1"]["p50"] >= 15  # robot 1's commands are held back 15 ms from tick 20
    assert_only_robot_1_held_back_commands(sums[0])


QSERVER_RESTART = """
[[fault]]
at = 40
action = "kill"
target = "qserver"
[[fault]]
at = 41
action = "restart"
target = "qserver"
"""


@pytest.mark.integration
def test_batches_a_restarted_q_service_applies_again_count_once_per_episode(procs, tmp_path):
    """The Q service is killed before its first checkpoint (none within the run), so the batches
    its first life applied are resent and applied again: qserver-batches.csv lists them twice,
    episode-staleness.csv once, as the service's own counters do. The world is held at the
    restart until the new Q service serves, so it applies every batch however slowly it starts
    (on a loaded host the world used to finish first)."""
    schedule = tmp_path / "faults.toml"
    schedule.write_text(QSERVER_RESTART)
    run = tmp_path / "run"
    result = procs.run(
        "up", CROSSING, "--ticks", "400", "--faults", str(schedule),
        "--set", "learning.checkpoint_s=600", "--swarm", procs.swarm,
        "--listen", free_endpoint(), "--run-dir", str(run), "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    # The restart does not wait for a merge that the dead Q service cannot make.
    assert "has not merged the tick before" not in result.stderr
    summary = read_json(run / "summary.json")
    sent = sum(r["updates_sent"] for r in summary["robots"].values())
    assert sent == summary["qserver"]["updates_applied"] > 0
    with (run / "qserver-batches.csv").open() as f:
        batches = [(r["robot"], r["seq"]) for r in csv.DictReader(f)]
    again = {b for b in batches if batches.count(b) > 1}
    assert {robot for robot, _ in again} == {"0", "1", "2"}  # the first life's batches, again
    with (run / "episode-staleness.csv").open() as f:
        stale = list(csv.DictReader(f))
    for robot, counters in summary["qserver"]["per_robot"].items():
        mine = [r for r in stale if r["robot"] == robot]
        assert sum(int(r["transitions"]) for r in mine) == counters["updates_applied"]
        assert max(int(r["staleness_max"]) for r in mine) == max(map(int, counters["staleness"]))


@pytest.mark.integration
def test_live_injection_delays_one_robot_and_restarts_another(procs, tmp_path):
    endpoint = free_endpoint()
    launcher = start_realtime(procs, tmp_path, endpoint, ticks=500)
    z = ("--swarm", procs.swarm, "--connect", endpoint)
    keys = Keys(procs.swarm)
    with observer(endpoint) as s:
        wait_for_tick(s, keys, 20)
        bad = procs.run("inject", "kill", "robot:7", *z)
        assert bad.returncode == 1 and "no such robot" in bad.stderr
        bad = procs.run("inject", "latency", "robot:1", "--ms", "-5", *z)
        assert bad.returncode == 2 and "--ms -5" in bad.stderr
        bad = procs.run("inject", "loss", "robot:1", "--p", "1.5", *z)
        assert bad.returncode == 2 and "--p 1.5" in bad.stderr
        ok = procs.run("inject", "latency", "robot:1", "--ms", "60", "--link", "cmd", *z)
        assert ok.returncode == 0 and "cmd: 60" in ok.stdout, ok.stderr
        assert procs.run("inject", "kill", "robot:2", *z).returncode == 0
        wait_for_tick(s, keys, 200)
        ok = procs.run("inject", "restart", "robot:2", *z)
        assert ok.returncode == 0 and "restarted" in ok.stdout, ok.stderr
    assert launcher.wait(timeout=120) == 0, (tmp_path / "up.out").read_text()
    summary = read_json(tmp_path / "summary.json")
    assert_balanced(summary)
    r2 = summary["robots"]["2"]
    assert r2["restarts"] == 1 and r2["exit_code"] == 0
    lat = summary["world"]["command_latency_ms"]
    assert lat["1"]["p50"] >= 60  # robot 1's commands are held back 60 ms for most of the run
    assert_only_robot_1_held_back_commands(summary)
    log = (tmp_path / "faults.csv").read_text()
    assert "latency robot:1" in log and "kill robot:2" in log and "restart robot:2" in log
    assert "refused: target robot:7" in log


@pytest.mark.integration
def test_a_killed_world_is_waited_for_and_a_restarted_one_resumes_the_swarm(procs, tmp_path):
    endpoint = free_endpoint()
    launcher = start_up(procs, tmp_path, endpoint, ticks=1500)
    z = ("--swarm", procs.swarm, "--connect", endpoint)
    keys = Keys(procs.swarm)
    with observer(endpoint) as s:
        wait_for_tick(s, keys, 60)
        assert procs.run("inject", "kill", "world", *z).returncode == 0
        robots = [p for p in processes_of(procs.swarm) if "robot" in p.cmdline()]
        assert len(robots) == 3  # waiting, not gone
        assert procs.run("inject", "restart", "world", *z).returncode == 0
        wait_for_tick(s, keys, 1550)  # the new world goes on after the ticks already merged
    assert launcher.wait(timeout=120) == 0, (tmp_path / "up.out").read_text()
    summary = read_json(tmp_path / "summary.json")
    assert_balanced(summary)
    assert summary["world"]["ticks"] == 1500  # the restarted world's own count
    assert all(r["exit_code"] == 0 for r in summary["robots"].values())


@pytest.mark.integration
def test_a_dead_router_is_restarted_and_the_swarm_goes_on(procs, tmp_path):
    endpoint = free_endpoint()
    launcher = start_realtime(procs, tmp_path, endpoint, ticks=400)
    keys = Keys(procs.swarm)
    with observer(endpoint) as s:
        wait_for_tick(s, keys, 50)
        (router,) = [p for p in processes_of(procs.swarm) if "router" in p.cmdline()]
        router.kill()
        wait_for_tick(s, keys, 300)
    assert launcher.wait(timeout=120) == 0, (tmp_path / "up.out").read_text()
    summary = read_json(tmp_path / "summary.json")
    assert summary["router"]["pid"] != router.pid and summary["router"]["exit_code"] == 0
    assert "restarting it" in (tmp_path / "up.out").read_text()
    assert_balanced(summary)
