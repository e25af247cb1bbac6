"""`swarm world` (and `python -m world`): its flags, and what runs it."""

from __future__ import annotations

import argparse

from swarm.args import Command, add_scenario_args, scenario_from_args, stop_condition, tick_list
from swarm.transport import add_zenoh_args, zenoh_args


def add_args(p: argparse.ArgumentParser) -> None:
    add_scenario_args(p, ("--clock",))
    p.add_argument(
        "--hold-at",
        type=tick_list,
        default=frozenset(),
        metavar="T,T,...",
        help="ticks at which to wait for the launcher's scheduled faults (set by swarm up)",
    )
    add_zenoh_args(p)


def run(ns: argparse.Namespace) -> int:
    from world.node import main

    scenario = scenario_from_args(ns)
    ticks, episodes = stop_condition(ns, scenario)
    z = zenoh_args(ns, "world")
    return main(scenario, z, ns.swarm, ns.run_dir, ticks, episodes, ns.hold_at)


COMMAND = Command(
    "world",
    "the world: physics, sensors, episodes, the clock",
    add_args,
    run,
    log_name=lambda ns: "world",
)
