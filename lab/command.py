"""`swarm study`: its flags, and what runs it."""

from __future__ import annotations

import argparse
from pathlib import Path

from swarm.args import Command, positive


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", type=Path, help="study TOML file (deploy/studies/*.toml)")
    p.add_argument("--quick", action="store_true", help="the study's [quick] sizes: a few minutes")
    p.add_argument(
        "--jobs", type=positive, default=2, help="runs in parallel (default: %(default)s)"
    )
    p.add_argument("--run-dir", type=Path, help="where the results go")


def run(ns: argparse.Namespace) -> int:
    from lab.sweep import main

    return main(ns)


STUDY = Command("study", "run a sweep of training runs and greedy evaluations", add_args, run)
