"""The grid index of sensing: it finds every close pair, and indexed readings equal full-grid ones."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from world import sensors
from world.sensors import OBSTACLE, ROBOT, grid_pairs, sense

ANGLES = np.radians([90.0, 45.0, 0.0, -45.0, -90.0])


def full_grid(points: np.ndarray, centres: np.ndarray, cutoff: float) -> tuple[np.ndarray, ...]:
    """Every (point, centre) pair: the straightforward reference the index must agree with."""
    return np.nonzero(np.ones((len(points), len(centres)), dtype=bool))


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
    """Robots are discs too (each owns its own), as in the world; readings must match bit for bit."""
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
    with pytest.MonkeyPatch.context() as m:
        m.setattr(sensors, "grid_pairs", full_grid)
        reference = sense(*args)
    np.testing.assert_array_equal(indexed[0], reference[0])
    np.testing.assert_array_equal(indexed[1], reference[1])
