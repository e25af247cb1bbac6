"""Chaos soak: a realtime swarm under a random fault every few seconds, then its accounting.

Starts `swarm up` (random scenario, 16 robots, realtime) and injects, through the launcher as
`swarm inject` does, a seeded random fault every `--every` seconds: kill or restart a robot,
pause it (resumed a few seconds later), latency or loss on one of its links (healed later), a
Q service crash (restarted a few seconds later). At the end it heals and restarts everything,
stops it (robots wait for their last batches to be acknowledged) and prints one JSON document: the faults, and per robot the
update batches' accounting (sent = applied + counted drops) and any process that died without
being told to.

    python benchmarks/chaos.py --minutes 10          # the soak of docs/FAULTS.md
    python benchmarks/chaos.py --minutes 0.5 --robots 4   # a smoke run
"""

from __future__ import annotations

import argparse
import json
import queue
import signal
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np
import zenoh
from common import free_endpoint, start, stop

from launch.injector import ask_launcher
from swarm.faults import FaultError, make_fault
from swarm.keys import Keys
from swarm.transport import ZenohArgs, open_session

ROOT = Path(__file__).resolve().parent.parent
SCENARIO = ROOT / "deploy" / "scenarios" / "random.toml"
UNDO_S = (1.0, 4.0)
"""A pause, a link fault or a Q service crash is undone after this many seconds (uniform)."""


