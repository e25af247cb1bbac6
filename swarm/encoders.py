"""State encoders: how a robot turns what it senses into a row index of the Q-table.

The encoder is part of the shared contract (robots and the Q service must agree on the number
of states), so it lives in `swarm/`. Each encoder sees only what a robot senses: its observation
and the motion broadcasts it heard over its IR links.

`paper` is the reference method: one occupancy bit per sector. The others are richer readings
of the same sensing, for studies (never a silent change of the reference):

| name | per sector | times | states (5 sectors) |
|---|---|---|---|
| paper | free / occupied | | 32 |
| goal | free / occupied | goal bearing: ahead, left, right, behind | 128 |
| bands | free / far / near (nearer than half the IR range) | | 243 |
| kind | free / obstacle / robot | | 243 |
| kind_bands | free / obstacle far, near / robot far, near | | 3,125 |
| kind_side | free / obstacle / robot | goal left or right of the heading | 486 |
| motion | free / occupied / a robot approaching (from its broadcast) | | 243 |
| motion_goal | as motion | goal bearing | 972 |
| kind_ttc | free / obstacle / robot / a robot on collision course (from its broadcast) | | 1,024 |
| tiles | kind_ttc's four, and the distance read | goal bearing | 2^41 (10,496 rows) |

Every encoder but `tiles` is a table's: a state is its own row. `tiles` is linear Q over tile
coding (`TileEncoder`): the state is the readings quantised as finely as the tilings tell them
apart, and it activates one row per sector and tiling plus one for the pattern of kinds, whose
sum is its Q-value (swarm/qlearning.py `TileQ`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Mapping
from typing import Protocol

import numpy as np

from swarm import geometry
from swarm.config import EncoderName, Scenario, tile_sizes
from swarm.protocol import IR_FREE, Motion, Obs


class Encoder(Protocol):
    """Maps an observation (and the neighbours heard) to a state in range(n_states), and a state
    to the rows of the table whose sum is its Q-value."""

    n_states: int
    n_rows: int
    """Rows of the table (of parameters): `n_states` for a table, the tiles for `tiles`."""
    n_active: int
    """Rows each state activates: 1 for a table."""
    uses_neighbours: bool

    def encode(self, obs: Obs, neighbours: Mapping[int, Motion]) -> int: ...

    def active(self, state: int) -> np.ndarray | None:
        """The rows a state activates, or None where the state is its own row (a table)."""
        ...


GOAL_BINS = 4
"""Goal bearing relative to the heading: ahead (within 45 degrees), left, right, behind."""


def goal_bearing(obs: Obs) -> float:
    """The goal's bearing from the robot, in [-pi, pi], positive to its left."""
    return geometry.bearing(obs.x, obs.y, obs.heading, obs.goal_x, obs.goal_y)


def goal_bin(obs: Obs) -> int:
    bearing = goal_bearing(obs)
    if abs(bearing) <= math.pi / 4:
        return 0
    if abs(bearing) >= 3 * math.pi / 4:
        return 3
    return 1 if bearing > 0 else 2


def goal_side(obs: Obs) -> int:
    """0 when the goal lies to the left of the heading (or straight ahead), 1 to the right."""
    return 0 if goal_bearing(obs) >= 0 else 1


class SectorEncoder:
    """A digit per IR sector (base `radix`), optionally times the goal bearing bin."""

    radix = 2
    uses_neighbours = False
    n_active = 1

    def __init__(self, scenario: Scenario, with_goal: bool) -> None:
        robot = scenario.robot
        self.angles = [math.radians(a) for a in robot.sensor_angles_deg]
        self.half_width = math.radians(robot.sensor_half_width_deg)
        self.ir_range = robot.ir_range
        self.with_goal = with_goal
        self.n_sector_states = self.radix ** len(self.angles)
        self.n_states = self.n_sector_states * (GOAL_BINS if with_goal else 1)

    @property
    def n_rows(self) -> int:
        return self.n_states

    def active(self, state: int) -> None:
        return None

    def digits(self, obs: Obs, neighbours: Mapping[int, Motion]) -> list[int]:
        return [1 if kind != IR_FREE else 0 for kind in obs.ir_kind]

    def encode(self, obs: Obs, neighbours: Mapping[int, Motion]) -> int:
        state = 0
        for i, digit in enumerate(self.digits(obs, neighbours)):
            state += digit * self.radix**i
        if self.with_goal:
            state += self.n_sector_states * goal_bin(obs)
        return state


