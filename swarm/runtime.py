"""What every process's thin adapter needs around its core: one inbox, signals, stats files.

Zenoh callbacks run on zenoh's threads; they only enqueue, so each core runs on its process's
main thread alone and needs no locks.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import json
import logging
import os
import queue
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from swarm.codec import decode, encode
from swarm.config import ConfigError, Scenario, scenario_from_dict
from swarm.faults import LINK_ACTIONS, Delayer, FaultError, LinkFaults, check_fault
from swarm.keys import Keys
from swarm.log import Rejections
from swarm.protocol import Config, Fault, ProtocolError

STOP = "stop"
_WAKE = ("wake", None)
"""What `Inbox.put_quiet` puts in the inbox's queue to wake the main thread."""


class Inbox:
    """A single queue of (tag, item) fed by zenoh callbacks and signal handlers.

    Quiet items (`put_quiet`) wait in a side queue without waking the main thread until as many
    are in as it said it `expect`s: a lockstep world waiting for 16 commands wakes once, not 16
    times (each wake is a futex call on zenoh's thread, a context switch, and Python's lock
    handed over and back). Every other item wakes it at once, and a wait's timeout still ends
    it: a quiet item that never comes costs what it cost before, a late wake.
    """

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self._quiet: deque[tuple[str, Any]] = deque()
        self._expected = 1

    def handler(self, tag: str) -> zenoh.handlers.Callback:
        """A zenoh callback that enqueues `(tag, item)` on zenoh's own thread: enqueueing is
        all it does, so it needs no Python thread of its own (zenoh's default, `indirect`,
        starts one per subscriber and adds a thread hop to every sample)."""
        put = self._q.put
        return zenoh.handlers.Callback(lambda item: put((tag, item)), indirect=False)

    def put(self, tag: str, item: Any = None) -> None:
        self._q.put((tag, item))

    def put_quiet(self, tag: str, item: Any = None) -> None:
        """Enqueue without waking the main thread, unless it expects no more than are in now."""
        self._quiet.append((tag, item))
        if len(self._quiet) >= self._expected:
            self._q.put(_WAKE)  # once in too often is harmless: `get` skips what it finds

    def expect(self, count: float) -> None:
        """Main thread: wake for quiet items only once `count` of them are in (at least 1;
        `math.inf`: only with another item or the timeout)."""
        self._expected = max(1, count)

    def take_quiet(self) -> list[tuple[str, Any]]:
        """The quiet items in now, taken out."""
        items = []
        while self._quiet:
            items.append(self._quiet.popleft())
        return items

    def get(self, timeout: float | None) -> tuple[str, Any] | None:
        """The next item (quiet ones first), or None when `timeout` seconds pass first (None
        waits forever)."""
        deadline = None if timeout is None else time.monotonic() + max(0.0, timeout)
        while True:
            if self._quiet:
                return self._quiet.popleft()
            try:
                left = None if deadline is None else max(0.0, deadline - time.monotonic())
                item = self._q.get(timeout=left)
            except queue.Empty:
                return self._quiet.popleft() if self._quiet else None
            if item is not _WAKE:
                return item

    def stop_on_signals(self) -> None:
        """SIGTERM and SIGINT put STOP in the inbox, so the main loop ends cleanly."""
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: self.put(STOP))


def liveliness_put(sample: zenoh.Sample) -> bool:
    """True if a liveliness sample says the token appeared, False if it vanished."""
    return sample.kind == zenoh.SampleKind.PUT


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write atomically, so a reader never sees half a file."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    os.replace(tmp, path)


CONFIG_RETRY_S = 0.5
"""Pause before asking a world that is up but did not answer for its config again."""


