# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False
"""The robots' IR sectors and IR links, and how near each robot comes to anything: exact, for all
robots at once, compiled (Cython).

A sector is the circular sector of radius R = radius + ir_range around a robot's centre that
spans heading + angle ± half_width. It reads the nearest object whose shape meets that region:
its kind, and the distance from the robot's edge to the nearest point of the intersection.
Geometry is exact (no ray sampling), so the readings do not depend on how many rays one casts.

A tick of a small scene is a few hundred floating-point operations per robot; as numpy array
code it cost a millisecond or more of per-call overhead, the largest part of a study's run time.
Here it is one compiled loop over the (robot, object) pairs that can touch, with the numpy
version's floating-point operations in the same order and the same C library functions, so
readings are the same bit for bit (tests/test_sensors_index.py keeps that version as its
reference). Discs are paired through a uniform grid, so a tick costs O(robots x neighbours)
rather than O(robots x discs); segments (the arena's walls, and the edges of every box's, wall's
and polygon's outline: seen from outside, a solid's nearest point in a sector is on its outline)
are few, each tested against every robot. Half widths up to 90 degrees keep every sector
convex, which the nearest-point rules below rely on.
"""

import math

import numpy as np

from libc.math cimport INFINITY, asin, atan2, cos, fabs, hypot, rint, sin, sqrt

from swarm.protocol import IR_FREE as FREE
from swarm.protocol import IR_OBSTACLE as OBSTACLE
from swarm.protocol import IR_ROBOT as ROBOT

cdef signed char _FREE = FREE, _OBSTACLE = OBSTACLE, _ROBOT = ROBOT
cdef double _PI = math.pi
cdef double _TAU = 2 * math.pi
cdef double _EPS = 1e-12
cdef double _SPREAD_MARGIN = 1e-6
"""Radians added to a disc's angular radius before sectors outside it are skipped: far more than
rounding, so a skipped (disc, sector) is one whose exact reading would be empty."""
cdef double _CELLS_PER_ITEM = 4
"""At most about this many grid cells per indexed item: sparse scenes get wider cells."""


def sense(
    poses,
    radius: float,
    sensor_angles,
    half_width: float,
    ir_range: float,
    circles,
    circle_kind,
    circle_owner,
    segments,
) -> tuple[np.ndarray, np.ndarray]:
    """IR readings of every robot in `poses`: kinds (n, S) int8 and distances (n, S) float64.

    `circles` are discs (x, y, r) of kind OBSTACLE or ROBOT; `circle_owner[j]` is the index in
    `poses` of the robot that is disc j (never sensed by itself), or -1. `segments` (x1, y1,
    x2, y2) are obstacles (walls, the edges of outlines). A free sector reads (FREE, ir_range).
    """
    poses = np.ascontiguousarray(poses, dtype=float).reshape(-1, 3)
    kinds, dists, _, _, _ = observe(
        poses,
        radius,
        np.ascontiguousarray(sensor_angles, dtype=float).reshape(-1),
        half_width,
        ir_range,
        0.0,
        np.ascontiguousarray(circles, dtype=float).reshape(-1, 3),
        np.ascontiguousarray(circle_kind, dtype=np.int8).reshape(-1),
        np.ascontiguousarray(circle_owner, dtype=np.intp).reshape(-1),
        np.ascontiguousarray(segments, dtype=float).reshape(-1, 4),
        np.empty((0, 4)),
        (INFINITY, INFINITY),
        np.full(len(poses), INFINITY),
    )
    return kinds, dists


