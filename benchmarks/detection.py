"""How fast the swarm notices a dead or a frozen robot.

Runs `swarm up` on the three-robot crossing in realtime, then, one robot at a time, SIGKILLs a
robot (and, in a second round, SIGSTOPs one) and reads from the world's and the Q service's logs
when each marked it failed. Prints one JSON document:

    python benchmarks/detection.py --kills 5 --freezes 2
    python benchmarks/detection.py --zenoh-config deploy/zenoh/peer.json5   # another lease
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import statistics
import sys
import tempfile
import time
import uuid
from datetime import datetime
from pathlib import Path

import psutil
from common import BenchmarkError, free_endpoint, start, stop

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "deploy" / "scenarios" / "crossing3.toml"
START_S = 60.0
DETECT_S = 30.0
"""Longest wait for one detection (a frozen robot waits for the whole lease)."""
LINE = re.compile(r"^(\S+ \S+) (world|qserver) \w+ robot (\d+) (failed|gone)")


def robot_pid(swarm: str, robot: int) -> int:
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info["cmdline"] or []
        if swarm in cmd and "robot" in cmd and str(robot) in cmd and "up" not in cmd:
            i = cmd.index("robot")
            if i + 1 < len(cmd) and cmd[i + 1] == str(robot):
                return p.pid
    raise BenchmarkError(f"robot {robot} of {swarm} is not running")


def detections(run_dir: Path) -> dict[tuple[str, int], float]:
    """(process, robot) -> wall-clock time the process logged the robot as failed or gone."""
    found = {}
    for name in ("world", "qserver"):
        path = run_dir / f"{name}.log"
        for line in path.read_text(encoding="utf-8").splitlines() if path.exists() else []:
            m = LINE.match(line)
            if m:
                at = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
                found.setdefault((m.group(2), int(m.group(3))), at)
    return found


def wait_until(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise BenchmarkError(f"timed out waiting for {what}")
        time.sleep(0.02)  # polling log files: there is no event to wait on


def measure(sig: signal.Signals, robot: int, swarm: str, run_dir: Path) -> dict[str, float | None]:
    pid = robot_pid(swarm, robot)
    t0 = time.time()
    os.kill(pid, sig)
    wait_until(
        lambda: ("world", robot) in detections(run_dir), DETECT_S, f"the world to see {robot}"
    )
    seen = detections(run_dir)
    out = {
        "world_ms": round(1000 * (seen[("world", robot)] - t0), 1),
        "qserver_ms": None,
    }
    if ("qserver", robot) in seen:
        out["qserver_ms"] = round(1000 * (seen[("qserver", robot)] - t0), 1)
    if sig == signal.SIGSTOP:
        os.kill(pid, signal.SIGKILL)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--kills", type=int, default=2, help="robots to kill (at most 3)")
    ap.add_argument("--freezes", type=int, default=1, help="robots to freeze after the kills")
    ap.add_argument("--zenoh-config", type=Path, help="zenoh config of the swarm's processes")
    ns = ap.parse_args(argv)
    n = ns.kills + ns.freezes
    if not 0 < n <= 3:
        ap.error("--kills + --freezes must be 1..3 (the crossing has 3 robots)")
    swarm = f"det{uuid.uuid4().hex[:8]}"
    run_dir = Path(tempfile.mkdtemp(prefix="detection-"))
    extra = ["--zenoh-config", str(ns.zenoh_config)] if ns.zenoh_config else []
    up = start(
        [sys.executable, "-m", "cli", "up", str(SCENARIO), "--mode", "realtime", "--ticks",
         "1000000", "--swarm", swarm, "--listen", free_endpoint(), "--run-dir", str(run_dir),
         "--quiet", *extra],
        stderr=(run_dir / "up.err").open("wb"),
    )  # fmt: skip
    try:
        wait_until(
            lambda: (
                " running " in (run_dir / "world.log").read_text(encoding="utf-8")
                if (run_dir / "world.log").exists()
                else False
            ),
            START_S,
            "the world to start",
        )
        kills = [measure(signal.SIGKILL, r, swarm, run_dir) for r in range(ns.kills)]
        freezes = [measure(signal.SIGSTOP, r, swarm, run_dir) for r in range(ns.kills, n)]
    finally:
        stop([up])
    world_kill = [k["world_ms"] for k in kills]
    print(
        json.dumps(
            {
                "benchmark": "detection",
                "zenoh_config": str(ns.zenoh_config or "deploy/zenoh/peer.json5"),
                "kill": kills,
                "kill_world_ms_max": max(world_kill) if world_kill else None,
                "kill_world_ms_median": statistics.median(world_kill) if world_kill else None,
                "freeze": freezes,
                "run_dir": str(run_dir),
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except BenchmarkError as exc:
        print(f"detection: {exc}", file=sys.stderr)
        sys.exit(1)
