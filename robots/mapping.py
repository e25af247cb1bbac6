"""The robot's internal map: occupancy from its own IR readings and pose, and a way round on it.

The paper's section 3.4 asks each robot to "build an implicit internal map (i.e., obstacles and
free spaces) from sensor data, update it and use it". Five occupancy bits cannot say which way
round an obstacle a robot had begun to go, so a greedy table dithers in front of it
(docs/RESULTS.md, "Why four lanes do not resolve"). A map remembers what was seen, and the
shortest way to the goal on it commits to one side: Ignore and Follow head for a point
`map.lookahead` m along that way (the sub-goal) instead of the goal.

Pure: numpy, `edt` (the Euclidean distance transform) and `dijkstra3d` (shortest ways on a
grid), two small numpy-only extensions: on scipy.ndimage and scipy.sparse.csgraph a mapping
robot measured 71 MB resident, on these 44 MB (docs/PERFORMANCE.md); no zenoh. What goes into
the map is the robot's own: its pose and the readings of its sectors (`Obs`), never the
world's obstacles. Obstacles only: a sector that reads a robot says that the cone before it is
free, not that the robot's place is taken (robots move; their broadcasts are for steering). A
moving obstacle is mapped where it was seen and cleared where a sector later reads through its
old place.

The sensor model: a sector is the cone of `sensor_half_width_deg` about its direction, from the
robot's edge out to `ir_range` (world/sensors.py). A reading at distance d says that the cone is
free of obstacles nearer than d, and that something lies on the arc at d (the classic sonar
model: the arc's cells each gain evidence, and views from elsewhere clear the ones that were
free). Evidence is kept as log-odds, clamped so that a cell can change its mind. With
`map.hit_arc` < 1 only the middle of the arc gains it, a narrower beam: a whole arc 0.4 m
from the robot's centre is 0.3 m long, and once widened by the robot's radius and clearance,
the gaps between dynamic8's obstacles closed on the map and robots went far round them
(docs/RESULTS.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import dijkstra3d
import edt
import numpy as np

from swarm.config import Scenario
from swarm.protocol import IR_OBSTACLE, Obs

HIT = 0.9
"""Log-odds gained by a cell on the arc of a sector that reads an obstacle."""
MISS = 0.4
"""Log-odds lost by a cell of a sector's cone nearer than its reading."""
LOW, HIGH = -2.0, 3.5
"""Bounds of a cell's log-odds, so that a cell can change its mind: an obstacle's cell seen
free 8 times is free again (a moving obstacle's trail fades where the robot looks again).
Clearing faster (0.7 a reading, bound 2.0) lost more robots to static obstacles on the
narrow passage and dynamic8 (the untrained table, one robot at a time)."""
OCCUPIED = 0.5
"""Log-odds above which a cell counts as an obstacle (an unseen cell, 0, counts as free)."""
STEPS = tuple(
    (dr, dc, math.hypot(dr, dc)) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0)
)
"""The 8-connected grid's steps: rows, columns, and length in cells."""


