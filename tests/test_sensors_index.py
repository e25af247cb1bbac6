"""The grid index of sensing finds every close pair, and indexed readings equal a full-grid
reference bit for bit."""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from world.sensors import (
    FREE,
    OBSTACLE,
    ROBOT,
    _closest_on_segment,
    _segment_nearest,
    grid_pairs,
    sense,
    wrap_angle,
)

ANGLES = np.radians([90.0, 45.0, 0.0, -45.0, -90.0])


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


def as_set(i: np.ndarray, j: np.ndarray) -> set[tuple[int, int]]:
    return set(zip(i.tolist(), j.tolist(), strict=True))


# Scenes from a few centimetres to tens of metres across, with coincident points.
scale = st.sampled_from([0.05, 1.0, 7.0, 60.0])
xy = st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0))


@settings(max_examples=150, deadline=None)
@given(
    scale=scale,
    points=st.lists(xy, max_size=40),
    centres=st.lists(xy, max_size=40),
    cutoff=st.floats(0.001, 0.5),
    shift=xy,
)
def test_grid_pairs_holds_every_close_pair_once(scale, points, centres, cutoff, shift) -> None:
    """Cutoffs are a fraction of the scene's size, so many pairs straddle cell borders."""
    cutoff *= scale
    p = (np.array(points, dtype=float).reshape(-1, 2) + shift) * scale
    c = (np.array(centres + points[:3], dtype=float).reshape(-1, 2) + shift) * scale
    i, j = grid_pairs(p, c, cutoff)
    found = as_set(i, j)
    assert len(found) == len(i), "a pair listed twice"
    gap = np.hypot(p[:, None, 0] - c[None, :, 0], p[:, None, 1] - c[None, :, 1])
    assert as_set(*np.nonzero(gap <= cutoff)) <= found


pose = st.tuples(st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(-math.pi, math.pi))
disc = st.tuples(
    st.floats(-1.0, 1.0), st.floats(-1.0, 1.0), st.floats(0.01, 0.3), st.sampled_from([0, 1])
)
segment = st.tuples(*[st.floats(-1.0, 1.0)] * 4)


@settings(max_examples=120, deadline=None)
@given(
    scale=st.sampled_from([0.5, 2.0, 10.0]),
    poses=st.lists(pose, min_size=1, max_size=60),
    discs=st.lists(disc, max_size=20),
    segments=st.lists(segment, max_size=4),
    half_deg=st.sampled_from([10.0, 22.5, 45.0, 90.0]),
    ir_range=st.floats(0.05, 0.8),
    radius=st.floats(0.02, 0.2),
)
def test_indexed_sensing_equals_the_full_grid(
    scale, poses, discs, segments, half_deg, ir_range, radius
) -> None:
    """Robots are discs too (each owns its own), as in the world; readings must match bit for bit.

    This covers the grid index, the sectors skipped outside a disc's angular radius and the
    pre-filters on distance and bounding box: none may change a reading."""
    xyh = np.array(poses, dtype=float) * [scale, scale, 1.0]
    d = np.array(discs, dtype=float).reshape(-1, 4) * [scale, scale, 1.0, 1.0]
    circles = np.concatenate([np.column_stack([xyh[:, :2], np.full(len(xyh), radius)]), d[:, :3]])
    kind = np.concatenate([np.full(len(xyh), ROBOT), np.where(d[:, 3] > 0, ROBOT, OBSTACLE)])
    owner = np.concatenate([np.arange(len(xyh)), np.full(len(d), -1)])
    args = (
        xyh,
        radius,
        ANGLES,
        math.radians(half_deg),
        ir_range,
        circles,
        kind,
        owner,
        np.array(segments, dtype=float).reshape(-1, 4) * scale,
    )
    indexed = sense(*args)
    reference = sense_reference(*args)
    np.testing.assert_array_equal(indexed[0], reference[0])
    np.testing.assert_array_equal(indexed[1], reference[1])
