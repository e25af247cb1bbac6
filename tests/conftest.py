"""Helpers for integration tests: free ports, private swarm names, and processes that never outlive a test."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import uuid
from pathlib import Path

import psutil
import pytest

from swarm.transport import free_endpoint

ROOT = Path(__file__).parent.parent
SCENARIOS = ROOT / "deploy" / "scenarios"


def wait_for_router(endpoint: str) -> None:
    """Block until a zenoh client can connect to `endpoint` (the transport's own retry deadline)."""
    from swarm.transport import ZenohArgs, open_session

    with open_session(ZenohArgs("client", (endpoint,), (), connect_timeout_s=30)):
        pass


def swarm_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "cli", *args]


def processes_of(swarm: str) -> list[psutil.Process]:
    """Every process whose command line names this swarm."""
    found = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info["cmdline"] or []
        if "--swarm" in cmd and swarm in cmd and p.pid != os.getpid():
            found.append(p)
    return found


class Procs:
    """Starts processes in their own process groups and kills every group at teardown."""

    def __init__(self, swarm: str) -> None:
        self.swarm = swarm
        self.started: list[subprocess.Popen] = []

    def own(self, run_dir: Path) -> tuple[str, ...]:
        """The flags that give a `swarm up` this test's swarm name, a free port and `run_dir`."""
        return ("--swarm", self.swarm, "--listen", free_endpoint(), "--run-dir", str(run_dir))

    def start(self, *args: str, log: Path | None = None) -> subprocess.Popen:
        out = log.open("wb") if log else subprocess.DEVNULL
        p = subprocess.Popen(
            swarm_cmd(*args),
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,
        )
        self.started.append(p)
        return p

    def run(self, *args: str, timeout: float = 240) -> subprocess.CompletedProcess:
        p = subprocess.Popen(
            swarm_cmd(*args),
            cwd=ROOT,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,
            text=True,
        )
        self.started.append(p)
        out, err = p.communicate(timeout=timeout)
        return subprocess.CompletedProcess(p.args, p.returncode, out, err)

    def cleanup(self) -> list[int]:
        """Kill what is left; returns the pids that were still alive (a test then fails)."""
        leftovers = [p.pid for p in processes_of(self.swarm)]
        for p in self.started:
            if p.poll() is None:
                leftovers.append(p.pid)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        for p in processes_of(self.swarm):
            p.kill()
        return sorted(set(leftovers))


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("swarm")
    group.addoption(
        "--fuzz-messages",
        type=int,
        default=10_000,
        help="messages tests/test_fuzz.py sends to the running swarm (default: %(default)s)",
    )
    group.addoption(
        "--fuzz-seed", type=int, default=1, help="seed of the fuzz messages (default: %(default)s)"
    )


@pytest.fixture
def fuzz_messages(request) -> int:
    return request.config.getoption("--fuzz-messages")


@pytest.fixture
def fuzz_seed(request) -> int:
    return request.config.getoption("--fuzz-seed")


@pytest.fixture
def procs(request):
    swarm = f"test{uuid.uuid4().hex[:10]}"
    p = Procs(swarm)
    yield p
    left = p.cleanup()
    if request.node.rep_call.passed if hasattr(request.node, "rep_call") else True:
        assert left == [], f"processes left running after the test: {left}"


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item, call):
    rep = yield
    if rep.when == "call":
        item.rep_call = rep
    return rep


def read_json(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))
