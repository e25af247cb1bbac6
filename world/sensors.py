"""The robots' IR sectors, computed exactly for all robots at once with numpy.

A sector is the circular sector of radius R = radius + ir_range around a robot's centre that
spans heading + angle ± half_width. It reads the nearest object whose shape meets that region:
its kind, and the distance from the robot's edge to the nearest point of the intersection.
Geometry is exact (no ray sampling), so the readings do not depend on how many rays one casts.

Work is done on the (robot, object) pairs that can possibly touch, then on (pair, sector)
arrays: no Python loop over robots or rays. Discs are paired through a uniform grid
(`grid_pairs`), so a tick costs O(robots x neighbours) rather than O(robots x discs); segments
(the arena's walls, and the edges of every box's, wall's and polygon's outline: seen from
outside, a solid's nearest point in a sector is on its outline) are few, each tested against
the robots near its bounding box. Half widths up to 90 degrees keep every sector convex, which
the nearest-point rules below rely on.
"""

from __future__ import annotations

import numpy as np

from swarm.geometry import wrap_angle
from swarm.protocol import IR_FREE as FREE
from swarm.protocol import IR_OBSTACLE as OBSTACLE
from swarm.protocol import IR_ROBOT as ROBOT

_EPS = 1e-12
_SPREAD_MARGIN = 1e-6
"""Radians added to a disc's angular radius before sectors outside it are skipped: far more than
rounding, so a skipped (disc, sector) is one whose exact reading would be empty."""
_CELLS_PER_ITEM = 4
"""At most about this many grid cells per indexed item: sparse scenes get wider cells."""
_SMALL_GRID = 256
"""Below this many (point, centre) pairs every pair is a candidate: cheaper than a grid."""


