"""What every command shares: flag types, the scenario and viewer flags, and the one driver that
runs a command (`swarm COMMAND ...` and `python -m world ...` alike).

Each process package declares its own command (`world/command.py` and the like): its flags,
built from these helpers, and the function that runs it. `cli/` gathers them into `swarm`.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from swarm.config import SECTIONS, ConfigError, Scenario, load_scenario
from swarm.keys import Keys
from swarm.log import setup_logging
from swarm.transport import TransportError, add_zenoh_args


@dataclass(frozen=True)
class Command:
    """One subcommand of `swarm`: its name and help, its flags, and what runs it."""

    name: str
    help: str
    add_args: Callable[[argparse.ArgumentParser], None]
    """Declares the command's flags on its parser."""
    run: Callable[[argparse.Namespace], int]
    """Runs the parsed command; returns the exit code. Heavy imports go inside it, so that
    `swarm robot` does not load what `swarm study` needs."""
    description: str | None = None
    log_name: Callable[[argparse.Namespace], str] | None = None
    """The process name on its log lines and of its log file in --run-dir; None: the command
    sets up no logging of its own (it logs as the launcher's console does)."""


def main(commands: Sequence[Command], argv: list[str] | None = None, prog: str = "swarm") -> int:
    """Parse `argv` against `commands` (a subcommand each, or the one command itself when there
    is just one) and run it; a bad scenario, flag or transport is one clear line and an exit code."""
    ap = argparse.ArgumentParser(
        prog=prog, description=commands[0].description if len(commands) == 1 else None
    )
    ap.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    if len(commands) == 1:
        commands[0].add_args(ap)
        ap.set_defaults(command=commands[0].name)
    else:
        sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
        for c in commands:
            c.add_args(sub.add_parser(c.name, help=c.help, description=c.description))
    ns = ap.parse_args(argv)
    command = next(c for c in commands if c.name == ns.command)
    try:
        try:
            Keys(getattr(ns, "swarm", "swarm"))  # validate the name before opening anything
        except ValueError as exc:
            raise ConfigError(str(exc)) from None
        if command.log_name is not None:
            name = command.log_name(ns)
            run_dir: Path | None = getattr(ns, "run_dir", None)
            setup_logging(name, run_dir / f"{name}.log" if run_dir else None, ns.log_level)
        return command.run(ns)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except TransportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


def non_negative(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a number >= 0, got {value}")
    return value


def positive(text: str) -> int:
    value = non_negative(text)
    if value == 0:
        raise argparse.ArgumentTypeError("expected a number >= 1, got 0")
    return value


def tick_list(text: str) -> frozenset[int]:
    try:
        ticks = frozenset(int(t) for t in text.split(",") if t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected ticks like 100,250") from None
    if any(t < 0 for t in ticks):
        raise argparse.ArgumentTypeError(f"{text!r}: ticks must be >= 0")
    return ticks


PARTS = ("router", "world", "qserver", "robots")
"""What `swarm up --only` may start (the viewer comes with --viz)."""


def parts(text: str) -> frozenset[str]:
    """`--only world,qserver`: the parts of the swarm this launcher starts."""
    chosen = frozenset(p.strip() for p in text.split(",") if p.strip())
    unknown = sorted(chosen - set(PARTS))
    if unknown or not chosen:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected a comma-separated list of {', '.join(PARTS)}"
        )
    return chosen


def robot_ids(text: str) -> frozenset[int]:
    """`0-49` or `0,3,5-9`: robot ids (checked against the scenario's robots once it is known)."""
    ids: set[int] = set()
    for part in text.split(","):
        first, dash, last = part.strip().partition("-")
        try:
            lo, hi = int(first), int(last if dash else first)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{text!r}: expected robot ids such as 0-49 or 0,3,5-9"
            ) from None
        if lo < 0 or hi < lo:
            raise argparse.ArgumentTypeError(
                f"{part.strip()!r}: expected FIRST-LAST, 0 <= FIRST <= LAST"
            )
        ids.update(range(lo, hi + 1))
    return frozenset(ids)


# --- the scenario -------------------------------------------------------------------------------


def add_scenario_args(p: argparse.ArgumentParser, clock_flags: tuple[str, ...] | None) -> None:
    """The scenario file and what may change it (`--robots`, `--set`); with `clock_flags`, what
    a run of it takes too (the clock, the seed, stop limits). Without, a command that only
    reads the scenario (`swarm scene`) still gives `scenario_from_args` what it reads."""
    p.add_argument("scenario", type=Path, help="scenario TOML file (deploy/scenarios/*.toml)")
    p.add_argument(
        "--robots", type=positive, metavar="N", help="number of robots (first N, or N random ones)"
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        type=override,
        metavar="SECTION.FIELD=VALUE",
        help="change one scenario field, VALUE in TOML syntax (e.g. learning.epsilon=0.05)",
    )
    if clock_flags is None:
        p.set_defaults(clock=None, seed=None)
        return
    p.add_argument(
        *clock_flags,
        dest="clock",
        choices=("lockstep", "realtime"),
        help="clock mode (default: the scenario's)",
    )
    p.add_argument(
        "--seed", type=non_negative, help="seed of every random stream (default: the scenario's)"
    )
    p.add_argument(
        "--ticks", type=non_negative, metavar="N", help="stop after N ticks (0: no limit)"
    )
    p.add_argument(
        "--episodes", type=non_negative, metavar="N", help="stop after N episodes (0: no limit)"
    )
    p.add_argument("--run-dir", type=Path, help="where logs, the table and metrics go")