def fetch_scenario(
    session: zenoh.Session, keys: Keys, wait_s: float, log: logging.Logger
) -> Scenario:
    """Ask the world for the scenario once its liveliness token is there, until `wait_s` passes.

    Waiting on the token, not retrying the get: a get that no queryable matches ends at once, so
    a hundred robots retrying it while the world starts would spin, and take the CPU the world
    and the other robots need to start."""
    deadline = time.monotonic() + wait_s
    changed = threading.Event()
    up = threading.Event()

    def on_token(sample: zenoh.Sample) -> None:
        (up.set if liveliness_put(sample) else up.clear)()
        changed.set()

    sub = session.liveliness().declare_subscriber(
        keys.alive("world"), zenoh.handlers.Callback(on_token, indirect=False), history=True
    )
    try:
        while True:
            if not up.is_set():
                log.info("waiting for a world on %s", keys.config)
            if up.wait(max(0.0, deadline - time.monotonic())):
                changed.clear()
                for reply in session.get(keys.config, timeout=1.0):
                    if reply.ok is None:
                        continue
                    try:
                        msg = decode(reply.ok.payload.to_bytes(), Config)
                        return scenario_from_dict(
                            msg.scenario, source=f"config served on {keys.config}", drawn=True
                        )
                    except (ProtocolError, ConfigError) as exc:
                        raise SystemExit(
                            f"error: the world's config on {keys.config} is unusable: {exc}"
                        ) from None
                # A world that is up but did not answer (starting, or gone): ask again when its
                # token changes, or after a pause.
                changed.wait(min(CONFIG_RETRY_S, max(0.0, deadline - time.monotonic())))
            if time.monotonic() >= deadline:
                raise SystemExit(
                    f"error: no world answered on {keys.config} within {wait_s:g} s; is `swarm world` "
                    f"running with --swarm {keys.swarm} and reachable through --connect?"
                )
    finally:
        sub.undeclare()


class LazyPublisher:
    """A publisher for observer-facing traffic that skips encoding and sending while no
    subscriber matches its key (zenoh would drop such a sample anyway). Not `lazy` when a
    subscriber must not miss a sample to a late matching notice. Lossy unless `reliable`
    (congestion BLOCK: a sample is never dropped for a full queue)."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        lazy: bool = True,
        through: Callable[[str, Callable[[], None]], bool] | None = None,
        reliable: bool = False,
        on_match: Callable[[], None] | None = None,
    ) -> None:
        if reliable:
            self._pub = session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        else:
            self._pub = session.declare_publisher(key)
        self.key = key
        self.lazy = lazy
        self._through = through
        """The link stage (`Node.through`) each send crosses, if any."""
        self._on_match = on_match
        """Called on zenoh's thread whenever `matched` changes."""
        self.matched = self._pub.matching_status.matching
        self._listener = self._pub.declare_matching_listener(
            zenoh.handlers.Callback(self._on_matching, indirect=False)
        )

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        self.matched = status.matching
        if self._on_match is not None:
            self._on_match()

    def send(self, make: Callable[[], Any]) -> None:
        """Encode and send the message `make()` builds, if anyone listens."""
        if self.matched or not self.lazy:
            payload = encode(make())
            if self._through is None:
                self._pub.put(payload)
            else:
                self._through(self.key, lambda: self._pub.put(payload))

    def undeclare(self) -> None:
        self._listener.undeclare()
        self._pub.undeclare()


class LinkPublisher:
    """A publisher whose puts cross the injected faults of one link (`Node.through`)."""

    def __init__(self, node: Node, link: str, pub: zenoh.Publisher) -> None:
        self.node = node
        self.link = link
        self.pub = pub
        self.key = str(pub.key_expr)

    def put(self, payload: bytes) -> bool:
        """Send now, later or never, as the link's faults say; False if the fault dropped it."""
        return self.node.through(self.link, self.key, lambda: self.pub.put(payload))

    def undeclare(self) -> None:
        self.pub.undeclare()