def observe(
    const double[:, ::1] poses,
    double radius,
    const double[::1] angles,
    double half_width,
    double ir_range,
    double link_range,
    const double[:, ::1] circles,
    const signed char[::1] kind,
    const long[::1] owner,
    const double[:, ::1] segments,
    const double[:, ::1] edges,
    arena,
    const double[::1] bound,
):
    """Everything the world reads off one tick's geometry, for the robots at `poses` (n, 3).

    Returns their IR kinds (n, S) int8 and distances (n, S); their separations, the least of
    `bound` and each one's surface-to-surface distance to the nearest other body: the discs
    `circles` but its own, the arena's box (`arena`: width, height) and `edges`, the segments
    not along its walls; and their IR links, each robot's peers (robots of `owner` whose centres
    are within `link_range`) as row starts plus the end, and the peers' rows in ascending
    order. Arrays are C-contiguous float64, int8 kinds and intp owners.
    """
    cdef Py_ssize_t n = poses.shape[0], n_sectors = angles.shape[0], m = circles.shape[0]
    cdef double width = arena[0], height = arena[1]
    cdef double reach = radius + ir_range
    cdef Py_ssize_t i, j, k, s, q, a, b, c, ring, ci, cj, total
    cdef double x, y, wall, dx, dy, gap, near, largest = 0.0, cutoff
    cdef bint side_a
    # np.empty and a fill here: np.full is a Python function, dearer than the fill at small n.
    obstacle_a = np.empty((n, n_sectors))
    robot_a = np.empty((n, n_sectors))
    centre_a = np.empty((n, n_sectors))
    # The unit boundary radii of every sector, (x, y) of its two edges: the same for every
    # object the robot is tested against.
    edges_a = np.empty((n, n_sectors, 4))
    best_a = np.empty(n)
    cdef double[:, ::1] obstacle = obstacle_a, other_robot = robot_a, centre = centre_a
    cdef double[:, :, ::1] edge = edges_a
    cdef double[::1] best = best_a
    for i in range(n):
        for s in range(n_sectors):
            obstacle[i, s] = other_robot[i, s] = INFINITY
            centre[i, s] = poses[i, 2] + angles[s]
            edge[i, s, 0] = cos(centre[i, s] + -half_width)
            edge[i, s, 1] = sin(centre[i, s] + -half_width)
            edge[i, s, 2] = cos(centre[i, s] + half_width)
            edge[i, s, 3] = sin(centre[i, s] + half_width)
    for i in range(n):
        x, y = poses[i, 0], poses[i, 1]
        wall = min(min(x, width - x), min(y, height - y)) - radius
        best[i] = min(bound[i], wall)
        for k in range(edges.shape[0]):
            best[i] = min(best[i], _segment_gap(x, y, &edges[k, 0]) - radius)
        for k in range(segments.shape[0]):
            _sense_segment(
                x, y, &segments[k, 0], &centre[i, 0], &edge[i, 0, 0], n_sectors, half_width,
                reach, &obstacle[i, 0],
            )

    for j in range(m):
        largest = max(largest, circles[j, 2])
    cutoff = max(reach + largest, link_range)
    cdef _Grid grid = _Grid(poses, circles, cutoff)
    cdef long[::1] start = grid.start, order = grid.order
    links_a = np.empty(16, dtype=np.intp)  # grown by doubling
    link_start_a = np.zeros(n + 1, dtype=np.intp)
    cdef long[::1] links = links_a, link_start = link_start_a
    for i in range(n):
        x, y = poses[i, 0], poses[i, 1]
        ci = <Py_ssize_t>((x - grid.lo_x) / grid.cell) + 1
        cj = <Py_ssize_t>((y - grid.lo_y) / grid.cell) + 1
        total = link_start[i]
        ring = 0
        # Ring 0 and 1 hold every disc within `cutoff`; rings farther out only the separation
        # needs, and only until no disc there can be nearer than the best found.
        while ring <= 1 or (ring - 1) * grid.cell - largest - radius <= best[i] + 1e-9 * grid.cell:
            if ring > 1 and ring > max(grid.cols, grid.rows):
                break
            for a in range(ci - ring, ci + ring + 1):
                if a < 0 or a >= grid.cols:
                    continue
                side_a = a == ci - ring or a == ci + ring
                for b in range(cj - ring, cj + ring + 1):
                    if b < 0 or b >= grid.rows or not (side_a or b == cj - ring or b == cj + ring):
                        continue
                    c = a * grid.rows + b
                    for q in range(start[c], start[c + 1]):
                        j = order[q]
                        if owner[j] == i:
                            continue
                        dx, dy = circles[j, 0] - x, circles[j, 1] - y
                        gap = hypot(dx, dy)
                        best[i] = min(best[i], gap - circles[j, 2] - radius)
                        if ring > 1:
                            continue
                        if owner[j] >= 0 and gap <= link_range:
                            if total == links.shape[0]:
                                grown = np.empty(2 * total, dtype=np.intp)
                                grown[:total] = links_a
                                links_a, links = grown, grown
                            # Into its place among this robot's peers, in ascending order.
                            k = total
                            while k > link_start[i] and links[k - 1] > owner[j]:
                                links[k] = links[k - 1]
                                k -= 1
                            links[k] = owner[j]
                            total += 1
                        if gap <= reach + circles[j, 2]:
                            _sense_disc(
                                dx, dy, gap, circles[j, 2], &centre[i, 0], &edge[i, 0, 0],
                                n_sectors, half_width, reach,
                                &other_robot[i, 0] if kind[j] == _ROBOT else &obstacle[i, 0],
                            )
            ring += 1
        link_start[i + 1] = total

    kinds_a = np.empty((n, n_sectors), dtype=np.int8)
    dists_a = np.empty((n, n_sectors))
    cdef signed char[:, ::1] kinds = kinds_a
    cdef double[:, ::1] dists = dists_a
    for i in range(n):
        for s in range(n_sectors):
            near = min(obstacle[i, s], other_robot[i, s])
            if near < INFINITY:
                kinds[i, s] = _OBSTACLE if obstacle[i, s] <= other_robot[i, s] else _ROBOT
                dists[i, s] = max(near - radius, 0.0)
            else:
                kinds[i, s] = _FREE
                dists[i, s] = ir_range
    return kinds_a, dists_a, best_a, link_start_a, links_a[: link_start[n]].copy()


