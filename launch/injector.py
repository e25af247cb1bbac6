"""The launcher's side of fault injection: `swarm inject` and `--faults` schedules.

The launcher owns the processes, so it carries out process faults itself (signals, restarts)
and forwards link faults to the robot's control key, where the robot's own transport stage
applies them. Every fault, injected live or scheduled, is logged with the tick it met in
`faults.csv` of the run directory.
"""

from __future__ import annotations

import csv
import signal
import threading
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from swarm.codec import decode, encode
from swarm.config import ConfigError
from swarm.faults import FaultError, Target, check_fault, make_fault
from swarm.keys import Keys
from swarm.protocol import Delta, Fault, ProtocolError, Tick
from swarm.runtime import liveliness_put

CONTROL_TIMEOUT_S = 3.0
"""How long a robot may take to answer a link fault."""
FIELDS = ("action", "target", "link", "ms", "jitter", "p", "from")
"""Options of a scheduled fault, named as `swarm inject`'s flags."""


class QServiceWatch:
    """What the launcher needs to know of the Q service at a scheduled tick. Before a process
    fault at tick t it waits until tick t-1 is merged (from the deltas), so the batches a robot
    sent before the fault are in; after restarting the Q service it waits until the new one
    announces itself, so the world goes on with a serving Q service however long the start
    takes (a lockstep run then replays whatever the timing)."""

    def __init__(self) -> None:
        self.tick = -1
        self.lives = 0
        """How many times the Q service's liveliness token has appeared."""
        self._cond = threading.Condition()

    def on_delta(self, sample: zenoh.Sample) -> None:
        try:
            tick = decode(sample.payload.to_bytes(), Delta).tick
        except ProtocolError:
            return
        with self._cond:
            if tick > self.tick:
                self.tick = tick
                self._cond.notify_all()

    def on_alive(self, sample: zenoh.Sample) -> None:
        if liveliness_put(sample):
            with self._cond:
                self.lives += 1
                self._cond.notify_all()

    def wait_for(self, tick: int, timeout_s: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: self.tick >= tick, timeout_s)

    def wait_for_life(self, lives: int, timeout_s: float) -> bool:
        """Wait until the token has appeared more than `lives` times."""
        with self._cond:
            return self._cond.wait_for(lambda: self.lives > lives, timeout_s)


class NoLauncher(FaultError):
    """Nobody answered on the launcher's key: the swarm was not started by `swarm up`."""


@dataclass(frozen=True)
class Scheduled:
    """One entry of a fault schedule: the fault, at a world tick or seconds after the start."""

    fault: Fault
    at_tick: int | None = None
    at_s: float | None = None