def override(text: str) -> tuple[str, str, object, str]:
    """`section.field=value` with a TOML value, for --set: (section, field, value, text)."""
    key, eq, value = text.partition("=")
    section, dot, name = key.strip().partition(".")
    if not eq or not dot or not section or not name:
        raise argparse.ArgumentTypeError(f"expected SECTION.FIELD=VALUE, got {text!r}")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        raise argparse.ArgumentTypeError(
            f"{key}: {value!r} is not a TOML value (strings need quotes)"
        ) from None
    return section, name, parsed, text


def scenario_from_args(ns: argparse.Namespace) -> Scenario:
    """The scenario file, then the --set flags, then --robots: a larger arena set on the command
    line is where --robots N random robots are placed. The --set flags are checked together, so
    settings that must change together (e.g. `merge` and `alpha_schedule`) can, in any order."""
    scenario = load_scenario(ns.scenario)
    sets: dict[str, dict[str, object]] = {}
    for section, name, value, _ in ns.overrides:
        if section not in SECTIONS:
            raise ConfigError(
                f"--set {section}.{name}: no section {section!r} (one of {', '.join(SECTIONS)})"
            )
        sets.setdefault(section, {})[name] = value
    if sets:
        given = ", ".join(f"{s}.{n}" for s, names in sets.items() for n in names)
        scenario = scenario.replace(**sets, source=f"--set {given}")
    if ns.robots is not None:
        scenario = scenario.with_robots(ns.robots)
    changes: dict = {}
    if ns.clock:
        changes["clock"] = {"mode": ns.clock}
    if ns.seed is not None:
        changes["seed"] = ns.seed
    return scenario.replace(**changes) if changes else scenario


def stop_condition(ns: argparse.Namespace, scenario: Scenario) -> tuple[int, int]:
    """(ticks, episodes): the flags win; `--ticks` alone means no episode limit."""
    if ns.ticks is None and ns.episodes is None:
        return scenario.run.ticks, scenario.run.episodes
    return ns.ticks or 0, ns.episodes or 0


def add_process_args(p: argparse.ArgumentParser, keeps: str, default_mode: str = "peer") -> None:
    """Flags of a process that takes its scenario from the world."""
    p.add_argument("--run-dir", type=Path, help=f"where {keeps} go")
    p.add_argument(
        "--wait",
        type=float,
        default=30.0,
        metavar="S",
        help="seconds to wait for the world's config",
    )
    add_zenoh_args(p, default_mode)


# --- the viewer's sinks -------------------------------------------------------------------------


@dataclass(frozen=True)
class VizSink:
    """Where `swarm viz` sends the view: spawn a native viewer, connect to a running one, serve
    the web viewer, or save a recording. `target` is the URL, WEB_PORT:GRPC_PORT or file."""

    kind: str
    target: str | None = None

    def __str__(self) -> str:
        return self.kind if self.target is None else f"{self.kind}={self.target}"


VIZ_SINKS = "spawn, connect[=URL], serve[=WEB_PORT:GRPC_PORT] or save[=FILE.rrd]"
WEB_PORT, GRPC_PORT = 9090, 9876
"""Ports of `--viz serve` without ports (rerun's defaults)."""


def viz_sink(text: str) -> VizSink:
    """A `--viz` value, checked before anything starts."""
    kind, eq, target = text.partition("=")
    if kind not in ("spawn", "connect", "serve", "save"):
        raise argparse.ArgumentTypeError(f"expected {VIZ_SINKS}, got {text!r}")
    if eq and not target:
        raise argparse.ArgumentTypeError(f"{kind}=: nothing after '='")
    if kind == "spawn" and eq:
        raise argparse.ArgumentTypeError(f"spawn takes no value, got {text!r}")
    if kind == "connect" and eq and not target.startswith(("rerun://", "rerun+http")):
        raise argparse.ArgumentTypeError(
            f"connect={target}: expected a rerun gRPC URL such as {grpc_url(GRPC_PORT)}"
        )
    sink = VizSink(kind, target or None)
    if kind == "serve":
        serve_ports(sink)
    return sink


def serve_ports(sink: VizSink) -> tuple[int, int]:
    """(web port, gRPC port) of a serve sink."""
    if sink.target is None:
        return WEB_PORT, GRPC_PORT
    web, colon, grpc = sink.target.partition(":")
    if not colon or not web.isdigit() or not grpc.isdigit():
        raise argparse.ArgumentTypeError(
            f"serve={sink.target}: expected two ports WEB_PORT:GRPC_PORT, e.g. serve=9090:9876"
        )
    ports = int(web), int(grpc)
    if not all(0 < p < 65536 for p in ports) or ports[0] == ports[1]:
        raise argparse.ArgumentTypeError(
            f"serve={sink.target}: expected two different ports in 1..65535"
        )
    return ports


def check_viz_sinks(sinks: list[VizSink]) -> None:
    """One sink of each kind: two would fight over the same port or file."""
    kinds = [s.kind for s in sinks]
    twice = sorted({k for k in kinds if kinds.count(k) > 1})
    if twice:
        raise ConfigError(f"--viz {twice[0]} given twice (one sink of each kind)")


def grpc_url(port: int) -> str:
    """The address a rerun gRPC server on this host serves its recordings on."""
    return f"rerun+http://127.0.0.1:{port}/proxy"


def web_viewer_url(web_port: int, grpc_port: int) -> str:
    """The page of the served web viewer, already pointed at the gRPC server."""
    return f"http://127.0.0.1:{web_port}/?url={quote(grpc_url(grpc_port), safe='')}"


def add_viz_arg(p: argparse.ArgumentParser, default_help: str) -> None:
    p.add_argument(
        "--viz",
        action="append",
        default=[],
        type=viz_sink,
        metavar="SINK",
        help=f"stream the view to rerun: {VIZ_SINKS}; repeatable ({default_help})",
    )
