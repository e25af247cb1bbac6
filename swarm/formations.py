"""Formations: the scenes researchers write (a circle, a line, a grid, blocks that swap places),
expanded into plain robots when a scenario loads.

A `[[formations]]` table is shorthand for `[[robots]]` tables: `swarm/config.py` expands each
here, after the file's own robots, and keeps only the robots, so nothing downstream (the world,
the robots, ORCA, the viewer, the served config) knows formations exist. Pure: no I/O, and the
one random draw (a `shuffled` assignment) comes from the scenario seed's own stream.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from swarm import seeding

Vec2 = tuple[float, float]

Assignment = Literal["mirrored", "shifted", "shuffled"]
"""Which goal place robot k of n takes: n-1-k ("mirrored": the order reversed, a grid turned by
180 degrees, so paths cross as on a circle), k + goal_shift mod n ("shifted"; 0 moves the
formation as a whole), or a permutation drawn from the scenario seed ("shuffled")."""

DECIMALS = 6
"""Places are rounded to the micrometre: an expanded scene reads cleanly, and a spacing exact on
paper (0.2 m between robots of radius 0.1 m) stays exact."""


class FormationError(ValueError):
    """A formation that cannot be expanded; the message names the field and why (the caller adds
    the file)."""


@dataclass(frozen=True)
class CircleFormation:
    """n robots evenly spaced counter-clockwise on a circle, each bound for the opposite point
    (the circle swap) or for the start `goal_shift` places further round."""

    n: int
    """Number of robots."""
    center: Vec2
    """Centre (x, y) in metres."""
    radius: float
    """Radius in metres."""
    start_angle_deg: float = 0.0
    """Where robot 0 starts, in degrees counter-clockwise from +x about the centre."""
    goal_shift: int | None = None
    """Robot k's goal is robot (k + goal_shift) mod n's start; by default its antipodal point."""


@dataclass(frozen=True)
class LineFormation:
    """n robots evenly spaced from `first` to `last`, bound for the places of a goal line."""

    n: int
    """Number of robots."""
    first: Vec2
    """Start of robot 0 (x, y) in metres."""
    last: Vec2
    """Start of robot n-1 (x, y) in metres (ignored when n = 1)."""
    goal_first: Vec2
    """Goal place 0 of the goal line (x, y) in metres."""
    goal_last: Vec2
    """Goal place n-1 of the goal line (x, y) in metres."""
    assignment: Assignment = "mirrored"
    """Which goal place each robot takes."""
    goal_shift: int | None = None
    """assignment = "shifted": robot k takes goal place (k + goal_shift) mod n."""


@dataclass(frozen=True)
class GridFormation:
    """rows x cols robots `spacing` apart around `center`, bound for the places of the same grid
    around `goal_center`. Robots are numbered row by row from the lower left."""

    rows: int
    """Rows (along y)."""
    cols: int
    """Columns (along x)."""
    spacing: float
    """Distance between neighbouring places in metres."""
    center: Vec2
    """Centre of the start grid (x, y) in metres."""
    goal_center: Vec2
    """Centre of the goal grid (x, y) in metres."""
    assignment: Assignment = "mirrored"
    """Which goal place each robot takes."""
    goal_shift: int | None = None
    """assignment = "shifted": robot k takes goal place (k + goal_shift) mod rows * cols."""


@dataclass(frozen=True)
class GroupsFormation:
    """Blocks of robots that swap places: one rows x cols grid around each centre, and block i's
    robots take block (i + goal_shift) mod m's starts, each the place of its own in its block."""

    centers: tuple[Vec2, ...]
    """Centre (x, y) of each block, in metres; at least two."""
    rows: int
    """Rows of each block (along y)."""
    cols: int
    """Columns of each block (along x)."""
    spacing: float
    """Distance between neighbouring places of a block in metres."""
    goal_shift: int | None = None
    """Block i goes to block (i + goal_shift) mod m; by default m // 2 (two blocks swap, four
    listed round a square cross to the opposite one)."""


