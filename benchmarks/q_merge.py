"""Transitions per second the Q service merges, against the bare Q-learning arithmetic.

For each batch size the script encodes random valid batches (the `kind` encoder's 243 states),
then times what the Q service does with each message on its hot path, in process: decode and
check the Update, apply it exactly once (sequence numbers, counters, changed entries), and
take the Delta every `--delta-every` batches. The ceiling, in the same run, is the bare update
loop (`q_update_rows`) over the same transitions on one table's rows as lists, with no checks
and no bookkeeping. Prints JSON:

    python benchmarks/q_merge.py --batch 1 16 256 --transitions 200000
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from qserver.merge import QService
from swarm.codec import decode, encode
from swarm.config import load_scenario
from swarm.protocol import Update
from swarm.qlearning import q_update_rows

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
TARGET = 500_000
"""Issue 6: transitions merged per second with batched updates."""


def batches(service: QService, size: int, total: int, rng: np.random.Generator) -> list[bytes]:
    n_states, robots = service.n_states, service.scenario.n_robots
    lrn = service.scenario.learning
    steps, ends = (0.0, lrn.reward_away), (lrn.reward_reached, lrn.reward_collision)
    out = []
    for i in range(max(1, total // size)):
        transitions = tuple(
            (
                int(rng.integers(n_states)),
                int(rng.integers(4)),
                ends[int(rng.integers(2))]
                if (done := bool(rng.random() < 0.05))
                else steps[int(rng.integers(2))],
                int(rng.integers(n_states)),
                done,
            )
            for _ in range(size)
        )
        out.append(encode(Update.of(i % robots, i // robots + 1, 0, 0, transitions)))
    return out


def merge_rate(size: int, total: int, delta_every: int) -> dict:
    scenario = load_scenario(SCENARIOS / "crossing3.toml")
    service = QService(scenario)
    payloads = batches(service, size, total, np.random.default_rng(size))
    cpu, wall = time.process_time(), time.perf_counter()
    for i, payload in enumerate(payloads, 1):
        why = service.apply(decode(payload, Update))
        assert why is None, why
        if i % delta_every == 0:
            service.take_deltas()
    cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
    n = len(payloads) * size
    assert service.totals()["updates_applied"] == n
    rows = np.zeros_like(service.tables[-1]).tolist()
    transitions = [t for p in payloads for t in decode(p, Update).transitions]
    bare = time.process_time()
    step = service.steps[-1]
    visits = np.zeros_like(service.visits[-1]) if step.visits else None
    q_update_rows(rows, tuple(transitions), step, service.gamma, visits)
    bare = time.process_time() - bare
    return {
        "batch": size,
        "transitions": n,
        "merged_per_s": round(n / cpu),
        "merged_per_s_wall": round(n / wall),
        "bare_update_per_s": round(n / bare),
        "ratio_to_bare": round(bare / cpu, 3),
        "target": TARGET,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 16, 256])
    ap.add_argument("--transitions", type=int, default=200_000)
    ap.add_argument("--delta-every", type=int, default=16, help="batches per published Delta")
    ns = ap.parse_args()
    if min(ns.batch) < 1 or ns.transitions < 1 or ns.delta_every < 1:
        ap.error("--batch, --transitions and --delta-every must be positive")
    results = [merge_rate(b, ns.transitions, ns.delta_every) for b in ns.batch]
    print(
        json.dumps(
            {
                "benchmark": "q_merge",
                "python": platform.python_version(),
                "load_average": os.getloadavg(),
                "results": results,
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
