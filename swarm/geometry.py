"""Plane geometry the processes share: angles, bearings, obstacle outlines."""

from __future__ import annotations

import math

import numpy as np

from swarm.config import BoxObstacle, PolygonObstacle, SegmentObstacle

Outlined = BoxObstacle | SegmentObstacle | PolygonObstacle
"""The static obstacles with corners: every kind but the circle."""


def wrap_angle(a: np.ndarray | float) -> np.ndarray:
    """Angles wrapped to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, dtype=float), 2 * np.pi)


def bearing(x: float, y: float, heading: float, to_x: float, to_y: float) -> float:
    """The bearing of (to_x, to_y) from a body at (x, y) facing `heading`, in [-pi, pi]: positive
    to its left. One angle, so `math.remainder`: exact, and far cheaper than numpy on a scalar."""
    return math.remainder(math.atan2(to_y - y, to_x - x) - heading, math.tau)


def box_corners(box: BoxObstacle) -> np.ndarray:
    """The box's four corners, counter-clockwise, in metres."""
    a = math.radians(box.angle_deg)
    rot = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    half = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * np.asarray(box.size) / 2
    return np.asarray(box.center, dtype=float) + half @ rot.T


def outline(obstacle: Outlined) -> np.ndarray:
    """The obstacle's boundary, its corners (k, 2) counter-clockwise, in metres: the one shape of
    it that the world's bodies, the IR sensing, ORCA and the viewer all take."""
    if isinstance(obstacle, BoxObstacle):
        return box_corners(obstacle)
    if isinstance(obstacle, SegmentObstacle):
        return np.asarray(obstacle.corners, dtype=float)
    points = np.asarray(obstacle.points, dtype=float)
    return points if obstacle.area > 0 else points[::-1]


def outline_edges(corners: np.ndarray) -> np.ndarray:
    """The edges (k, 4) of an outline, x1, y1, x2, y2, from each corner to the next."""
    return np.hstack([corners, np.roll(corners, -1, axis=0)])


def turns(corners: np.ndarray) -> np.ndarray:
    """At each corner of a counter-clockwise outline, the cross product of the edge in and the
    edge out: positive where it is convex, negative where reflex, 0 on a straight run."""
    e_in = corners - np.roll(corners, 1, axis=0)
    e_out = np.roll(corners, -1, axis=0) - corners
    return e_in[:, 0] * e_out[:, 1] - e_in[:, 1] * e_out[:, 0]


def convex_pieces(corners: np.ndarray) -> list[np.ndarray]:
    """Convex polygons that tile a simple counter-clockwise outline: the outline itself if it is
    convex, else triangles (ear clipping).

    pymunk's own `autogeometry.convex_decomposition` is approximate: its pieces cover more than
    the polygon for about 1 % of random star-shaped ones, which here would be phantom walls.
    """
    if np.all(turns(corners) >= 0):
        return [corners]
    left = list(range(len(corners)))
    pieces = []
    while len(left) > 3:
        p = corners[left]
        turn = turns(p)
        if np.any(turn == 0):  # a corner on a straight run: the rest has the same shape without it
            left.pop(int(np.flatnonzero(turn == 0)[0]))
            continue
        for k in np.flatnonzero(turn > 0):
            a, b, c = p[k - 1], p[k], p[(k + 1) % len(p)]
            others = np.delete(p, [(k - 1) % len(p), k, (k + 1) % len(p)], axis=0)
            if not np.any(_in_triangle(others, a, b, c)):  # an ear: cut it off
                pieces.append(np.array([a, b, c]))
                left.pop(int(k))
                break
        else:
            raise ValueError("no ear to cut: the outline is not a simple polygon")
    pieces.append(corners[left])
    return pieces


def _in_triangle(q: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Whether points q (m, 2) lie in the counter-clockwise triangle abc or on its boundary."""

    def left_of(u: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (v[0] - u[0]) * (q[:, 1] - u[1]) - (v[1] - u[1]) * (q[:, 0] - u[0]) >= 0

    return left_of(a, b) & left_of(b, c) & left_of(c, a)
