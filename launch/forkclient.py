"""The launcher's end of the robots' fork server (`launch.forkserver`, whose docstring gives the
protocol): kept apart so that the server, and every robot forked from it, never imports what
only the launcher needs (subprocess and its threads)."""

from __future__ import annotations

import contextlib
import json
import os
import queue
import select
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import IO, Any

from launch.forkserver import START_S
from swarm.log import last_words
from swarm.runtime import die_with_parent


class ForkServerError(RuntimeError):
    """The fork server did not start or refused a request; the message says why."""


class ForkedProcess:
    """A robot forked by the server, with the part of `subprocess.Popen` the launcher uses."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None
        self._ended = threading.Event()

    def end(self, code: int) -> None:
        self.returncode = code
        self._ended.set()

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        if not self._ended.wait(timeout):
            raise subprocess.TimeoutExpired(f"forked process {self.pid}", timeout or 0.0)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class ForkClient:
    """The launcher's end: the server runs in the swarm's process group (killed with it)."""

    def __init__(self, swarm: str, log: Path, process_group: int) -> None:
        with log.open("wb") as err:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "launch.forkserver", "--swarm", swarm],
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE,
                stderr=err,
                process_group=process_group,
                preexec_fn=die_with_parent,
                text=True,
                bufsize=1,
            )
        self.log = log
        self._replies: queue.SimpleQueue[dict[str, Any] | None] = queue.SimpleQueue()
        self._children: dict[int, ForkedProcess] = {}
        self._lock = threading.Lock()
        threading.Thread(target=self._read, args=(self.proc.stdout,), daemon=True).start()

    def _read(self, replies: IO[str]) -> None:
        # Signals are for the launcher's main thread (see Launcher._watch).
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT, signal.SIGTERM})
        for line in replies:
            try:
                msg = json.loads(line)
            except ValueError:
                continue  # not the server's (a child cannot write here); never stop reading
            if "exit" in msg:
                child = self._children.pop(msg["exit"], None)
                if child is not None:
                    child.end(int(msg["code"]))
                continue
            if "forked" in msg:  # registered here: its exit may be the very next line
                child = self._children[msg["forked"]] = ForkedProcess(msg["forked"])
                msg["forked"] = child
            self._replies.put(msg)
        # The server is gone, and its children with it (PR_SET_PDEATHSIG): each has ended
        # once it is gone (its pidfd readable), not before.
        for child in self._children.values():
            with contextlib.suppress(ProcessLookupError):
                pidfd = os.pidfd_open(child.pid)
                try:
                    select.select([pidfd], [], [], START_S)
                finally:
                    os.close(pidfd)
            child.end(-signal.SIGKILL)
        self._replies.put(None)

    def fork(self, argv: list[str], log: Path, append: bool = False) -> ForkedProcess:
        """Start `swarm ARGV` as a child of the server, its output in `log`."""
        with self._lock:
            request = {"argv": argv, "log": str(log), "append": append}
            try:
                assert self.proc.stdin is not None
                self.proc.stdin.write(json.dumps(request) + "\n")
                self.proc.stdin.flush()
                reply = self._replies.get(timeout=START_S)
            except (OSError, queue.Empty):
                reply = None
        if reply is None:
            raise ForkServerError(
                f"the robots' fork server did not answer: {last_words(self.log)} (see {self.log})"
            )
        if "error" in reply:
            raise ForkServerError(f"the robots' fork server refused {argv}: {reply['error']}")
        return reply["forked"]

    def close(self) -> None:
        """End the server (its stdin closes); children still running die with it."""
        with contextlib.suppress(OSError):
            assert self.proc.stdin is not None
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=START_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
