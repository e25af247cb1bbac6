"""The robots' fork server: each robot a process of its own that runs `swarm robot ...`."""

from __future__ import annotations

import signal

import psutil
import pytest

from launch.forkclient import ForkClient, ForkServerError
from tests.helpers import free_endpoint, wait_for_router, wait_until

pytestmark = pytest.mark.integration


def ended(pid: int) -> bool:
    """Gone, or a zombie that init has not reaped yet."""
    try:
        return psutil.Process(pid).status() == psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return True


@pytest.fixture
def server(tmp_path):
    client = ForkClient("forktest", tmp_path / "forkserver.out", process_group=0)
    yield client
    client.close()
    if client.proc.poll() is None:
        client.proc.kill()


def test_a_forked_robot_runs_the_command_and_reports_its_exit(server, tmp_path):
    ok = server.fork(["robot", "--help"], tmp_path / "help.out")
    assert ok.wait(30) == 0 and ok.poll() == 0
    assert (tmp_path / "help.out").read_text().startswith("usage: swarm robot")
    bad = server.fork(["robot", "1", "--no-such-flag"], tmp_path / "bad.out")
    assert bad.wait(30) == 2
    assert "unrecognized arguments: --no-such-flag" in (tmp_path / "bad.out").read_text()
    again = server.fork(["robot", "1", "--no-such-flag"], tmp_path / "help.out", append=True)
    assert again.wait(30) == 2
    assert (tmp_path / "help.out").read_text().startswith("usage: swarm robot [-h]")


def test_a_forked_robot_is_its_own_process_and_dies_with_the_server(procs, server, tmp_path):
    endpoint = free_endpoint()
    router = procs.start("router", "--swarm", procs.swarm, "--listen", endpoint)
    wait_for_router(endpoint)
    # No world comes: the robot waits for one (up to --wait), its session open.
    argv = ["robot", "0", "--swarm", procs.swarm, "--connect", endpoint, "--wait", "120"]
    robots = [server.fork(argv, tmp_path / f"r{i}.out") for i in range(2)]
    for r in robots:
        p = psutil.Process(r.pid)
        assert p.ppid() == server.proc.pid
        # As `ps` shows it, once the child has set its title: the command `swarm up` printed.
        wait_until(lambda p=p: p.cmdline()[-8:] == argv, f"title {argv} of robot {p.pid}")
        assert p.cmdline()[-8:] == argv
    robots[0].send_signal(signal.SIGTERM)
    assert robots[0].wait(30) == -signal.SIGTERM
    server.proc.kill()
    assert robots[1].wait(30) == -signal.SIGKILL  # PR_SET_PDEATHSIG
    assert ended(robots[1].pid)
    with pytest.raises(ForkServerError, match="did not answer"):
        server.fork(argv, tmp_path / "late.out")
    router.terminate()
    assert router.wait(20) == 0


def test_a_log_that_cannot_be_written_is_refused_with_its_path(server, tmp_path):
    with pytest.raises(ForkServerError, match=r"cannot write the log .*/nowhere/r\.out"):
        server.fork(["robot", "--help"], tmp_path / "nowhere" / "r.out")
    assert server.fork(["robot", "--help"], tmp_path / "ok.out").wait(30) == 0
