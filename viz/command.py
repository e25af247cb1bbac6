"""`swarm viz` (and `python -m viz`): its flags, and what runs it."""

from __future__ import annotations

import argparse

from swarm.args import Command, VizSink, add_process_args, add_viz_arg, check_viz_sinks
from swarm.config import ConfigError
from swarm.transport import zenoh_args


def add_args(p: argparse.ArgumentParser) -> None:
    add_viz_arg(p, "default: spawn")
    p.add_argument(
        "--recording-id",
        metavar="ID",
        help="rerun recording id; processes logging with the same id merge into one recording "
        "(default: a new one)",
    )
    # A client of the router, not a peer in the swarm's mesh: the world and the Q service
    # would link to it directly, and while a busy, niced viewer was slow to take those links the
    # router no longer brokered their samples to it (a recording without a run's first ticks).
    add_process_args(
        p, "the recording (--viz save without FILE) and the viewer's counters", "client"
    )


def run(ns: argparse.Namespace) -> int:
    from viz.node import main

    check_viz_sinks(ns.viz)
    if ns.run_dir is None and any(s.kind == "save" and s.target is None for s in ns.viz):
        raise ConfigError("--viz save: give a file (save=FILE.rrd) or --run-dir")
    sinks = ns.viz or [VizSink("spawn")]
    return main(zenoh_args(ns, "viewer"), ns.swarm, ns.run_dir, sinks, ns.recording_id, ns.wait)


COMMAND = Command(
    "viz",
    "the viewer: streams the swarm to rerun, live or recorded",
    add_args,
    run,
    log_name=lambda ns: "viz",
)
