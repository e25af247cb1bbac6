"""The commands that start and steer a swarm: `swarm router`, `swarm up`, `swarm eval`,
`swarm inject`, and `swarm keys` (the credentials of the secure profile)."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from pathlib import Path

from swarm import evaluation
from swarm.args import (
    PARTS,
    Command,
    add_scenario_args,
    add_viz_arg,
    check_viz_sinks,
    parts,
    positive,
    robot_ids,
)
from swarm.config import ConfigError
from swarm.faults import (
    LINK_ACTIONS,
    LINKS,
    PARTITION_LINKS,
    PROCESS_ACTIONS,
    FaultError,
    Target,
    make_fault,
)
from swarm.keys import Keys
from swarm.runtime import Inbox
from swarm.transport import (
    CA_FILE,
    DEFAULT_ENDPOINT,
    DEFAULT_SECURE_ENDPOINT,
    ROLES,
    add_zenoh_args,
    open_session,
    robot_identity,
    zenoh_args,
)

log = logging.getLogger("swarm")


def add_swarm_args(p: argparse.ArgumentParser) -> None:
    """The swarm's name and how this launcher's processes reach its router."""
    p.add_argument(
        "--swarm", default="default", help="swarm name; namespaces every key (default: %(default)s)"
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--listen",
        default=None,
        metavar="ENDPOINT",
        help="the endpoint of the router this launcher starts (default: tcp/127.0.0.1:7447; with "
        "--secure: tls/127.0.0.1:7447)",
    )
    where.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="start no router: join the one at ENDPOINT (this host's `swarm router`, which "
        "reaches the other hosts': docs/DEPLOY.md)",
    )


def add_linger_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--linger",
        type=float,
        default=LINGER_S,
        metavar="S",
        help="without the world here: stop once it has been gone S seconds (a link cut shorter "
        "than that heals; default: %(default)s)",
    )


LINGER_S = 20.0
"""How long a launcher without the world keeps its processes once the world is gone."""


def add_launch_args(p: argparse.ArgumentParser) -> None:
    """Flags of the commands that launch a whole swarm."""
    add_scenario_args(p, ("--mode", "--clock"))
    add_swarm_args(p)
    p.add_argument(
        "--only",
        type=parts,
        default=frozenset(PARTS),
        metavar="PARTS",
        help=f"start only these parts of the swarm, the rest joining from elsewhere: any of "
        f"{','.join(PARTS)} (default: all; without router, give --connect)",
    )
    p.add_argument(
        "--robot-ids",
        type=robot_ids,
        metavar="IDS",
        help="the robots this launcher starts, e.g. 0-49 or 0,3,5-9 (default: all)",
    )
    add_linger_arg(p)

    p.add_argument(
        "--zenoh-mode",
        choices=("peer", "client"),
        default=None,
        help="zenoh mode of world, Q service and robots (default: peer; with --secure: client)",
    )
    p.add_argument(
        "--secure",
        type=Path,
        metavar="DIR",
        help="the secure profile: mutual TLS with the credentials in DIR (from `swarm keys`), "
        "every process a client of the router, whose access control gives each only its own "
        "keys (docs/SECURITY.md)",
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
        "--policy",
        metavar="SPEC",
        help="robots act by this policy instead of the table, and learn nothing: module:callable "
        "or a .onnx file (docs/ENVIRONMENTS.md)",
    )
    p.add_argument(
        "--faults",
        type=Path,
        metavar="FILE",
        help="TOML schedule of faults to inject ([[fault]] at = TICK or at_s = S, ...)",
    )
    add_viz_arg(p, "save without FILE: swarm.rrd in the run directory")


def add_up_args(p: argparse.ArgumentParser) -> None:
    add_launch_args(p)
    p.add_argument(
        "--eval-every",
        type=positive,
        metavar="K",
        help="greedy learning curve: the Q service copies its tables every K episodes (and after "
        "the last), each copy evaluated greedily after the run: greedy_curve.csv",
    )
    p.add_argument(
        "--snapshot-every",
        type=positive,
        metavar="K",
        help="only the Q service's copies of --eval-every, not evaluated (a study evaluates them "
        "itself)",
    )
    p.add_argument(
        "--eval-episodes",
        type=positive,
        metavar="M",
        help="greedy episodes per checkpoint of --eval-every "
        f"(default: {evaluation.CURVE_EPISODES})",
    )


def check_up_args(ns: argparse.Namespace) -> None:
    """What argparse cannot check of `swarm up`'s flags, before anything starts."""
    if ns.eval_episodes is not None and ns.eval_every is None:
        raise ConfigError(
            "--eval-episodes needs --eval-every: it sets the greedy episodes of each checkpoint"
        )
    if ns.eval_every is not None and ns.snapshot_every is not None:
        raise ConfigError("give --eval-every or --snapshot-every, not both")


