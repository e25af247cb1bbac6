"""Injected faults: what each one means, how it is checked, and the link stage that applies
delay, jitter and loss inside a process's own transport, so faults need no root and no netem.

A link is a class of a robot's traffic, both directions at the robot:

- `ir`: its motion broadcasts out, its neighbours' in;
- `cmd`: its commands to the world;
- `obs`: its observations from the world;
- `q`: its update batches to the Q service, the table deltas and pulls back.

Process faults (`kill`, `pause`, `resume`, `restart`) are carried out by the `swarm up` launcher,
which owns the processes; link faults (`latency`, `loss`, `partition`, `heal`) by the robot's
`LinkFaults`. Whether a message is dropped, and by how much it is delayed, depends only on the
seed, the link, the key and the message's number on that key, never on timing or thread order,
so a run with the same faults at the same ticks replays identically in lockstep.
"""

from __future__ import annotations

import dataclasses
import heapq
import itertools
import threading
import time
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from swarm.keys import parse_id
from swarm.protocol import Fault

LINKS = ("ir", "cmd", "obs", "q")
PROCESS_ACTIONS = ("kill", "pause", "resume", "restart")
LINK_ACTIONS = ("latency", "loss", "partition", "heal")
PARTITION_LINKS = {"qserver": ("q",), "world": ("obs", "cmd"), "robots": ("ir",)}
"""`partition robot:N --from PEER`: the links cut (loss 1) between robot N and PEER."""
MAX_DELAY_MS = 60_000.0


class FaultError(ValueError):
    """A fault that cannot be injected; the message says which part is wrong."""


@dataclass(frozen=True)
class Target:
    """Who a fault acts on: `robot:<id>`, `qserver`, `world` or `router`."""

    role: str
    robot: int | None = None

    @classmethod
    def parse(cls, text: str) -> Target:
        role, sep, rest = text.partition(":")
        if role in ("qserver", "world", "router") and not sep:
            return cls(role)
        robot = parse_id(rest) if role == "robot" and sep else None
        if robot is not None:
            return cls("robot", robot)
        raise FaultError(f"target {text!r}: expected robot:<id>, qserver, world or router")

    def __str__(self) -> str:
        return self.role if self.robot is None else f"{self.role}:{self.robot}"

    @property
    def process(self) -> str:
        """The launcher's name for the process."""
        return self.role if self.robot is None else f"robot-{self.robot}"


def make_fault(
    action: str,
    target: str,
    links: tuple[str, ...] = ("all",),
    delay_ms: float = 0.0,
    jitter_ms: float = 0.0,
    loss: float = 0.0,
    peer: str = "",
) -> Fault:
    """A checked Fault: `links` may hold `all`; raises FaultError naming what is wrong."""
    expanded = LINKS if "all" in links else tuple(dict.fromkeys(links))
    fault = Fault(action, target, expanded, float(delay_ms), float(jitter_ms), float(loss), peer)
    check_fault(fault, None)
    return fault


def check_fault(fault: Fault, n_robots: int | None) -> Target:
    """The fault's target if the fault is valid (for a swarm of `n_robots`, when known)."""
    if fault.action not in PROCESS_ACTIONS + LINK_ACTIONS:
        raise FaultError(
            f"action {fault.action!r}: expected one of {', '.join(PROCESS_ACTIONS + LINK_ACTIONS)}"
        )
    target = Target.parse(fault.target)
    if n_robots is not None and target.robot is not None and target.robot >= n_robots:
        raise FaultError(
            f"target {fault.target}: no such robot (the swarm has robots 0..{n_robots - 1})"
        )
    if fault.action in LINK_ACTIONS and target.role != "robot":
        raise FaultError(f"{fault.action}: link faults act on a robot's links, not {target}")
    if bad := [link for link in fault.links if link not in LINKS]:
        raise FaultError(f"link {bad[0]!r}: expected one of {', '.join(LINKS)} or all")
    if not 0 <= fault.delay_ms <= MAX_DELAY_MS:
        raise FaultError(f"--ms {fault.delay_ms:g}: expected 0 to {MAX_DELAY_MS:g}")
    if not 0 <= fault.jitter_ms <= MAX_DELAY_MS:
        raise FaultError(f"--jitter {fault.jitter_ms:g}: expected 0 to {MAX_DELAY_MS:g}")
    if not 0 <= fault.loss <= 1:
        raise FaultError(f"--p {fault.loss:g}: a probability, expected 0 to 1")
    if fault.action == "partition" and fault.peer not in PARTITION_LINKS:
        raise FaultError(
            f"partition --from {fault.peer!r}: expected one of {', '.join(PARTITION_LINKS)}"
        )
    return target


