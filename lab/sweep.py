"""`swarm study STUDY.toml`: every cell of a study on `--jobs` processes, each run written as it
finishes, then what it leaves; `--resume RUN_DIR` runs what a stopped study had not."""

from __future__ import annotations

import argparse
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict
from datetime import UTC, datetime
from multiprocessing import get_context
from pathlib import Path

from lab.report import append_run, read_runs, write_outputs, write_runs
from lab.runners import run_cell
from lab.study import Cell, cells, load_study
from swarm.config import ConfigError
from swarm.log import elapsed_and_eta
from swarm.runtime import die_with_parent, write_json


def flags(ns: argparse.Namespace) -> dict:
    """The flags that decide a study's runs (not --jobs, not where they go), as study.json
    keeps them for --resume to check."""
    return {
        "quick": ns.quick,
        "seeds": None if ns.seeds is None else list(ns.seeds),
        "episodes": ns.episodes,
        "eval_episodes": ns.eval_episodes,
        "eval_every": ns.eval_every,
    }


def _spelt(given: dict) -> str:
    """The flags of `flags()` as one types them."""
    out = ["--quick"] if given["quick"] else []
    if given["seeds"] is not None:
        out.append(f"--seeds {','.join(str(s) for s in given['seeds'])}")
    out += [
        f"--{k.replace('_', '-')} {given[k]}"
        for k in ("episodes", "eval_episodes", "eval_every")
        if given[k] is not None
    ]
    return " ".join(out) or "no flags"


def _check_resume(run_dir: Path, started: dict, todo: list[Cell]) -> None:
    """Refuse to resume `run_dir` with another study, other flags or other runs than it began
    with: its rows would not be the study's any more."""
    try:
        then = json.loads((run_dir / "study.json").read_text(encoding="utf-8"))
        then_flags = then["flags"]
        then_cells = json.loads((run_dir / "cells.json").read_text(encoding="utf-8"))["cells"]
    except (OSError, ValueError, KeyError):
        raise ConfigError(
            f"--resume {run_dir}: not the run directory of a study that can be resumed (no "
            "study.json with its flags, or no cells.json)"
        ) from None
    now = json.loads(json.dumps(started))  # as JSON has it: tuples are lists
    if (now["study"], now["axes"]) != (then.get("study"), then.get("axes")):
        differ = [k for k, v in now["study"].items() if v != then.get("study", {}).get(k)]
        raise ConfigError(
            f"--resume {run_dir}: {now['file']} is not the study it was started with "
            f"({then.get('file')}): {', '.join(differ or ['axes'])} differ"
        )
    if now["flags"] != then_flags:
        raise ConfigError(
            f"--resume {run_dir}: it was started with {_spelt(then_flags)}, not "
            f"{_spelt(now['flags'])}: give the same"
        )
    if len(todo) != len(then_cells):
        raise ConfigError(f"--resume {run_dir}: {len(then_cells)} runs then, {len(todo)} now")
    # Where a run's table goes follows from how RUN_DIR is spelt: not a difference.
    mine = json.loads(json.dumps([asdict(c) | {"table": None} for c in todo]))
    for cell, theirs in zip(mine, then_cells, strict=True):
        if cell != theirs | {"table": None}:
            raise ConfigError(
                f"--resume {run_dir}: run {cell['label']} seed {cell['seed']} is not the one it "
                "was started with (a scenario file it uses changed since)"
            )


def main(ns: argparse.Namespace) -> int:
    study_path: Path = ns.study
    study, axes = load_study(study_path)
    sizes = study.sizes(ns.quick, ns.seeds, ns.episodes, ns.eval_episodes, ns.eval_every)
    base = (study_path.parent / study.scenario).resolve()
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    run_dir = (
        ns.resume
        or ns.run_dir
        or Path("runs") / f"study-{study.name}{'-quick' if ns.quick else ''}-{stamp}"
    )
    todo = cells(study, axes, base, sizes, str(study_path), run_dir / "tables")
    started = {
        "file": str(study_path.resolve()),
        "study": asdict(study),
        "axes": [asdict(a) for a in axes],
        "flags": flags(ns),
    }
    order = {(c.label, c.seed): i for i, c in enumerate(todo)}
    done: list[dict] = []
    if ns.resume:
        _check_resume(run_dir, started, todo)
        done = read_runs(run_dir)
        unknown = [r for r in done if (r["label"], r["seed"]) not in order]
        if unknown:
            raise ConfigError(
                f"--resume {run_dir}: results.csv has a run the study does not: "
                f"{unknown[0]['label']} seed {unknown[0]['seed']}"
            )
    else:
        (run_dir / "tables").mkdir(parents=True, exist_ok=True)
        write_json(run_dir / "study.json", started)
        write_json(run_dir / "cells.json", {"cells": [asdict(c) for c in todo]})
    # Only whole runs, once each, so that appending goes on from a clean end.
    write_runs(run_dir, done, study.window)
    finished = {(r["label"], r["seed"]) for r in done}
    left = [c for c in todo if (c.label, c.seed) not in finished]
    print(
        f"study {study.name}: {len(todo)} runs ({len(todo) // len(sizes.seeds)} cells) on "
        f"{ns.jobs} jobs -> {run_dir}"
        + (f"; resuming: {len(done)} done, {len(left)} to run" if ns.resume else ""),
        file=sys.stderr,
    )
    started_s = time.perf_counter()
    # Workers (and the swarms they start) die with this process, however it ends: SIGTERM's
    # default action would leave them running on, orphaned.
    with ProcessPoolExecutor(
        max_workers=ns.jobs, mp_context=get_context("spawn"), initializer=die_with_parent
    ) as pool:
        futures = [pool.submit(run_cell, c) for c in left]
        try:
            for n, future in enumerate(as_completed(futures), start=1):
                row = future.result()
                append_run(run_dir, row, study.window)
                print(
                    f"  [{len(done) + n}/{len(todo)}] {row['label']} seed {row['seed']}: greedy success {row['greedy_success']:.0%}, collision {row['greedy_collision']:.0%} ({row['wall_s']:.0f} s; {elapsed_and_eta(time.perf_counter() - started_s, n, len(left))})",
                    file=sys.stderr,
                )
        finally:  # a run that failed stops the study: the runs not started do not start
            for future in futures:
                future.cancel()
    rows = sorted(read_runs(run_dir), key=lambda r: order[(r["label"], r["seed"])])
    write_outputs(study, axes, rows, run_dir, study_path)
    print(
        f"done in {time.perf_counter() - started_s:.0f} s: {run_dir / 'report.md'}",
        file=sys.stderr,
    )
    return 0