def add_eval_args(p: argparse.ArgumentParser) -> None:
    add_launch_args(p)
    p.add_argument(
        "--table",
        type=Path,
        help="the table to evaluate (qtable.npz of a run); with --policy, none is needed",
    )
    p.add_argument(
        "--jitter",
        type=float,
        default=evaluation.START_JITTER,
        metavar="M",
        help="start/goal jitter in metres (default: %(default)s)",
    )
    p.add_argument(
        "--heading-jitter",
        type=float,
        default=evaluation.HEADING_JITTER_DEG,
        metavar="DEG",
        help="start heading jitter (default: %(default)s)",
    )


def add_robots_args(p: argparse.ArgumentParser) -> None:
    """`swarm robots`: robots of a swarm whose world runs elsewhere; the scenario is the world's."""
    p.add_argument("ids", type=robot_ids, metavar="IDS", help="robot ids, e.g. 0-49 or 0,3,5-9")
    p.add_argument(
        "--swarm", default="default", help="swarm name; namespaces every key (default: %(default)s)"
    )
    p.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="the router to join, this host's (default: tcp/127.0.0.1:7447; with --secure: "
        "tls/127.0.0.1:7447)",
    )
    p.add_argument(
        "--zenoh-mode", choices=("peer", "client"), default=None, help="the robots' zenoh mode"
    )
    p.add_argument("--secure", type=Path, metavar="DIR", help="the secure profile's credentials")
    p.add_argument("--zenoh-config", type=Path, metavar="FILE", help="the robots' zenoh config")
    p.add_argument("--exec-robots", action="store_true", help="exec each robot, not forked")
    p.add_argument("--policy", metavar="SPEC", help="robots act by this policy (as swarm up)")
    p.add_argument("--run-dir", type=Path, help="where the robots' logs and counters go")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.add_argument(
        "--wait",
        type=float,
        default=60.0,
        metavar="S",
        help="seconds to wait for the world's config (default: %(default)s)",
    )
    add_linger_arg(p)
    p.set_defaults(
        scenario=None, overrides=[], robots=None, clock=None, seed=None, ticks=None,
        episodes=None, viz=[], faults=None, listen=None, only=frozenset({"robots"}),
    )  # fmt: skip


def run_robots(ns: argparse.Namespace) -> int:
    from launch.launcher import up

    ns.robot_ids, ns.connect = (
        ns.ids,
        ns.connect or (DEFAULT_ENDPOINT if ns.secure is None else DEFAULT_SECURE_ENDPOINT),
    )
    return up(ns, kind="robots")


def run_up(ns: argparse.Namespace) -> int:
    from launch.launcher import up

    check_viz_sinks(ns.viz)
    check_up_args(ns)
    return up(ns)


def run_eval(ns: argparse.Namespace) -> int:
    from launch.launcher import evaluate

    check_viz_sinks(ns.viz)
    return evaluate(ns)


def add_inject_args(p: argparse.ArgumentParser) -> None:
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


def run_inject(ns: argparse.Namespace) -> int:
    """`swarm inject`: checked before anything is sent; a refused fault changes nothing."""
    from launch.injector import NoLauncher, ask_launcher, forward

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
    with open_session(zenoh_args(ns, "launcher")) as session:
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


def add_router_args(p: argparse.ArgumentParser) -> None:
    add_zenoh_args(p, default_mode="router")
    p.add_argument(
        "--robots",
        type=positive,
        metavar="N",
        help="with --secure: the swarm's robot count, which its access control gives keys to "
        "(default: the robot certificates in DIR, robot-0.pem on)",
    )


def run_router(ns: argparse.Namespace) -> int:
    """A Python zenoh session in router mode is the router; it runs until SIGTERM or Ctrl-C.
    With --secure it enforces the swarm's access control (`launch/access.py`)."""
    z = zenoh_args(ns, "router")
    if ns.robots is not None and z.secure is None:
        raise ConfigError("--robots needs --secure: it sizes the router's access control")
    if z.secure is not None:
        from launch.access import access_control

        n = ns.robots if ns.robots is not None else robot_credentials(z.secure.directory)
        access = access_control(Keys(ns.swarm), n)
        z = dataclasses.replace(z, secure=dataclasses.replace(z.secure, access=access))
    inbox = Inbox()
    inbox.stop_on_signals()
    with open_session(z):
        log.info("router of swarm %r listening on %s", ns.swarm, ", ".join(z.listen))
        inbox.get(None)
    return 0


def robot_credentials(directory: Path) -> int:
    """How many robots, 0 to N - 1, have a certificate in a `swarm keys` directory (the router
    needs none of their keys)."""
    n = 0
    while (directory / f"{robot_identity(n)}.pem").is_file():
        n += 1
    return n


def add_keys_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("directory", type=Path, metavar="DIR", help="where the credentials go")
    p.add_argument("--robots", type=positive, required=True, metavar="N", help="robots 0 to N - 1")
    p.add_argument(
        "--days", type=positive, default=365, help="validity of the certificates (default: 365)"
    )
    p.add_argument(
        "--force", action="store_true", help="replace the credentials of a directory made before"
    )


