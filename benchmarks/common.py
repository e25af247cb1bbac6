"""What the benchmarks share: starting and stopping process groups, a run's summary, the memory
of processes, the machine, and the JSON document each prints."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path
from typing import Any

import psutil

from swarm.runtime import die_with_parent
from swarm.transport import free_endpoint

__all__ = ["free_endpoint"]  # re-exported: every benchmark picks its ports here

STOP_TIMEOUT_S = 10.0
"""How long a process may take to exit after SIGTERM before its process group is killed."""


def start(argv: list[str], **popen: Any) -> subprocess.Popen:
    """Start a process in a process group of its own, so stopping it reaches all it started."""
    popen.setdefault("stdout", subprocess.DEVNULL)
    return subprocess.Popen(
        argv,
        stdin=subprocess.DEVNULL,
        start_new_session=True,
        preexec_fn=die_with_parent,
        **popen,
    )


def _signal_group(proc: subprocess.Popen, sig: signal.Signals) -> None:
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, sig)


def stop(procs: list[subprocess.Popen], timeout_s: float = STOP_TIMEOUT_S) -> None:
    """SIGTERM each process group, then SIGKILL the groups of those still running at the deadline."""
    running = [p for p in procs if p.poll() is None]
    for p in running:
        _signal_group(p, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for p in running:
        try:
            p.wait(timeout=max(0.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            print(f"pid {p.pid} outlived SIGTERM by {timeout_s:g} s: killed", file=sys.stderr)
            _signal_group(p, signal.SIGKILL)
            p.wait()


def swarm_processes(swarm: str) -> list[psutil.Process]:
    """Every process whose command line names this swarm (`--swarm NAME`)."""
    found = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info["cmdline"] or []
        if "--swarm" in cmd and swarm in cmd:
            found.append(p)
    return found


def robot_processes(swarm: str) -> list[psutil.Process]:
    """The robot processes of this swarm (`swarm robot ID --swarm NAME`)."""
    return [p for p in swarm_processes(swarm) if "robot" in p.info["cmdline"]]


def memory_mb(procs: list[psutil.Process]) -> dict[str, float] | None:
    """Median resident (RSS), proportional (PSS) and unique (USS) memory of `procs` in MiB;
    None unless every one was read. RSS counts every page a process maps, shared or not: a
    robot forked from `swarm up`'s fork server counts what it shares with the server and its
    siblings; PSS splits shared pages among their users, USS counts only its own."""
    infos = []
    for p in procs:
        with contextlib.suppress(psutil.Error):
            infos.append(p.memory_full_info())
    if not procs or len(infos) < len(procs):
        return None
    return {
        f"{k}_mb": round(statistics.median(getattr(m, k) for m in infos) / 2**20, 1)
        for k in ("rss", "pss", "uss")
    }


class BenchmarkError(RuntimeError):
    """A run failed; the message says where its logs are."""


def finish_up(up: subprocess.Popen, timeout_s: float, run_dir: Path) -> dict[str, Any]:
    """Wait for a `swarm up` run, stop its process group whatever happens; its summary.json."""
    try:
        up.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        raise BenchmarkError(f"the run outlived {timeout_s:g} s; logs in {run_dir}") from None
    finally:
        stop([up])
    if up.returncode != 0:
        raise BenchmarkError(f"swarm up exited with code {up.returncode}; logs in {run_dir}")
    return json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))


def machine() -> dict[str, Any]:
    """What a benchmark's figures depend on besides the code."""
    return {
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "zenoh": version("eclipse-zenoh"),
    }


def emit(doc: dict[str, Any], output: Path | None) -> None:
    """Print a benchmark's JSON document, and write it to `output` too if given."""
    text = json.dumps(doc, indent=2)
    print(text)
    if output:
        output.write_text(text + "\n", encoding="utf-8")


def exit_on_sigterm() -> None:
    """Turn SIGTERM into SystemExit, so the finally blocks stop every process started so far."""
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(128 + signal.SIGTERM))
