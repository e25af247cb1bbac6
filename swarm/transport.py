"""Zenoh session setup shared by every process: CLI flags, config, opening with clear errors.

Modelled on the zenoh-python examples' common.py: `--mode`, `--connect`, `--listen`,
`--zenoh-config`, multicast scouting always off (endpoints are explicit). `--secure DIR` is the
secure profile (docs/SECURITY.md): mutual TLS with the process's own certificate from `swarm
keys`, every process a client of the router, whose access control gives each only its own keys.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import socket
from dataclasses import dataclass
from importlib.util import find_spec
from pathlib import Path
from typing import Any

import zenoh

from swarm.config import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_SECURE_ENDPOINT = "tls/127.0.0.1:7447"
"""The router's endpoint in the secure profile: TLS, on loopback unless `--listen` says otherwise."""
DEFAULT_SWARM = "default"
CONNECT_TIMEOUT_S = 5.0
ROUTERS_ONLY = {"router": [], "peer": ["router"], "client": ["router"]}
"""`scouting/gossip/autoconnect` of a session with `mesh` off."""


class TransportError(RuntimeError):
    """The session could not be opened: the message says which endpoint and why."""


CA_FILE = "ca.pem"
"""The certificate of the test CA in a `swarm keys` directory; `<identity>.pem` and
`<identity>.key` beside it are each process's certificate and private key."""
ROLES = ("router", "world", "qserver", "launcher", "viewer")
"""The identities of the secure profile other than the robots' (`robot_identity`): the common
names of their certificates, which the router's access control knows them by."""


def robot_identity(robot: int) -> str:
    return f"robot-{robot}"


@dataclass(frozen=True)
class Secure:
    """A process in the secure profile: whose credentials it holds, in which directory, and for
    the router the access control it enforces (`launch/access.py`)."""

    directory: Path
    identity: str
    access: dict[str, Any] | None = None
    """The router's access-control `rules`, `subjects` and `policies`; None for every other
    process."""

    @property
    def ca(self) -> Path:
        return self.directory / CA_FILE

    @property
    def certificate(self) -> Path:
        return self.directory / f"{self.identity}.pem"

    @property
    def private_key(self) -> Path:
        return self.directory / f"{self.identity}.key"


def check_credentials(directory: Path, identities: list[str]) -> None:
    """Refuse, before anything starts, a directory that lacks the CA or a credential needed."""
    if not directory.is_dir():
        raise ConfigError(f"--secure {directory}: no such directory (make it with `swarm keys`)")
    if not (directory / CA_FILE).is_file():
        raise ConfigError(f"--secure {directory}: no {CA_FILE} (make it with `swarm keys`)")
    creds = (Secure(directory, i) for i in identities)
    missing = [
        c.identity for c in creds if not (c.certificate.is_file() and c.private_key.is_file())
    ]
    if missing:
        shown = ", ".join(missing[:5]) + (
            f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        )
        raise ConfigError(
            f"--secure {directory}: no certificate and key for {shown} (`swarm keys {directory} "
            "--robots N --force` makes a new set)"
        )


@dataclass(frozen=True)
class ZenohArgs:
    """How a process joins the zenoh network."""

    mode: str
    """'peer', 'client' or 'router'."""
    connect: tuple[str, ...]
    """Endpoints to connect to (the router)."""
    listen: tuple[str, ...]
    """Endpoints to listen on."""
    config_file: str | None = None
    """A zenoh JSON5 config file applied before the flags above."""
    connect_timeout_s: float = CONNECT_TIMEOUT_S
    """How long to keep trying the connect endpoints before giving up."""
    mesh: bool = True
    """Connect to every peer that gossip names. False: to routers only, and the peers that want
    this one connect to it (a robot that hears no broadcasts needs no link to other robots,
    and a full mesh costs each robot a link, buffers and keep-alives per robot)."""
    secure: Secure | None = None
    """The secure profile: mutual TLS with these credentials (and the router's access control)."""