def sense(
    poses: np.ndarray,
    radius: float,
    sensor_angles: np.ndarray,
    half_width: float,
    ir_range: float,
    circles: np.ndarray,
    circle_kind: np.ndarray,
    circle_owner: np.ndarray,
    segments: np.ndarray,
    near: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """IR readings of every robot in `poses`: kinds (n, S) int8 and distances (n, S) float64.

    `circles` are discs (x, y, r) of kind OBSTACLE or ROBOT; `circle_owner[j]` is the index in
    `poses` of the robot that is disc j (never sensed by itself), or -1. `segments` (x1, y1,
    x2, y2) are obstacles (walls, the edges of outlines). A free sector reads (FREE, ir_range).
    `near` is what `near_pairs` returns for poses and circles with a cutoff of at least radius +
    ir_range + the largest circle radius, for a caller that needs those pairs too; by default it
    is found here.
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    angles = np.asarray(sensor_angles, dtype=float).reshape(-1)
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    circle_kind = np.asarray(circle_kind).reshape(-1)
    circle_owner = np.asarray(circle_owner).reshape(-1)
    segments = np.asarray(segments, dtype=float).reshape(-1, 4)
    n, n_sectors = len(poses), len(angles)
    reach = radius + ir_range

    centre = poses[:, 2:3] + angles[None, :]  # sector centre directions (n, S)
    # Per sector the nearest obstacle (first half) and the nearest robot (second half).
    nearest = np.full(2 * n * n_sectors, np.inf)

    if len(circles):
        if near is None:
            near = near_pairs(poses[:, :2], circles[:, :2], reach + circles[:, 2].max())
        robot, obj, gap = near
        touch = (gap <= reach + circles[obj, 2]) & (circle_owner[obj] != robot)
        robot, obj = robot[touch], obj[touch]
    if len(circles) and len(robot):  # most ticks of a sparse swarm have no pair at all
        pair, sector, dist = _disc_nearest(
            poses[robot, :2], circles[obj], centre[robot], half_width, reach
        )
        is_robot = circle_kind[obj[pair]] == ROBOT
        np.minimum.at(nearest, is_robot * (n * n_sectors) + robot[pair] * n_sectors + sector, dist)
    if len(segments):
        robot, obj = _segment_pairs(poses, segments, reach)
    if len(segments) and len(robot):
        dist = _segment_nearest(poses[robot, :2], segments[obj], centre[robot], half_width, reach)
        sectors = robot[:, None] * n_sectors + np.arange(n_sectors)
        np.minimum.at(nearest, sectors.ravel(), dist.ravel())

    obstacle, other_robot = nearest.reshape(2, -1)
    best = np.minimum(obstacle, other_robot)
    kinds = np.where(obstacle <= other_robot, OBSTACLE, ROBOT)
    kinds = np.where(np.isfinite(best), kinds, FREE).astype(np.int8)
    dists = np.where(np.isfinite(best), np.maximum(best - radius, 0.0), ir_range)
    return kinds.reshape(n, n_sectors), dists.reshape(n, n_sectors)


def grid_pairs(
    points: np.ndarray, centres: np.ndarray, cutoff: float
) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i, j) of `points` and `centres` that lie in the same or adjacent grid cells.

    Cells are at least `cutoff` wide, so every pair closer than `cutoff` is among them (callers
    apply their exact test to these candidates). Centres are counted into a dense cell table and
    each point reads its 3 x 3 block: O(n + m + pairs) instead of the O(n m) full grid. A few
    points and centres are simply all paired.
    """
    if len(points) * len(centres) <= _SMALL_GRID:
        return _all_pairs(len(points), len(centres))
    both = np.concatenate([points, centres])
    x, y = both[:, 0], both[:, 1]  # one column at a time: numpy reduces (N, 2) on axis 0 slowly
    lo = np.array([x.min(), y.min()])
    span = np.array([x.max(), y.max()]) - lo
    items = len(both)
    # Widened a hair so that rounding never puts two points `cutoff` apart two cells apart.
    cell = max(
        cutoff * (1 + 1e-9),
        float(np.sqrt(span[0] * span[1] / (_CELLS_PER_ITEM * items))),
        float(span.sum() / items),
        _EPS,
    )
    shape = (span / cell).astype(np.intp) + 3  # an empty border ring around the occupied cells

    def cell_of(p: np.ndarray) -> np.ndarray:
        c = ((p - lo) / cell).astype(np.intp) + 1  # truncation is floor: p - lo >= 0
        return c[:, 0] * shape[1] + c[:, 1]

    key = cell_of(centres)
    order = np.argsort(key, kind="stable")
    start = np.zeros(shape[0] * shape[1] + 1, dtype=np.intp)
    np.cumsum(np.bincount(key, minlength=shape[0] * shape[1]), out=start[1:])
    block = (np.arange(-1, 2)[:, None] * shape[1] + np.arange(-1, 2)[None, :]).ravel()
    query = (cell_of(points)[:, None] + block[None, :]).ravel()
    first = start[query]
    count = start[1:][query] - first
    i = np.repeat(np.arange(len(points)), count.reshape(len(points), -1).sum(axis=1))
    # The k-th pair of a run of `count` pairs from `first` is order[first + k].
    skip = np.repeat(first - (np.cumsum(count) - count), count)
    return i, order[np.arange(len(skip)) + skip]


def near_pairs(
    points: np.ndarray, centres: np.ndarray, cutoff: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(i, j, distance) of every pair of `points` and `centres` at most `cutoff` apart.

    Pairs come grouped by point, in ascending order; distances are hypot(centre - point).
    """
    i, j = grid_pairs(points, centres, cutoff)
    (px, py), (cx, cy) = np.ascontiguousarray(points.T), np.ascontiguousarray(centres.T)
    dx, dy = cx[j] - px[i], cy[j] - py[i]  # gathers from 1-d arrays are the fast kind
    # Squares (with room for their rounding) drop most candidates before the slower hypot.
    maybe = dx * dx + dy * dy <= cutoff * cutoff * (1 + 1e-9)
    i, j = i[maybe], j[maybe]
    gap = np.hypot(dx[maybe], dy[maybe])
    near = gap <= cutoff
    return i[near], j[near], gap[near]


def _segment_pairs(
    poses: np.ndarray, segments: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """(robot, segment) index pairs whose segment passes within the sensing reach.

    A robot that far from a segment's bounding box (plus a rounding margin) cannot be that near
    the segment, so in a large swarm the exact test runs only on the robots near each box.
    """
    c = poses[:, :2]
    if len(c) * len(segments) <= _SMALL_GRID:
        robot, seg = _all_pairs(len(c), len(segments))
    else:
        lo = np.minimum(segments[:, :2], segments[:, 2:]) - reach * (1 + 1e-9)
        hi = np.maximum(segments[:, :2], segments[:, 2:]) + reach * (1 + 1e-9)
        robot, seg = np.nonzero(
            (c[:, None, 0] >= lo[:, 0])
            & (c[:, None, 0] <= hi[:, 0])
            & (c[:, None, 1] >= lo[:, 1])
            & (c[:, None, 1] <= hi[:, 1])
        )
    a, e = segments[seg, :2], segments[seg, 2:] - segments[seg, :2]
    closest = _closest_on_segment(c[robot], a, e)
    gap = np.sqrt(_dot(closest - c[robot], closest - c[robot]))
    near = gap <= reach
    return robot[near], seg[near]


def _all_pairs(n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Every (i, j), i < n, j < m, grouped by i: what small scenes test instead of an index."""
    return np.divmod(np.arange(n * m), m)


def _dot(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """u . v over the last axis (of two): the sum np.sum(u * v, -1) makes, far faster."""
    return u[..., 0] * v[..., 0] + u[..., 1] * v[..., 1]


def _closest_on_segment(c: np.ndarray, a: np.ndarray, e: np.ndarray) -> np.ndarray:
    """The point of segment a + t e, t in [0, 1], nearest to c (broadcasting over leading axes)."""
    t = _dot(c - a, e) / np.maximum(_dot(e, e), _EPS)
    return a + np.minimum(np.maximum(t, 0.0), 1.0)[..., None] * e  # np.clip, less its wrapper


def _edge_dirs(centre: np.ndarray, half_width: float) -> tuple[np.ndarray, np.ndarray]:
    """x and y (..., 2 edges) of the unit boundary radii of the sectors of directions `centre`."""
    edges = centre[..., None] + np.array([-half_width, half_width])
    return np.cos(edges), np.sin(edges)


def _disc_nearest(
    c: np.ndarray, discs: np.ndarray, centre: np.ndarray, half_width: float, reach: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pair, sector, distance) from robot centres c (P, 2) to the nearest point of disc ∩ sector.

    Only the sectors within the disc's angular radius can meet it (every sector when the centre
    is inside the disc): the others, usually four of five, are skipped. If the disc centre's
    bearing is inside the sector's span, the disc's own nearest point (d - r along that bearing)
    is in the sector whenever the two meet. Otherwise the nearest point of the intersection is
    where a boundary radius enters the disc. A distance is inf where they do not meet.
    """
    v = discs[:, :2] - c  # (P, 2)
    r = discs[:, 2]
    d = np.hypot(v[:, 0], v[:, 1])
    bearing = np.arctan2(v[:, 1], v[:, 0])
    turn = bearing[:, None] - centre  # (P, S)
    rough = np.abs(turn - 2 * np.pi * np.rint(turn / (2 * np.pi)))  # |wrap|, to rounding
    spread = np.where(d > r, np.arcsin(np.minimum(r / np.maximum(d, _EPS), 1.0)), np.pi)
    pair, sector = np.nonzero(rough <= half_width + spread[:, None] + _SPREAD_MARGIN)
    v, r, d = v[pair], r[pair], d[pair]
    in_span = np.abs(wrap_angle(turn[pair, sector])) <= half_width
    along = np.maximum(d - r, 0.0)
    facing = np.where(in_span & (along <= reach), along, np.inf)

    # Boundary radius t u, t in [0, reach], enters the disc at t = u.v - sqrt((u.v)^2 - d^2 + r^2).
    ux, uy = _edge_dirs(centre[pair, sector], half_width)  # (Q, 2 edges)
    proj = ux * v[:, None, 0] + uy * v[:, None, 1]
    disc2 = proj**2 - (d**2 - r**2)[:, None]
    root = np.sqrt(np.maximum(disc2, 0.0))
    enter, leave = proj - root, proj + root
    hits = (disc2 >= 0) & (leave >= 0) & (enter <= reach)
    entry = np.where(hits, np.maximum(enter, 0.0), np.inf)
    entry = np.minimum(entry[:, 0], entry[:, 1])  # faster than min over an axis of two
    return pair, sector, np.where(in_span, facing, entry)


def _segment_nearest(
    c: np.ndarray, segments: np.ndarray, centre: np.ndarray, half_width: float, reach: float
) -> np.ndarray:
    """Distance (P, S) from each robot centre to the nearest point of segment ∩ sector, or inf.

    The part of a segment inside a convex sector is a sub-segment; its nearest point to the
    centre is an endpoint inside the sector, a crossing of a boundary radius, or the segment's
    closest point to the centre when that one is inside.
    """
    a, b = segments[:, :2], segments[:, 2:]
    e = b - a
    closest = _closest_on_segment(c, a, e)
    # The three candidates (P, 3): where each lies from the centre is the same for every
    # sector, so only its angle off each sector's direction is worked out per sector.
    v = np.stack([a, b, closest], axis=1) - c[:, None, :]
    dist = np.sqrt(_dot(v, v))
    d = np.hypot(v[..., 0], v[..., 1])
    off = np.abs(wrap_angle(np.arctan2(v[..., 1], v[..., 0])[:, :, None] - centre[:, None, :]))
    inside = (d <= reach)[..., None] & ((off <= half_width) | (d <= _EPS)[..., None])
    seen = np.where(inside, dist[..., None], np.inf)  # (P, 3, S)
    best = np.minimum(np.minimum(seen[:, 0], seen[:, 1]), seen[:, 2])

    # Crossing of radius c + s R u (s in [0, 1]) with a + t e (t in [0, 1]).
    ux, uy = _edge_dirs(centre, half_width)  # (P, S, 2 edges)
    rx, ry = reach * ux, reach * uy
    offset = (a - c)[:, None, None, :]
    ex = e[:, None, None, :]
    denom = rx * ex[..., 1] - ry * ex[..., 0]
    safe = np.where(np.abs(denom) > _EPS, denom, 1.0)
    s = (offset[..., 0] * ex[..., 1] - offset[..., 1] * ex[..., 0]) / safe
    t = (offset[..., 0] * ry - offset[..., 1] * rx) / safe
    crosses = (np.abs(denom) > _EPS) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    crossing = np.where(crosses, s * reach, np.inf)
    crossing = np.minimum(crossing[..., 0], crossing[..., 1])
    return np.minimum(best, crossing)
