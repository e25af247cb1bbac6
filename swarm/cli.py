"""The `swarm` command: one subcommand per process, and `swarm up` for the whole swarm."""

from __future__ import annotations

import argparse
import logging
import sys
import tomllib
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

from swarm.config import SECTIONS, ConfigError, Scenario, load_scenario
from swarm.faults import (
    LINK_ACTIONS,
    LINKS,
    PARTITION_LINKS,
    PROCESS_ACTIONS,
    FaultError,
    Target,
    make_fault,
)
from swarm.log import setup_logging
from swarm.protocol import Keys
from swarm.runtime import Inbox
from swarm.transport import TransportError, add_zenoh_args, open_session, zenoh_args

log = logging.getLogger("swarm")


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


def add_scenario_args(p: argparse.ArgumentParser, clock_flags: tuple[str, ...]) -> None:
    p.add_argument("scenario", type=Path, help="scenario TOML file (deploy/scenarios/*.toml)")
    p.add_argument(
        "--robots", type=positive, metavar="N", help="number of robots (first N, or N random ones)"
    )
    p.add_argument(
        *clock_flags,
        dest="clock",
        choices=("lockstep", "realtime"),
        help="clock mode (default: the scenario's)",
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
    """The scenario file, then each --set, then --robots: a larger arena set on the command line
    is where --robots N random robots are placed."""
    scenario = load_scenario(ns.scenario)
    for section, name, value, _ in ns.overrides:
        if section not in SECTIONS:
            raise ConfigError(
                f"--set {section}.{name}: no section {section!r} (one of {', '.join(SECTIONS)})"
            )
        scenario = scenario.replace(**{section: {name: value}}, source=f"--set {section}.{name}")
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


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="swarm", description=__doc__)
    ap.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("router", help="the zenoh router every process connects to")
    add_zenoh_args(p, default_mode="router")

    p = sub.add_parser("world", help="the world: physics, sensors, episodes, the clock")
    add_scenario_args(p, ("--clock",))
    p.add_argument(
        "--hold-at",
        type=tick_list,
        default=frozenset(),
        metavar="T,T,...",
        help="ticks at which to wait for the launcher's scheduled faults (set by swarm up)",
    )
    add_zenoh_args(p)

    p = sub.add_parser("qserver", help="the Q-table service (the shared score base)")
    p.add_argument("--scenario", type=Path, help="scenario file (default: ask the world)")
    p.add_argument("--table", type=Path, help="start from this saved table (.npz)")
    add_process_args(p, "the table checkpoint and counters")

    p = sub.add_parser("robot", help="one robot")
    p.add_argument("id", type=non_negative, help="robot id (0-based index in the scenario)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="a restart: continue the counters this robot left in --run-dir",
    )
    add_process_args(p, "the robot's counters")

    add_inject_parser(sub)

    p = sub.add_parser("up", help="start a whole swarm: router, world, Q service and every robot")
    add_scenario_args(p, ("--mode", "--clock"))
    add_launch_args(p)

    p = sub.add_parser("viz", help="the viewer: streams the swarm to rerun, live or recorded")
    add_viz_arg(p, "default: spawn")
    p.add_argument(
        "--recording-id",
        metavar="ID",
        help="rerun recording id; processes logging with the same id merge into one recording "
        "(default: a new one)",
    )
    add_process_args(p, "the recording (--viz save without FILE) and the viewer's counters")

    add_study_parser(sub)

    p = sub.add_parser(
        "eval", help="evaluate a saved table greedily (frozen, epsilon 0) in a whole swarm"
    )
    add_scenario_args(p, ("--mode", "--clock"))
    add_launch_args(p)
    p.add_argument(
        "--table", type=Path, required=True, help="the table to evaluate (qtable.npz of a run)"
    )
    p.add_argument(
        "--jitter",
        type=float,
        default=0.1,
        metavar="M",
        help="start/goal jitter in metres (default: %(default)s)",
    )
    p.add_argument(
        "--heading-jitter",
        type=float,
        default=10.0,
        metavar="DEG",
        help="start heading jitter (default: %(default)s)",
    )
    return ap


def add_study_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("study", help="run a sweep of training runs and greedy evaluations")
    p.add_argument("study", type=Path, help="study TOML file (deploy/studies/*.toml)")
    p.add_argument("--quick", action="store_true", help="the study's [quick] sizes: a few minutes")
    p.add_argument(
        "--jobs", type=positive, default=2, help="runs in parallel (default: %(default)s)"
    )
    p.add_argument("--run-dir", type=Path, help="where the results go")


def add_inject_parser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "inject",
        help="inject a fault into a running swarm",
        description="Process faults (kill, pause, resume, restart) are carried out by the swarm's "
        "`swarm up` launcher; link faults (latency, loss, partition, heal) by the robot itself, "
        "through the launcher when there is one (which logs them), else directly.",
    )
    p.add_argument("action", choices=PROCESS_ACTIONS + LINK_ACTIONS, help="what to inject")
    p.add_argument("target", help="robot:<id>, qserver, world or router")
    p.add_argument("--ms", type=float, default=0.0, help="latency: delay in milliseconds")
    p.add_argument("--jitter", type=float, default=0.0, help="latency: +- uniform jitter in ms")
    p.add_argument("--p", type=float, default=1.0, help="loss: probability (default: 1)")
    p.add_argument(
        "--link",
        action="append",
        choices=(*LINKS, "all"),
        help="the robot's links to act on (repeatable; default: all)",
    )
    p.add_argument(
        "--from", dest="peer", default="", choices=tuple(PARTITION_LINKS), help="partition: from"
    )
    add_zenoh_args(p, default_mode="client")