def add_zenoh_args(parser: argparse.ArgumentParser, default_mode: str = "peer") -> None:
    g = parser.add_argument_group("zenoh")
    g.add_argument(
        "--swarm",
        default=DEFAULT_SWARM,
        help="swarm name; namespaces every key (default: %(default)s)",
    )
    g.add_argument(
        "--mode",
        choices=("peer", "client", "router"),
        default=None,
        help=f"zenoh mode (default: {default_mode}; with --secure: {secure_mode(default_mode)})",
    )
    parser.set_defaults(default_mode=default_mode)
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to connect to (default: {DEFAULT_ENDPOINT}; with --secure: "
        f"{DEFAULT_SECURE_ENDPOINT})",
    )
    g.add_argument(
        "--listen",
        "-l",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help="endpoint to listen on",
    )
    g.add_argument(
        "--zenoh-config",
        "--config",
        dest="zenoh_config",
        metavar="FILE",
        help="zenoh JSON5 config file",
    )
    g.add_argument(
        "--secure",
        type=Path,
        metavar="DIR",
        help="the secure profile: mutual TLS with this process's credentials in DIR (from "
        "`swarm keys`); every process but the router is its client (docs/SECURITY.md)",
    )


def secure_mode(default_mode: str) -> str:
    """The mode of a process in the secure profile: the router stays one, everyone else is its
    client, since its access control acts only on what passes through it."""
    return "router" if default_mode == "router" else "client"


def zenoh_args(ns: argparse.Namespace, identity: str) -> ZenohArgs:
    """Defaults: a router listens on the default endpoint; others connect to it and listen on
    loopback. `identity` names the credentials this process holds with `--secure`."""
    secure = None
    mode = ns.mode or ns.default_mode
    if ns.secure is not None:
        mode = secure_mode(ns.default_mode)
        if ns.mode not in (None, mode):
            raise ConfigError(
                f"--mode {ns.mode}: with --secure this process is a {mode} (the router's access "
                "control acts only on what passes through it)"
            )
        check_credentials(ns.secure, [identity])
        secure = Secure(ns.secure.resolve(), identity)
    default = DEFAULT_ENDPOINT if secure is None else DEFAULT_SECURE_ENDPOINT
    if mode == "router":
        listen = tuple(ns.listen or [default])
        connect = tuple(ns.connect or [])
    else:
        connect = tuple(ns.connect or [default])
        listen = tuple(ns.listen or (["tcp/127.0.0.1:0"] if mode == "peer" else []))
    if secure is not None:
        check_tls_endpoints((*connect, *listen))
    return ZenohArgs(mode, connect, listen, ns.zenoh_config, secure=secure)


def check_tls_endpoints(endpoints: tuple[str, ...]) -> None:
    """With --secure every link is TLS: a tcp/ endpoint would be a link without it."""
    plain = [e for e in endpoints if not e.startswith("tls/")]
    if plain:
        raise ConfigError(f"{plain[0]}: with --secure every endpoint is tls/HOST:PORT")


def shipped_config(name: str) -> Path:
    """The zenoh config file deploy/zenoh/<name>.json5 that the project ships. Found from the
    package's spec, not `importlib.resources`, which imports tempfile, shutil, zipfile and the
    compression modules into every process (1.5 MB resident in a fresh interpreter)."""
    spec = find_spec("deploy")
    if spec is None or not spec.submodule_search_locations:
        raise TransportError("the deploy package (its zenoh configs) is not installed")
    return Path(spec.submodule_search_locations[0]) / "zenoh" / f"{name}.json5"


def make_config(z: ZenohArgs) -> zenoh.Config:
    default = z.mode if z.secure is None else f"secure-{z.mode}"
    path = Path(z.config_file) if z.config_file else shipped_config(default)
    try:
        conf = zenoh.Config.from_file(str(path))
    except Exception as exc:
        raise TransportError(f"{path}: not a valid zenoh config: {exc}") from None
    conf.insert_json5("mode", json.dumps(z.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(z.listen)))
    conf.insert_json5("connect/endpoints", json.dumps(list(z.connect)))
    if not z.mesh:
        conf.insert_json5("scouting/gossip/autoconnect", json.dumps(ROUTERS_ONLY))
    if z.connect:
        # Give up within seconds, with a clear error, unless the file says otherwise: the router
        # of a host (host-router.json5) starts without the other hosts' routers and keeps trying.
        if conf.get_json("connect/timeout_ms") == "null":
            conf.insert_json5("connect/timeout_ms", str(int(z.connect_timeout_s * 1000)))
        if conf.get_json("connect/exit_on_failure") == "null":
            conf.insert_json5("connect/exit_on_failure", "true")
    if z.secure is not None:
        fill_secure(conf, z.secure, z.mode, path)
    return conf


