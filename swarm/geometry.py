"""Plane geometry the processes share: angles, bearings, box corners."""

from __future__ import annotations

import math

import numpy as np

from swarm.config import BoxObstacle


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
