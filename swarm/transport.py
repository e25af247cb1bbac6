"""Zenoh session setup shared by every process: CLI flags, config, opening with clear errors.

Modelled on the zenoh-python examples' common.py: `--mode`, `--connect`, `--listen`,
`--zenoh-config`, multicast scouting always off (endpoints are explicit).
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import socket
from dataclasses import dataclass
from importlib.util import find_spec
from pathlib import Path

import zenoh

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_SWARM = "default"
CONNECT_TIMEOUT_S = 5.0
ROUTERS_ONLY = {"router": [], "peer": ["router"], "client": ["router"]}
"""`scouting/gossip/autoconnect` of a session with `mesh` off."""


class TransportError(RuntimeError):
    """The session could not be opened: the message says which endpoint and why."""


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
        default=default_mode,
        help="zenoh mode (default: %(default)s)",
    )
    g.add_argument(
        "--connect",
        "-e",
        action="append",
        default=None,
        metavar="ENDPOINT",
        help=f"endpoint to connect to (default: {DEFAULT_ENDPOINT})",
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


def zenoh_args(ns: argparse.Namespace) -> ZenohArgs:
    """Defaults: a router listens on the default endpoint; others connect to it and listen on loopback."""
    if ns.mode == "router":
        listen = tuple(ns.listen or [DEFAULT_ENDPOINT])
        connect = tuple(ns.connect or [])
    else:
        connect = tuple(ns.connect or [DEFAULT_ENDPOINT])
        listen = tuple(ns.listen or (["tcp/127.0.0.1:0"] if ns.mode == "peer" else []))
    return ZenohArgs(ns.mode, connect, listen, ns.zenoh_config)


def shipped_config(mode: str) -> Path:
    """The zenoh config file deploy/zenoh/<mode>.json5 that the project ships. Found from the
    package's spec, not `importlib.resources`, which imports tempfile, shutil, zipfile and the
    compression modules into every process (1.5 MB resident in a fresh interpreter)."""
    spec = find_spec("deploy")
    if spec is None or not spec.submodule_search_locations:
        raise TransportError("the deploy package (its zenoh configs) is not installed")
    return Path(spec.submodule_search_locations[0]) / "zenoh" / f"{mode}.json5"


def make_config(z: ZenohArgs) -> zenoh.Config:
    path = Path(z.config_file) if z.config_file else shipped_config(z.mode)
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
        conf.insert_json5("connect/timeout_ms", str(int(z.connect_timeout_s * 1000)))
        conf.insert_json5("connect/exit_on_failure", "true")
    return conf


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
            port = re.search(r"tcp/[^ \]:]+:\d+", text)
            raise TransportError(
                f"cannot listen on {port.group(0) if port else list(z.listen)}: address already in use"
            ) from None
        if "Unable to connect" in text:
            raise TransportError(
                f"cannot reach {', '.join(z.connect)} within {z.connect_timeout_s:g} s: "
                "is `swarm router` running there?"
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