cdef class _Grid:
    """The discs counted into a uniform grid over the robots and discs: cells at least `cutoff`
    wide with an empty border ring, so a robot's own cell and the 8 round it hold every disc
    whose centre is within `cutoff`. Disc j of cell c is order[start[c]:start[c + 1]]."""

    cdef public object start, order
    cdef double lo_x, lo_y, cell
    cdef Py_ssize_t cols, rows

    def __init__(self, const double[:, ::1] poses, const double[:, ::1] circles, double cutoff):
        cdef Py_ssize_t i, j, c, items = poses.shape[0] + circles.shape[0]
        cdef double lo_x = INFINITY, lo_y = INFINITY, hi_x = -INFINITY, hi_y = -INFINITY
        for i in range(poses.shape[0]):
            lo_x, hi_x = min(lo_x, poses[i, 0]), max(hi_x, poses[i, 0])
            lo_y, hi_y = min(lo_y, poses[i, 1]), max(hi_y, poses[i, 1])
        for j in range(circles.shape[0]):
            lo_x, hi_x = min(lo_x, circles[j, 0]), max(hi_x, circles[j, 0])
            lo_y, hi_y = min(lo_y, circles[j, 1]), max(hi_y, circles[j, 1])
        if items == 0:
            lo_x = lo_y = hi_x = hi_y = 0.0
        cdef double span_x = hi_x - lo_x, span_y = hi_y - lo_y
        self.cell = max(
            cutoff * (1 + 1e-9),
            sqrt(span_x * span_y / (_CELLS_PER_ITEM * max(items, 1))),
            (span_x + span_y) / max(items, 1),
            _EPS,
        )
        self.lo_x, self.lo_y = lo_x, lo_y
        self.cols = <Py_ssize_t>(span_x / self.cell) + 3
        self.rows = <Py_ssize_t>(span_y / self.cell) + 3
        self.start = np.zeros(self.cols * self.rows + 1, dtype=np.intp)
        self.order = np.empty(circles.shape[0], dtype=np.intp)
        cdef long[::1] start = self.start, order = self.order
        key_a = np.empty(circles.shape[0], dtype=np.intp)
        cdef long[::1] key = key_a
        for j in range(circles.shape[0]):
            key[j] = (
                (<Py_ssize_t>((circles[j, 0] - lo_x) / self.cell) + 1) * self.rows
                + <Py_ssize_t>((circles[j, 1] - lo_y) / self.cell) + 1
            )
            start[key[j] + 1] += 1
        for c in range(self.cols * self.rows):
            start[c + 1] += start[c]
        fill_a = self.start[: self.cols * self.rows].copy()
        cdef long[::1] fill = fill_a
        for j in range(circles.shape[0]):
            order[fill[key[j]]] = j
            fill[key[j]] += 1


cpdef double wrap(double a):
    """An angle wrapped to (-pi, pi], as swarm.geometry.wrap_angle computes it (Python's float
    modulo, as numpy's)."""
    return _PI - ((_PI - a) % _TAU)


cdef inline double _segment_gap(double x, double y, const double* segment):
    """The distance from (x, y) to a segment (x1, y1, x2, y2)."""
    cdef double ax = segment[0], ay = segment[1]
    cdef double ex = segment[2] - ax, ey = segment[3] - ay
    cdef double along = ((x - ax) * ex + (y - ay) * ey) / max(ex * ex + ey * ey, 1e-12)
    cdef double t = min(max(along, 0.0), 1.0)
    return hypot((x - ax) - t * ex, (y - ay) - t * ey)