def run_keys(ns: argparse.Namespace) -> int:
    try:
        from launch.keys import make_keys
    except ImportError as exc:
        raise ConfigError(
            f"swarm keys needs the cryptography package ({exc}): pip install -e '.[secure]'"
        ) from None
    make_keys(ns.directory, ns.robots, ns.days, ns.force)
    print(
        f"{ns.directory}: a test CA ({CA_FILE}) and a certificate and key for "
        f"{', '.join(ROLES)} and robots 0-{ns.robots - 1}, valid {ns.days} days; "
        "run with --secure DIR (docs/SECURITY.md)"
    )
    return 0


ROUTER = Command(
    "router",
    "the zenoh router every process connects to",
    add_router_args,
    run_router,
    log_name=lambda ns: "router",
)


def add_status_args(p: argparse.ArgumentParser) -> None:
    add_zenoh_args(p, default_mode="client")
    p.add_argument(
        "--timeout",
        type=float,
        default=2.0,
        metavar="S",
        help="seconds to wait for the answers (default: %(default)s)",
    )


def run_status(ns: argparse.Namespace) -> int:
    """`swarm status`: which of the swarm's processes are up, seen through this host's router
    (their liveliness tokens), and whether every robot of the world's scenario is among them.
    Exit code 0 only for a whole swarm: the world, the Q service and every robot."""
    from swarm.runtime import fetch_scenario

    keys = Keys(ns.swarm)
    with open_session(zenoh_args(ns, "launcher")) as session:
        tokens = {
            str(r.ok.key_expr).removeprefix(keys.alive("")).strip("/")
            for r in session.liveliness().get(keys.alive("**"), timeout=ns.timeout)
            if r.ok is not None
        }
        n = None
        if "world" in tokens:
            n = fetch_scenario(session, keys, ns.timeout, log).n_robots
    robots = sorted(int(t.split("/")[1]) for t in tokens if t.startswith("robot/"))
    names = {"world": "world", "qserver": "Q service", "viz": "viewer"}
    print(
        f"swarm {ns.swarm!r}: "
        + ", ".join(f"{shown} {'up' if t in tokens else 'not seen'}" for t, shown in names.items())
    )
    missing = [] if n is None else sorted(set(range(n)) - set(robots))
    of = "" if n is None else f" of {n}"
    print(f"robots up: {len(robots)}{of}" + (f" ({ids_text(robots)})" if robots else ""))
    if missing:
        print(f"robots not seen: {ids_text(missing)}")
    whole = {"world", "qserver"} <= tokens and n is not None and not missing
    return 0 if whole else 1


def ids_text(ids: list[int]) -> str:
    """Sorted ids as ranges: [0, 1, 2, 5] -> "0-2, 5" (what `--robot-ids` takes, comma-spaced)."""
    runs: list[list[int]] = []
    for i in ids:
        if runs and i == runs[-1][1] + 1:
            runs[-1][1] = i
        else:
            runs.append([i, i])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


STATUS = Command(
    "status",
    "which processes of a swarm are up, seen from this host",
    add_status_args,
    run_status,
)
ROBOTS = Command(
    "robots",
    "start robots of a swarm whose world runs elsewhere (e.g. robots 0-49 on this host)",
    add_robots_args,
    run_robots,
    description="Start robots IDS from this host's fork server, joining the swarm through the "
    "router at --connect, with the scenario the world serves. Exits, stopping them, once the "
    "world has been gone --linger seconds, or on Ctrl-C; the code is non-zero if a robot "
    "failed (docs/DEPLOY.md).",
)
KEYS = Command(
    "keys",
    "make a test CA and the credentials of the secure profile (--secure DIR)",
    add_keys_args,
    run_keys,
    description="A test CA (ca.pem, ca.key) and, for the router, the world, the Q service, the "
    "launcher (`swarm up`, `swarm inject`), the viewer and each robot, a private key (0600) and "
    "a certificate whose common name is its identity. Keep ca.key off the hosts that run "
    "processes; give each host only ca.pem and its processes' files.",
)
INJECT = Command(
    "inject",
    "inject a fault into a running swarm",
    add_inject_args,
    run_inject,
    description="Process faults (kill, pause, resume, restart) are carried out by the swarm's "
    "`swarm up` launcher; link faults (latency, loss, partition, heal) by the robot itself, "
    "through the launcher when there is one (which logs them), else directly.",
    log_name=lambda ns: "inject",
)
UP = Command(
    "up", "start a whole swarm: router, world, Q service and every robot", add_up_args, run_up
)
EVAL = Command(
    "eval",
    "evaluate a saved table greedily (frozen, epsilon 0) in a whole swarm",
    add_eval_args,
    run_eval,
)
