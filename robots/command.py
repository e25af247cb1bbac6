"""`swarm robot ID` (and `python -m robots ID`): its flags, and what runs it."""

from __future__ import annotations

import argparse
import sys

from swarm.args import Command, add_process_args, non_negative
from swarm.transport import robot_identity, zenoh_args


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("id", type=non_negative, help="robot id (0-based index in the scenario)")
    p.add_argument(
        "--resume",
        action="store_true",
        help="a restart: continue the counters this robot left in --run-dir",
    )
    p.add_argument(
        "--policy",
        metavar="SPEC",
        help="act by this policy instead of the table, learning nothing: module:callable or a "
        ".onnx file (docs/ENVIRONMENTS.md)",
    )
    add_process_args(p, "the robot's counters")


def without_openssl() -> None:
    """Keep OpenSSL's libcrypto out of a robot process, before numpy.random loads: its import
    of `secrets` brings `hmac`, whose `_hashlib` maps libcrypto in every robot, which hashes
    nothing. hashlib and hmac fall back to their built-in code without it."""
    sys.modules.setdefault("_hashlib", None)  # type: ignore[arg-type]


def run(ns: argparse.Namespace) -> int:
    without_openssl()
    from robots.node import main

    z = zenoh_args(ns, robot_identity(ns.id))
    return main(ns.id, z, ns.swarm, ns.run_dir, ns.wait, ns.resume, ns.policy)


COMMAND = Command("robot", "one robot", add_args, run, log_name=lambda ns: f"robot-{ns.id}")
