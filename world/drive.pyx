# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False
"""What a tick does to the robots' bodies around pymunk's step, compiled (Cython): the unicycle
drive written into the bodies' batch records before it, and the poses, path lengths, goal
distances and speeds read from them after it.

Small arrays cost numpy a few microseconds an operation, and a tick of a few robots made some
fifty of them; each function here is one call. The floating-point operations are the numpy
version's, in the same order, so a run gives the same records bit for bit.
"""

import numpy as np

from libc.math cimport cos, hypot, sin, sqrt

from swarm.protocol import IR_OBSTACLE, IR_ROBOT
from world.sensors cimport wrap


def command(
    const double[:, ::1] records,
    const long[::1] read,
    const long[::1] row,
    const long[::1] running,
    const double[::1] speed,
    const double[::1] turn,
    double max_speed,
    double max_turn,
    double dt,
    const long[::1] write,
    Py_ssize_t width,
):
    """The batch records to write (angle, vx, vy at the columns `write` of rows `width` wide, as
    one flat array) for every body of `records` (read as pymunk gave them; `read` the columns
    of angle, x, y, vx, vy): the running robots (`row[i]` is robot i's record) turned by their
    clamped rate over `dt` and moving at their clamped speed along the new heading, every other
    body as it was."""
    out_a = np.empty((records.shape[0], width))
    cdef double[:, ::1] out = out_a
    cdef Py_ssize_t b, k, i
    cdef double s, t, heading
    for b in range(records.shape[0]):
        out[b, write[0]] = records[b, read[0]]
        out[b, write[1]] = records[b, read[3]]
        out[b, write[2]] = records[b, read[4]]
    for k in range(running.shape[0]):
        i = running[k]
        b = row[i]
        s = min(max(speed[i], 0.0), max_speed)
        t = min(max(turn[i], -max_turn), max_turn)
        heading = wrap(records[b, read[0]] + t * dt)
        out[b, write[0]] = heading
        out[b, write[1]] = s * cos(heading)
        out[b, write[2]] = s * sin(heading)
    return out_a.ravel()


def advance(
    const double[:, ::1] records,
    const long[::1] read,
    const long[::1] row,
    const long[::1] running,
    double[:, ::1] pose,
    long[::1] ticks,
    double[::1] path,
    const double[:, ::1] goal,
    double tolerance,
):
    """After the physics: each running robot's pose (heading wrapped), tick count and path
    length updated in place from `records` (as `command` reads them); returns which of them are
    within `tolerance` of their goals, and their speeds."""
    near_a = np.empty(running.shape[0], dtype=np.uint8)
    speed_a = np.empty(running.shape[0])
    cdef unsigned char[::1] near = near_a
    cdef double[::1] speed = speed_a
    cdef Py_ssize_t k, i, b
    cdef double x, y, dx, dy
    for k in range(running.shape[0]):
        i = running[k]
        b = row[i]
        x, y = records[b, read[1]], records[b, read[2]]
        dx, dy = x - pose[i, 0], y - pose[i, 1]
        pose[i, 0], pose[i, 1] = x, y
        pose[i, 2] = wrap(records[b, read[0]])
        ticks[i] += 1
        path[i] += sqrt(dx * dx + dy * dy)
        near[k] = hypot(x - goal[i, 0], y - goal[i, 1]) <= tolerance
        speed[k] = hypot(records[b, read[3]], records[b, read[4]])
    return near_a.view(bool), speed_a


def circles(
    const double[:, ::1] pose,
    const long[::1] in_arena,
    const long[::1] observed,
    double radius,
    const double[:, ::1] discs,
    const double[:, ::1] movers,
):
    """The discs the robots sense and keep apart from, as `world.sensors.observe` takes them:
    the robots in the arena (ids `in_arena`, at `pose`), then the static `discs` and the moving
    obstacles (`movers`, x y r rows); with their kinds (robots IR_ROBOT) and owners (robot i's
    row among the `observed` ones, or -1). Both id lists ascend."""
    cdef Py_ssize_t n = in_arena.shape[0], nd = discs.shape[0], total
    total = n + nd + movers.shape[0]
    out_a = np.empty((total, 3))
    kind_a = np.empty(total, dtype=np.int8)  # np.full is a Python function: dearer at small n
    owner_a = np.empty(total, dtype=np.intp)
    cdef double[:, ::1] out = out_a
    cdef signed char[::1] kind = kind_a
    cdef long[::1] owner = owner_a
    cdef signed char robot = IR_ROBOT, obstacle = IR_OBSTACLE
    cdef Py_ssize_t k, i, c, r = 0
    for k in range(n):
        i = in_arena[k]
        out[k, 0], out[k, 1], out[k, 2] = pose[i, 0], pose[i, 1], radius
        while r < observed.shape[0] and observed[r] < i:
            r += 1
        kind[k] = robot
        owner[k] = r if r < observed.shape[0] and observed[r] == i else -1
    for k in range(nd):
        for c in range(3):
            out[n + k, c] = discs[k, c]
    for k in range(movers.shape[0]):
        for c in range(3):
            out[n + nd + k, c] = movers[k, c]
    for k in range(n, total):
        kind[k], owner[k] = obstacle, -1
    return out_a, kind_a, owner_a
