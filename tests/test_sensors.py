"""Exact IR sector sensing: hand-computed cases and a property test against dense sampling."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from world.sensors import FREE, OBSTACLE, ROBOT, sense

RADIUS, IR_RANGE = 0.1, 0.5
REACH = RADIUS + IR_RANGE
ANGLES_DEG = (90.0, 45.0, 0.0, -45.0, -90.0)
ANGLES = np.radians(ANGLES_DEG)
HALF = math.radians(22.5)
NO_SEGMENTS = np.zeros((0, 4))


def read(poses, circles=(), kinds=None, owners=None, segments=NO_SEGMENTS, half=HALF):
    """sense() with the default robot and five default sectors."""
    circles = np.array(circles, dtype=float).reshape(-1, 3)
    kinds = np.full(len(circles), OBSTACLE) if kinds is None else np.array(kinds)
    owners = np.full(len(circles), -1) if owners is None else np.array(owners)
    return sense(
        np.array(poses, dtype=float).reshape(-1, 3),
        RADIUS,
        ANGLES,
        half,
        IR_RANGE,
        circles,
        kinds,
        owners,
        np.array(segments, dtype=float).reshape(-1, 4),
    )


def polar(d: float, deg: float, origin=(0.0, 0.0)) -> tuple[float, float]:
    a = math.radians(deg)
    return origin[0] + d * math.cos(a), origin[1] + d * math.sin(a)


@pytest.mark.parametrize("sector", range(5))
def test_disc_in_the_middle_of_a_sector_sets_only_that_sector(sector: int) -> None:
    kinds, dists = read([0, 0, 0], [(*polar(0.4, ANGLES_DEG[sector]), 0.05)])
    expected = [FREE] * 5
    expected[sector] = OBSTACLE
    assert kinds[0].tolist() == expected
    assert dists[0, sector] == pytest.approx(0.4 - 0.05 - RADIUS)
    assert all(dists[0, s] == IR_RANGE for s in range(5) if s != sector)
    assert kinds.dtype == np.int8 and dists.dtype == np.float64


def test_disc_just_out_of_range_sets_nothing() -> None:
    kinds, dists = read([0, 0, 0], [(REACH + 0.05 + 1e-3, 0.0, 0.05)])
    assert kinds[0].tolist() == [FREE] * 5
    assert dists[0].tolist() == [IR_RANGE] * 5
    kinds, dists = read([0, 0, 0], [(REACH + 0.05 - 1e-3, 0.0, 0.05)])
    assert kinds[0, 2] == OBSTACLE
    assert dists[0, 2] == pytest.approx(IR_RANGE - 1e-3)


def test_disc_straddling_two_sectors_sets_both() -> None:
    d, r, bearing = 0.4, 0.08, 20.0  # spans about 8.5..31.5 degrees, across the 22.5 boundary
    kinds, dists = read([0, 0, 0], [(*polar(d, bearing), r)])
    assert kinds[0].tolist() == [FREE, OBSTACLE, OBSTACLE, FREE, FREE]
    # Sector 0 holds the bearing: the disc's nearest point d - r.
    assert dists[0, 2] == pytest.approx(d - r - RADIUS)
    # Sector 45: the 22.5-degree boundary radius enters the disc.
    off = math.radians(22.5 - bearing)
    enter = d * math.cos(off) - math.sqrt(r**2 - (d * math.sin(off)) ** 2)
    assert dists[0, 1] == pytest.approx(enter - RADIUS)


def test_heading_rotates_the_sectors() -> None:
    heading = math.radians(30.0)
    disc = (*polar(0.4, 30.0 + 90.0, origin=(1.0, 2.0)), 0.05)  # 90 degrees left of the heading
    kinds, dists = read([1.0, 2.0, heading], [disc])
    assert kinds[0].tolist() == [OBSTACLE, FREE, FREE, FREE, FREE]
    assert dists[0, 0] == pytest.approx(0.25)


def test_robot_sees_other_robots_as_robots_and_never_itself() -> None:
    poses = [(0.0, 0.0, 0.0), (0.5, 0.0, math.pi)]
    circles = [(0.0, 0.0, RADIUS), (0.5, 0.0, RADIUS)]
    kinds, dists = read(poses, circles, kinds=[ROBOT, ROBOT], owners=[0, 1])
    for k in range(2):
        assert kinds[k].tolist() == [FREE, FREE, ROBOT, FREE, FREE]
        assert dists[k, 2] == pytest.approx(0.5 - 2 * RADIUS)


def test_wall_in_front_sets_the_front_sector_at_its_distance() -> None:
    wall = [(1.4, 0.0, 1.4, 2.0)]
    kinds, dists = read([1.0, 1.0, 0.0], segments=wall)
    # The wall is 0.4 ahead; the 45-degree sectors reach it along their 22.5-degree radii
    # (0.4 / cos 22.5 = 0.433 < 0.6), the side sectors only beyond their reach.
    assert kinds[0].tolist() == [FREE, OBSTACLE, OBSTACLE, OBSTACLE, FREE]
    assert dists[0, 2] == pytest.approx(0.4 - RADIUS)
    assert dists[0, 1] == pytest.approx(0.4 / math.cos(math.radians(22.5)) - RADIUS)
    assert dists[0, 3] == pytest.approx(dists[0, 1])


def test_segment_seen_only_through_a_boundary_radius() -> None:
    # Endpoints out of reach; the 45-degree sector meets it only where its 22.5-degree radius
    # crosses it, 0.5 / cos 22.5 = 0.541 from the centre.
    kinds, dists = read([0, 0, 0], segments=[(0.5, -0.7, 0.5, 0.7)])
    assert kinds[0].tolist() == [FREE, OBSTACLE, OBSTACLE, OBSTACLE, FREE]
    assert dists[0, 2] == pytest.approx(0.5 - RADIUS)
    assert dists[0, 1] == pytest.approx(0.5 / math.cos(math.radians(22.5)) - RADIUS)


def test_chord_across_a_sector_boundary_is_nearest_on_that_boundary() -> None:
    a, b = polar(0.5, 15.0), polar(0.5, 30.0)
    kinds, dists = read([0, 0, 0], segments=[(*a, *b)])
    assert kinds[0].tolist() == [FREE, OBSTACLE, OBSTACLE, FREE, FREE]
    # Its closest point to the centre, the chord's midpoint, lies on the 22.5-degree radius.
    expected = 0.5 * math.cos(math.radians(7.5)) - RADIUS
    assert dists[0, 1] == pytest.approx(expected)
    assert dists[0, 2] == pytest.approx(expected)


def test_nearest_object_kind_wins() -> None:
    circles = [(0.45, 0.0, 0.05), (0.3, 0.02, 0.05)]
    kinds, dists = read([0, 0, 0], circles, kinds=[OBSTACLE, ROBOT])
    assert kinds[0, 2] == ROBOT
    assert dists[0, 2] == pytest.approx(math.hypot(0.3, 0.02) - 0.05 - RADIUS)
    kinds, _ = read([0, 0, 0], circles, kinds=[ROBOT, OBSTACLE])
    assert kinds[0, 2] == OBSTACLE


def test_wrap_around_near_pi() -> None:
    # Heading just below +pi; a disc at bearing -179 degrees is 2 degrees off the heading.
    heading = math.radians(179.0)
    kinds, dists = read([0, 0, heading], [(*polar(0.4, -179.0), 0.05)])
    assert kinds[0].tolist() == [FREE, FREE, OBSTACLE, FREE, FREE]
    assert dists[0, 2] == pytest.approx(0.25)
    # Heading pi: its 90-degree sector points to -90 degrees; a segment there crosses -pi too.
    kinds, _ = read([0, 0, math.pi], [(*polar(0.4, -90.0), 0.05)])
    assert kinds[0].tolist() == [OBSTACLE, FREE, FREE, FREE, FREE]
    kinds, _ = read([0, 0, -math.pi], segments=[(-0.4, -0.1, -0.4, 0.1)])
    assert kinds[0].tolist() == [FREE, FREE, OBSTACLE, FREE, FREE]


def test_disc_covering_the_robot_fills_every_sector() -> None:
    kinds, dists = read([0, 0, 0], [(0.05, 0.0, 0.3)])
    assert kinds[0].tolist() == [OBSTACLE] * 5
    assert dists[0].tolist() == [0.0] * 5


def test_no_robots_and_no_objects() -> None:
    kinds, dists = read(np.zeros((0, 3)))
    assert kinds.shape == (0, 5) and dists.shape == (0, 5)
    kinds, dists = read([0, 0, 0])
    assert kinds[0].tolist() == [FREE] * 5


# --- property test against a dense-sampling reference ------------------------------------------

MARGIN = 0.01
"""Reference sectors are shrunk and grown by this many metres to skip boundary cases."""
STEP = 0.004
"""Spacing of the reference's sample points, m (well under MARGIN)."""


