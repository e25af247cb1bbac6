"""The newcomer's path: a second run right after the first on the same port, a process that
fails at start saying why on the launcher's console, bad input refused before anything starts,
and progress with elapsed time and an ETA."""

from __future__ import annotations

import socket

import pytest

from launch.launcher import Progress
from swarm.log import elapsed_and_eta
from swarm.protocol import Episode
from swarm.transport import free_endpoint
from tests.helpers import CROSSING


def time_wait_on(endpoint: str) -> None:
    """Leave a connection in TIME_WAIT on the listening side of `endpoint`'s port, as a run's
    router leaves those it closed first (which side closes first depends on the run)."""
    host, port = endpoint.removeprefix("tcp/").rsplit(":", 1)
    with socket.create_server((host, int(port))) as server:
        client = socket.create_connection((host, int(port)))
        accepted, _ = server.accept()
        accepted.close()  # the listening side closes first: its end goes to TIME_WAIT
        client.recv(1)
        client.close()


@pytest.mark.integration
def test_a_second_swarm_up_right_after_the_first_gets_the_same_port(procs, tmp_path):
    """The first run's connections may be in TIME_WAIT when the second starts: no listener, so
    the port is free (only a live listener makes it busy: test_swarm_integration)."""
    endpoint = free_endpoint()
    for run in ("first", "second"):
        done = procs.run(
            "up", CROSSING, "--episodes", "2", "--swarm", f"{procs.swarm}-{run}",
            "--listen", endpoint, "--run-dir", str(tmp_path / run), "--quiet",
        )  # fmt: skip
        assert done.returncode == 0, done.stderr
        assert (tmp_path / run / "summary.json").is_file()
        time_wait_on(endpoint)


@pytest.mark.integration
def test_a_process_that_fails_at_start_says_why_on_the_launchers_console(procs, tmp_path):
    """A damaged checkpoint in the run directory: the Q service refuses it and exits; the
    launcher prints the Q service's own error line, not only where its log is."""
    (tmp_path / "qtable.npz").write_bytes(b"not a table")
    done = procs.run("up", CROSSING, "--episodes", "2", *procs.own(tmp_path), "--quiet")
    assert done.returncode == 1
    line = next(x for x in done.stderr.splitlines() if "qserver exited unexpectedly" in x)
    assert "qtable.npz: damaged or not a Q-table checkpoint" in line, done.stderr


@pytest.mark.integration
@pytest.mark.parametrize(
    ("flags", "says"),
    [
        (("eval", "--table", "/etc/passwd"), "/etc/passwd: damaged or not a Q-table checkpoint"),
        (("up", "--zenoh-config", "{bad}"), "not a valid zenoh config"),
    ],
)
def test_bad_input_is_refused_before_any_process_starts(procs, tmp_path, flags, says):
    command, *rest = flags
    bad = tmp_path / "bad.json5"
    bad.write_text("{ not json5", encoding="utf-8")
    rest = [str(bad) if a == "{bad}" else a for a in rest]
    run_dir = tmp_path / "run"
    done = procs.run(command, CROSSING, *rest, *procs.own(run_dir), "--quiet", timeout=60)
    assert done.returncode in (1, 2) and says in done.stderr, done.stderr
    assert not run_dir.exists()  # nothing started, nothing written


def test_progress_says_elapsed_time_and_an_eta():
    assert elapsed_and_eta(65, 0.25, 1.0) == "elapsed 0:01:05, ETA 0:03:15"
    assert elapsed_and_eta(5, 0, 1.0) == "elapsed 0:00:05"  # no rate yet: no ETA
    assert elapsed_and_eta(5, 3, 0) == "elapsed 0:00:05"  # no limit: no ETA
    progress = Progress(started=0.0)
    progress.on_episode(Episode(0, 99, 99, 3, 0, 0, 0))
    line = progress.line(episodes=4, ticks=0)
    assert line.startswith("episodes 1/4  success 100.0%") and ", ETA " in line
    assert ", ETA " in progress.line(episodes=0, ticks=1000)  # a tick limit: ETA from ticks
