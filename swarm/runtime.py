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
from swarm.protocol import Config, Keys, ProtocolError, decode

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
