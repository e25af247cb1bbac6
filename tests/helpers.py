"""Helpers the test modules share: paths, private swarm names, processes that never outlive a
test, zenoh observers and waits (every wait on an event, with a deadline), and rerun recordings
read back. The fixtures that use them are in conftest.py; no test module imports another."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import signal
import subprocess
import sys
import time
import uuid
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path

import psutil

from swarm.codec import decode
from swarm.keys import Keys
from swarm.protocol import Tick
from swarm.transport import ZenohArgs, free_endpoint, open_session

__all__ = [
    "CROSSING",
    "ROOT",
    "SCENARIOS",
    "Procs",
    "by_tick",
    "free_endpoint",
    "observer",
    "processes_of",
    "read_json",
    "read_rrd",
    "start_realtime",
    "start_up",
    "swarm_cmd",
    "swarm_name",
    "wait_for_router",
    "wait_for_tick",
    "wait_until",
]

ROOT = Path(__file__).parent.parent
SCENARIOS = ROOT / "deploy" / "scenarios"
CROSSING = str(SCENARIOS / "crossing3.toml")


def swarm_name() -> str:
    """A swarm name no other test uses (every key and process of a test's swarm carries it)."""
    return f"test{uuid.uuid4().hex[:10]}"


def wait_for_router(endpoint: str) -> None:
    """Block until a zenoh client can connect to `endpoint` (the transport's own retry deadline)."""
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
        """Run to its exit, which must come within `timeout` (else TimeoutExpired)."""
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


def read_json(path: Path) -> dict:
    return json.loads(path.read_text(encoding="utf-8"))


# --- a running swarm, seen from outside ----------------------------------------------------------


def start_up(procs: Procs, run_dir: Path, endpoint: str, ticks: int) -> subprocess.Popen:
    """`swarm up` of the crossing in the background, logging to run_dir/up.out."""
    return procs.start(
        "up", CROSSING, "--ticks", str(ticks), "--swarm", procs.swarm, "--listen", endpoint,
        "--run-dir", str(run_dir), "--quiet", log=run_dir / "up.out",
    )  # fmt: skip


def start_realtime(procs: Procs, run_dir: Path, endpoint: str, ticks: int) -> subprocess.Popen:
    """`swarm up` of the crossing in realtime at 50 Hz, in the background: a test that acts on
    the running swarm from outside has the run's seconds to do it in (a lockstep run of a few
    hundred ticks can end before the test's own session has subscribed)."""
    return procs.start(
        "up", CROSSING, "--mode", "realtime", "--set", "clock.tick_s=0.02", "--ticks", str(ticks),
        "--swarm", procs.swarm, "--listen", endpoint, "--run-dir", str(run_dir), "--quiet",
        log=run_dir / "up.out",
    )  # fmt: skip


def observer(endpoint: str):
    """A zenoh peer session of the test's own, linked to the swarm's router at `endpoint`."""
    return open_session(ZenohArgs("peer", (endpoint,), ("tcp/127.0.0.1:0",), connect_timeout_s=30))


def wait_for_tick(session, keys: Keys, tick: int, timeout: float = 60.0) -> None:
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


def wait_until(ready: Callable[[], bool], what: str, timeout: float = 30.0) -> None:
    """Poll `ready` until it holds, for state no event announces (another process's title or
    log file); fails at the deadline, saying what it waited for."""
    deadline = time.monotonic() + timeout
    while not ready():
        assert time.monotonic() < deadline, f"no {what} within {timeout:g} s"
        time.sleep(0.05)


# --- rerun recordings ----------------------------------------------------------------------------


def read_rrd(path: Path) -> dict[str, list[dict]]:
    """Every row of every temporal or static chunk, by entity path."""
    from rerun.chunk import RrdReader  # rerun only for the tests that read recordings

    rows: dict[str, list[dict]] = defaultdict(list)
    for chunk in RrdReader(str(path)).stream():
        record = chunk.to_record_batch()
        if "log_time" in record.schema.names:  # nanosecond timestamps; not needed here
            record = record.drop_columns(["log_time"])
        batch = record.to_pydict()
        n = len(batch["rerun.controls.RowId"])
        rows[chunk.entity_path] += [{k: v[i] for k, v in batch.items()} for i in range(n)]
    return rows


def by_tick(rows: list[dict], component: str) -> dict[int, list]:
    return {r["tick"]: r[component] for r in rows if r.get(component) is not None}