def plan(rng: np.random.Generator, robots: int) -> tuple[str, dict]:
    """One random fault: (action, options)."""
    kind = rng.choice(
        ["kill", "restart", "pause", "latency", "loss", "qserver"],
        p=[0.15, 0.15, 0.15, 0.2, 0.2, 0.15],
    )
    robot = f"robot:{int(rng.integers(robots))}"
    link = str(rng.choice(["ir", "cmd", "obs", "q"]))
    if kind == "latency":
        return "latency", {
            "target": robot,
            "links": (link,),
            "delay_ms": float(rng.integers(10, 300)),
            "jitter_ms": float(rng.integers(0, 50)),
        }
    if kind == "loss":
        return "loss", {"target": robot, "links": (link,), "loss": float(rng.uniform(0.05, 0.5))}
    if kind == "qserver":
        return "kill", {"target": "qserver"}
    return str(kind), {"target": robot}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--robots", type=int, default=16)
    ap.add_argument("--every", type=float, default=3.0, help="seconds between faults")
    ap.add_argument("--seed", type=int, default=1)
    ns = ap.parse_args(argv)
    rng = np.random.default_rng(ns.seed)
    swarm = f"chaos{uuid.uuid4().hex[:8]}"
    endpoint = free_endpoint()
    run_dir = Path(tempfile.mkdtemp(prefix="chaos-"))
    up = start(
        [sys.executable, "-m", "cli", "up", str(SCENARIO), "--robots", str(ns.robots),
         "--mode", "realtime", "--ticks", "100000000", "--swarm", swarm, "--listen", endpoint,
         "--run-dir", str(run_dir), "--quiet"],
        stderr=(run_dir / "up.err").open("wb"),
    )  # fmt: skip
    keys = Keys(swarm)
    injected: list[dict] = []
    undo: list[tuple[float, str, dict]] = []
    killed: set[str] = set()
    paused: set[str] = set()
    faulty: set[str] = set()

    def inject(session, action: str, options: dict) -> None:
        fault = make_fault(action, **options)
        try:
            result = ask_launcher(session, keys, fault, timeout_s=30.0)
        except FaultError as exc:
            result = f"refused: {exc}"
        injected.append({"t": round(time.monotonic() - t0, 2), "fault": action, **options,
                         "result": result})  # fmt: skip
        print(
            f"{injected[-1]['t']:8.2f} s  {action} {options['target']}: {result}", file=sys.stderr
        )

    try:
        with open_session(ZenohArgs("client", (endpoint,), (), connect_timeout_s=60)) as session:
            t0 = time.monotonic()
            wait_for_launcher(session, keys)
            t0 = time.monotonic()
            end = t0 + 60 * ns.minutes
            next_fault = t0 + ns.every
            while time.monotonic() < end:
                now = time.monotonic()
                for item in [u for u in undo if u[0] <= now]:
                    undo.remove(item)
                    inject(session, item[1], item[2])
                if now >= next_fault:
                    next_fault += ns.every
                    action, options = plan(rng, ns.robots)
                    target = options["target"]
                    if target in killed and action != "restart":
                        action, options = "restart", {"target": target}
                    inject(session, action, options)
                    if action == "kill" and target == "qserver":
                        undo.append((now + rng.uniform(*UNDO_S), "restart", options))
                    elif action == "kill":
                        killed.add(target)
                    elif action == "restart":
                        killed.discard(target)
                        paused.discard(target)
                    elif action == "pause":
                        paused.add(target)
                        undo.append((now + rng.uniform(*UNDO_S), "resume", options))
                    else:
                        faulty.add(target)
                        heal = {"target": target}
                        undo.append((now + rng.uniform(*UNDO_S), "heal", heal))
                time.sleep(min(0.05, max(0.0, next_fault - time.monotonic())))
            for _, action, options in sorted(undo, key=lambda u: u[0]):
                inject(session, action, options)
            for target in sorted(killed):
                inject(session, "restart", {"target": target})
            for target in sorted(faulty):
                inject(session, "heal", {"target": target})
            wait_until_all_alive(session, keys, ns.robots)
        up.send_signal(signal.SIGINT)
        up.wait(timeout=120)
    finally:
        stop([up])
    summary = json.loads((run_dir / "summary.json").read_text(encoding="utf-8"))
    per_robot = summary["qserver"]["per_robot"]
    accounts = {}
    for rid, r in summary["robots"].items():
        applied = per_robot.get(rid, {}).get("updates_applied", 0)
        accounts[rid] = {
            "sent": r.get("updates_sent"),
            "applied": applied,
            "dropped": r.get("updates_dropped"),
            "balanced": r.get("updates_sent") == applied + r.get("updates_dropped", 0),
            "restarts": r.get("restarts"),
            "exit_code": r.get("exit_code"),
        }
    unexpected = [
        name
        for name in ("world", "qserver", "router")
        if summary[name].get("exit_code") not in (0, None)
    ] + [f"robot-{rid}" for rid, a in accounts.items() if a["exit_code"] not in (0, None)]
    print(
        json.dumps(
            {
                "benchmark": "chaos",
                "minutes": ns.minutes,
                "robots": ns.robots,
                "faults": len(injected),
                "faults_by_kind": {
                    k: sum(f["fault"] == k for f in injected)
                    for k in sorted({f["fault"] for f in injected})
                },
                "world_ticks": summary["world"].get("ticks"),
                "episodes": summary["world"].get("episodes"),
                "sent": sum(a["sent"] or 0 for a in accounts.values()),
                "applied": sum(a["applied"] for a in accounts.values()),
                "dropped": sum(a["dropped"] or 0 for a in accounts.values()),
                "balanced": all(a["balanced"] for a in accounts.values()),
                "duplicates": summary["qserver"].get("duplicates"),
                "unexpected_exits": unexpected,
                "accounts": accounts,
                "run_dir": str(run_dir),
            },
            indent=2,
        )
    )
    return 0 if all(a["balanced"] for a in accounts.values()) and not unexpected else 1


def wait_until_all_alive(session, keys: Keys, robots: int, timeout_s: float = 120.0) -> None:
    """Until the liveliness tokens of the world, the Q service and every robot are all up, so
    that the stop finds every process running (restarted ones included)."""
    wanted = {keys.alive("world"), keys.alive("qserver")} | {
        keys.alive("robot", r) for r in range(robots)
    }
    events: queue.SimpleQueue = queue.SimpleQueue()
    sub = session.liveliness().declare_subscriber(f"{keys.root}/alive/**", events.put, history=True)
    alive: set[str] = set()
    deadline = time.monotonic() + timeout_s
    try:
        while not wanted <= alive:
            sample = events.get(timeout=max(0.0, deadline - time.monotonic()))
            key = str(sample.key_expr)
            alive.add(key) if sample.kind == zenoh.SampleKind.PUT else alive.discard(key)
    finally:
        sub.undeclare()


def wait_for_launcher(session, keys: Keys) -> None:
    """Until the launcher answers (a harmless heal of robot 0 is the probe)."""
    probe = make_fault("heal", "robot:0")
    deadline = time.monotonic() + 120
    while True:
        try:
            ask_launcher(session, keys, probe, timeout_s=5.0)
            return
        except FaultError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)  # the launcher and robot 0 are still starting


if __name__ == "__main__":
    sys.exit(main())
