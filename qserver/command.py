"""`swarm qserver` (and `python -m qserver`): its flags, and what runs it."""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm.args import Command, add_process_args, positive
from swarm.config import ConfigError, load_scenario
from swarm.transport import zenoh_args


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", type=Path, help="scenario file (default: ask the world)")
    p.add_argument("--table", type=Path, help="start from this saved table (.npz)")
    p.add_argument(
        "--snapshot-every",
        type=positive,
        default=0,
        metavar="K",
        help="copy the tables to RUN_DIR/snapshots/episode-NNNNN.npz at every K-th episode "
        "boundary (0 included) and after the last episode (needs --run-dir)",
    )
    add_process_args(p, "the table checkpoint and counters")


def run(ns: argparse.Namespace) -> int:
    from qserver.node import main

    if ns.table is not None and not ns.table.is_file():
        raise ConfigError(f"{ns.table}: --table: no such file")
    if ns.snapshot_every and ns.run_dir is None:
        raise ConfigError("--snapshot-every needs --run-dir: the snapshots go to RUN_DIR/snapshots")
    scenario = load_scenario(ns.scenario) if ns.scenario else None
    z = zenoh_args(ns, "qserver")
    return main(z, ns.swarm, ns.run_dir, ns.table, scenario, ns.wait, ns.snapshot_every)


COMMAND = Command(
    "qserver",
    "the Q-table service (the shared score base)",
    add_args,
    run,
    log_name=lambda ns: "qserver",
)
