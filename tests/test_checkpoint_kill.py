"""Checkpoints under SIGKILL and damage: the file on disk is always a complete table its writer
wrote, stray temporary files never pile up, and `swarm qserver` refuses a damaged file."""

from __future__ import annotations

import dataclasses
import json
import os
import queue
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from qserver import store
from qserver.merge import QService
from swarm.config import load_scenario, scenario_from_dict
from swarm.keys import Keys
from swarm.protocol import SHARED_TABLE, Update
from swarm.transport import ZenohArgs, open_session
from tests.helpers import ROOT, SCENARIOS, free_endpoint, wait_for_router

pytestmark = pytest.mark.integration

ROUNDS = 16
SEED = 7
KILL_WINDOW_S = 0.05  # a kill lands up to this long after a write began (one takes 10-40 ms here)
# 128 independent tables of 972 x 4: a 4 MB checkpoint, whose write can be caught halfway
N_ROBOTS = 128
BIG = {
    "name": "kill",
    "arena": {"width": 34, "height": 2 * N_ROBOTS // 16 + 2},
    "robots": [
        {
            "start": [1 + 2 * (i % 16), 1 + 2 * (i // 16)],
            "goal": [2 + 2 * (i % 16), 2 + 2 * (i // 16)],
        }
        for i in range(N_ROBOTS)
    ],
    "learning": {"sharing": "independent", "encoder": "motion_goal"},
}

# The writer: a fresh interpreter that imports only what the Q service's checkpoint code needs
# (so it starts fast), waits for its first sequence number on stdin, then saves checkpoints through
# the real store until it is killed. Table t of write `seq` holds seq + t / 1000 everywhere, at
# version seq; each write's start and end go to stdout in one write(2) each.
WRITER = """
import itertools, json, os, sys
from pathlib import Path
from qserver import store
from qserver.merge import QService
from swarm.config import scenario_from_dict
service = QService(scenario_from_dict(json.loads(sys.argv[2]), source="test"))
first = int(sys.stdin.readline())
for seq in itertools.count(first):
    for t, table in service.tables.items():
        table[:] = seq + t / 1000
        service.versions[t] = seq
    os.write(1, b"start %d\\n" % seq)
    store.save(service, Path(sys.argv[1]))
    os.write(1, b"done %d\\n" % seq)
"""


class Reports:
    """The lines a child writes on its stdout, read as they come; every wait has a deadline."""

    def __init__(self, child: subprocess.Popen) -> None:
        self.fd = child.stdout.fileno()
        self.buf = b""
        self.lines: list[str] = []

    def _read(self, timeout: float) -> bool:
        """Read what is there within `timeout`; False at the deadline or at end of file."""
        if not select.select([self.fd], [], [], max(timeout, 0.0))[0]:
            return False
        chunk = os.read(self.fd, 65536)
        self.buf += chunk
        *done, self.buf = self.buf.split(b"\n")
        self.lines += [line.decode() for line in done]
        return bool(chunk)

    def until(self, line: str, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while line not in self.lines:
            assert self._read(deadline - time.monotonic()), (
                f"no {line!r} within {timeout} s: {self.lines}"
            )

    def during(self, seconds: float) -> None:
        """Keep reading for `seconds`: this sets the moment of the kill, it waits for nothing."""
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self._read(deadline - time.monotonic())

    def rest(self) -> None:
        """Everything the dead child wrote (its end of the pipe is closed)."""
        while self._read(10.0):
            pass

    def seqs(self, word: str) -> list[int]:
        return [int(line.split()[1]) for line in self.lines if line.split()[0] == word]


def spawn_writer(path: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", WRITER, str(path), json.dumps(BIG)],
        cwd=ROOT,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        start_new_session=True,
    )


def test_sigkill_during_checkpoint_writes_leaves_the_old_or_the_new_table(tmp_path):
    path = tmp_path / "qtable.npz"
    loaded = QService(scenario_from_dict(BIG, source="test"))
    rng = np.random.default_rng(SEED)
    on_disk: int | None = None  # the write the checkpoint holds: none yet
    in_flight = strays_left = partial = 0
    children: list[subprocess.Popen] = []
    try:
        upcoming = spawn_writer(path)  # the next round's writer starts while this round runs
        children.append(upcoming)
        for r in range(ROUNDS):
            child = upcoming
            if r + 1 < ROUNDS:
                upcoming = spawn_writer(path)
                children.append(upcoming)
            first = 1000 * (r + 1)
            child.stdin.write(b"%d\n" % first)
            child.stdin.flush()
            reports = Reports(child)
            reports.until(f"start {first + int(rng.integers(0, 3))}", timeout=60)
            reports.during(rng.uniform(0, KILL_WINDOW_S))
            os.kill(child.pid, signal.SIGKILL)
            assert child.wait(timeout=30) == -signal.SIGKILL
            reports.rest()

            started, done = reports.seqs("start"), reports.seqs("done")
            allowed = {done[-1] if done else on_disk}
            if started[-1] not in done:  # killed during this write: it may or may not be in
                allowed.add(started[-1])
                in_flight += 1
            stray = path.with_name(f".{path.name}.{child.pid}.tmp")
            if stray.exists():  # killed between creating the temporary file and the rename
                strays_left += 1
                if path.exists() and stray.stat().st_size < path.stat().st_size:
                    partial += 1  # killed while the table was still being written out
            if path.exists():
                store.load(loaded, path, resume=True)  # the real loader refuses a partial file
                on_disk = loaded.versions[0]
                for t, table in loaded.tables.items():
                    assert loaded.versions[t] == on_disk
                    assert np.all(table == on_disk + t / 1000), f"round {r}: table {t} mixed"
            else:
                on_disk = None
            assert on_disk in allowed, f"round {r}: holds {on_disk}, reports {reports.lines}"
            # the next writer removes a dead one's temporary file: at most this round's and the last
            assert len(list(tmp_path.glob(f".{path.name}.*.tmp"))) <= 2
    finally:
        for c in children:
            if c.poll() is None:
                c.kill()
            c.wait()
            c.stdin.close()
            c.stdout.close()
    print(
        f"\n{ROUNDS} SIGKILLs: {in_flight} during a write, {strays_left} after the temporary file "
        f"was created and before the rename ({partial} of them while it was still short)"
    )
    # the test means something only if kills really land inside writes
    assert strays_left >= ROUNDS // 4 and in_flight >= strays_left
    store.save(loaded, path)  # a later writer: the strays of dead ones go
    assert not list(tmp_path.glob(f".{path.name}.*.tmp"))


CROSSING = SCENARIOS / "crossing3.toml"


def crossing_checkpoint(**learning: str) -> dict[str, np.ndarray]:
    """What the Q service of the crossing (with `learning` changed) checkpoints after one batch."""
    s = load_scenario(CROSSING)
    service = QService(dataclasses.replace(s, learning=dataclasses.replace(s.learning, **learning)))
    service.apply(Update.of(0, 1, 0, 0, ((1, 1, 2.0, 1, True),)))
    return store.snapshot(service)


def damaged_checkpoints(tmp_path: Path) -> dict[str, bytes]:
    """One damaged file of each kind, by what is wrong with it."""

    def npz(arrays: dict[str, np.ndarray]) -> bytes:
        store.write(arrays, tmp_path / "x.npz")
        return (tmp_path / "x.npz").read_bytes()

    good = npz(crossing_checkpoint())
    return {
        "truncated": good[: len(good) // 2],
        "empty": b"",
        "garbage": np.random.default_rng(SEED).bytes(len(good)),
        "other arrays": npz({"x": np.zeros(3)}),
        "inconsistent arrays": npz({**crossing_checkpoint(), "versions": np.zeros(0, np.int64)}),
        "wrong shape (another encoder)": npz(crossing_checkpoint(encoder="motion_goal")),
        "another encoder of the same shape": npz(crossing_checkpoint(encoder="bands")),
    }


def test_qserver_refuses_a_damaged_checkpoint_and_a_stray_temporary_file_is_harmless(
    procs, tmp_path
):
    endpoint = free_endpoint()
    router = procs.start("router", "--swarm", procs.swarm, "--listen", endpoint)
    wait_for_router(endpoint)
    run = tmp_path / "run"
    run.mkdir()
    path = run / "qtable.npz"
    args = ["--scenario", str(CROSSING), "--swarm", procs.swarm, "--connect", endpoint]
    for kind, data in damaged_checkpoints(tmp_path).items():
        path.write_bytes(data)
        r = procs.run("qserver", *args, "--run-dir", str(run), timeout=60)
        assert r.returncode != 0 and str(path) in r.stderr, (kind, r.stderr)
        assert "Traceback" not in r.stderr, (kind, r.stderr)
        assert path.read_bytes() == data, kind  # not replaced by an empty table
        assert "serving" not in (run / "qserver.log").read_text(), kind

    # a good checkpoint next to the partial temporary file of a writer killed mid-write
    store.write(crossing_checkpoint(), path)
    dead = subprocess.Popen([sys.executable, "-c", ""])
    dead.wait()
    stray = path.with_name(f".{path.name}.{dead.pid}.tmp")
    stray.write_bytes(path.read_bytes()[:1000])
    up: queue.SimpleQueue = queue.SimpleQueue()
    with open_session(ZenohArgs("client", (endpoint,), (), connect_timeout_s=30)) as s:
        sub = s.liveliness().declare_subscriber(
            Keys(procs.swarm).alive("qserver"), lambda sample: up.put(sample), history=True
        )
        q = procs.start("qserver", *args, "--run-dir", str(run), log=tmp_path / "q.out")
        up.get(timeout=60)  # announced: the checkpoint is loaded
        sub.undeclare()
    for p in (q, router):
        p.terminate()
        assert p.wait(timeout=30) == 0
    assert "resumed from" in (run / "qserver.log").read_text()
    assert not stray.exists()  # its first save removed it
    resumed = QService(load_scenario(CROSSING))
    store.load(resumed, path, resume=True)
    assert (
        resumed.tables[SHARED_TABLE][1, 1] == pytest.approx(0.8)
        and resumed.totals()["version"] == 1
    )
