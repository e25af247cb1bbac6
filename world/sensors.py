"""The robots' IR sectors, computed exactly for all robots at once with numpy.

A sector is the circular sector of radius R = radius + ir_range around a robot's centre that
spans heading + angle ± half_width. It reads the nearest object whose shape meets that region:
its kind, and the distance from the robot's edge to the nearest point of the intersection.
Geometry is exact (no ray sampling), so the readings do not depend on how many rays one casts.

Work is done on the (robot, object) pairs that can possibly touch (a cheap distance test on
the full grid first), then on (pair, sector) arrays: no Python loop over robots or rays. Half
widths up to 90 degrees keep every sector convex, which the nearest-point rules below rely on.
"""

from __future__ import annotations

import numpy as np

from swarm.protocol import IR_FREE as FREE
from swarm.protocol import IR_OBSTACLE as OBSTACLE
from swarm.protocol import IR_ROBOT as ROBOT

_EPS = 1e-12


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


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
) -> tuple[np.ndarray, np.ndarray]:
    """IR readings of every robot in `poses`: kinds (n, S) int8 and distances (n, S) float64.

    `circles` are discs (x, y, r) of kind OBSTACLE or ROBOT; `circle_owner[j]` is the index in
    `poses` of the robot that is disc j (never sensed by itself), or -1. `segments` (x1, y1,
    x2, y2) are obstacles. A free sector reads (FREE, ir_range).
    """
    poses = np.asarray(poses, dtype=float).reshape(-1, 3)
    angles = np.asarray(sensor_angles, dtype=float).reshape(-1)
    circles = np.asarray(circles, dtype=float).reshape(-1, 3)
    circle_kind = np.asarray(circle_kind).reshape(-1)
    circle_owner = np.asarray(circle_owner).reshape(-1)
    segments = np.asarray(segments, dtype=float).reshape(-1, 4)
    n, n_sectors = len(poses), len(angles)
    reach = radius + ir_range

    # Sector centre directions (n, S) and the unit vectors of their two boundary radii.
    centre = poses[:, 2:3] + angles[None, :]
    edges = np.stack([centre - half_width, centre + half_width], axis=-1)  # (n, S, 2)
    edge_dirs = np.stack([np.cos(edges), np.sin(edges)], axis=-1)  # (n, S, 2 edges, 2 xy)

    nearest = {OBSTACLE: np.full(n * n_sectors, np.inf), ROBOT: np.full(n * n_sectors, np.inf)}

    def record(robot: np.ndarray, kinds: np.ndarray, dist: np.ndarray) -> None:
        """Fold (pair, sector) nearest distances into the per-kind minimum of each sector."""
        flat = robot[:, None] * n_sectors + np.arange(n_sectors)[None, :]
        for kind, best in nearest.items():
            mine = kinds == kind
            np.minimum.at(best, flat[mine].ravel(), dist[mine].ravel())

    if len(circles):
        robot, obj = _circle_pairs(poses, circles, circle_owner, reach)
    if len(circles) and len(robot):  # most ticks of a sparse swarm have no pair at all
        dist = _disc_nearest(
            poses[robot, :2], circles[obj], centre[robot], edge_dirs[robot], half_width, reach
        )
        record(robot, circle_kind[obj], dist)
    if len(segments):
        robot, obj = _segment_pairs(poses, segments, reach)
    if len(segments) and len(robot):
        dist = _segment_nearest(
            poses[robot, :2], segments[obj], centre[robot], edge_dirs[robot], half_width, reach
        )
        record(robot, np.full(len(robot), OBSTACLE), dist)

    obstacle, other_robot = nearest[OBSTACLE], nearest[ROBOT]
    best = np.minimum(obstacle, other_robot)
    kinds = np.where(obstacle <= other_robot, OBSTACLE, ROBOT)
    kinds = np.where(np.isfinite(best), kinds, FREE).astype(np.int8)
    dists = np.where(np.isfinite(best), np.maximum(best - radius, 0.0), ir_range)
    return kinds.reshape(n, n_sectors), dists.reshape(n, n_sectors)


