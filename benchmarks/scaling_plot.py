"""How cost grows with the swarm: one log-log PNG from the JSON of two benchmarks.

Left: lockstep robot-steps per second of the emulator, of the bare zenoh echo and of the echo
of the emulator's own message flow (its ceiling; issue 23's target is 0.6 of it), of that flow
with the robot's own step in each robot (`echo.py --robot-step`), and PettingZoo
MPE's agent-steps/s, against the number of robot processes (`lockstep_throughput.py --output`;
with `--before`, the emulator of an earlier run too). Right: milliseconds per world tick against
the number of robots in one world, with the targets (`world_tick.py`, its stdout saved to a
file). Prints where it wrote the PNG:

    python benchmarks/lockstep_throughput.py --robots 4 16 64 --output lockstep.json
    python benchmarks/world_tick.py --robots 16 64 256 1000 4000 10000 > world.json
    python benchmarks/scaling_plot.py lockstep.json world.json --output docs/scaling.png
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

NEEDS = {
    "lockstep_throughput.py": {"robots", "emulator_steps_per_s", "echo_steps_per_s"},
    "world_tick.py": {"robots", "scenario", "ms_per_tick"},
}
"""The fields each benchmark's results must have."""


def load(path: Path, what: str) -> list[dict[str, Any]]:
    """The `results` of a benchmark's JSON document; SystemExit naming the file if it is not one."""
    try:
        results = json.loads(path.read_text(encoding="utf-8"))["results"]
        missing = set().union(*(NEEDS[what] - set(r) for r in results)) if results else {"any"}
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise SystemExit(f"error: {path}: not the JSON of {what} ({exc})") from None
    if missing:
        raise SystemExit(f"error: {path}: not the JSON of {what} (no {', '.join(sorted(missing))})")
    return results


def plot(
    lockstep: list[dict[str, Any]],
    world: list[dict[str, Any]],
    out: Path,
    before: list[dict[str, Any]] | None = None,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker

    fig, (left, right) = plt.subplots(1, 2, figsize=(11, 4.5))
    n = [r["robots"] for r in lockstep]
    left.loglog(n, [r["emulator_steps_per_s"] for r in lockstep], "o-", label="emulator")
    if before:
        b = [r["robots"] for r in before]
        left.loglog(b, [r["emulator_steps_per_s"] for r in before], "o:", label="emulator, before")
    left.loglog(n, [r["echo_steps_per_s"] for r in lockstep], "s--", label="bare zenoh echo")
    flow = [
        (r["robots"], r["flow_echo_steps_per_s"]) for r in lockstep if "flow_echo_steps_per_s" in r
    ]
    if flow:
        fn, fs = zip(*flow, strict=True)
        left.loglog(fn, fs, "^--", label="flow echo (ceiling)")
        left.loglog(fn, [0.6 * v for v in fs], ":", color="grey", label="target: 0.6 flow echo")
    stepped = [
        (r["robots"], r["flow_step_echo_steps_per_s"])
        for r in lockstep
        if "flow_step_echo_steps_per_s" in r
    ]
    if stepped:
        left.loglog(*zip(*stepped, strict=True), "v--", label="flow echo with the robot's step")
    mpe = [
        (r["robots"], r["mpe_agent_steps_per_s"])
        for r in lockstep
        if r.get("mpe_agent_steps_per_s")
    ]
    if mpe:
        left.loglog(*zip(*mpe, strict=True), "d-.", label="MPE simple_spread (agent-steps/s)")
    left.set(xlabel="robot processes", ylabel="robot-steps / s", title="Lockstep throughput")
    left.set_xticks(n, labels=[str(k) for k in n], minor=False)
    left.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    random = sorted((r for r in world if r["scenario"] == "random"), key=lambda r: r["robots"])
    m = [r["robots"] for r in random]
    right.loglog(m, [r["ms_per_tick"] for r in random], "o-", label="world tick (wall)")
    targets = [(r["robots"], r["target_ms"]) for r in random if r.get("target_ms")]
    if targets:
        right.loglog(*zip(*targets, strict=True), "rv", label="target")
    right.set(xlabel="robots in one world", ylabel="ms / tick", title="World core alone")
    for ax in (left, right):
        ax.grid(True, which="both", alpha=0.3)
    low, high = left.get_ylim()
    left.set_ylim(low, high * 6)  # room above the lines for the legend
    left.legend(loc="upper right", fontsize="small", ncol=2)
    right.legend()
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("lockstep", type=Path, help="JSON of lockstep_throughput.py")
    ap.add_argument("world", type=Path, help="JSON of world_tick.py")
    ap.add_argument("--output", type=Path, default=Path("scaling.png"))
    ap.add_argument("--before", type=Path, help="JSON of an earlier lockstep_throughput.py run")
    ns = ap.parse_args(argv)
    before = None if ns.before is None else load(ns.before, "lockstep_throughput.py")
    lockstep = load(ns.lockstep, "lockstep_throughput.py")
    plot(lockstep, load(ns.world, "world_tick.py"), ns.output, before)
    print(f"wrote {ns.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