def fault_from_options(options: dict[str, Any], where: str) -> Fault:
    """A fault from `swarm inject`-style options; errors say `where` it came from."""
    unknown = sorted(set(options) - set(FIELDS))
    if unknown:
        raise ConfigError(f"{where}: unknown field {unknown[0]!r}; expected {', '.join(FIELDS)}")
    for name in ("action", "target"):
        if not isinstance(options.get(name), str):
            raise ConfigError(f"{where}.{name}: expected a string")
    links = options.get("link", "all")
    try:
        return make_fault(
            options["action"],
            options["target"],
            tuple(links) if isinstance(links, list) else (str(links),),
            float(options.get("ms", 0.0)),
            float(options.get("jitter", 0.0)),
            float(options.get("p", 1.0 if options["action"] == "loss" else 0.0)),
            str(options.get("from", "")),
        )
    except (FaultError, TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from None


def load_schedule(path: Path, n_robots: int) -> list[Scheduled]:
    """Read a `[[fault]]` TOML schedule: `at = <tick>` or `at_s = <seconds>`, then the options
    of `swarm inject` (action, target, link, ms, jitter, p, from)."""
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{path}: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    entries = raw.get("fault", [])
    if set(raw) - {"fault"} or not isinstance(entries, list):
        raise ConfigError(f"{path}: expected only [[fault]] entries")
    schedule = []
    for i, entry in enumerate(entries):
        where = f"{path}: fault[{i}]"
        entry = dict(entry)
        at, at_s = entry.pop("at", None), entry.pop("at_s", None)
        if (at is None) == (at_s is None):
            raise ConfigError(f"{where}: give exactly one of at (a tick) or at_s (seconds)")
        if at is not None and (type(at) is not int or at < 0):
            raise ConfigError(f"{where}.at: expected a tick >= 0, got {at!r}")
        if at_s is not None and (type(at_s) not in (int, float) or at_s < 0):
            raise ConfigError(f"{where}.at_s: expected seconds >= 0, got {at_s!r}")
        fault = fault_from_options(entry, where)
        try:
            check_fault(fault, n_robots)
        except FaultError as exc:
            raise ConfigError(f"{where}: {exc}") from None
        schedule.append(Scheduled(fault, at, None if at_s is None else float(at_s)))
    return sorted(schedule, key=lambda s: (s.at_tick is None, s.at_tick or 0, s.at_s or 0.0))


def describe(fault: Fault) -> str:
    parts = [fault.action, fault.target]
    if fault.action in ("latency", "loss"):
        parts.append(f"links {','.join(fault.links)}")
    if fault.action == "latency":
        parts.append(f"{fault.delay_ms:g}±{fault.jitter_ms:g} ms")
    if fault.action == "loss":
        parts.append(f"p {fault.loss:g}")
    if fault.action == "partition":
        parts.append(f"from {fault.peer}")
    return " ".join(parts)


class Injector:
    """Applies faults to a running swarm and logs them; `process` hooks are the launcher's."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        n_robots: int,
        run_dir: Path,
        signal_process: Callable[[str, signal.Signals], str],
        restart_process: Callable[[str], str],
    ) -> None:
        self.session = session
        self.keys = keys
        self.n_robots = n_robots
        self.signal_process = signal_process
        self.restart_process = restart_process
        self.last_tick: zenoh.Sample | None = None
        self.started = time.monotonic()
        self._f = (run_dir / "faults.csv").open("a", newline="", encoding="utf-8")
        self._log = csv.writer(self._f)
        if self._f.tell() == 0:
            self._log.writerow(["time_s", "tick", "source", "fault", "result"])

    def tick(self) -> int | None:
        """The world's latest tick the launcher heard of (decoded only when needed)."""
        if self.last_tick is None:
            return None
        try:
            return decode(self.last_tick.payload.to_bytes(), Tick).tick
        except ProtocolError:
            return None

    def inject(self, fault: Fault, source: str, tick: int | None = None) -> str:
        """Carry out one fault (at `tick`, if the world holds there); raises FaultError
        (nothing changed) if it cannot be."""
        try:
            target = check_fault(fault, self.n_robots)
            result = self._carry_out(fault, target)
        except FaultError as exc:
            self._record(source, fault, f"refused: {exc}", tick)
            raise
        self._record(source, fault, result, tick)
        return result

    def _carry_out(self, fault: Fault, target: Target) -> str:
        if fault.action == "kill":
            return self.signal_process(target.process, signal.SIGKILL)
        if fault.action == "pause":
            return self.signal_process(target.process, signal.SIGSTOP)
        if fault.action == "resume":
            return self.signal_process(target.process, signal.SIGCONT)
        if fault.action == "restart":
            return self.restart_process(target.process)
        assert target.robot is not None
        return forward(self.session, self.keys, target.robot, fault)

    def _record(self, source: str, fault: Fault, result: str, tick: int | None) -> None:
        elapsed = round(time.monotonic() - self.started, 3)
        tick = self.tick() if tick is None else tick
        self._log.writerow([elapsed, tick, source, describe(fault), result])
        self._f.flush()

    def close(self) -> None:
        self._f.close()


def forward(session: zenoh.Session, keys: Keys, robot: int, fault: Fault) -> str:
    """Send a link fault to the robot's control key; its answer, or FaultError."""
    key = keys.control(robot)
    for reply in session.get(key, payload=encode(fault), timeout=CONTROL_TIMEOUT_S):
        if reply.ok is not None:
            return f"robot {robot}: {reply.ok.payload.to_string()}"
        why = reply.err.payload.to_string()
        if why == "Timeout":  # zenoh's own error reply: the queryable exists but did not answer
            why = f"robot {robot} did not answer within {CONTROL_TIMEOUT_S:g} s (paused?)"
        raise FaultError(why)
    raise FaultError(f"robot {robot} did not answer on {key}: is it running?")


def ask_launcher(session: zenoh.Session, keys: Keys, fault: Fault, timeout_s: float) -> str:
    """`swarm inject`: hand a fault to the swarm's launcher; its answer, or FaultError."""
    for reply in session.get(keys.launcher, payload=encode(fault), timeout=timeout_s):
        if reply.ok is not None:
            return reply.ok.payload.to_string()
        raise FaultError(reply.err.payload.to_string())
    raise NoLauncher(
        f"no `swarm up` launcher answered on {keys.launcher}: is swarm {keys.swarm!r} running "
        "and reachable through --connect?"
    )