def _circle_pairs(
    poses: np.ndarray, circles: np.ndarray, owner: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """(robot, disc) index pairs close enough to touch some sector, excluding a robot's own disc."""
    gap = np.hypot(circles[None, :, 0] - poses[:, None, 0], circles[None, :, 1] - poses[:, None, 1])
    near = gap <= reach + circles[None, :, 2]
    near &= owner[None, :] != np.arange(len(poses))[:, None]
    return np.nonzero(near)


def _segment_pairs(
    poses: np.ndarray, segments: np.ndarray, reach: float
) -> tuple[np.ndarray, np.ndarray]:
    """(robot, segment) index pairs whose segment passes within the sensing reach."""
    a, e = segments[None, :, :2], segments[None, :, 2:] - segments[None, :, :2]
    closest = _closest_on_segment(poses[:, None, :2], a, e)
    gap = np.linalg.norm(closest - poses[:, None, :2], axis=-1)
    return np.nonzero(gap <= reach)


def _closest_on_segment(c: np.ndarray, a: np.ndarray, e: np.ndarray) -> np.ndarray:
    """The point of segment a + t e, t in [0, 1], nearest to c (broadcasting over leading axes)."""
    length2 = np.sum(e * e, axis=-1)
    t = np.sum((c - a) * e, axis=-1) / np.maximum(length2, _EPS)
    return a + np.clip(t, 0.0, 1.0)[..., None] * e


def _inside(
    points: np.ndarray, c: np.ndarray, centre: np.ndarray, half_width: float, reach: float
) -> np.ndarray:
    """Whether points (P, S, 2) lie in the sectors of centres c (P, 2) and directions (P, S)."""
    v = points - c[:, None, :]
    d = np.hypot(v[..., 0], v[..., 1])
    off = np.abs(wrap_angle(np.arctan2(v[..., 1], v[..., 0]) - centre))
    return (d <= reach) & ((off <= half_width) | (d <= _EPS))


def _disc_nearest(
    c: np.ndarray,
    discs: np.ndarray,
    centre: np.ndarray,
    edge_dirs: np.ndarray,
    half_width: float,
    reach: float,
) -> np.ndarray:
    """Distance (P, S) from each robot centre to the nearest point of disc ∩ sector, or inf.

    If the disc centre's bearing is inside the sector's span, the disc's own nearest point
    (d - r along that bearing) is in the sector whenever the two meet. Otherwise the nearest
    point of the intersection is where a boundary radius enters the disc.
    """
    v = discs[:, :2] - c  # (P, 2)
    r = discs[:, 2]
    d = np.hypot(v[:, 0], v[:, 1])
    bearing = np.arctan2(v[:, 1], v[:, 0])
    in_span = np.abs(wrap_angle(bearing[:, None] - centre)) <= half_width  # (P, S)
    along = np.maximum(d - r, 0.0)[:, None]
    facing = np.where(in_span & (along <= reach), along, np.inf)

    # Boundary radius t u, t in [0, reach], enters the disc at t = u.v - sqrt((u.v)^2 - d^2 + r^2).
    proj = np.einsum("psex,px->pse", edge_dirs, v)
    disc2 = proj**2 - (d**2 - r**2)[:, None, None]
    root = np.sqrt(np.maximum(disc2, 0.0))
    enter, leave = proj - root, proj + root
    hits = (disc2 >= 0) & (leave >= 0) & (enter <= reach)
    entry = np.where(hits, np.maximum(enter, 0.0), np.inf).min(axis=-1)
    return np.where(in_span, facing, entry)


def _segment_nearest(
    c: np.ndarray,
    segments: np.ndarray,
    centre: np.ndarray,
    edge_dirs: np.ndarray,
    half_width: float,
    reach: float,
) -> np.ndarray:
    """Distance (P, S) from each robot centre to the nearest point of segment ∩ sector, or inf.

    The part of a segment inside a convex sector is a sub-segment; its nearest point to the
    centre is an endpoint inside the sector, a crossing of a boundary radius, or the segment's
    closest point to the centre when that one is inside.
    """
    n_sectors = centre.shape[1]
    a, b = segments[:, :2], segments[:, 2:]
    e = b - a
    closest = _closest_on_segment(c, a, e)
    candidates = [np.broadcast_to(p[:, None, :], (len(c), n_sectors, 2)) for p in (a, b, closest)]
    best = np.full(centre.shape, np.inf)
    for p in candidates:
        dist = np.linalg.norm(p - c[:, None, :], axis=-1)
        best = np.where(_inside(p, c, centre, half_width, reach), np.minimum(best, dist), best)

    # Crossing of radius c + s R u (s in [0, 1]) with a + t e (t in [0, 1]).
    ru = reach * edge_dirs  # (P, S, 2, 2)
    offset = (a - c)[:, None, None, :]
    ex = e[:, None, None, :]
    denom = ru[..., 0] * ex[..., 1] - ru[..., 1] * ex[..., 0]
    safe = np.where(np.abs(denom) > _EPS, denom, 1.0)
    s = (offset[..., 0] * ex[..., 1] - offset[..., 1] * ex[..., 0]) / safe
    t = (offset[..., 0] * ru[..., 1] - offset[..., 1] * ru[..., 0]) / safe
    crosses = (np.abs(denom) > _EPS) & (s >= 0) & (s <= 1) & (t >= 0) & (t <= 1)
    crossing = np.where(crosses, s * reach, np.inf).min(axis=-1)
    return np.minimum(best, crossing)
