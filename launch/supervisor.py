"""The launcher's children: start each in the swarm's process group (robots from the fork
server), watch it end, signal, restart and stop it, and leave nothing behind."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from rich.console import Console

from launch.forkclient import ForkClient, ForkedProcess, ForkServerError
from swarm.faults import FaultError
from swarm.runtime import Inbox, die_with_parent

STOP_TIMEOUT_S = 15.0
"""How long a process may take to exit after SIGTERM before it is killed."""

console = Console(stderr=True, highlight=False)
"""The launcher's console: stderr, so stdout stays free for what a command prints."""


@dataclass
class Child:
    name: str
    argv: list[str]
    log: Path
    proc: subprocess.Popen | ForkedProcess | None = None
    stopped_by_us: bool = False
    killed: bool = False
    injected: set[int] = field(default_factory=set)
    """Pids of this child's lives that an injected fault ended (not failures)."""
    restarts: int = 0


class LaunchError(RuntimeError):
    """A process the swarm needs did not start; the message says which and why."""


class Launcher:
    def __init__(self, children: list[Child]) -> None:
        self.children = children
        self.inbox = Inbox()
        self.group: int | None = None
        self.forks: ForkClient | None = None
        """Where robots are forked from, once `start_fork_server` ran (else each is exec'd)."""

    def start_fork_server(self, swarm: str, log: Path) -> None:
        """Start the robots' fork server in the swarm's process group (the first child's), or
        as the leader of a new one if it is the first (a launcher of robots only)."""
        self.forks = ForkClient(swarm, log, 0 if self.group is None else self.group)
        if self.group is None:
            self.group = self.forks.proc.pid

    def start(self, child: Child, append: bool = False) -> None:
        if self.forks is not None and child.name.startswith("robot-"):
            try:
                child.proc = self.forks.fork(child.argv, child.log, append)
            except ForkServerError as exc:
                raise LaunchError(str(exc)) from None
        else:
            with child.log.open("ab" if append else "wb") as out:
                child.proc = subprocess.Popen(
                    [sys.executable, "-m", "cli", *child.argv],
                    stdin=subprocess.DEVNULL,
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    process_group=0 if self.group is None else self.group,
                    preexec_fn=die_with_parent,
                )
        if self.group is None:
            self.group = child.proc.pid
        threading.Thread(target=self._watch, args=(child, child.proc), daemon=True).start()

    def _watch(self, child: Child, proc: subprocess.Popen | ForkedProcess) -> None:
        # Ctrl-C and SIGTERM must reach the main thread: a signal the kernel hands to this
        # thread would leave the main thread blocked on its inbox (seen with --quiet).
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        proc.wait()
        self.inbox.put("exit", (child, proc))

    def child(self, name: str) -> Child:
        for c in self.children:
            if c.name == name:
                return c
        raise FaultError(f"{name}: no such process in this swarm")

    def signal_process(self, name: str, sig: signal.Signals) -> str:
        """An injected kill, pause or resume; a kill waits until the process is gone."""
        c = self.child(name)
        if c.proc is None or c.proc.poll() is not None:
            raise FaultError(f"{name} is not running")
        if sig == signal.SIGKILL:
            c.injected.add(c.proc.pid)
        c.proc.send_signal(sig)
        if sig == signal.SIGKILL:
            c.proc.wait()
        verb = {signal.SIGKILL: "killed", signal.SIGSTOP: "paused", signal.SIGCONT: "resumed"}
        return f"{name} (pid {c.proc.pid}) {verb[sig]}"

    def restart(self, name: str) -> str:
        """Kill the process if it still runs, then start it again; a robot resumes its
        counters and sequence numbers, a Q service loads its checkpoint."""
        c = self.child(name)
        old = c.proc
        if old is not None and old.poll() is None:
            c.injected.add(old.pid)
            old.send_signal(signal.SIGCONT)  # a paused process cannot die before it runs
            old.kill()
            old.wait()
        if name.startswith("robot-") and "--resume" not in c.argv:
            c.argv = [*c.argv, "--resume"]
        self.start(c, append=True)
        c.restarts += 1
        return f"{name} restarted (pid {old.pid if old else None} -> {c.proc.pid})"

    def stop(self, names: list[str]) -> None:
        """SIGTERM these children, then wait for them; SIGKILL any that outlives the timeout."""
        chosen = [
            c
            for c in self.children
            if c.name in names and c.proc is not None and c.proc.poll() is None
        ]
        for c in chosen:
            c.stopped_by_us = True
            c.proc.send_signal(signal.SIGTERM)
            c.proc.send_signal(signal.SIGCONT)  # a paused process must run to stop
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for c in chosen:
            try:
                c.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                console.print(
                    f"[red]{c.name} did not stop within {STOP_TIMEOUT_S:g} s: killed[/red]"
                )
                c.killed = True
                c.proc.kill()
                c.proc.wait()

    def kill_group(self) -> None:
        if self.forks is not None:
            self.forks.close()
        if self.group is not None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.group, signal.SIGKILL)