@dataclass(frozen=True)
class LinkFault:
    """What one link suffers: a delay of `delay_ms` ± `jitter_ms` (uniform) and loss `loss`."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0


class LinkFaults:
    """The faults on one robot's links, and the fate of each message that crosses them.

    Thread-safe: zenoh's thread asks about incoming messages, the main thread about outgoing
    ones and changes the faults.
    """

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.faults: dict[str, LinkFault] = {}
        self.dropped: Counter[str] = Counter()
        self.delayed: Counter[str] = Counter()
        self._numbers: Counter[tuple[str, str]] = Counter()
        self._lock = threading.Lock()

    def apply(self, fault: Fault) -> str:
        """Change the links as `fault` says (already checked); returns what is now in force."""
        with self._lock:
            faults = dict(self.faults)
            if fault.action == "heal":
                faults = {}
            elif fault.action == "partition":
                for link in PARTITION_LINKS[fault.peer]:
                    faults[link] = dataclasses.replace(faults.get(link, LinkFault()), loss=1.0)
            for link in fault.links if fault.action in ("latency", "loss") else ():
                old = faults.get(link, LinkFault())
                faults[link] = (
                    dataclasses.replace(old, delay_ms=fault.delay_ms, jitter_ms=fault.jitter_ms)
                    if fault.action == "latency"
                    else dataclasses.replace(old, loss=fault.loss)
                )
            self.faults = {k: v for k, v in faults.items() if v != LinkFault()}
            return self.describe()

    def describe(self) -> str:
        if not self.faults:
            return "no link faults"
        return "; ".join(
            f"{link}: {f.delay_ms:g}±{f.jitter_ms:g} ms, loss {f.loss:g}"
            for link, f in sorted(self.faults.items())
        )

    def fate(self, link: str, key: str, droppable: bool = True) -> float | None:
        """None to drop the next message on `key`, else the seconds to hold it back (0: none);
        a message that is not `droppable` is only ever delayed."""
        fault = self.faults.get(link)
        if fault is None:
            return 0.0
        with self._lock:
            self._numbers[link, key] += 1
            number = self._numbers[link, key]
        rng = np.random.default_rng(
            [self.seed, LINKS.index(link), zlib.crc32(key.encode()), number]
        )
        if droppable and fault.loss and rng.random() < fault.loss:
            with self._lock:
                self.dropped[link] += 1
            return None
        delay_ms = fault.delay_ms + fault.jitter_ms * rng.uniform(-1.0, 1.0)
        if delay_ms <= 0:
            return 0.0
        with self._lock:
            self.delayed[link] += 1
        return delay_ms / 1000.0

    def counters(self) -> dict:
        return {
            "link_faults": self.describe(),
            "dropped_by_link": dict(self.dropped),
            "delayed_by_link": dict(self.delayed),
        }


class Delayer:
    """Runs callables later, in due order, on one thread of its own (started on first use).

    What is still waiting at `close` is dropped and counted in `discarded`.
    """

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Callable[[], None]]] = []
        self._order = itertools.count()
        self._cond = threading.Condition()
        self._thread: threading.Thread | None = None
        self._closed = False
        self.discarded = 0

    def later(self, delay_s: float, fn: Callable[[], None]) -> None:
        with self._cond:
            if self._closed:
                self.discarded += 1
                return
            heapq.heappush(self._heap, (time.monotonic() + delay_s, next(self._order), fn))
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="delayer", daemon=True)
                self._thread.start()
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._closed and (not self._heap or self._heap[0][0] > time.monotonic()):
                    self._cond.wait(None if not self._heap else self._heap[0][0] - time.monotonic())
                if self._closed:
                    return
                _, _, fn = heapq.heappop(self._heap)
            fn()

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self.discarded += len(self._heap)
            self._heap.clear()
            self._cond.notify()
        if self._thread is not None:
            self._thread.join()