class PaperEncoder(SectorEncoder):
    """The paper's state: bit i set when IR sector i reads a robot or an obstacle."""

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario, with_goal=False)


class BandsEncoder(SectorEncoder):
    """Per sector: free, something far, something nearer than half the IR range."""

    radix = 3

    def digits(self, obs: Obs, neighbours: Mapping[int, Motion]) -> list[int]:
        return [
            0 if kind == IR_FREE else 2 if dist < self.ir_range / 2 else 1
            for kind, dist in zip(obs.ir_kind, obs.ir_dist, strict=True)
        ]


class KindEncoder(SectorEncoder):
    """Per sector: free, an obstacle, or a robot (the IR receivers tell a robot by its link).

    The paper's bit says "an ARS or an obstacle"; telling them apart lets a robot learn that a
    wall behind its target is no reason to turn, while a robot ahead is."""

    radix = 3

    def digits(self, obs: Obs, neighbours: Mapping[int, Motion]) -> list[int]:
        return list(obs.ir_kind)


class KindSideEncoder(KindEncoder):
    """`kind` times the side the goal is on (left or right of the heading).

    The sensors read the same on both sides of a gap that cannot be passed, where the way round
    is opposite; the goal's side tells the two apart. (It did not remove the timeouts of the
    narrow passage's old 3 x 3 m arena, whose cause was the walls: docs/RESULTS.md.)"""

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario, with_goal=False)
        self.n_states = self.n_sector_states * 2

    def encode(self, obs: Obs, neighbours: Mapping[int, Motion]) -> int:
        return super().encode(obs, neighbours) + self.n_sector_states * goal_side(obs)


class KindBandsEncoder(SectorEncoder):
    """Per sector: free, an obstacle or a robot, each far or nearer than half the IR range.

    In a crowd every sector of `kind` reads something most of the time, so it cannot tell a
    robot about to touch from one half a metre away."""

    radix = 5

    def digits(self, obs: Obs, neighbours: Mapping[int, Motion]) -> list[int]:
        near = self.ir_range / 2
        return [
            0 if kind == IR_FREE else 2 * kind - 1 + (dist < near)
            for kind, dist in zip(obs.ir_kind, obs.ir_dist, strict=True)
        ]


class MotionEncoder(SectorEncoder):
    """Per sector: free, occupied, or holding a robot whose broadcast says it is approaching."""

    radix = 3
    uses_neighbours = True

    def digits(self, obs: Obs, neighbours: Mapping[int, Motion]) -> list[int]:
        digits = [1 if kind != IR_FREE else 0 for kind in obs.ir_kind]
        vx, vy = obs.speed * math.cos(obs.heading), obs.speed * math.sin(obs.heading)
        for m in neighbours.values():
            dx, dy = m.x - obs.x, m.y - obs.y
            closing = (m.speed * math.cos(m.heading) - vx) * dx + (
                m.speed * math.sin(m.heading) - vy
            ) * dy
            if closing < 0:
                self.mark(digits, obs, dx, dy, 2)
        return digits

    def mark(self, digits: list[int], obs: Obs, dx: float, dy: float, digit: int) -> None:
        """Set `digit` in every sector whose cone holds the bearing of (dx, dy) (on a boundary,
        both sectors)."""
        bearing = math.atan2(dy, dx) - obs.heading
        for i, angle in enumerate(self.angles):
            if abs(math.remainder(bearing - angle, math.tau)) <= self.half_width:
                digits[i] = digit


