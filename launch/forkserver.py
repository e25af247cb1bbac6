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
import ctypes
import gc
import importlib
import json
import os
import select
import signal
import sys
import traceback
from typing import Any

import setproctitle

from robots.command import COMMAND as ROBOT
from robots.command import without_openssl
from swarm import args
from swarm.runtime import die_with_parent

PRELOADED = ("robots.node", "numpy.random", "shutil")
"""What the server imports before it forks (after `swarm`, which sets the environment numpy
reads when it loads): the robot code, and what a robot imports only once it runs (its random
streams: numpy.random with hashlib, OpenSSL kept out (`without_openssl`); argparse's help
formatter: shutil with bz2 and lzma). Imported here, a robot shares their pages instead of
making its own."""
START_S = 30.0
"""How long the launcher waits for the server to answer a request."""


def _run_child(argv: list[str], out: int, server_fds: tuple[int, ...]) -> int:
    """What a forked robot runs: `swarm ARGV` with its output on `out`."""
    # What `ps` and psutil show, so the robot reads as the process the launcher printed.
    setproctitle.setproctitle(" ".join([sys.executable, "-m", "cli", *argv]))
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
        code: Any = args.main([ROBOT], argv[1:], prog="swarm robot")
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


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m launch.forkserver", description=__doc__)
    parser.add_argument("--swarm", required=True, help="the swarm it serves (for ps and cleanup)")
    parser.parse_args()
    # The protocol's own descriptor, before anything can print: stdout goes to stderr.
    replies = os.dup(1)
    os.dup2(2, 1)
    without_openssl()
    for name in PRELOADED:
        importlib.import_module(name)
    # What the imports made lives as long as the robots: in the permanent generation, no robot's
    # collections traverse it, which would also copy every page they touch into each robot. The
    # heap the imports freed goes back to the system: a forked robot maps what is left.
    gc.collect()
    gc.freeze()
    ctypes.CDLL(None).malloc_trim(0)
    ForkServer(0, replies).serve()
    return 0


if __name__ == "__main__":
    sys.exit(main())
