"""A swarm launched in parts, as on several hosts: `swarm up --only` and `swarm robots` (one
machine here; tests/test_hosts.py puts the parts in network namespaces of their own)."""

import subprocess

import numpy as np
import pytest

from lab.inprocess import run_lockstep
from swarm.config import load_scenario
from tests.helpers import CROSSING, ROOT, free_endpoint, read_json, swarm_cmd, wait_until


def split(procs, tmp_path, *args: str, secure: tuple[str, ...] = ()):
    """World, Q service and router from one launcher, the robots from `swarm robots`."""
    endpoint = free_endpoint()
    if secure:
        endpoint = endpoint.replace("tcp/", "tls/")
    up = procs.start(
        "up", CROSSING, "--only", "router,world,qserver", "--listen", endpoint,
        "--swarm", procs.swarm, "--run-dir", str(tmp_path / "a"), "--quiet", *args, *secure,
        log=tmp_path / "a.out",
    )  # fmt: skip
    robots = procs.start(
        "robots", "0-2", "--connect", endpoint, "--swarm", procs.swarm, *secure,
        "--run-dir", str(tmp_path / "b"), "--quiet", log=tmp_path / "b.out",
    )  # fmt: skip
    return endpoint, up, robots


@pytest.mark.integration
@pytest.mark.parametrize("profile", ["plain", "secure"])
def test_a_swarm_in_two_launchers_runs_as_swarm_up_does(procs, tmp_path, profile):
    """The table and episodes of the lockstep run in process (which `swarm up` gives); each
    launcher reports only its own processes, and the robots' exits once the world is gone. In
    the secure profile too: `swarm robots` asks the world's scenario as the launcher."""
    secure: tuple[str, ...] = ()
    if profile == "secure":
        keys = procs.run("keys", str(tmp_path / "keys"), "--robots", "3")
        assert keys.returncode == 0, keys.stderr
        secure = ("--secure", str(tmp_path / "keys"))
    _, up, robots = split(procs, tmp_path, "--ticks", "600", "--seed", "3", secure=secure)
    assert up.wait(timeout=120) == 0, (tmp_path / "a.out").read_text()
    assert robots.wait(timeout=60) == 0, (tmp_path / "b.out").read_text()
    run = run_lockstep(load_scenario(CROSSING).replace(seed=3), ticks=600)
    with np.load(tmp_path / "a" / "qtable.npz") as z:
        assert np.array_equal(z["values"][0], run.service.tables[-1])
    a, b = read_json(tmp_path / "a" / "summary.json"), read_json(tmp_path / "b" / "summary.json")
    assert a["robots"] == {} and a["world"]["ticks"] == 600
    assert b["world"]["pid"] is None and sorted(b["robots"]) == ["0", "1", "2"]
    per_robot = a["qserver"]["per_robot"]
    for i, r in b["robots"].items():
        assert r["exit_code"] == 0
        assert r["updates_sent"] == per_robot[i]["updates_applied"] + r["updates_dropped"]
    assert "the world finished: stopping" in (tmp_path / "b.out").read_text()


@pytest.mark.integration
def test_status_and_inject_reach_the_swarm_from_any_launcher_s_host(procs, tmp_path):
    """`swarm status` sees the whole swarm; the fault on robot 1 is carried out by the robots'
    launcher, which restarts it, and the other launcher does not answer for a process it does
    not have."""
    endpoint, up, robots = split(
        procs, tmp_path, "--mode", "realtime", "--set", "clock.tick_s=0.02", "--ticks", "600"
    )
    status = ("status", "--swarm", procs.swarm, "--connect", endpoint)
    wait_until(lambda: procs.run(*status).returncode == 0, "a whole swarm", 60)
    assert "robots up: 3 of 3 (0-2)" in procs.run(*status).stdout
    out = procs.run("inject", "restart", "robot:1", "--swarm", procs.swarm, "--connect", endpoint)
    assert out.returncode == 0, out.stderr
    assert "robot-1 restarted" in out.stdout
    assert up.wait(timeout=120) == 0
    assert robots.wait(timeout=60) == 0, (tmp_path / "b.out").read_text()
    assert read_json(tmp_path / "b" / "robot-1.json")["restarts"] == 1


@pytest.mark.parametrize(
    "args, message",
    [
        (("--only", "world,qserver"), "--only without router: give --connect ENDPOINT"),
        (
            ("--only", "router,world", "--connect", "tcp/127.0.0.1:9"),
            "--connect: this launcher starts no router then",
        ),
        (("--robot-ids", "1,7"), "--robot-ids: robot 7 is not in crossing3 (robots 0-2)"),
        (("--robot-ids", "2-1"), "'2-1': expected FIRST-LAST, 0 <= FIRST <= LAST"),
        (("--only", "robots,moon"), "expected a comma-separated list of router, world"),
        (
            ("--only", "robots", "--connect", "tcp/127.0.0.1:9", "--faults", "x.toml"),
            "--faults: needs the world and the Q service in --only",
        ),
    ],
)
def test_a_bad_split_is_one_line_before_anything_starts(tmp_path, args, message):
    out = subprocess.run(
        [*swarm_cmd("up", CROSSING, "--ticks", "10", "--run-dir", str(tmp_path / "run")), *args],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 2 and message in out.stderr, out.stderr
    assert not (tmp_path / "run").exists()


@pytest.mark.integration
def test_status_names_what_is_missing(procs, tmp_path):
    endpoint = free_endpoint()
    up = procs.start(
        "up", CROSSING, "--only", "router,world,qserver", "--listen", endpoint, "--ticks", "0",
        "--swarm", procs.swarm, "--run-dir", str(tmp_path), "--quiet", log=tmp_path / "up.out",
    )  # fmt: skip
    status = ("status", "--swarm", procs.swarm, "--connect", endpoint)
    wait_until(lambda: "Q service up" in procs.run(*status).stdout, "the Q service", 60)
    out = procs.run(*status)
    up.terminate()  # the world waits for its robots: stop it as Ctrl-C would
    assert up.wait(timeout=60) == 130
    assert out.returncode == 1
    assert "world up, Q service up, viewer not seen" in out.stdout
    assert "robots up: 0 of 3" in out.stdout and "robots not seen: 0-2" in out.stdout
