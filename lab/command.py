"""`swarm study`: its flags, and what runs it."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

from swarm.args import Command, positive

_SEEDS = re.compile(r"(\d+)(?:-(\d+))?")


def seeds(text: str) -> tuple[int, ...]:
    """Seeds as a researcher types them: a range `0-7`, a list `0,2,5`, or both `0-3,9`."""
    out: list[int] = []
    for part in text.split(","):
        m = _SEEDS.fullmatch(part.strip())
        if m is None:
            raise argparse.ArgumentTypeError(
                f"expected seeds as a range 0-7, a list 0,2,5 or both 0-3,9, got {text!r}"
            )
        first, last = int(m[1]), int(m[2] or m[1])
        if last < first:
            raise argparse.ArgumentTypeError(f"{part.strip()!r}: a range goes up, as in 0-7")
        out += range(first, last + 1)
    twice = sorted({s for s in out if out.count(s) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"seed {twice[0]} given twice in {text!r}")
    return tuple(out)


def add_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("study", type=Path, help="study TOML file (deploy/studies/*.toml)")
    p.add_argument("--quick", action="store_true", help="the study's [quick] sizes: a few minutes")
    p.add_argument(
        "--seeds",
        type=seeds,
        metavar="0-7|0,2,5|0-3,9",
        help="the seeds of every cell, instead of the file's (or --quick's)",
    )
    p.add_argument(
        "--episodes",
        type=positive,
        metavar="N",
        help="training episodes per run, instead of the file's (or --quick's)",
    )
    p.add_argument(
        "--eval-episodes",
        type=positive,
        metavar="M",
        help="greedy evaluation episodes per run, instead of the file's (or --quick's)",
    )
    p.add_argument(
        "--eval-every",
        type=positive,
        metavar="K",
        help="greedy checkpoints every K training episodes, instead of the file's",
    )
    p.add_argument(
        "--jobs", type=positive, default=2, help="runs in parallel (default: %(default)s)"
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument("--run-dir", type=Path, help="where the results go")
    where.add_argument(
        "--resume",
        type=Path,
        metavar="RUN_DIR",
        help="finish the study RUN_DIR was started with (the same file and flags): the runs "
        "in its results.csv are kept, the others run",
    )


def run(ns: argparse.Namespace) -> int:
    from lab.sweep import main

    return main(ns)


STUDY = Command("study", "run a sweep of training runs and greedy evaluations", add_args, run)