TTC_HORIZON_S = 1.0
"""`kind_ttc`: a heard robot is on collision course when the two bodies would touch within this
many seconds, both keeping their velocities (a decision is held 0.3 s; robots link within
0.7 m, 0.7 s at a closing speed of 1 m/s)."""


def time_to_contact(dx: float, dy: float, vx: float, vy: float, reach: float) -> float:
    """Seconds until two bodies whose centres are (dx, dy) apart, the second moving at (vx, vy)
    relative to the first, come within `reach` of each other (the sum of their radii): 0 if
    they are already, inf if they never do. The first root of |d + v t| = reach."""
    c = dx * dx + dy * dy - reach * reach
    if c <= 0:
        return 0.0
    b = dx * vx + dy * vy
    if b >= 0:
        return math.inf
    a = vx * vx + vy * vy
    disc = b * b - a * c
    if disc < 0:
        return math.inf
    return (-b - math.sqrt(disc)) / a


class KindTtcEncoder(MotionEncoder):
    """`kind`, and 3 in every sector that holds a robot on collision course: its broadcast and
    the robot's own motion say the two touch within `TTC_HORIZON_S`.

    The crowd's collisions in dynamic8 are robots, static and moving obstacles about evenly
    (docs/RESULTS.md); `kind` cannot tell a robot crossing ahead from one that will pass. Moving
    obstacles send no broadcast: they read as obstacles, their motion unknown."""

    radix = 4

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario, with_goal=False)
        self.reach = 2 * scenario.robot.radius

    def digits(self, obs: Obs, neighbours: Mapping[int, Motion]) -> list[int]:
        digits = list(obs.ir_kind)
        vx, vy = obs.speed * math.cos(obs.heading), obs.speed * math.sin(obs.heading)
        for m in neighbours.values():
            dx, dy = m.x - obs.x, m.y - obs.y
            ux, uy = m.speed * math.cos(m.heading) - vx, m.speed * math.sin(m.heading) - vy
            if time_to_contact(dx, dy, ux, uy, self.reach) <= TTC_HORIZON_S:
                self.mark(digits, obs, dx, dy, 3)
        return digits