def tick_list(text: str) -> frozenset[int]:
    try:
        ticks = frozenset(int(t) for t in text.split(",") if t)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected ticks like 100,250") from None
    if any(t < 0 for t in ticks):
        raise argparse.ArgumentTypeError(f"{text!r}: ticks must be >= 0")
    return ticks


def add_process_args(p: argparse.ArgumentParser, keeps: str) -> None:
    """Flags of a process that takes its scenario from the world."""
    p.add_argument("--run-dir", type=Path, help=f"where {keeps} go")
    p.add_argument(
        "--wait",
        type=float,
        default=30.0,
        metavar="S",
        help="seconds to wait for the world's config",
    )
    add_zenoh_args(p)


def add_launch_args(p: argparse.ArgumentParser) -> None:
    """Flags of the commands that launch a whole swarm."""
    p.add_argument(
        "--swarm", default="default", help="swarm name; namespaces every key (default: %(default)s)"
    )
    p.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help="router endpoint (default: tcp/127.0.0.1:7447)",
    )
    p.add_argument(
        "--zenoh-mode",
        choices=("peer", "client"),
        default="peer",
        help="zenoh mode of world, Q service and robots",
    )
    p.add_argument(
        "--exec-robots",
        action="store_true",
        help="start each robot as a new interpreter, not forked from one that imported the robot "
        "code once (slower to start; no memory shared between robots)",
    )
    p.add_argument(
        "--zenoh-config",
        type=Path,
        metavar="FILE",
        help="zenoh JSON5 config for world, Q service and robots (default: deploy/zenoh/<mode>.json5)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument(
        "--faults",
        type=Path,
        metavar="FILE",
        help="TOML schedule of faults to inject ([[fault]] at = TICK or at_s = S, ...)",
    )
    add_viz_arg(p, "save without FILE: swarm.rrd in the run directory")


def main(argv: list[str] | None = None) -> int:
    ns = parser().parse_args(argv)
    try:
        return run(ns)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except TransportError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


def run(ns: argparse.Namespace) -> int:
    try:
        Keys(getattr(ns, "swarm", "study"))  # validate the name before opening anything
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if ns.command == "study":
        from deploy.study import main as study_main

        return study_main(ns)
    check_viz_sinks(getattr(ns, "viz", []))
    if ns.command in ("up", "eval"):
        from deploy.launcher import evaluate, up

        return up(ns) if ns.command == "up" else evaluate(ns)
    run_dir: Path | None = getattr(ns, "run_dir", None)
    name = {"robot": f"robot-{getattr(ns, 'id', '')}"}.get(ns.command, ns.command)
    setup_logging(name, run_dir / f"{name}.log" if run_dir else None, ns.log_level)
    z = zenoh_args(ns)
    if ns.command == "inject":
        return inject(ns, z)
    if ns.command == "router":
        return run_router(z, ns.swarm)
    if ns.command == "world":
        from world.node import main as world_main

        scenario = scenario_from_args(ns)
        ticks, episodes = stop_condition(ns, scenario)
        return world_main(scenario, z, ns.swarm, run_dir, ticks, episodes, ns.hold_at)
    if ns.command == "qserver":
        from qserver.node import main as q_main

        if ns.table is not None and not ns.table.is_file():
            raise ConfigError(f"{ns.table}: --table: no such file")
        scenario = load_scenario(ns.scenario) if ns.scenario else None
        return q_main(z, ns.swarm, run_dir, ns.table, scenario, ns.wait)
    if ns.command == "viz":
        from viz.node import main as viz_main

        if run_dir is None and any(s.kind == "save" and s.target is None for s in ns.viz):
            raise ConfigError("--viz save: give a file (save=FILE.rrd) or --run-dir")

        return viz_main(
            z, ns.swarm, run_dir, ns.viz or [VizSink("spawn")], ns.recording_id, ns.wait
        )
    from robots.node import main as robot_main

    return robot_main(ns.id, z, ns.swarm, run_dir, ns.wait, ns.resume)


def inject(ns: argparse.Namespace, z) -> int:
    """`swarm inject`: checked before anything is sent; a refused fault changes nothing."""
    from deploy.injector import NoLauncher, ask_launcher, forward

    try:
        fault = make_fault(
            ns.action,
            ns.target,
            tuple(ns.link or ("all",)),
            ns.ms,
            ns.jitter,
            ns.p if ns.action == "loss" else 0.0,
            ns.peer,
        )
    except FaultError as exc:
        raise ConfigError(str(exc)) from None
    keys = Keys(ns.swarm)
    with open_session(z) as session:
        try:
            try:
                answer = ask_launcher(session, keys, fault, timeout_s=10.0)
            except NoLauncher:
                target = Target.parse(fault.target)
                if fault.action in PROCESS_ACTIONS or target.robot is None:
                    raise
                answer = forward(session, keys, target.robot, fault)
        except FaultError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 1
    print(answer)
    return 0


def run_router(z, swarm: str) -> int:
    """A Python zenoh session in router mode is the router; it runs until SIGTERM or Ctrl-C."""
    inbox = Inbox()
    inbox.stop_on_signals()
    with open_session(z):
        log.info("router of swarm %r listening on %s", swarm, ", ".join(z.listen))
        inbox.get(None)
    return 0