class Node:
    """What every process's adapter shares: one inbox that all its zenoh callbacks feed, the
    entities it declared (undeclared on close), a stop flag, and the decoding of what arrives
    with bad messages counted and reported."""

    def __init__(self, session: zenoh.Session, log: logging.Logger) -> None:
        self.session = session
        self.inbox = Inbox()
        self.stopping = False
        self.rejections = Rejections(log)
        self._handlers: dict[str, Callable[[Any], None]] = {}
        self._decls: list[Any] = []
        self.link_faults: LinkFaults | None = None
        """Injected link faults, for processes that accept them (`accept_faults`)."""
        self.delayer = Delayer()
        self.cpu_at_run: float | None = None
        """The process's CPU seconds when its run began (`begin_run`)."""

    def begin_run(self) -> None:
        """Mark the start of the run (the world's first tick, a robot's first act, the Q
        service's first tick or update), once: `cpu` then tells the run from the start-up."""
        if self.cpu_at_run is None:
            self.cpu_at_run = time.process_time()

    def cpu(self) -> dict[str, float | None]:
        """The summary's CPU counters: `cpu_s`, all the process's CPU seconds, and `cpu_run_s`,
        those since its run began (None if it never did), which per-step figures divide."""
        now = time.process_time()
        run = None if self.cpu_at_run is None else round(now - self.cpu_at_run, 3)
        return {"cpu_s": round(now, 3), "cpu_run_s": run}

    def on(
        self,
        tag: str,
        handler: Callable[[Any], None],
        link: str | None = None,
        droppable: bool = True,
        deliver: Callable[[Any], None] | None = None,
        quiet: bool = False,
    ) -> zenoh.handlers.Callback:
        """Handle inbox items tagged `tag`; returns the callback that enqueues them, through
        the faults of `link` if given (delays only, unless `droppable`), as quiet items if
        `quiet` (`Inbox.put_quiet`). With `deliver`, each sample goes to it instead, on zenoh's
        thread, and it puts `tag` items in the inbox when the main thread should wake."""
        self._handlers[tag] = handler
        if link is None and deliver is None and not quiet:
            return self.inbox.handler(tag)
        put = deliver or functools.partial(self.inbox.put_quiet if quiet else self.inbox.put, tag)

        def arrive(sample: zenoh.Sample) -> None:
            faults = self.link_faults
            if link is None or faults is None or not faults.faults:  # on every sample
                put(sample)
                return
            self.through(link, str(sample.key_expr), lambda: put(sample), droppable)

        return zenoh.handlers.Callback(arrive, indirect=False)

    def through(
        self, link: str, key: str, deliver: Callable[[], None], droppable: bool = True
    ) -> bool:
        """Deliver a message on `key` now, later or never, as the faults injected on `link`
        say; False if it was dropped."""
        faults = self.link_faults
        if faults is None or not faults.faults:
            deliver()
            return True
        delay = faults.fate(link, key, droppable)
        if delay is None:
            return False
        if delay:
            self.delayer.later(delay, deliver)
        else:
            deliver()
        return True

    def accept_faults(self, key: str, seed: int, target: str, log: logging.Logger) -> None:
        """Serve `key`, on which `swarm inject` (through the launcher) sets this process's link
        faults; the reply says what is in force, or why the fault was refused."""
        self.link_faults = faults = LinkFaults(seed)

        def answer(query: zenoh.Query) -> None:
            try:
                if query.payload is None:
                    raise ProtocolError("no fault in the query")
                fault = decode(query.payload.to_bytes(), Fault)
                check_fault(fault, None)
                if fault.target != target:
                    raise FaultError(f"this is {target}, not {fault.target}")
                if fault.action not in LINK_ACTIONS:
                    raise FaultError(f"{fault.action}: not a link fault")
            except (ProtocolError, FaultError) as exc:
                query.reply_err(str(exc).encode())
                return
            now = faults.apply(fault)
            log.warning("injected %s: %s", fault.action, now)
            query.reply(query.key_expr, now.encode())

        self.serve(key, answer)

    def subscribe(
        self,
        key: str,
        tag: str,
        handler: Callable[[zenoh.Sample], None],
        link: str | None = None,
        droppable: bool = True,
        quiet: bool = False,
    ) -> None:
        callback = self.on(tag, handler, link, droppable, quiet=quiet)
        self._decls.append(self.session.declare_subscriber(key, callback))

    def watch(self, key: str, tag: str, handler: Callable[[zenoh.Sample], None]) -> None:
        """Liveliness of `key` (with history): the handler gets PUT and DELETE samples."""
        sub = self.session.liveliness().declare_subscriber(key, self.on(tag, handler), history=True)
        self._decls.append(sub)

    def serve(
        self, key: str, handler: Callable[[zenoh.Query], None], *, inline: bool = False
    ) -> None:
        """A queryable answered on the main thread (or, `inline`, on zenoh's thread for
        immutable answers), then dropped, which finalises the query."""

        def answer(query: zenoh.Query) -> None:
            handler(query)
            query.drop()

        callback = answer if inline else self.on(f"query {key}", answer)
        self._decls.append(self.session.declare_queryable(key, callback))

    def publisher(
        self, key: str, *, express: bool = False, lossless: bool = False, link: str | None = None
    ) -> zenoh.Publisher | LinkPublisher:
        """`express` traffic skips batching. `lossless` traffic is never dropped for a full queue
        (congestion BLOCK): what a lockstep run waits for, and the update batches, whose
        accounting must hold. The rest is dropped then, as a radio would lose it, rather than
        held: a router that cannot pass a BLOCK message on to a slow link holds every other
        message behind it, the other hosts' too (docs/FAULTS.md, "Between hosts, emulated").
        With `link`, puts cross that link's injected faults."""
        congestion = zenoh.CongestionControl.BLOCK if lossless else zenoh.CongestionControl.DROP
        pub = self.session.declare_publisher(key, congestion_control=congestion, express=express)
        wrapped = pub if link is None else LinkPublisher(self, link, pub)
        self._decls.append(wrapped)
        return wrapped

    def lazy_publisher(
        self, key: str, reliable: bool = False, on_match: Callable[[], None] | None = None
    ) -> LazyPublisher:
        pub = LazyPublisher(self.session, key, reliable=reliable, on_match=on_match)
        self._decls.append(pub)
        return pub

    def announce(self, key: str) -> None:
        """Declare this process's liveliness token."""
        self._decls.append(self.session.liveliness().declare_token(key))

    def handle(self, item: tuple[str, Any] | None) -> None:
        if item is None:
            return
        tag, payload = item
        if tag == STOP:
            self.stopping = True
        else:
            self._handlers[tag](payload)

    def receive(self, sample: zenoh.Sample, cls: type) -> Any:
        """The decoded message, or None after counting and reporting why it was refused."""
        try:
            return decode(sample.payload.to_bytes(), cls)
        except ProtocolError as exc:
            self.reject(str(sample.key_expr), str(exc))
            return None

    def reject(self, sender: str, reason: str) -> None:
        self.rejections(sender, reason)

    def close(self) -> None:
        self.delayer.close()
        for d in reversed(self._decls):
            d.undeclare()
        self._decls.clear()


LOW_PRIORITY = 19
"""The nice value of a process that yields the CPU (`yield_cpu`): the lowest priority."""


def yield_cpu(nice: int = LOW_PRIORITY) -> None:
    """Run every thread of this process at `nice` from now on. Linux keeps a nice value per
    thread, and a thread inherits its creator's: the threads zenoh started are lowered one by
    one (until a pass finds none new: one not yet lowered may start another meanwhile), and
    those started later are lowered with them. Raising a nice value needs no privilege; one
    already higher is kept."""
    lowered: set[int] = set()
    while True:
        try:
            tids = {int(t) for t in os.listdir("/proc/self/task")} - lowered
        except OSError:  # no /proc: this thread alone
            tids = set() if lowered else {0}
        if not tids:
            return
        for tid in tids:
            with contextlib.suppress(OSError):  # a thread that ended meanwhile
                now = os.getpriority(os.PRIO_PROCESS, tid)
                os.setpriority(os.PRIO_PROCESS, tid, max(now, nice))
        lowered |= tids


def die_with_parent() -> None:
    """Die if the parent process dies (PR_SET_PDEATHSIG): in a child before it execs or runs."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)
