"""What every process's thin adapter needs around its core: one inbox, signals, stats files.

Zenoh callbacks run on zenoh's threads; they only enqueue, so each core runs on its process's
main thread alone and needs no locks.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import zenoh

from swarm.config import ConfigError, Scenario, scenario_from_dict
from swarm.log import Rejections
from swarm.protocol import Config, Keys, ProtocolError, decode, encode

STOP = "stop"


class Inbox:
    """A single queue of (tag, item) fed by zenoh callbacks and signal handlers."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()

    def handler(self, tag: str) -> Callable[[Any], None]:
        put = self._q.put
        return lambda item: put((tag, item))

    def put(self, tag: str, item: Any = None) -> None:
        self._q.put((tag, item))

    def get(self, timeout: float | None) -> tuple[str, Any] | None:
        """The next item, or None when `timeout` seconds pass first (None waits forever)."""
        try:
            return self._q.get(timeout=None if timeout is None else max(0.0, timeout))
        except queue.Empty:
            return None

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


def fetch_scenario(
    session: zenoh.Session, keys: Keys, wait_s: float, log: logging.Logger
) -> Scenario:
    """Ask the world for the scenario, retrying until `wait_s` passes."""
    deadline = time.monotonic() + wait_s
    told = False
    while True:
        for reply in session.get(keys.config, timeout=1.0):
            if reply.ok is None:
                continue
            try:
                msg = decode(reply.ok.payload.to_bytes(), Config)
                return scenario_from_dict(msg.scenario, source=f"config served on {keys.config}")
            except (ProtocolError, ConfigError) as exc:
                raise SystemExit(
                    f"error: the world's config on {keys.config} is unusable: {exc}"
                ) from None
        if time.monotonic() >= deadline:
            raise SystemExit(
                f"error: no world answered on {keys.config} within {wait_s:g} s; is `swarm world` "
                f"running with --swarm {keys.swarm} and reachable through --connect?"
            )
        if not told:
            log.info("waiting for a world on %s", keys.config)
            told = True


class LazyPublisher:
    """A publisher for observer-facing traffic that skips encoding and sending while no
    subscriber matches its key (zenoh would drop such a sample anyway). Not `lazy` when a
    subscriber must not miss a sample to a late matching notice. Lossy unless `reliable`
    (congestion BLOCK: a sample is never dropped for a full queue)."""

    def __init__(
        self, session: zenoh.Session, key: str, lazy: bool = True, reliable: bool = False
    ) -> None:
        if reliable:
            self._pub = session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        else:
            self._pub = session.declare_publisher(key)
        self.lazy = lazy
        self.matched = self._pub.matching_status.matching
        self._listener = self._pub.declare_matching_listener(self._on_matching)

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        self.matched = status.matching

    def send(self, make: Callable[[], Any]) -> None:
        """Encode and send the message `make()` builds, if anyone listens."""
        if self.matched or not self.lazy:
            self._pub.put(encode(make()))

    def undeclare(self) -> None:
        self._listener.undeclare()
        self._pub.undeclare()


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

    def on(self, tag: str, handler: Callable[[Any], None]) -> Callable[[Any], None]:
        """Handle inbox items tagged `tag`; returns the callback that enqueues them."""
        self._handlers[tag] = handler
        return self.inbox.handler(tag)

    def subscribe(self, key: str, tag: str, handler: Callable[[zenoh.Sample], None]) -> None:
        self._decls.append(self.session.declare_subscriber(key, self.on(tag, handler)))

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

    def publisher(self, key: str, *, lockstep: bool = False) -> zenoh.Publisher:
        """`lockstep` traffic is never dropped (congestion BLOCK) and skips batching (express)."""
        if lockstep:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK, express=True
            )
        else:
            pub = self.session.declare_publisher(key)
        self._decls.append(pub)
        return pub

    def lazy_publisher(self, key: str, reliable: bool = False) -> LazyPublisher:
        pub = LazyPublisher(self.session, key, reliable=reliable)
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
        for d in reversed(self._decls):
            d.undeclare()
        self._decls.clear()
