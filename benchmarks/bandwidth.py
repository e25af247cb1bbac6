"""Bytes per robot per tick on each key, as a zenoh observer of a real lockstep swarm hears them.

It starts `swarm up deploy/scenarios/random.toml --robots N --ticks T` and a session that
subscribes to every key of the swarm, and adds up the payload sizes (MessagePack, without
zenoh's own framing) per kind of key over the ticks it heard. Three kinds are sent only because
someone listens: `world/state` and `q/merged` (for observers such as `swarm viz`) and `ir/...`
broadcasts (robots whose encoder reads them listen; the shipped encoders do not). Prints JSON:

    python benchmarks/bandwidth.py --robots 16 --ticks 600
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections import defaultdict
from pathlib import Path

from common import free_endpoint, start, stop
from echo import peer

from swarm.keys import Keys
from swarm.transport import open_session

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "deploy" / "scenarios" / "random.toml"
PER_ROBOT = {"robot/obs": "Obs", "robot/cmd": "Cmd", "q/update": "Update", "ir": "Motion"}
"""Kinds of key with one publisher (or one receiver) per robot."""


def kind_of(keys: Keys, key: str) -> str:
    parts = key.removeprefix(keys.root + "/").split("/")
    if parts[0] == "robot":
        return f"robot/{parts[-1]}"
    if parts[0] in ("q", "world"):
        return "/".join(parts[:2])
    return parts[0]


def measure(robots: int, ticks: int, timeout_s: float) -> dict:
    swarm = f"bench-{uuid.uuid4().hex[:12]}"
    keys, endpoint = Keys(swarm), free_endpoint()
    sizes: dict[str, int] = defaultdict(int)
    counts: dict[str, int] = defaultdict(int)
    lock, done = threading.Lock(), threading.Event()

    def heard(sample) -> None:
        kind = kind_of(keys, str(sample.key_expr))
        with lock:
            sizes[kind] += len(sample.payload.to_bytes())
            counts[kind] += 1

    with tempfile.TemporaryDirectory(prefix="bench-") as run_dir:
        argv = [sys.executable, "-m", "cli", "up", str(SCENARIO), "--robots", str(robots)]
        argv += ["--ticks", str(ticks), "--swarm", swarm, "--listen", endpoint]
        argv += ["--run-dir", run_dir, "--quiet"]
        out = Path(run_dir) / "up.out"
        with out.open("wb") as f:
            up = start(argv, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
        try:
            session = None
            deadline = time.monotonic() + timeout_s
            while session is None:
                try:
                    session = open_session(peer(endpoint))
                except Exception:  # the router is not listening yet
                    if up.poll() is not None or time.monotonic() > deadline:
                        raise
                    done.wait(0.2)
            with session:
                sub = session.declare_subscriber(f"{keys.root}/**", heard)
                try:
                    up.wait(timeout=max(1.0, deadline - time.monotonic()))
                finally:
                    sub.undeclare()
        finally:
            stop([up])
        if up.returncode != 0:
            raise SystemExit(f"swarm up exited with {up.returncode}: {out.read_text()[-2000:]}")
    heard_ticks = counts.get("world/tick", 0)
    if not heard_ticks:
        raise SystemExit("the observer heard no tick")
    rows = {}
    for kind in sorted(sizes):
        per_tick = sizes[kind] / heard_ticks
        rows[kind] = {
            "messages_per_tick": round(counts[kind] / heard_ticks, 2),
            "bytes_per_message": round(sizes[kind] / counts[kind], 1),
            "bytes_per_tick": round(per_tick, 1),
            **(
                {"bytes_per_robot_per_tick": round(per_tick / robots, 1)}
                if kind in PER_ROBOT
                else {}
            ),
        }
    return {"robots": robots, "ticks_heard": heard_ticks, "keys": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", type=int, nargs="+", default=[16])
    ap.add_argument("--ticks", type=int, default=600)
    ap.add_argument("--timeout", type=float, default=300.0, help="seconds per run")
    ns = ap.parse_args()
    if min(ns.robots) < 1 or ns.ticks < 1:
        ap.error("--robots and --ticks must be positive")
    print(
        json.dumps(
            {
                "benchmark": "bandwidth",
                "results": [measure(n, ns.ticks, ns.timeout) for n in ns.robots],
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