Formation = CircleFormation | LineFormation | GridFormation | GroupsFormation

KINDS: dict[str, type[Formation]] = {
    "circle": CircleFormation,
    "line": LineFormation,
    "grid": GridFormation,
    "groups": GroupsFormation,
}
"""The formation of each `kind` a `[[formations]]` table may name."""


def expand(
    formations: Sequence[Formation],
    *,
    width: float,
    height: float,
    radius: float,
    seed: int,
    given: Sequence[tuple[Vec2, Vec2]] = (),
) -> list[tuple[Vec2, Vec2]]:
    """The (start, goal) of every formation's robots, in order, placed after the `given` robots.

    Every start and goal is at least one robot `radius` inside the `width` x `height` arena, no
    two starts and no two goals of a formation's robots are closer than two radii (to each other
    or to a given robot's), and every robot has somewhere to go; else a FormationError names the
    formation's field (`formations[i]...`) and why.
    """
    starts = np.array([s for s, _ in given], dtype=float).reshape(-1, 2)
    goals = np.array([g for _, g in given], dtype=float).reshape(-1, 2)
    placed: list[tuple[Vec2, Vec2]] = []
    for i, f in enumerate(formations):
        where = f"formations[{i}]"
        new_starts, new_goals = _places(f, where, seed, i)
        new_starts, new_goals = (np.round(p, DECIMALS) + 0.0 for p in (new_starts, new_goals))
        start_fields, goal_fields = _PLACED_BY[type(f)]
        arena = (width, height, radius)
        _check_places(f"{where} ({start_fields})", "start", new_starts, starts, arena)
        _check_places(f"{where} ({goal_fields})", "goal", new_goals, goals, arena)
        for k in np.flatnonzero(np.hypot(*(new_goals - new_starts).T) < 10.0**-DECIMALS):
            raise FormationError(
                f"{where} ({goal_fields}, assignment): robots[{len(starts) + k}] has its goal at "
                f"its own start {_point(new_starts[k])}: expected a goal place that moves it"
            )
        starts, goals = np.vstack([starts, new_starts]), np.vstack([goals, new_goals])
        placed += [(_vec(a), _vec(b)) for a, b in zip(new_starts, new_goals, strict=True)]
    return placed


_PLACED_BY: dict[type[Formation], tuple[str, str]] = {
    CircleFormation: ("center, radius", "center, radius, goal_shift"),
    LineFormation: ("first, last", "goal_first, goal_last"),
    GridFormation: ("center, spacing", "goal_center, spacing"),
    GroupsFormation: ("centers, spacing", "centers, spacing, goal_shift"),
}
"""The fields that place a formation's starts and its goals, which an error about them names."""


def _places(f: Formation, where: str, seed: int, index: int) -> tuple[np.ndarray, np.ndarray]:
    """Starts and goals (n x 2) of formation number `index`, its fields checked."""
    if isinstance(f, CircleFormation):
        _need(f.n >= 1, where, "n", "at least one robot", f.n)
        _need(f.radius > 0, where, "radius", "a positive number", f.radius)
        _need(
            f.goal_shift is None or f.goal_shift % f.n != 0,
            where,
            "goal_shift",
            f"a shift that moves the robots (not a multiple of n = {f.n})",
            f.goal_shift,
        )
        angles = math.radians(f.start_angle_deg) + 2 * math.pi * np.arange(f.n) / f.n
        center = np.asarray(f.center)
        starts = center + f.radius * np.column_stack([np.cos(angles), np.sin(angles)])
        if f.goal_shift is None:
            return starts, 2 * center - starts
        return starts, starts[(np.arange(f.n) + f.goal_shift) % f.n]
    if isinstance(f, LineFormation):
        _need(f.n >= 1, where, "n", "at least one robot", f.n)
        t = (np.arange(f.n) / max(f.n - 1, 1))[:, None]
        first, goal_first = np.asarray(f.first), np.asarray(f.goal_first)
        starts = first + t * (np.asarray(f.last) - first)
        slots = goal_first + t * (np.asarray(f.goal_last) - goal_first)
        return starts, slots[_assignment(f.assignment, f.goal_shift, f.n, where, seed, index)]
    if isinstance(f, GridFormation):
        offsets = _grid(f.rows, f.cols, f.spacing, where)
        slots = np.asarray(f.goal_center) + offsets
        order = _assignment(f.assignment, f.goal_shift, len(offsets), where, seed, index)
        return np.asarray(f.center) + offsets, slots[order]
    _need(len(f.centers) >= 2, where, "centers", "at least two blocks", f.centers)
    m = len(f.centers)
    shift = m // 2 if f.goal_shift is None else f.goal_shift
    _need(
        shift % m != 0,
        where,
        "goal_shift",
        f"a shift that moves the blocks (not a multiple of the {m} blocks)",
        shift,
    )
    offsets = _grid(f.rows, f.cols, f.spacing, where)
    centers = np.asarray(f.centers)
    goal_centers = centers[(np.arange(m) + shift) % m]
    return (
        (centers[:, None, :] + offsets[None]).reshape(-1, 2),
        (goal_centers[:, None, :] + offsets[None]).reshape(-1, 2),
    )


