"""The compiled sensing (world.sensors) equals the numpy array code it replaced, bit for bit:
IR readings, separations and IR links, in scenes small and large enough for its grid index and
its ring search."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.geometry import wrap_angle
from world.sensors import FREE, OBSTACLE, ROBOT, observe

ANGLES = np.radians([90.0, 45.0, 0.0, -45.0, -90.0])
_EPS = 1e-12
# The segment geometry of the numpy version, as it was.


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


def sense_reference(poses, radius, angles, half, ir_range, circles, kind, owner, segments):
    """sense() as it was before the index: every robot against every disc and segment, in every
    sector, with the same floating-point operations (the segment geometry is shared)."""
    n, reach = len(poses), radius + ir_range
    centre = poses[:, 2:3] + angles[None, :]
    nearest = {
        OBSTACLE: np.full((n, len(angles)), np.inf),
        ROBOT: np.full((n, len(angles)), np.inf),
    }
    for j, (x, y, r) in enumerate(circles):
        v = np.array([x, y]) - poses[:, :2]
        d = np.hypot(v[:, 0], v[:, 1])
        touch = (d <= reach + r) & (owner[j] != np.arange(n))
        in_span = np.abs(wrap_angle(np.arctan2(v[:, 1], v[:, 0])[:, None] - centre)) <= half
        along = np.maximum(d - r, 0.0)[:, None]
        facing = np.where(in_span & (along <= reach), along, np.inf)
        edges = centre[..., None] + np.array([-half, half])
        proj = np.cos(edges) * v[:, None, None, 0] + np.sin(edges) * v[:, None, None, 1]
        disc2 = proj**2 - (d**2 - r**2)[:, None, None]
        root = np.sqrt(np.maximum(disc2, 0.0))
        hits = (disc2 >= 0) & (proj + root >= 0) & (proj - root <= reach)
        entry = np.where(hits, np.maximum(proj - root, 0.0), np.inf).min(axis=-1)
        dist = np.where(touch[:, None], np.where(in_span, facing, entry), np.inf)
        nearest[kind[j]] = np.minimum(nearest[kind[j]], dist)
    for seg in segments:
        a, e = seg[None, :2], seg[None, 2:] - seg[None, :2]
        gap = np.linalg.norm(_closest_on_segment(poses[:, :2], a, e) - poses[:, :2], axis=-1)
        dist = _segment_nearest(poses[:, :2], np.tile(seg, (n, 1)), centre, half, reach)
        nearest[OBSTACLE] = np.minimum(
            nearest[OBSTACLE], np.where(gap[:, None] <= reach, dist, np.inf)
        )
    obstacle, other = nearest[OBSTACLE], nearest[ROBOT]
    best = np.minimum(obstacle, other)
    kinds = np.where(np.isfinite(best), np.where(obstacle <= other, OBSTACLE, ROBOT), FREE)
    return kinds.astype(np.int8), np.where(
        np.isfinite(best), np.maximum(best - radius, 0.0), ir_range
    )


def separation_reference(poses, radius, circles, owner, edges, width, height, bound):
    """Each robot's least surface distance to the arena's box, every edge and every disc but its
    own, as the numpy version measured a small scene: all of them at once."""
    x, y = poses[:, 0], poses[:, 1]
    best = np.minimum(
        bound, np.minimum(np.minimum(x, width - x), np.minimum(y, height - y)) - radius
    )
    if len(edges):
        ax, ay, bx, by = edges.T
        ex, ey = bx - ax, by - ay
        dx, dy = x[:, None] - ax, y[:, None] - ay
        along = (dx * ex + dy * ey) / np.maximum(ex * ex + ey * ey, 1e-12)
        t = np.minimum(np.maximum(along, 0.0), 1.0)
        best = np.minimum(best, np.hypot(dx - t * ex, dy - t * ey).min(axis=1) - radius)
    gaps = np.hypot(x[:, None] - circles[:, 0], y[:, None] - circles[:, 1]) - circles[:, 2]
    gaps[owner == np.arange(len(poses))[:, None]] = np.inf
    return np.minimum(best, gaps.min(axis=1, initial=np.inf) - radius)


def links_reference(poses, circles, owner, link_range):
    """Each robot's peers, the rows of the other robots' discs within link range, ascending."""
    gap = np.hypot(circles[None, :, 0] - poses[:, None, 0], circles[None, :, 1] - poses[:, None, 1])
    peers = [
        sorted(
            int(owner[j]) for j in np.flatnonzero(gap[i] <= link_range) if owner[j] not in (-1, i)
        )
        for i in range(len(poses))
    ]
    return np.cumsum([0] + [len(p) for p in peers]), [p for row in peers for p in row]


pose = st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-math.pi, math.pi))
disc = st.tuples(
    st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.01, 0.3), st.sampled_from([0, 1])
)
segment = st.tuples(*[st.floats(-1.0, 1.0)] * 4)


@settings(max_examples=150, deadline=None)
@given(
    scale=st.sampled_from([0.5, 2.0, 10.0, 60.0]),
    poses=st.lists(pose, min_size=1, max_size=60),
    discs=st.lists(disc, max_size=20),
    segments=st.lists(segment, max_size=4),
    half_deg=st.sampled_from([10.0, 22.5, 45.0, 90.0]),
    ir_range=st.floats(0.05, 0.8),
    radius=st.floats(0.02, 0.2),
    link_range=st.floats(0.0, 3.0),
    bound=st.floats(0.0, 5.0),
)
def test_compiled_sensing_equals_the_numpy_version(
    scale, poses, discs, segments, half_deg, ir_range, radius, link_range, bound
) -> None:
    """Robots are discs too (each owns its own), as in the world; every output must match bit
    for bit.

    Scenes up to 60 m across with robots as close as they come put many pairs across the grid's
    cell borders, and robots alone in a large scene far into its ring search; nothing may change
    a reading, a separation or a link."""
    xyh = np.array(poses, dtype=float) * [scale, scale, 1.0]
    d = np.array(discs, dtype=float).reshape(-1, 4) * [scale, scale, 1.0, 1.0]
    circles = np.concatenate([np.column_stack([xyh[:, :2], np.full(len(xyh), radius)]), d[:, :3]])
    kind = np.concatenate([np.full(len(xyh), ROBOT), np.where(d[:, 3] > 0, ROBOT, OBSTACLE)])
    owner = np.concatenate([np.arange(len(xyh)), np.full(len(d), -1)])
    walls = np.array(segments, dtype=float).reshape(-1, 4) * scale
    half = math.radians(half_deg)
    width = height = 2.0 * scale
    bounds = np.full(len(xyh), bound * scale)
    kinds, dists, separation, start, peers = observe(
        xyh,
        radius,
        ANGLES,
        half,
        ir_range,
        link_range * scale,
        circles,
        kind.astype(np.int8),
        owner.astype(np.intp),
        walls,
        walls,
        (width, height),
        bounds.copy(),
    )
    reference = sense_reference(xyh, radius, ANGLES, half, ir_range, circles, kind, owner, walls)
    np.testing.assert_array_equal(kinds, reference[0])
    np.testing.assert_array_equal(dists, reference[1])
    np.testing.assert_array_equal(
        separation,
        separation_reference(xyh, radius, circles, owner, walls, width, height, bounds),
    )
    ref_start, ref_peers = links_reference(xyh, circles, owner, link_range * scale)
    np.testing.assert_array_equal(start, ref_start)
    np.testing.assert_array_equal(peers, ref_peers)


def test_a_robot_alone_finds_its_nearest_disc_rings_away() -> None:
    """A crowd in the middle of a large arena sets the grid's cells small; a robot 40 m away,
    with only the walls as a bound, must still find the crowd's nearest disc exactly."""
    rng = np.random.default_rng(0)
    crowd = np.column_stack([rng.uniform(499.6, 500.4, (200, 2)), rng.uniform(-3, 3, 200)])
    poses = np.concatenate([crowd, [[540.0, 540.0, 0.0]]])
    radius = 0.1
    circles = np.column_stack([poses[:, :2], np.full(len(poses), radius)])
    owner = np.arange(len(poses))
    separation = observe(
        poses,
        radius,
        ANGLES,
        math.radians(22.5),
        0.3,
        0.5,
        circles,
        np.full(len(poses), ROBOT, dtype=np.int8),
        owner,
        np.empty((0, 4)),
        np.empty((0, 4)),
        (1000.0, 1000.0),
        np.full(len(poses), np.inf),
    )[2]
    reference = separation_reference(
        poses, radius, circles, owner, np.empty((0, 4)), 1000.0, 1000.0, np.full(len(poses), np.inf)
    )
    np.testing.assert_array_equal(separation, reference)
    assert 55 < separation[-1] < 57  # the crowd's nearest robot, not a wall 460 m away
