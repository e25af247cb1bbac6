"""The robots' fork server: one process that imports the robot code once and forks each robot.

Each robot is still its own OS process running exactly `swarm robot ID ...` (the line `swarm up`
prints), but a fresh interpreter spends 0.2 CPU-s importing Python, numpy and zenoh before it
does anything: 100 robots starting together are 20 CPU-s of imports on a 2-core machine. Forked
from here, a robot starts with them done. Nothing here opens a zenoh session, and the server has
one thread only, so every child starts clean and opens its own session after the fork.

The launcher talks to the server over its stdin and stdout, one JSON object per line:

- request: `{"argv": ["robot", "3", ...], "log": PATH, "append": BOOL}`;
- reply: `{"forked": PID}` or `{"error": TEXT}`;
- event: `{"exit": PID, "code": CODE}` when a child ends (CODE negative for a signal).

The server ends when its stdin closes. Children die with it (PR_SET_PDEATHSIG), and it dies
with the launcher.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import importlib
import json
import os
import queue
import select
import signal
import subprocess
import sys
import threading
import traceback
from pathlib import Path
from typing import IO, Any

import setproctitle

import swarm.cli

PRELOADED = ("robots.node",)
"""What the server imports before it forks (after `swarm`, which sets the environment numpy
reads when it loads)."""
START_S = 30.0
"""How long the launcher waits for the server to answer a request."""


def die_with_parent() -> None:
    """Die if the parent process dies (PR_SET_PDEATHSIG): in a child before it execs or runs."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)


def _run_child(argv: list[str], out: int, server_fds: tuple[int, ...]) -> int:
    """What a forked robot runs: `swarm ARGV` with its output on `out`."""
    # What `ps` and psutil show, so the robot reads as the process the launcher printed.
    setproctitle.setproctitle(" ".join([sys.executable, "-m", "swarm", *argv]))
    signal.set_wakeup_fd(-1)
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    die_with_parent()
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(out, 1)
    os.dup2(out, 2)
    for fd in {out, null, *server_fds} - {0, 1, 2}:
        os.close(fd)
    sys.argv = ["swarm", *argv]
    try:
        code: Any = swarm.cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    except BaseException:
        traceback.print_exc()
        code = 1
    if isinstance(code, str):  # as the interpreter does for SystemExit("message")
        print(code, file=sys.stderr)
        code = 1
    return int(code or 0)


class ForkServer:
    """Forks on request and reports each child's end; single-threaded by design."""

    def __init__(self, requests: int, replies: int) -> None:
        self.requests = os.fdopen(requests, "r", encoding="utf-8")
        self.replies = os.fdopen(replies, "w", encoding="utf-8", buffering=1)
        self.children: set[int] = set()
        self.wake_r, self.wake_w = os.pipe()
        os.set_blocking(self.wake_w, False)
        signal.set_wakeup_fd(self.wake_w)
        signal.signal(signal.SIGCHLD, lambda *_: None)

    def send(self, message: dict[str, Any]) -> None:
        self.replies.write(json.dumps(message) + "\n")

    def fork(self, line: str) -> None:
        try:
            request = json.loads(line)
            argv = [str(a) for a in request["argv"]]
            log, append = str(request["log"]), bool(request.get("append", False))
        except (ValueError, KeyError, TypeError) as exc:
            self.send({"error": f"bad request {line.strip()!r}: {exc}"})
            return
        flags = os.O_WRONLY | os.O_CREAT | (os.O_APPEND if append else os.O_TRUNC)
        try:
            out = os.open(log, flags, 0o644)
        except OSError as exc:
            self.send({"error": f"cannot write the log {log}: {exc.strerror}"})
            return
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            server_fds = (self.requests.fileno(), self.replies.fileno(), self.wake_r, self.wake_w)
            code = 1
            try:
                code = _run_child(argv, out, server_fds)
            finally:
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        os.close(out)
        self.children.add(pid)
        self.send({"forked": pid})

    def reap(self) -> None:
        while self.children:
            try:
                pid, status = os.waitpid(-1, os.WNOHANG)
            except ChildProcessError:
                return
            if pid == 0:
                return
            self.children.discard(pid)
            self.send({"exit": pid, "code": os.waitstatus_to_exitcode(status)})

    def serve(self) -> None:
        requests = self.requests.fileno()
        while True:
            ready, _, _ = select.select([requests, self.wake_r], [], [])
            if self.wake_r in ready:
                os.read(self.wake_r, 4096)
            self.reap()
            if requests in ready:
                line = self.requests.readline()
                if not line:
                    return  # the launcher is done (or gone)
                self.fork(line)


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
                [sys.executable, "-m", "deploy.forkserver", "--swarm", swarm],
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
            text = self.log.read_text(encoding="utf-8", errors="replace").strip().splitlines()
            raise ForkServerError(
                f"the robots' fork server did not answer: {text[-1] if text else 'no output'} "
                f"(see {self.log})"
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


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m deploy.forkserver", description=__doc__)
    parser.add_argument("--swarm", required=True, help="the swarm it serves (for ps and cleanup)")
    parser.parse_args()
    # The protocol's own descriptor, before anything can print: stdout goes to stderr.
    replies = os.dup(1)
    os.dup2(2, 1)
    for name in PRELOADED:
        importlib.import_module(name)
    # What the imports made lives as long as the robots: in the permanent generation, no robot's
    # collections traverse it, which would also copy every page they touch into each robot.
    gc.collect()
    gc.freeze()
    ForkServer(0, replies).serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