def _grid(rows: int, cols: int, spacing: float, where: str) -> np.ndarray:
    """Offsets from a grid's centre of its places, row by row from the lower left."""
    _need(rows >= 1, where, "rows", "at least one row", rows)
    _need(cols >= 1, where, "cols", "at least one column", cols)
    _need(spacing > 0, where, "spacing", "a positive number", spacing)
    row, col = np.divmod(np.arange(rows * cols), cols)
    return np.column_stack([(col - (cols - 1) / 2) * spacing, (row - (rows - 1) / 2) * spacing])


def _assignment(
    kind: Assignment, shift: int | None, n: int, where: str, seed: int, index: int
) -> np.ndarray:
    """Robot k's goal place, for each k."""
    if kind == "shifted":
        if shift is None:
            raise FormationError(f"{where}.goal_shift: required with assignment = 'shifted'")
        return (np.arange(n) + shift) % n
    if shift is not None:
        raise FormationError(
            f"{where}.goal_shift: only with assignment = 'shifted' (this formation's is {kind!r})"
        )
    if kind == "mirrored":
        return np.arange(n)[::-1]
    return seeding.formation(seed, index).permutation(n)


def _check_places(
    where: str,
    noun: str,
    points: np.ndarray,
    earlier: np.ndarray,
    arena: tuple[float, float, float],
) -> None:
    """Each point one radius inside the arena and two radii from the earlier ones and each other."""
    width, height, radius = arena
    for k, p in enumerate(points):
        if not (radius <= p[0] <= width - radius and radius <= p[1] <= height - radius):
            raise FormationError(
                f"{where}: robots[{len(earlier) + k}]'s {noun} {_point(p)}: expected a point at "
                f"least one robot radius ({radius:g} m) inside the {width:g} x {height:g} arena"
            )
    every = np.vstack([earlier, points])
    for k, p in enumerate(points):
        j = len(earlier) + k
        gaps = np.hypot(*(every[:j] - p).T)
        # Rounded places: a gap exact on paper may come out a few ulps short.
        close = np.flatnonzero(gaps < 2 * radius - 1e-9)
        if close.size:
            raise FormationError(
                f"{where}: robots[{j}]'s {noun} is {gaps[close[0]]:.4g} m from robots[{close[0]}]'s: "
                f"expected at least two robot radii ({2 * radius:g} m) between {noun}s"
            )


def _need(ok: bool, where: str, name: str, expected: str, value: Any) -> None:
    if not ok:
        raise FormationError(f"{where}.{name}: expected {expected}, got {value!r}")


def _point(p: np.ndarray) -> str:
    return f"({p[0]:g}, {p[1]:g})"


def _vec(p: np.ndarray) -> Vec2:
    return (float(p[0]), float(p[1]))