def fill_secure(conf: zenoh.Config, secure: Secure, mode: str, path: Path) -> None:
    """Put the credentials' paths (and the router's access control) into a secure config, and
    refuse one that would not be secure: mutual TLS off, or a router without a deny-by-default
    access control."""
    side = "listen" if mode == "router" else "connect"
    tls = {
        "root_ca_certificate": str(secure.ca),
        f"{side}_private_key": str(secure.private_key),
        f"{side}_certificate": str(secure.certificate),
    }
    for name, value in tls.items():
        conf.insert_json5(f"transport/link/tls/{name}", json.dumps(value))
    if mode == "router":
        if secure.access is None:
            raise TransportError("a router in the secure profile needs its access control")
        for name in ("rules", "subjects", "policies"):
            conf.insert_json5(f"access_control/{name}", json.dumps(secure.access[name]))
    wanted = {"transport/link/tls/enable_mtls": True}
    if mode == "router":
        wanted |= {"access_control/enabled": True, "access_control/default_permission": "deny"}
    for key, value in wanted.items():
        if json.loads(conf.get_json(key)) != value:
            raise TransportError(
                f"{path}: with --secure, {key.replace('/', '.')} must be {json.dumps(value)}"
            )


ZENOH_THREADS = (
    "(app: (worker_threads: 1), rx: (handover: app), acc: (handover: app), net: (handover: app),"
    " tx: (worker_threads: 1))"
)
"""Zenoh's thread pools in a robot process (`ZENOH_RUNTIME`, unless set already): one worker
thread that polls the sockets, receives and runs the callbacks, and one that sends. zenoh's
default polls, receives (on two threads) and sends on threads of their own, so each message that
came in woke two threads in turn; with this a lockstep robot's CPU per step fell by 14-26 %
(docs/PERFORMANCE.md). Sending keeps its own thread: a blocking put (a full queue) made on the
receiving thread, as a callback may, must not wait on itself. The world and the Q service, with
a link per robot, keep zenoh's default: on one receiving thread, a realtime world of 200 robots
answered fewer steps in time."""


def few_zenoh_threads() -> None:
    """Before the process's first session: zenoh's pools on two threads (`ZENOH_THREADS`)."""
    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_THREADS)


def open_session(z: ZenohArgs) -> zenoh.Session:
    """Open a session or raise TransportError within seconds (port in use, router unreachable)."""
    zenoh.init_log_from_env_or("error")
    conf = make_config(z)
    # zenoh's threads inherit this mask: SIGTERM/SIGINT then always reach the main thread, whose
    # blocking waits they interrupt (a signal taken by another thread would not wake it).
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        text = str(exc)
        if "Address already in use" in text:
            port = re.search(r"t(?:cp|ls)/[^ \]:]+:\d+", text)
            raise TransportError(
                f"cannot listen on {port.group(0) if port else list(z.listen)}: address already in use"
            ) from None
        if "Unable to connect" in text:
            hint = "is `swarm router` running there?"
            if z.secure is not None:
                hint = (
                    f"is a `swarm router --secure` running there, with certificates of the CA "
                    f"in {z.secure.directory}?"
                )
            raise TransportError(
                f"cannot reach {', '.join(z.connect)} within {z.connect_timeout_s:g} s: {hint}"
            ) from None
        raise TransportError(
            f"cannot open a zenoh session ({z.mode}): {text.split(' at /')[0]}"
        ) from None
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def free_endpoint() -> str:
    """A loopback TCP endpoint on a port that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"
