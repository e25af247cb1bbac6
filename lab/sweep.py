"""`swarm study STUDY.toml`: every cell of a study on `--jobs` processes, then what it leaves."""

from __future__ import annotations

import argparse
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path

from lab.report import write_outputs
from lab.runners import run_cell
from lab.study import cells, load_study
from swarm.log import elapsed_and_eta
from swarm.runtime import die_with_parent, write_json


def main(ns: argparse.Namespace) -> int:
    study_path: Path = ns.study
    study, axes = load_study(study_path)
    base = (study_path.parent / study.scenario).resolve()
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    run_dir = (
        ns.run_dir or Path("runs") / f"study-{study.name}{'-quick' if ns.quick else ''}-{stamp}"
    )
    todo = cells(study, axes, base, ns.quick, str(study_path), run_dir / "tables")
    (run_dir / "tables").mkdir(parents=True, exist_ok=True)
    write_json(
        run_dir / "study.json",
        {"study": asdict(study), "axes": [asdict(a) for a in axes], "quick": ns.quick},
    )
    write_json(run_dir / "cells.json", {"cells": [asdict(c) for c in todo]})
    print(
        f"study {study.name}: {len(todo)} runs ({len(todo) // max(1, len(study.quick.seeds if ns.quick else study.seeds))} cells) on {ns.jobs} jobs -> {run_dir}",
        file=sys.stderr,
    )
    rows = []
    started = time.perf_counter()
    # Workers (and the swarms they start) die with this process, however it ends: SIGTERM's
    # default action would leave them running on, orphaned.
    with ProcessPoolExecutor(
        max_workers=ns.jobs, mp_context=get_context("spawn"), initializer=die_with_parent
    ) as pool:
        for row in pool.map(run_cell, todo):
            rows.append(row)
            print(
                f"  [{len(rows)}/{len(todo)}] {row['label']} seed {row['seed']}: greedy success {row['greedy_success']:.0%}, collision {row['greedy_collision']:.0%} ({row['wall_s']:.0f} s; {elapsed_and_eta(time.perf_counter() - started, len(rows), len(todo))})",
                file=sys.stderr,
            )
    write_outputs(study, axes, rows, run_dir, study_path)
    print(
        f"done in {time.perf_counter() - started:.0f} s: {run_dir / 'report.md'}", file=sys.stderr
    )
    return 0
