"""The real swarm: separate OS processes, real zenoh sessions on loopback, real pymunk physics."""

from __future__ import annotations

import csv
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import psutil
import pytest

from swarm.transport import CONNECT_TIMEOUT_S
from tests.helpers import CROSSING, free_endpoint, read_json, wait_for_router

pytestmark = pytest.mark.integration
TICKS = "400"


def up(procs, run_dir, *extra, endpoint=None, timeout=240):
    return procs.run(
        "up",
        CROSSING,
        "--ticks",
        TICKS,
        "--swarm",
        procs.swarm,
        "--listen",
        endpoint or free_endpoint(),
        "--run-dir",
        str(run_dir),
        "--quiet",
        *extra,
        timeout=timeout,
    )


def assert_accounting(summary):
    robots = summary["robots"]
    sent = sum(r["updates_sent"] for r in robots.values())
    assert sent > 0
    assert sent == summary["qserver"]["updates_applied"] == summary["qserver"]["updates_received"]
    assert summary["qserver"]["duplicates"] == 0 and summary["qserver"]["rejected"] == 0
    assert all(r["unacked"] == 0 and r["dropped_overflow"] == 0 for r in robots.values())


@dataclass(frozen=True)
class Run:
    """One `swarm up` of the crossing, which the tests below read."""

    result: subprocess.CompletedProcess
    dir: Path
    summary: dict
    pids: set[int]
    """Every process of the swarm, by the summary."""
    alive: list[int]
    """Those still running right after `swarm up` exited (pids are not yet reused)."""


@pytest.fixture(scope="module")
def run(module_procs, tmp_path_factory) -> Run:
    run_dir = tmp_path_factory.mktemp("up")
    result = up(module_procs, run_dir)
    assert result.returncode == 0, result.stderr
    s = read_json(run_dir / "summary.json")
    pids = {
        s["world"]["pid"],
        s["qserver"]["pid"],
        s["router"]["pid"],
        *(r["pid"] for r in s["robots"].values()),
    }
    return Run(result, run_dir, s, pids, [p for p in pids if psutil.pid_exists(p)])


def test_swarm_up_prints_the_command_lines_to_run_by_hand(run):
    assert "swarm robot 2 " in run.result.stderr


def test_the_summary_reports_every_process(run):
    s = run.summary
    assert {"scenario", "mode", "seed", "world", "qserver", "robots"} <= set(s)
    assert {"pid", "ticks", "episodes", "late_commands"} <= set(s["world"])
    assert {
        "pid",
        "updates_received",
        "updates_applied",
        "duplicates",
        "rejected",
        "version",
        "nonzero_entries",
    } <= set(s["qserver"])
    assert set(s["robots"]) == {"0", "1", "2"}
    for r in s["robots"].values():
        assert {"pid", "ticks", "episodes", "reached", "collisions", "updates_sent"} <= set(r)


def test_every_part_is_a_process_of_its_own_and_none_outlives_the_run(run):
    assert len(run.pids) >= 6
    assert run.alive == []


def test_the_world_runs_every_tick_with_no_late_command(run):
    assert run.summary["world"]["ticks"] == int(TICKS)
    assert run.summary["world"]["late_commands"] == 0


def test_every_update_sent_is_applied_once(run):
    assert_accounting(run.summary)


def test_the_saved_table_is_the_one_the_q_service_learned(run):
    q = run.summary["qserver"]
    assert q["nonzero_entries"] > 0 and q["version"] > 0
    with np.load(run.dir / "qtable.npz") as z:
        assert np.count_nonzero(z["values"]) == q["nonzero_entries"]


def test_the_episode_log_has_its_header(run):
    assert (run.dir / "episodes.csv").read_text().startswith("episode,robot,outcome")


def test_episode_times_list_every_episode_in_order(run):
    with (run.dir / "episode-times.csv").open() as f:
        ends = list(csv.DictReader(f))
    assert len(ends) == run.summary["world"]["episodes"] > 0
    ticks, walls = [int(e["tick"]) for e in ends], [float(e["wall_s"]) for e in ends]
    assert ticks == sorted(ticks) and walls == sorted(walls) and ticks[-1] < int(TICKS)


def test_episode_staleness_holds_every_applied_transition_once(run):
    """Per robot and episode, the staleness of what the Q service applied."""
    with (run.dir / "episode-staleness.csv").open() as f:
        stale = list(csv.DictReader(f))
    for robot, counters in run.summary["qserver"]["per_robot"].items():
        mine = [r for r in stale if r["robot"] == robot]
        assert sum(int(r["transitions"]) for r in mine) == counters["updates_applied"] > 0
        hist = {int(k): v for k, v in counters["staleness"].items()}
        assert sum(float(r["staleness_mean"]) * int(r["transitions"]) for r in mine) == (
            pytest.approx(sum(k * v for k, v in hist.items()), abs=0.01 * len(mine))
        )
        assert max(int(r["staleness_max"]) for r in mine) == max(hist)