def _disc_samples(x: float, y: float, r: float) -> np.ndarray:
    rings = np.linspace(0.0, r, max(2, math.ceil(r / STEP) + 1))
    points = [np.array([[x, y]])]
    for rho in rings[1:]:
        n = max(8, math.ceil(2 * math.pi * rho / STEP))
        a = np.linspace(0.0, 2 * math.pi, n, endpoint=False)
        points.append(np.stack([x + rho * np.cos(a), y + rho * np.sin(a)], axis=1))
    return np.concatenate(points)


def _segment_samples(x1: float, y1: float, x2: float, y2: float) -> np.ndarray:
    n = max(2, math.ceil(math.hypot(x2 - x1, y2 - y1) / STEP) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    return np.array([x1, y1]) + t * np.array([x2 - x1, y2 - y1])


def _sector_gap(v: np.ndarray, direction: float, half: float, reach: float) -> np.ndarray:
    """Signed distance of points v (relative to the robot centre) to a sector: < 0 inside."""
    d = np.hypot(v[:, 0], v[:, 1])
    off = np.abs((np.arctan2(v[:, 1], v[:, 0]) - direction + np.pi) % (2 * np.pi) - np.pi)
    to_radii = []
    for edge in (direction - half, direction + half):
        u = np.array([math.cos(edge), math.sin(edge)])
        t = np.clip(v @ u, 0.0, reach)
        to_radii.append(np.hypot(v[:, 0] - t * u[0], v[:, 1] - t * u[1]))
    to_radius = np.minimum(*to_radii)
    in_span = off <= half
    inside = in_span & (d <= reach)
    outside = np.where(in_span, d - reach, to_radius)
    return np.where(inside, -np.minimum(reach - d, to_radius), outside)


def _reference(poses, half, ir_range, points, point_kind, point_owner, grow):
    """Per-kind nearest sample in each sector grown by `grow` metres (negative: shrunk)."""
    best = {k: np.full((len(poses), len(ANGLES)), np.inf) for k in (OBSTACLE, ROBOT)}
    for i, (x, y, h) in enumerate(poses):
        v = points - [x, y]
        d = np.hypot(v[:, 0], v[:, 1])
        for s, a in enumerate(ANGLES):
            gap = _sector_gap(v, h + a, half, RADIUS + ir_range)
            inside = (gap <= grow) & (point_owner != i)
            for k in best:
                mine = inside & (point_kind == k)
                if mine.any():
                    best[k][i, s] = d[mine].min()
    return best


coord = st.floats(-1.0, 1.0, allow_nan=False)
robot_pose = st.tuples(coord, coord, st.floats(-math.pi, math.pi))
disc = st.tuples(coord, coord, st.floats(0.02, 0.3), st.sampled_from([OBSTACLE, ROBOT]))
segment = st.tuples(coord, coord, coord, coord)


@settings(max_examples=60, deadline=None)
@given(
    poses=st.lists(robot_pose, min_size=1, max_size=3),
    robots_are_discs=st.booleans(),
    discs=st.lists(disc, max_size=4),
    segments=st.lists(segment, max_size=3),
    half_deg=st.sampled_from([10.0, 22.5, 45.0, 90.0]),
    ir_range=st.floats(0.2, 0.8),
)
def test_sense_matches_dense_sampling(
    poses, robots_are_discs, discs, segments, half_deg, ir_range
) -> None:
    half = math.radians(half_deg)
    circles = [(x, y, r) for x, y, r, _ in discs]
    kinds = [k for *_, k in discs]
    owners = [-1] * len(discs)
    if robots_are_discs:
        circles += [(x, y, RADIUS) for x, y, _ in poses]
        kinds += [ROBOT] * len(poses)
        owners += list(range(len(poses)))
    got_kind, got_dist = sense(
        np.array(poses, dtype=float),
        RADIUS,
        ANGLES,
        half,
        ir_range,
        np.array(circles, dtype=float).reshape(-1, 3),
        np.array(kinds, dtype=int),
        np.array(owners, dtype=int),
        np.array(segments, dtype=float).reshape(-1, 4),
    )

    clouds = [_disc_samples(*c) for c in circles] + [_segment_samples(*s) for s in segments]
    labels = [(k, o) for k, o in zip(kinds, owners, strict=True)] + [(OBSTACLE, -1)] * len(segments)
    if clouds:
        points = np.concatenate(clouds)
        point_kind = np.concatenate(
            [[k] * len(c) for c, (k, _) in zip(clouds, labels, strict=True)]
        )
        point_owner = np.concatenate(
            [[o] * len(c) for c, (_, o) in zip(clouds, labels, strict=True)]
        )
    else:
        points, point_kind, point_owner = np.zeros((0, 2)), np.zeros(0), np.zeros(0)
    strict = _reference(poses, half, ir_range, points, point_kind, point_owner, -MARGIN)
    loose = _reference(poses, half, ir_range, points, point_kind, point_owner, +MARGIN)

    for i in range(len(poses)):
        for s in range(len(ANGLES)):
            near_strict = min(strict[OBSTACLE][i, s], strict[ROBOT][i, s])
            near_loose = min(loose[OBSTACLE][i, s], loose[ROBOT][i, s])
            if not np.isfinite(near_loose):  # nothing even in the grown sector
                assert got_kind[i, s] == FREE and got_dist[i, s] == ir_range
                continue
            if not np.isfinite(near_strict):  # only touches the boundary band: skip
                continue
            # Every point of a shape is within STEP of a sample, and the exact reading clamps
            # points inside the robot's body to its edge.
            true = got_dist[i, s] + RADIUS
            assert max(near_loose, RADIUS) - STEP <= true <= max(near_strict, RADIUS) + 1e-9
            for winner, loser in ((OBSTACLE, ROBOT), (ROBOT, OBSTACLE)):
                if strict[winner][i, s] < loose[loser][i, s] - STEP:
                    assert got_kind[i, s] == winner