cdef void _sense_disc(
    double vx, double vy, double d, double r, const double* centre, const double* edge,
    Py_ssize_t n_sectors, double half_width, double reach, double* nearest,
):
    """Lower `nearest` (S,) to the distance from a robot centre to the nearest point of disc ∩
    sector, for a disc at (vx, vy) from the centre, d = |v|, of radius r; `edge` holds each
    sector's unit boundary radii (x, y, x, y).

    Only the sectors within the disc's angular radius can meet it (every sector when the centre
    is inside the disc): the others, usually four of five, are skipped. If the disc centre's
    bearing is inside the sector's span, the disc's own nearest point (d - r along that bearing)
    is in the sector whenever the two meet. Otherwise the nearest point of the intersection is
    where a boundary radius enters the disc.
    """
    cdef double bearing = atan2(vy, vx)
    cdef double spread = asin(min(r / max(d, _EPS), 1.0)) if d > r else _PI
    cdef double turn, rough, along, dist, proj, disc2, root
    cdef Py_ssize_t s, e
    for s in range(n_sectors):
        turn = bearing - centre[s]
        rough = fabs(turn - _TAU * rint(turn / _TAU))  # |wrap|, to rounding
        if not rough <= half_width + spread + _SPREAD_MARGIN:
            continue
        if fabs(wrap(turn)) <= half_width:
            along = max(d - r, 0.0)
            dist = along if along <= reach else INFINITY
        else:
            # Boundary radius t u, t in [0, reach], enters the disc at
            # t = u.v - sqrt((u.v)^2 - d^2 + r^2).
            dist = INFINITY
            for e in range(2):
                proj = edge[4 * s + 2 * e] * vx + edge[4 * s + 2 * e + 1] * vy
                disc2 = proj * proj - (d * d - r * r)
                root = sqrt(max(disc2, 0.0))
                if disc2 >= 0 and proj + root >= 0 and proj - root <= reach:
                    dist = min(dist, max(proj - root, 0.0))
        nearest[s] = min(nearest[s], dist)


cdef void _sense_segment(
    double x, double y, const double* segment, const double* centre, const double* edge,
    Py_ssize_t n_sectors, double half_width, double reach, double* nearest,
):
    """Lower `nearest` (S,) to the distance from (x, y) to the nearest point of segment ∩ sector,
    for a segment (x1, y1, x2, y2) that passes within `reach` (`edge` as `_sense_disc`'s).

    The part of a segment inside a convex sector is a sub-segment; its nearest point to the
    centre is an endpoint inside the sector, a crossing of a boundary radius, or the segment's
    closest point to the centre when that one is inside.
    """
    cdef double ax = segment[0], ay = segment[1]
    cdef double ex = segment[2] - ax, ey = segment[3] - ay
    cdef double t = ((x - ax) * ex + (y - ay) * ey) / max(ex * ex + ey * ey, _EPS)
    t = min(max(t, 0.0), 1.0)
    cdef double px = ax + t * ex, py = ay + t * ey
    if not sqrt((px - x) * (px - x) + (py - y) * (py - y)) <= reach:
        return
    # The three candidates: where each lies from the centre is the same for every sector, so
    # only its angle off each sector's direction is worked out per sector.
    cdef double vx[3]
    cdef double vy[3]
    cdef double d[3]
    cdef double dist[3]
    cdef double bearing[3]
    vx[0], vx[1], vx[2] = ax - x, segment[2] - x, px - x
    vy[0], vy[1], vy[2] = ay - y, segment[3] - y, py - y
    cdef Py_ssize_t s, k, e
    for k in range(3):
        d[k] = hypot(vx[k], vy[k])
        dist[k] = sqrt(vx[k] * vx[k] + vy[k] * vy[k])
        bearing[k] = atan2(vy[k], vx[k])
    cdef double ox = ax - x, oy = ay - y
    cdef double best, off, rx, ry, denom, along
    for s in range(n_sectors):
        best = INFINITY
        for k in range(3):
            off = fabs(wrap(bearing[k] - centre[s]))
            if d[k] <= reach and (off <= half_width or d[k] <= _EPS):
                best = min(best, dist[k])
        # Crossing of radius c + s R u (s in [0, 1]) with a + t e (t in [0, 1]).
        for e in range(2):
            rx, ry = reach * edge[4 * s + 2 * e], reach * edge[4 * s + 2 * e + 1]
            denom = rx * ey - ry * ex
            if fabs(denom) > _EPS:
                along = (ox * ey - oy * ex) / denom
                t = (ox * ry - oy * rx) / denom
                if 0 <= along <= 1 and 0 <= t <= 1:
                    best = min(best, along * reach)
        nearest[s] = min(nearest[s], best)