@dataclass(frozen=True)
class Grid:
    """Where the map lies: the world point of cell (0, 0)'s corner, its cell side and shape."""

    x0: float
    y0: float
    cell: float
    rows: int
    cols: int

    @classmethod
    def around(cls, points: list[tuple[float, float]], margin: float, cell: float) -> Grid:
        """The grid covering `points` widened by `margin`, its corner on multiples of `cell` (so
        that two grids' cells line up and a kept map can be copied into a larger one)."""
        xs, ys = [p[0] for p in points], [p[1] for p in points]
        i0, j0 = math.floor((min(xs) - margin) / cell), math.floor((min(ys) - margin) / cell)
        i1, j1 = math.ceil((max(xs) + margin) / cell), math.ceil((max(ys) + margin) / cell)
        return cls(i0 * cell, j0 * cell, cell, j1 - j0, i1 - i0)

    def union(self, other: Grid) -> Grid:
        x0, y0 = min(self.x0, other.x0), min(self.y0, other.y0)
        x1 = max(self.x0 + self.cols * self.cell, other.x0 + other.cols * other.cell)
        y1 = max(self.y0 + self.rows * self.cell, other.y0 + other.rows * other.cell)
        return Grid(x0, y0, self.cell, round((y1 - y0) / self.cell), round((x1 - x0) / self.cell))

    def offset(self, other: Grid) -> tuple[int, int]:
        """Rows and columns from this grid's cell (0, 0) to `other`'s."""
        return round((other.y0 - self.y0) / self.cell), round((other.x0 - self.x0) / self.cell)

    def cells(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Rows, columns and an inside mask of the cells of world points."""
        r = np.floor((y - self.y0) / self.cell).astype(np.int64)
        c = np.floor((x - self.x0) / self.cell).astype(np.int64)
        return r, c, (r >= 0) & (r < self.rows) & (c >= 0) & (c < self.cols)

    def cell_of(self, x: float, y: float) -> tuple[int, int] | None:
        """The row and column of the cell holding (x, y), or None off the grid."""
        r, c, inside = self.cells(np.array([x]), np.array([y]))
        return (int(r[0]), int(c[0])) if inside[0] else None

    def centre(self, r: int, c: int) -> tuple[float, float]:
        return self.x0 + (c + 0.5) * self.cell, self.y0 + (r + 0.5) * self.cell


class InternalMap:
    """One robot's occupancy map and the way to its goal on it.

    `begin` at each of the robot's episodes, `sense` at every observation, `plan` when it
    decides; `subgoal` and `path_distance` read the last plan.
    """

    def __init__(self, scenario: Scenario) -> None:
        cfg, robot = scenario.map, scenario.robot
        self.cfg = cfg
        self.radius = robot.radius
        # Sample points of one sector's cone, in the robot's frame: half a cell apart in range
        # and along the farthest arc, from the robot's edge out to its IR range.
        step = cfg.cell / 2
        half = math.radians(robot.sensor_half_width_deg)
        n_r = max(2, math.ceil(robot.ir_range / step))
        n_a = max(3, math.ceil(2 * half * (robot.radius + robot.ir_range) / step) + 1)
        ranges = np.arange(n_r + 1) * (robot.ir_range / n_r)
        spread = np.linspace(-half, half, n_a)
        sectors = np.radians(robot.sensor_angles_deg)
        n = ranges.size * spread.size
        self.sample_sector = np.repeat(np.arange(sectors.size), n)
        """The sector of each sample, sectors in `Obs.ir_kind`'s order."""
        self.sample_range = np.tile(np.repeat(ranges, spread.size), sectors.size)
        """Distance of each sample from the robot's edge."""
        beam = max(cfg.hit_arc * half, float(np.abs(spread).min())) + 1e-9
        self.sample_beam = np.tile(np.abs(spread) <= beam, ranges.size * sectors.size)
        """Whether a sample lies within the middle `map.hit_arc` of its cone, or is the middle
        one (where a reading marks an obstacle)."""
        angle = np.repeat(sectors, n) + np.tile(spread, ranges.size * sectors.size)
        reach = robot.radius + self.sample_range
        self.sample_x, self.sample_y = reach * np.cos(angle), reach * np.sin(angle)
        """Each sample in the robot's frame (x ahead, y to its left), m."""
        self.grid: Grid | None = None
        self.log_odds = np.zeros((0, 0))
        self.episode = -1
        self._occupied: np.ndarray | None = None
        self._goal: tuple[int, int] | None = None
        self._clearance = cfg.clearance
        """The clearance the last plan keeps (0 after `map.no_way = "nearest"` squeezed it)."""
        self.dist = np.zeros((0, 0))
        """Length of the way to the goal from each cell's centre, m (inf: none on the map)."""
        self.pred = np.zeros(0, dtype=np.int64)
        """Each cell's next cell on its way to the goal (flat index; negative: none)."""
        self.clear = np.zeros((0, 0))
        """Distance from each cell's centre to the nearest mapped obstacle's, m (inf: none)."""
        self.plans = 0
        """Shortest-way searches run (a plan is searched again only when the map changed)."""

    # --- the map ----------------------------------------------------------------------------

    def begin(self, obs: Obs) -> None:
        """A new episode of the robot: an empty map ("episode"), or the kept one grown to cover
        this episode's start and goal ("kept")."""
        self.episode = obs.episode
        grid = Grid.around(
            [(obs.x, obs.y), (obs.goal_x, obs.goal_y)], self.cfg.margin, self.cfg.cell
        )
        if self.grid is not None and self.cfg.memory == "kept":
            grid = self.grid.union(grid)
            if grid != self.grid:
                grown = np.zeros((grid.rows, grid.cols))
                r, c = grid.offset(self.grid)
                grown[r : r + self.grid.rows, c : c + self.grid.cols] = self.log_odds
                self.log_odds = grown
        else:
            self.log_odds = np.zeros((grid.rows, grid.cols))
        self.grid = grid
        self._occupied, self._goal = None, None

    def sense(self, obs: Obs) -> None:
        """Take in one observation's IR readings from the robot's pose."""
        if self.grid is None or obs.episode != self.episode:
            self.begin(obs)
        grid = self.grid
        assert grid is not None
        cos, sin = math.cos(obs.heading), math.sin(obs.heading)
        x = obs.x + self.sample_x * cos - self.sample_y * sin
        y = obs.y + self.sample_x * sin + self.sample_y * cos
        r, c, inside = grid.cells(x, y)
        kinds = np.asarray(obs.ir_kind)[self.sample_sector]
        d = np.asarray(obs.ir_dist, dtype=float)[self.sample_sector]
        rng = self.sample_range
        # Nearer than the reading, by more than half a cell: no obstacle there. A robot read at
        # d says nothing of what lies behind it.
        free = inside & (rng < d - grid.cell / 2)
        hit = (
            inside & self.sample_beam & (kinds == IR_OBSTACLE) & (np.abs(rng - d) <= grid.cell / 2)
        )
        odds = self.log_odds
        fr, fc = r[free], c[free]
        odds[fr, fc] = np.maximum(odds[fr, fc] - MISS, LOW)
        hr, hc = r[hit], c[hit]
        odds[hr, hc] = np.minimum(odds[hr, hc] + HIT, HIGH)

    @property
    def occupied(self) -> np.ndarray:
        return self.log_odds > OCCUPIED

    # --- the way round ----------------------------------------------------------------------

    def plan(self, obs: Obs) -> None:
        """The shortest way to the goal from every cell, around the mapped obstacles widened by
        the robot's radius and `map.clearance` (edt, then dijkstra3d's 8-connected Euclidean
        distance field); worked out again only if the obstacles or the goal's cell changed.
        With `map.no_way = "nearest"`, if no cell near the robot has a way (it starts or ends
        near an obstacle, or was pushed near one), again without the clearance."""
        grid = self.grid
        assert grid is not None
        occupied = self.occupied
        goal = grid.cell_of(obs.goal_x, obs.goal_y)
        if not (
            goal == self._goal
            and self._occupied is not None
            and np.array_equal(occupied, self._occupied)
        ):
            self._occupied, self._goal = occupied, goal
            self._search(occupied, goal, self.cfg.clearance)
        if (
            self.cfg.no_way == "nearest"
            and self._clearance > 0
            and not math.isfinite(self._entry(obs.x, obs.y, near_only=True)[1])
        ):
            self._search(occupied, goal, 0.0)

    def _search(self, occupied: np.ndarray, goal: tuple[int, int] | None, clearance: float) -> None:
        """`clear`, `dist` and `pred`: the ways to `goal`'s cell that keep the robot's edge
        `clearance` m from the obstacles of `occupied`."""
        grid = self.grid
        assert grid is not None
        self.plans += 1
        self._clearance = clearance
        if occupied.any():
            self.clear = edt.edt(~occupied, anisotropy=(grid.cell, grid.cell), black_border=False)
        else:
            self.clear = np.full(occupied.shape, np.inf)
        passable = self.clear >= self.radius + clearance + grid.cell / 2
        if goal is None:
            self.dist = np.full(passable.shape, np.inf)
            self.pred = np.full(passable.size, -1, dtype=np.int64)
            return
        passable[goal] = True
        self.dist = dijkstra3d.euclidean_distance_field(
            passable, source=goal, anisotropy=(grid.cell, grid.cell, 1.0)
        ).astype(float)
        self.pred = self._descent(self.dist)

    def _descent(self, dist: np.ndarray) -> np.ndarray:
        """Each cell's next cell on its way to the goal: the neighbour whose distance plus the
        step to it is least, which is the cell's own distance (flat indices; -1: none, at the
        goal or where no way leads)."""
        rows, cols = dist.shape
        padded = np.pad(dist, 1, constant_values=np.inf)
        best = np.full(dist.shape, np.inf)
        pred = np.full(dist.shape, -1, dtype=np.int64)
        index = np.arange(rows * cols).reshape(rows, cols)
        for dr, dc, length in STEPS:
            through = (
                padded[1 + dr : 1 + dr + rows, 1 + dc : 1 + dc + cols] + length * self.cfg.cell
            )
            better = through < best
            best[better] = through[better]
            pred[better] = (index + dr * cols + dc)[better]
        # The field is float32: a step on the way matches to within its rounding, never exactly.
        on_way = np.isfinite(dist) & (dist > 0) & (best <= dist + 1e-5)
        pred[~on_way] = -1
        return pred.ravel()

    def _entry(self, x: float, y: float, near_only: bool = False) -> tuple[int, float]:
        """Where the robot at (x, y) joins the way: the cell near it whose way to the goal plus
        the straight step to its centre is shortest; if none near it has a way (it stands within
        a widened obstacle, or mapped obstacles wall it in), the cell of the whole map that is
        shortest so (`map.no_way = "goal"`: the goal's own cell, whatever lies between) or that
        is shortest so among the cells with a way nearest the robot ("nearest": within `reach`
        cells of the nearest). Its flat index and that length (-1 and inf if no cell has a way)."""
        grid = self.grid
        assert grid is not None
        reach = math.ceil((self.radius + self.cfg.clearance) / grid.cell) + 1
        r, c, _ = grid.cells(np.array([x]), np.array([y]))
        rr = np.arange(max(0, r[0] - reach), min(grid.rows, r[0] + reach + 1))
        cc = np.arange(max(0, c[0] - reach), min(grid.cols, c[0] + reach + 1))
        windows = [(rr, cc), (np.arange(grid.rows), np.arange(grid.cols))]
        for whole, (rows, cols) in enumerate(windows[: 1 if near_only else 2]):
            if not rows.size or not cols.size:
                continue
            dist = self.dist[np.ix_(rows, cols)]
            cx = grid.x0 + (cols + 0.5) * grid.cell
            cy = grid.y0 + (rows + 0.5) * grid.cell
            straight = np.hypot(cx[None, :] - x, cy[:, None] - y)
            total = dist + straight
            if whole and self.cfg.no_way == "nearest":
                # Out of the widened obstacle first: only the cells with a way nearest the robot.
                near = np.where(np.isfinite(dist), straight, np.inf)
                total = np.where(near <= near.min() + reach * grid.cell, total, np.inf)
            k = int(np.argmin(total))
            best = float(total.flat[k])
            if math.isfinite(best):
                return int(rows[k // cols.size]) * grid.cols + int(cols[k % cols.size]), best
        return -1, math.inf

    def path_distance(self, x: float, y: float) -> float:
        """The length of the way from (x, y) to the goal on the last plan (inf if none)."""
        return self._entry(x, y)[1]

    def subgoal(self, obs: Obs) -> tuple[float, float]:
        """The point the robot heads for: `map.lookahead` m along its way to the goal, the goal
        itself when that is nearer, or when the map has no way to it (a map is not the world:
        what it does not know it treats as free, and a goal it cannot reach, it still tries)."""
        goal = (obs.goal_x, obs.goal_y)
        grid = self.grid
        assert grid is not None
        if math.hypot(obs.goal_x - obs.x, obs.goal_y - obs.y) <= self.cfg.lookahead:
            return goal
        cell, _ = self._entry(obs.x, obs.y)
        if cell < 0:
            return goal
        way = [grid.centre(*divmod(cell, grid.cols))]
        while math.hypot(way[-1][0] - obs.x, way[-1][1] - obs.y) < self.cfg.lookahead:
            cell = int(self.pred[cell])
            way.append(grid.centre(*divmod(cell, grid.cols)) if cell >= 0 else goal)
            if cell < 0:
                break
        # Pure pursuit of a point further along a bend cuts its corner: the sub-goal is the
        # farthest point of the way that the robot can head for straight.
        return next((p for p in reversed(way[1:]) if self._in_sight(obs.x, obs.y, p)), way[-1])

    def _in_sight(self, x: float, y: float, point: tuple[float, float]) -> bool:
        """Whether the straight line from (x, y) to `point` keeps the clearance from every mapped
        obstacle (or, for a robot already nearer one, comes no nearer than it is)."""
        grid = self.grid
        assert grid is not None
        n = max(1, math.ceil(math.hypot(point[0] - x, point[1] - y) / (grid.cell / 2)))
        t = np.linspace(0.0, 1.0, n + 1)
        r, c, inside = grid.cells(x + t * (point[0] - x), y + t * (point[1] - y))
        clear = np.where(inside, self.clear[np.where(inside, r, 0), np.where(inside, c, 0)], np.inf)
        return bool(np.all(clear[1:] >= min(self.radius + self.cfg.clearance, clear[0])))
