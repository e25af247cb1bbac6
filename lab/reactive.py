"""A hand-written reactive rule saved as a Q-table: the baseline a learnt table should beat.

    python -m lab.reactive rule.npz [--encoder kind]
    swarm eval deploy/scenarios/dynamic8.toml --table rule.npz --episodes 50

The table's greedy action in every state: Ignore when the three front sectors (45, 0 and -45
degrees) read nothing, else turn away from the side that reads more, the 45-degree sector
weighing twice the 90-degree one (TurnL on a tie). It reads only what the encoder's sector digits
say (free or not), so it works with any sector encoder; whatever else a state holds (the goal's
bin, the distance band) it ignores.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from qserver import store
from qserver.merge import QService
from swarm.config import PAPER_ACTIONS, load_scenario
from swarm.encoders import ENCODERS, SectorEncoder, make_encoder
from swarm.protocol import SHARED_TABLE, Action

BASE = Path(__file__).resolve().parent.parent / "deploy" / "scenarios" / "crossing3.toml"
"""Any scenario does: it only gives the table its sensors and its shape."""


def rule(occupied: list[bool]) -> Action:
    """The action for sectors ordered left (90 degrees) to right (-90 degrees)."""
    left, front_left, ahead, front_right, right = occupied
    if not (front_left or ahead or front_right):
        return Action.IGNORE
    return Action.TURN_R if left + 2 * front_left > right + 2 * front_right else Action.TURN_L


def table(encoder: SectorEncoder) -> np.ndarray:
    """1 for the rule's action in every state, 0 elsewhere."""
    q = np.zeros((encoder.n_states, len(PAPER_ACTIONS)))
    for state in range(encoder.n_states):
        sectors = state % encoder.n_sector_states
        occupied = [
            (sectors // encoder.radix**i) % encoder.radix != 0 for i in range(len(encoder.angles))
        ]
        q[state, rule(occupied)] = 1.0
    return q


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m lab.reactive", description=__doc__)
    parser.add_argument("out", type=Path, help="where to write the table (a qtable.npz)")
    parser.add_argument("--encoder", default="kind", choices=sorted(ENCODERS))
    ns = parser.parse_args(argv)
    scenario = load_scenario(BASE).replace(
        name="reactive-rule", learning={"encoder": ns.encoder, "sharing": "shared"}
    )
    encoder = make_encoder(scenario)
    service = QService(scenario)
    service.tables[SHARED_TABLE][:] = table(encoder)
    store.save(service, ns.out)
    print(f"{ns.out}: the reactive rule for encoder {ns.encoder!r} ({encoder.n_states} states)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