class TileEncoder(KindTtcEncoder):
    """Linear Q over tile coding (Sutton & Barto 2018, 9.5.4): readings that differ a little
    share most of their rows, so what is learnt in one situation carries to the ones near it,
    which a table of `kind` states cannot do.

    Per sector, its `kind_ttc` digit, the distance read (in [0, 1] of the IR range, 1 when
    free) and the bearing of the goal (the sub-goal, with a map): each of `learning.tilings`
    tilings, offset from the others by 1 / tilings of a tile (by 1 in distance and 3 in bearing:
    asymmetric offsets), cuts the distance into `learning.tile_bins` tiles and the bearing into
    twice as many round the circle, and gives one row per (tiling, sector). One more row for the
    five digits together and the quarter of the circle the goal bearing is in: the sectors'
    joint pattern, as the `kind_ttc` table has it. Q(s, a) is the sum of those rows' values.

    The state is each reading quantised to 1 / tilings of a tile, in which every tiling's tile
    is exact: bearing level + bearing levels x (the `kind_ttc` state + 4^sectors x the distance
    levels, sector 0 least significant), so that a transition still travels as one integer per
    state and the Q service works out the same rows (PROTOCOL.md, "Tiles")."""

    n_rows = 0  # set per scenario (a table's encoders derive it from their states)

    def __init__(self, scenario: Scenario) -> None:
        super().__init__(scenario)
        lrn = scenario.learning
        self.tilings, self.bins = lrn.tilings, lrn.tile_bins
        self.n_sectors = len(self.angles)
        self.dist_levels = self.bins * self.tilings
        self.bearing_levels = 2 * self.bins * self.tilings
        self.n_states, self.n_rows = tile_sizes(self.n_sectors, self.tilings, self.bins)
        self.block = (self.bins + 1) * 4 * 2 * self.bins
        """Rows of one (tiling, sector): distance tiles (one more than bins: the offsets) x
        digits x bearing tiles (round the circle)."""
        self.n_active = self.tilings * self.n_sectors + 1
        j = np.arange(self.tilings)
        self._offsets = (j, (3 * j) % self.tilings)
        """Each tiling's offset in distance and in bearing levels (1 and 3 per tiling)."""
        self._bases = (j[:, None] * self.n_sectors + np.arange(self.n_sectors)) * self.block
        self.active = functools.lru_cache(maxsize=256)(self._active)
        """The rows of a state; the last few remembered (a decision reads its state twice, the
        Q service a state and the next one)."""

    def encode(self, obs: Obs, neighbours: Mapping[int, Motion]) -> int:
        digits = self.digits(obs, neighbours)
        levels = 0
        for kind, dist in zip(reversed(digits), reversed(obs.ir_dist), strict=True):
            d = 1.0 if kind == IR_FREE else min(1.0, max(0.0, dist / self.ir_range))
            levels = levels * self.dist_levels + min(
                int(d * self.dist_levels), self.dist_levels - 1
            )
        pattern = sum(digit * 4**i for i, digit in enumerate(digits))  # kind_ttc's state
        u = (goal_bearing(obs) + math.pi) / math.tau
        bearing = min(int(u * self.bearing_levels), self.bearing_levels - 1)
        return bearing + self.bearing_levels * (pattern + 4**self.n_sectors * levels)

    def decode(self, state: int) -> tuple[list[int], int, int]:
        """A state's fine distance level per sector, its pattern of digits (`kind_ttc`'s state)
        and its fine bearing level."""
        rest, bearing = divmod(state, self.bearing_levels)
        levels, pattern = divmod(rest, 4**self.n_sectors)
        dists = []
        for _ in range(self.n_sectors):
            levels, level = divmod(levels, self.dist_levels)
            dists.append(level)
        return dists, pattern, bearing

    def _active(self, state: int) -> np.ndarray:
        """The rows of `state`, ascending by (tiling, sector), the pattern's row last."""
        dists, pattern, bearing = self.decode(state)
        kinds = [pattern // 4**i % 4 for i in range(self.n_sectors)]
        k, n = self.tilings, 2 * self.bins
        d_off, b_off = self._offsets
        d_tile = (np.asarray(dists)[None, :] + d_off[:, None]) // k
        b_tile = ((bearing + b_off) // k) % n
        rows = self._bases + (d_tile * 4 + np.asarray(kinds)[None, :]) * n + b_tile[:, None]
        quarter = ((4 * bearing + self.bearing_levels // 2) // self.bearing_levels) % 4
        last = self.tilings * self.n_sectors * self.block + pattern * 4 + quarter
        out = np.append(rows.ravel(), last)
        out.flags.writeable = False
        return out


ENCODERS: dict[EncoderName, Callable[[Scenario], Encoder]] = {
    "paper": PaperEncoder,
    "goal": lambda s: SectorEncoder(s, with_goal=True),
    "bands": lambda s: BandsEncoder(s, with_goal=False),
    "kind": lambda s: KindEncoder(s, with_goal=False),
    "kind_bands": lambda s: KindBandsEncoder(s, with_goal=False),
    "kind_side": KindSideEncoder,
    "motion": lambda s: MotionEncoder(s, with_goal=False),
    "motion_goal": lambda s: MotionEncoder(s, with_goal=True),
    "kind_ttc": KindTtcEncoder,
    "tiles": TileEncoder,
}


def make_encoder(scenario: Scenario) -> Encoder:
    return ENCODERS[scenario.learning.encoder](scenario)
