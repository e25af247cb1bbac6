"""State encoders: how a robot turns what it senses into a row index of the Q-table.

The encoder is part of the shared contract (robots and the Q service must agree on the number
of states), so it lives in `swarm/`. Each encoder sees only what a robot senses: its observation
and the motion broadcasts it heard over its IR links.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Protocol

from swarm.config import Scenario
from swarm.protocol import Motion, Obs


class Encoder(Protocol):
    """Maps an observation (and the neighbours heard) to a state in range(n_states)."""

    n_states: int

    def encode(self, obs: Obs, neighbours: Mapping[int, Motion]) -> int: ...


class PaperEncoder:
    """The paper's state: one occupancy bit per IR sector (robot or obstacle), 2**n_sensors states.

    Bit i is sensor i of `robot.sensor_angles_deg` (bit 0 is the first, 90 degrees by default).
    """

    def __init__(self, scenario: Scenario) -> None:
        self.n_sensors = len(scenario.robot.sensor_angles_deg)
        self.n_states = 1 << self.n_sensors

    def encode(self, obs: Obs, neighbours: Mapping[int, Motion]) -> int:
        state = 0
        for i, kind in enumerate(obs.ir_kind):
            if kind:
                state |= 1 << i
        return state


ENCODERS: dict[str, Callable[[Scenario], Encoder]] = {"paper": PaperEncoder}


def make_encoder(scenario: Scenario) -> Encoder:
    return ENCODERS[scenario.learning.encoder](scenario)