def test_a_robots_episode_log_has_a_row_per_finished_episode(run):
    r0 = run.summary["robots"]["0"]
    with (run.dir / "robot-0-episodes.csv").open() as f:
        mine = list(csv.DictReader(f))
    assert len(mine) == r0["reached"] + r0["collisions"] + r0["timeouts"]
    assert {
        "episode",
        "outcome",
        "ticks",
        "reward",
        "table_version",
        "decisions",
        "explored",
    } <= set(mine[0])


def test_independent_tables_learn_apart(procs, tmp_path):
    result = procs.run(
        "up", CROSSING, "--ticks", "300", "--set", 'learning.sharing="independent"',
        "--swarm", procs.swarm, "--listen", free_endpoint(), "--run-dir", str(tmp_path / "run"),
        "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    s = read_json(tmp_path / "run" / "summary.json")
    assert_accounting(s)
    per_robot = s["qserver"]["per_robot"]
    for rid, r in s["robots"].items():
        assert per_robot[rid]["updates_applied"] == r["updates_sent"]
        # Nobody else writes a robot's own table: it acts on the latest version, unless a
        # deadline passed under load (it acted without the table, or its batch came late).
        if r["stale_acts"] == 0 and s["qserver"]["late_batches"] == 0:
            assert set(per_robot[rid]["staleness"]) == {"0"}, (rid, per_robot[rid], r)
    with np.load(tmp_path / "run" / "qtable.npz") as z:
        assert sorted(z["ids"].tolist()) == [0, 1, 2]
        assert not np.array_equal(z["values"][0], z["values"][1])


def test_the_same_swarm_started_one_process_at_a_time(procs, tmp_path):
    endpoint = free_endpoint()
    common = ["--swarm", procs.swarm, "--connect", endpoint, "--run-dir", str(tmp_path)]
    router = procs.start(
        "router", "--swarm", procs.swarm, "--listen", endpoint, log=tmp_path / "router.out"
    )
    world = procs.start("world", CROSSING, "--ticks", TICKS, *common, log=tmp_path / "world.out")
    q = procs.start("qserver", *common, log=tmp_path / "q.out")
    robots = [procs.start("robot", str(i), *common, log=tmp_path / f"r{i}.out") for i in range(3)]
    assert world.wait(timeout=180) == 0
    for p in [*robots, q, router]:
        p.terminate()
        assert p.wait(timeout=20) == 0
    sent = sum(read_json(tmp_path / f"robot-{i}.json")["updates_sent"] for i in range(3))
    qs = read_json(tmp_path / "qserver.json")
    assert sent > 0 and sent == qs["updates_applied"]
    assert read_json(tmp_path / "world.json")["ticks"] == int(TICKS)


def differences(a, b, path=""):
    """The paths where two nested values differ, with both values (a readable failure)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return [
            d
            for k in sorted(set(a) | set(b))
            for d in differences(a.get(k), b.get(k), f"{path}/{k}")
        ]
    if isinstance(a, tuple | list) and isinstance(b, tuple | list) and len(a) == len(b):
        return [
            d
            for i, (x, y) in enumerate(zip(a, b, strict=False))
            for d in differences(x, y, f"{path}[{i}]")
        ]
    return [] if a == b else [f"{path}: {a!r} != {b!r}"]


def test_lockstep_runs_with_the_same_seed_are_identical(procs, tmp_path):
    """Also whether the robots are forked (the default) or each a new interpreter."""
    runs = []
    for name, how in (("a", ()), ("b", ("--exec-robots",))):
        result = up(procs, tmp_path / name, "--seed", "7", *how)
        assert result.returncode == 0, result.stderr
        runs.append(tmp_path / name)

    def comparable(run):
        s = read_json(run / "summary.json")
        drop = {
            "pid",
            "exit_code",
            "rejected_by_sender",
            "resends",
            "deltas_applied",
            "table_pulls",
            "run_s",
            "cpu_s",
            "cpu_run_s",
            "command_latency_ms",
            "incomplete_ticks",  # ticks merged at their deadline, e.g. the last one at exit
        }
        clean = lambda d: {k: v for k, v in d.items() if k not in drop}  # noqa: E731
        return clean(s["world"]), clean(s["qserver"]), {k: clean(v) for k, v in s["robots"].items()}

    a, b = comparable(runs[0]), comparable(runs[1])
    assert a == b, differences(a, b)
    with np.load(runs[0] / "qtable.npz") as a, np.load(runs[1] / "qtable.npz") as b:
        assert np.array_equal(a["values"], b["values"]) and np.count_nonzero(a["values"]) > 0
    assert (runs[0] / "episodes.csv").read_text() == (runs[1] / "episodes.csv").read_text()


def test_a_bad_scenario_fails_fast_and_starts_nothing(procs, tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(
        'name = "bad"\n[[robots]]\nstart = [1.0, 1.0]\ngoal = [2.0, 2.0]\n[learning]\ngamma = "high"\n'
    )
    result = procs.run(
        "up",
        str(bad),
        "--swarm",
        procs.swarm,
        "--listen",
        free_endpoint(),
        "--run-dir",
        str(tmp_path / "run"),
    )
    assert result.returncode == 2
    assert (
        str(bad) in result.stderr
        and "learning.gamma: expected a number, got 'high'" in result.stderr
    )
    assert not (tmp_path / "run").exists()


GIVES_UP_S = 60
"""Deadline for a process that cannot listen or connect to exit. It gives up at once (port in
use) or after its connect timeout (`CONNECT_TIMEOUT_S`, which its message names), never waits
for ever; how fast it does on a loaded machine is for no test to time."""


def test_port_in_use_and_unreachable_router_fail_and_say_why(procs, tmp_path):
    endpoint = free_endpoint()
    router = procs.start("router", "--swarm", procs.swarm, "--listen", endpoint)
    wait_for_router(endpoint)  # the first router holds the port
    result = procs.run("router", "--swarm", procs.swarm, "--listen", endpoint, timeout=GIVES_UP_S)
    assert result.returncode == 1 and "address already in use" in result.stderr
    unreachable = free_endpoint()
    result = procs.run(
        "robot", "0", "--swarm", procs.swarm, "--connect", unreachable, timeout=GIVES_UP_S
    )
    assert result.returncode == 1 and "cannot reach" in result.stderr
    assert f"cannot reach {unreachable} within {CONNECT_TIMEOUT_S:g} s" in result.stderr
    router.terminate()
    assert router.wait(timeout=10) == 0


def test_swarm_up_on_a_port_in_use_says_so_and_leaves_nothing(procs, tmp_path):
    endpoint = free_endpoint()
    router = procs.start("router", "--swarm", procs.swarm, "--listen", endpoint)
    wait_for_router(endpoint)
    result = up(procs, tmp_path, endpoint=endpoint, timeout=GIVES_UP_S)
    assert result.returncode == 1 and "address already in use" in result.stderr
    router.terminate()
    assert router.wait(timeout=10) == 0


def test_bad_cli_arguments_are_named(procs):
    result = procs.run("up", CROSSING, "--robots", "0", "--swarm", procs.swarm)
    assert result.returncode == 2 and "--robots" in result.stderr
    result = procs.run(
        "up", CROSSING, "--robots", "9", "--swarm", procs.swarm, "--listen", free_endpoint()
    )
    assert result.returncode == 2 and "--robots 9 asks for more robots than the 3" in result.stderr
    result = procs.run("robot", "0", "--swarm", "a/b")
    assert result.returncode != 0 and "not a valid swarm name" in result.stderr


def test_run_process_left_running_is_detected(procs):
    """The fixture itself: a process we start and leave is found (so the other tests can trust it)."""
    p = procs.start("router", "--swarm", procs.swarm, "--listen", free_endpoint())
    assert p.poll() is None
    left = procs.cleanup()
    assert p.pid in left
    assert p.wait(timeout=10) == -9 or p.returncode is not None
    procs.started.clear()


def test_eval_runs_the_frozen_table_greedily_and_sends_no_update(procs, tmp_path, run):
    table = run.dir / "qtable.npz"  # what the module's run learned
    result = procs.run(
        "eval", CROSSING, "--table", str(table), "--episodes", "5", "--swarm", procs.swarm,
        "--listen", free_endpoint(), "--run-dir", str(tmp_path / "eval"), "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    s = read_json(tmp_path / "eval" / "summary.json")
    ev = s["eval"]
    assert ev["episodes"] == 5 and ev["robot_episodes"] == 15
    rates = ev["success_rate"] + ev["collision_rate"] + ev["timeout_rate"]
    assert rates == pytest.approx(1.0)
    assert set(ev["collision_with"]) == {"robot", "obstacle", "moving_obstacle", "wall"}
    assert sum(ev["collision_with"].values()) == pytest.approx(ev["collision_rate"])
    assert s["qserver"]["updates_received"] == 0
    assert all(r["updates_sent"] == 0 and r["explored"] == 0 for r in s["robots"].values())
    with np.load(table) as a, np.load(tmp_path / "eval" / "qtable.npz") as b:
        assert np.array_equal(a["values"], b["values"]) and np.count_nonzero(a["values"])
    scenario = read_json(tmp_path / "eval" / "scenario.json")
    assert scenario["learning"]["frozen"] and scenario["episode"]["start_jitter"] == 0.1


def test_set_overrides_reach_every_process(procs, tmp_path):
    result = procs.run(
        "up", CROSSING, "--ticks", "100", "--set", "learning.epsilon=1.0",
        "--set", "learning.action_ticks=1", "--set", 'learning.free_space="learn"',
        "--swarm", procs.swarm, "--listen", free_endpoint(), "--run-dir", str(tmp_path), "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    s = read_json(tmp_path / "summary.json")
    for r in s[
        "robots"
    ].values():  # epsilon 1: every decision explores (a final obs is no decision)
        finals = r["reached"] + r["collisions"] + r["timeouts"]
        assert r["explored"] == r["ticks"] - finals > 0
    result = procs.run("up", CROSSING, "--set", "learning.alpha=7", "--swarm", procs.swarm)
    assert (
        result.returncode == 2 and "--set learning.alpha: learning.alpha: expected" in result.stderr
    )
