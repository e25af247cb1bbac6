"""The viewer's pure core: protocol messages in, rerun archetypes out, batched over ticks.

No zenoh here: viz/node.py feeds it decoded messages, so tests drive it with hand-made ones and
read the recording back. Every kind of thing on the map is one entity for the whole swarm (one
Points2D holds every robot of a tick, one LineStrips2D every IR sector), and ticks are buffered
and sent as columns (`send_columns`) a few times a second: logging each tick with `log` cost
about 2 ms a tick for three robots here, columns a few hundredths of that (docs/PERFORMANCE.md).
Entity paths are listed in docs/VISUALIZATION.md.
"""

from __future__ import annotations

import bisect
import colorsys
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from swarm.config import BoxObstacle, CircleObstacle, PolygonObstacle, Scenario, SegmentObstacle
from swarm.encoders import make_encoder
from swarm.faults import LinkFault, LinkFaults
from swarm.geometry import Outlined, outline
from swarm.protocol import (
    EVENT_COLLISION,
    EVENT_REACHED,
    IR_FREE,
    IR_OBSTACLE,
    IR_ROBOT,
    OTHER_OBSTACLE,
    OTHER_WALL,
    SHARED_TABLE,
    Delta,
    Episode,
    Fault,
    Merged,
    QStats,
    State,
    Status,
    Table,
    published_tables,
)
from swarm.qlearning import delta_arrays, initial_table

APP_ID = "zenoh-swarm"
TRAIL_TICKS = 30
"""Length of a robot's trail, in ticks."""
WINDOW = 50
"""Episodes in the moving window of the swarm's outcome rates."""
LAG_TICKS = 2
"""A tick is drawn once the State of a tick this much later arrived (the launcher's holds and
faults come another way)."""
MERGED_LAG_TICKS = 10
"""The rewards, actions and staleness of a tick are sent once this many later ticks were drawn:
the Q service merges a tick after its robots acted, so its report comes after the State."""
TABLE_PERIOD_S = 0.5
"""Shortest wall-clock time between two logged Q-tables (the table changes every tick)."""
PAUSE_S = 3.0
"""A process that is alive but has not sent what it owes for this long shows as paused (a
robot: its commands, which the world's States list as late)."""
HOLD_TICKS = 10
"""A fault heard at most this many ticks after the world held for scheduled faults is taken for
one of them (a fault injected live has no exact tick anyway)."""
HOLD_WAIT_S = 2.0
"""After the world held at a tick, ticks from it on are drawn only this much later (wall
seconds), so the scheduled faults, which come another way, are heard before their ticks are
drawn."""
ARC_POINTS = 7
"""Points on the arc of a drawn IR sector."""

IR_COLOURS = {
    IR_FREE: (200, 200, 200, 255),
    IR_OBSTACLE: (255, 150, 0, 220),
    IR_ROBOT: (230, 30, 60, 220),
}
LINK_CLEAN, LINK_DELAYED, LINK_LOSSY, LINK_CUT = 0, 1, 2, 3
"""Class ids of `swarm/links`: what the injected faults of its two robots' `ir` links do to it."""
LINK_CLASSES = {
    LINK_CLEAN: ("clean", (60, 140, 255, 200)),
    LINK_DELAYED: ("delayed", (255, 170, 0, 235)),
    LINK_LOSSY: ("lossy", (200, 40, 220, 235)),
    LINK_CUT: ("cut", (230, 20, 20, 235)),
}
EVENT_COLOURS = {EVENT_COLLISION: (230, 20, 20, 140), EVENT_REACHED: (30, 200, 60, 140)}
GREY = (130, 130, 130, 255)
"""Robots whose process failed or never joined (they stand as obstacles)."""


def robot_colours(n: int) -> np.ndarray:
    """A stable, well-spread colour per robot id (golden-ratio hues), RGBA uint8 (n, 4)."""
    rgb = [colorsys.hsv_to_rgb((i * 0.618033988749895) % 1.0, 0.7, 0.95) for i in range(n)]
    return np.array([[*(round(255 * c) for c in col), 255] for col in rgb], dtype=np.uint8)


def blueprint(scenario: Scenario) -> rrb.Blueprint:
    """The default layout: the map large, time series and the Q-table beside it, events below."""
    table = "shared" if scenario.learning.sharing == "shared" else "0"
    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Horizontal(
                rrb.Spatial2DView(name="map", origin="/swarm"),
                rrb.Vertical(
                    rrb.TimeSeriesView(
                        name="swarm outcomes (last 50 episodes)", origin="/learning"
                    ),
                    rrb.TimeSeriesView(name="Q updates / s", origin="/q/updates_per_s"),
                    rrb.Tabs(
                        rrb.TimeSeriesView(name="reward", origin="/robots/reward"),
                        rrb.TimeSeriesView(name="action", origin="/robots/action"),
                        rrb.TimeSeriesView(name="table version", origin="/q/version"),
                        rrb.TimeSeriesView(name="staleness", origin="/q/staleness"),
                    ),
                    rrb.TensorView(
                        name="Q-table (states x actions)",
                        origin=f"/q/table/{table}",
                        slice_selection=rrb.TensorSliceSelection(width=0, height=1),
                        scalar_mapping=rrb.TensorScalarMapping(colormap="viridis"),
                    ),
                    rrb.Tabs(
                        rrb.TextDocumentView(name="processes", origin="/processes"),
                        rrb.TextDocumentView(name="robots", origin="/robots/summary"),
                    ),
                ),
                column_shares=[3, 2],
            ),
            rrb.TextLogView(name="events", origin="/events"),
            row_shares=[4, 1],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="tick"),
    )


@dataclass
class RobotTally:
    """One robot's outcomes as the viewer saw them."""

    reached: int = 0
    collisions: int = 0
    timeouts: int = 0
    reward: float = 0.0
    late_since: float | None = None
    """Wall time of the first State of the run of States that list it late, if the last does."""
    finished: int = -1
    """Episode whose outcome was counted last."""


@dataclass
class Liveness:
    """A process's liveliness token and what it last sent."""

    up: bool = True
    since: float = 0.0
    heard: float | None = None
    shown: str = ""


@dataclass
class Counters:
    """What the viewer counts about itself (viz.json)."""

    ticks: int = 0
    """Ticks drawn (one State each)."""
    merged: int = 0
    """Batches the Q service reported merged."""
    deltas: int = 0
    tables_logged: int = 0
    collision_events: int = 0
    reached_events: int = 0
    late: int = 0
    """States that came after their tick was drawn, and merged batches of ticks never drawn
    (not shown). A batch merged after its tick's rewards were sent is sent later, at its tick:
    in a fast lockstep run the Q service's report can trail the States by many ticks."""
    table_gaps: int = 0
    """Deltas that did not follow the version held (the adapter then pulls the table)."""
    qserver_ends: int = 0
    """Empty Merged heard: the last message of a Q service that exits (docs/PROTOCOL.md)."""


@dataclass
class _Rows:
    """Column buffers of one entity: the ticks (and wall times) of its rows and their lengths."""

    ticks: list[int] = field(default_factory=list)
    walls: list[float] = field(default_factory=list)
    lengths: list[int] = field(default_factory=list)
    parts: dict[str, list[np.ndarray]] = field(default_factory=dict)

    def add(self, tick: int, wall: float, length: int, **parts: np.ndarray) -> None:
        self.ticks.append(tick)
        self.walls.append(wall)
        self.lengths.append(length)
        for name, value in parts.items():
            self.parts.setdefault(name, []).append(value)

    def joined(self, name: str) -> np.ndarray:
        return np.concatenate(self.parts[name])


@dataclass
class _Unplaced:
    """A link fault heard, not yet given the tick it acts from."""

    tick: int
    """The tick after the last State heard when it came (where a live fault acts from)."""
    wall: float
    robot: int
    fault: LinkFault | None
    text: str


class SwarmView:
    """Draws one swarm into a rerun recording.

    Feed it messages with the `on_*` methods (any order within a tick, the wall-clock time of
    arrival with those that need one) and call `flush(now)` a few times a second; `close()`
    sends everything that is left. `wall_clock` adds a `wall` timeline (realtime runs).
    """

    def __init__(self, scenario: Scenario, rec: rr.RecordingStream, wall_clock: bool) -> None:
        self.scenario = scenario
        self.rec = rec
        self.wall_clock = wall_clock
        self.n = scenario.n_robots
        robot = scenario.robot
        self.radius = robot.radius
        self.colours = robot_colours(self.n)
        self.counters = Counters()
        # Sector outlines in the robot's frame, as angles: centre, arc, centre.
        half = math.radians(robot.sensor_half_width_deg)
        centres = np.radians(np.asarray(robot.sensor_angles_deg, dtype=float))
        self._arc = centres[:, None] + np.linspace(-half, half, ARC_POINTS)[None, :]
        self.sectors = len(robot.sensor_angles_deg)
        self._states: dict[int, tuple[State, float]] = {}
        self._merged: dict[int, tuple[float, dict[int, tuple[float, int, int]]]] = {}
        """Per tick: wall time of the first batch merged, each robot's (reward, action, staleness)."""
        self._drawn = -1
        """Last tick drawn."""
        self._latest = -1
        """Latest tick whose State arrived."""
        self._latest_wall = 0.0
        self._episode = -1
        self._markers: list[tuple[float, float, int, str]] = []
        self._in_trail = [False] * self.n
        """Whether each robot's trail runs in this episode (it starts anew otherwise)."""
        self._carried: dict[int, np.ndarray] = {}
        """Each robot's last positions (at most TRAIL_TICKS - 1) since its trail began."""
        self.tally = [RobotTally() for _ in range(self.n)]
        self._tally_changed = False
        self._outcomes: deque[tuple[float, float, float]] = deque(maxlen=WINDOW)
        self._episode_rows: list[tuple[int, float, tuple[float, float, float]]] = []
        self._q_rows: list[tuple[int, float, float]] = []
        self._last_qstats: tuple[float, int] | None = None
        self._text: list[tuple[int, float, str, str]] = []
        encoder = make_encoder(scenario)
        self.n_rows = encoder.n_rows
        self.row_name = "state" if encoder.n_active == 1 else "tile"
        """What a table's row is: a state, or a tile (`encoder = "tiles"`)."""
        ids = published_tables(scenario.learning.sharing, self.n)
        self.n_actions = scenario.learning.n_actions
        self.tables = {tid: initial_table(scenario.learning, encoder) for tid in ids}
        self.versions = dict.fromkeys(ids, 0)
        self._table_logged: dict[int, int] = dict.fromkeys(ids, -1)
        self._table_at = -math.inf
        self.processes: dict[str, Liveness] = {}
        self._processes_changed = False
        self.qserver_open = False
        """Whether the Q service was heard since its last end (an empty Merged): a viewer that
        stops waits a little for that end, so that it has all the Q service sent."""
        self.link_faults: dict[int, LinkFaults] = {}
        """Each robot's link faults now, kept by the robot's own rules (swarm/faults.py)."""
        self._ir_changes: list[tuple[int, int, LinkFault | None]] = []
        """(first tick, robot, its `ir` fault) not drawn yet, in tick order (a fault dated by a
        hold can come after one dated by a later State)."""
        self._ir_faults: dict[int, LinkFault] = {}
        """The `ir` faults in force at the tick being drawn."""
        self._held = -1
        self._held_wall = -math.inf
        self._unplaced: list[_Unplaced] = []
        """Faults heard with no hold just before: they may belong to a hold still on its way."""
        """The last tick the world held at for scheduled faults."""
        self._static()

    # --- what does not change -----------------------------------------------------------------

    def _static(self) -> None:
        s, rec = self.scenario, self.rec
        w, h = s.arena.width, s.arena.height
        rec.log(
            "swarm/arena",
            rr.LineStrips2D([[(0, 0), (w, 0), (w, h), (0, h), (0, 0)]], colors=[(90, 90, 90)]),
            static=True,
        )
        discs = [o for o in s.obstacles if isinstance(o, CircleObstacle)]
        if discs:
            rec.log(
                "swarm/obstacles/discs",
                rr.Points2D(
                    [o.center for o in discs],
                    radii=[o.radius for o in discs],
                    colors=[(110, 110, 120)],
                ),
                static=True,
            )
        for name, kind in (
            ("boxes", BoxObstacle),
            ("segments", SegmentObstacle),
            ("polygons", PolygonObstacle),
        ):
            outlined = [o for o in s.obstacles if isinstance(o, kind)]
            if outlined:
                rec.log(
                    f"swarm/obstacles/{name}",
                    rr.LineStrips2D(
                        [_closed_outline(o) for o in outlined], colors=[(110, 110, 120)], radii=0.01
                    ),
                    static=True,
                )
        rec.log(
            "swarm",
            rr.AnnotationContext(
                [rr.ClassDescription(info=(i, f"robot {i}")) for i in range(self.n)]
            ),
            static=True,
        )
        rec.log(
            "swarm/ir",
            rr.AnnotationContext(
                [
                    (IR_FREE, "free", IR_COLOURS[IR_FREE]),
                    (IR_OBSTACLE, "obstacle", IR_COLOURS[IR_OBSTACLE]),
                    (IR_ROBOT, "robot", IR_COLOURS[IR_ROBOT]),
                ]
            ),
            static=True,
        )
        rec.log("swarm/ir", rr.LineStrips2D.from_fields(show_labels=False), static=True)
        rec.log(
            "swarm/links",
            rr.AnnotationContext([(k, name, c) for k, (name, c) in LINK_CLASSES.items()]),
            static=True,
        )
        rec.log("swarm/targets", rr.Boxes2D.from_fields(show_labels=False), static=True)
        names = [f"robot {i}" for i in range(self.n)]
        colours = [tuple(int(v) for v in c[:3]) for c in self.colours]
        for path in ("robots/reward", "robots/action"):
            rec.log(path, rr.SeriesPoints(names=names, colors=colours, marker_sizes=2), static=True)
        rec.log(
            "learning/outcomes",
            rr.SeriesLines(
                names=["success", "collision", "timeout"],
                colors=[(30, 200, 60), (230, 20, 20), (150, 150, 150)],
            ),
            static=True,
        )

    # --- messages in ------------------------------------------------------------------------

    def on_state(self, state: State, wall: float) -> None:
        if state.tick <= self._drawn:
            self.counters.late += 1
            return
        self._states[state.tick] = (state, wall)
        if state.tick > self._latest:
            self._latest, self._latest_wall = state.tick, wall
        self._heard("world", wall)

    def state_fault(self, state: State) -> str | None:
        """Why a State cannot be drawn for this scenario, or None (the adapter rejects it)."""
        k, m = len(state.ids), len(state.sensed)
        columns = (state.x, state.y, state.heading, state.status)
        if any(len(c) != k for c in columns):
            return f"columns of {[len(c) for c in columns]} values for {k} robots"
        if 2 * m != len(state.goal) or {len(state.ir_kind), len(state.ir_dist)} != {
            self.sectors * m
        }:
            return f"sensed columns that do not fit {m} robots of {self.sectors} sectors"
        if len(state.links) % 2 or len(state.movers) != 2 * len(self.scenario.moving_obstacles):
            return "an odd number of link ends or movers' coordinates"
        robots = (*state.ids, *state.sensed, *state.links, *state.late)
        if robots and max(robots) >= self.n:
            return f"robot {max(robots)} in a scenario of {self.n}"
        if not set(state.links[::2]) <= set(state.sensed) <= set(state.ids):
            return "a sensed robot not in the arena, or a link from a robot that did not sense"
        if any(e[1] >= self.n for e in state.events):
            return f"an event of a robot outside the scenario's {self.n}"
        return None

    def on_merged(self, merged: Merged, wall: float) -> None:
        """Batches the Q service applied: each robot's reward and action, how stale its table was;
        none, once it has sent all it will (it exits)."""
        if not merged.batches:
            self.counters.qserver_ends += 1
            self.qserver_open = False
            return
        self._heard("qserver", wall)
        for robot, tick, reward, action, stale in merged.batches:
            self.counters.merged += 1
            self.tally[robot].reward += reward
            _, row = self._merged.setdefault(tick, (wall, {}))
            row[robot] = (reward, action, stale)

    def on_delta(self, delta: Delta, wall: float) -> bool:
        """Apply a table delta; False if it does not follow the version held (pull the table)."""
        self.counters.deltas += 1
        self._heard("qserver", wall)
        if delta.table not in self.tables or delta.version <= self.versions[delta.table]:
            return True
        if delta.base_version != self.versions[delta.table]:
            self.counters.table_gaps += 1
            return False
        states, actions, values = delta_arrays(delta)
        keep = (states < self.n_rows) & (actions < self.n_actions) & np.isfinite(values)
        self.tables[delta.table][states[keep], actions[keep]] = values[keep]
        self.versions[delta.table] = delta.version
        return True

    def on_table(self, table: Table) -> None:
        """A whole table (pulled on a gap or on start)."""
        values = np.frombuffer(table.values, dtype="<f8")
        if (
            table.table not in self.tables
            or (table.n_states, table.n_actions) != (self.n_rows, self.n_actions)
            or values.size != self.n_rows * self.n_actions
        ):
            raise ValueError(
                f"table {table.table} of {table.n_states} x {table.n_actions}: this scenario's "
                f"tables are {sorted(self.tables)} of {self.n_rows} x {self.n_actions}"
            )
        if table.version >= self.versions[table.table]:
            self.tables[table.table] = values.reshape(self.n_rows, self.n_actions).copy()
            self.versions[table.table] = table.version

    def on_qstats(self, q: QStats, wall: float) -> None:
        self._heard("qserver", wall)
        if self._last_qstats is not None and wall > self._last_qstats[0]:
            rate = (q.updates_applied - self._last_qstats[1]) / (wall - self._last_qstats[0])
            self._q_rows.append((max(self._latest, 0), wall, rate))
        self._last_qstats = (wall, q.updates_applied)

    def on_episode(self, e: Episode, wall: float) -> None:
        n = max(1, e.reached + e.collisions + e.timeouts + e.failed)
        self._outcomes.append((e.reached / n, e.collisions / n, e.timeouts / n))
        rates = tuple(float(np.mean([o[i] for o in self._outcomes])) for i in range(3))
        self._episode_rows.append((e.tick, wall, rates))
        self._text.append(
            (
                e.tick,
                wall,
                f"episode {e.episode} ended after {e.ticks} ticks: {e.reached} reached, "
                f"{e.collisions} collided, {e.timeouts} timed out, {e.failed} failed",
                "INFO",
            )
        )

    def on_alive(self, name: str, up: bool, wall: float) -> None:
        """A liveliness token appeared or vanished (`name`: world, qserver, robot N, viz)."""
        p = self.processes.setdefault(name, Liveness(up=up, since=wall))
        p.up, p.since = up, wall
        self._processes_changed = True
        robot = int(name.split()[1]) if name.startswith("robot ") else None
        if not up and self.link_faults.pop(robot, None) is not None:
            self._ir_change(max(self._latest + 1, self._held), robot, None)

    def on_fault(self, robot: int, fault: Fault, wall: float) -> None:
        """A link fault (latency, loss, partition, heal) the robot accepts (the adapter checks).

        A scheduled fault acts from the tick the world held at (`on_hold`), and the hold and the
        fault reach the viewer by different ways, in either order: a fault heard at most
        HOLD_TICKS after a hold acts from the hold's tick; one heard with no hold just before
        waits up to HOLD_WAIT_S for one, and otherwise (a live fault) acts from the tick after
        the last State heard when it came."""
        p = self.processes.get(f"robot {robot}")
        if p is not None and not p.up:
            return  # a dead robot answers no fault; its restart starts without any
        faults = self.link_faults.setdefault(robot, LinkFaults(self.scenario.seed))
        now = faults.apply(fault)
        change = _Unplaced(
            self._latest + 1,
            wall,
            robot,
            faults.faults.get("ir"),
            f"robot {robot}: {fault.action}: {now}",
        )
        if self._held >= 0 and self._held >= self._latest - HOLD_TICKS:
            self._place(self._held, change)
        else:
            self._unplaced.append(change)
        self._processes_changed = True

    def _place(self, tick: int, change: _Unplaced) -> None:
        self._ir_change(tick, change.robot, change.fault)
        self._text.append((tick, change.wall, change.text, "WARN"))

    def _ir_change(self, tick: int, robot: int, fault: LinkFault | None) -> None:
        bisect.insort(self._ir_changes, (tick, robot, fault), key=lambda change: change[0])

    def on_hold(self, tick: int, wall: float) -> None:
        """The world holds at `tick` until the launcher has carried out its scheduled faults."""
        if tick > self._held:
            self._held, self._held_wall = tick, wall
        for change in [c for c in self._unplaced if c.tick <= tick]:
            self._unplaced.remove(change)
            self._place(tick, change)

    def _heard(self, name: str, wall: float) -> None:
        self.qserver_open |= name == "qserver"
        p = self.processes.get(name)
        if p is not None:
            p.heard = wall

    # --- rows out -----------------------------------------------------------------------------

    def flush(self, now: float, final: bool = False) -> None:
        """Send every tick that is complete (all of them if `final`), and what changed."""
        for change in [c for c in self._unplaced if final or now - c.wall >= HOLD_WAIT_S]:
            self._unplaced.remove(change)  # no hold came: a live fault
            self._place(change.tick, change)
        cutoff = math.inf if final else self._latest - LAG_TICKS
        if not final and now - self._held_wall < HOLD_WAIT_S:
            cutoff = min(cutoff, self._held - 1)
        if self._unplaced:
            cutoff = min(cutoff, min(c.tick for c in self._unplaced) - 1)
        ready = sorted(t for t in self._states if t <= cutoff)
        if ready:
            self._draw([self._states.pop(t) for t in ready])
            self._drawn = ready[-1]
        self._send_merged(final)
        self._send_rates()
        self._send_text()
        self._send_processes(now)
        self._send_tally()
        if final or now - self._table_at >= TABLE_PERIOD_S:
            self._send_tables()
            self._table_at = now

    def close(self, now: float) -> None:
        self.flush(now, final=True)

    def _times(self, ticks: list[int], walls: list[float]) -> list[rr.TimeColumn]:
        cols = [rr.TimeColumn("tick", sequence=np.asarray(ticks, dtype=np.int64))]
        if self.wall_clock:
            cols.append(rr.TimeColumn("wall", timestamp=np.asarray(walls, dtype=np.float64)))
        return cols

    def _at(self, tick: int, wall: float) -> None:
        self.rec.set_time("tick", sequence=tick)
        if self.wall_clock:
            self.rec.set_time("wall", timestamp=wall)

    def _draw(self, states: list[tuple[State, float]]) -> None:
        """The map of each tick: robots, headings, targets, trails, IR sectors, links, events.

        Plain lists per tick, numpy once for all the ticks: per-tick array work cost more than
        everything else the viewer does."""
        ticks, walls, counts = [], [], []
        ids: list[int] = []
        xs: list[float] = []
        ys: list[float] = []
        hs: list[float] = []
        status: list[int] = []
        movers: list[float] = []
        fresh: list[bool] = []
        seen_counts, seen_ids = [], []
        obs_xyh: list[tuple[float, float, float]] = []
        goals: list[float] = []
        kinds: list[int] = []
        dists: list[float] = []
        link_counts: list[int] = []
        link_ends: list[tuple[float, float, float, float]] = []
        link_classes: list[int] = []
        link_labels: list[str] = []
        events = _Rows()
        for state, wall in states:
            tick, k = state.tick, len(state.ids)
            while self._ir_changes and self._ir_changes[0][0] <= tick:
                _, robot, fault = self._ir_changes.pop(0)
                if fault is None:
                    self._ir_faults.pop(robot, None)
                else:
                    self._ir_faults[robot] = fault
            ticks.append(tick)
            walls.append(wall)
            counts.append(k)
            ids += state.ids
            xs += state.x
            ys += state.y
            hs += state.heading
            status += state.status
            movers += state.movers
            markers_changed = False
            if state.episode != self._episode:
                self._episode = state.episode
                self._in_trail = [False] * self.n
                markers_changed, self._markers = bool(self._markers), []
            for r in state.ids:
                fresh.append(not self._in_trail[r])
                self._in_trail[r] = True
            self._tally_outcomes(state, wall)
            index = dict(zip(state.ids, range(k), strict=True))
            seen_counts.append(len(state.sensed))
            seen_ids += state.sensed
            obs_xyh += [
                (state.x[a], state.y[a], state.heading[a]) for a in map(index.get, state.sensed)
            ]
            goals += state.goal
            kinds += state.ir_kind
            dists += state.ir_dist
            n_links = 0
            for r, peer in zip(state.links[::2], state.links[1::2], strict=True):
                a, b = index[r], index.get(peer)
                if b is not None:
                    link_ends.append((state.x[a], state.y[a], state.x[b], state.y[b]))
                    kind, label = self._link_style(r, peer)
                    link_classes.append(kind)
                    link_labels.append(label)
                    n_links += 1
            link_counts.append(n_links)
            if state.events:
                self._events(state, wall, index)
                markers_changed = True
            if markers_changed:
                m = self._markers
                events.add(
                    tick,
                    wall,
                    len(m),
                    pos=np.array([(x, y) for x, y, _, _ in m]).reshape(-1, 2),
                    colours=np.array(
                        [EVENT_COLOURS[k] for _, _, k, _ in m], dtype=np.uint8
                    ).reshape(-1, 4),
                    labels=np.array([label for *_, label in m], dtype=str),
                )
            self.counters.ticks += 1
        times = self._times(ticks, walls)
        send = self.rec.send_columns
        pos = np.column_stack([xs, ys]).reshape(-1, 2)
        robot_ids = np.asarray(ids, dtype=np.int64)
        colours = self.colours[robot_ids]
        stood = np.isin(np.asarray(status), (Status.FAILED, Status.ABSENT))
        colours[stood] = GREY
        total = len(ids)
        send(
            "swarm/robots",
            times,
            rr.Points2D.columns(
                positions=pos,
                radii=np.full(total, self.radius, dtype=np.float32),
                colors=colours,
                class_ids=robot_ids,
            ).partition(counts),
        )
        heading = np.asarray(hs, dtype=float)
        vec = 2 * self.radius * np.column_stack([np.cos(heading), np.sin(heading)])
        send(
            "swarm/headings",
            times,
            rr.Arrows2D.columns(origins=pos, vectors=vec, colors=colours).partition(counts),
        )
        send(
            "swarm/trails",
            times,
            rr.LineStrips2D.columns(
                strips=self._trails(robot_ids, pos, np.asarray(fresh, dtype=bool)),
                colors=colours,
                radii=np.full(total, self.radius / 5, dtype=np.float32),
            ).partition(counts),
        )
        self._send_observed(times, seen_counts, seen_ids, obs_xyh, goals, kinds, dists)
        send(
            "swarm/links",
            times,
            rr.LineStrips2D.columns(
                strips=np.asarray(link_ends, dtype=float).reshape(-1, 2, 2),
                class_ids=np.asarray(link_classes, dtype=np.int64),
                radii=np.where(
                    np.asarray(link_classes) == LINK_CLEAN, self.radius / 8, self.radius / 4
                ).astype(np.float32),
                labels=link_labels,
            ).partition(link_counts),
        )
        n_movers = len(self.scenario.moving_obstacles)
        if n_movers:
            radii = np.array([m.radius for m in self.scenario.moving_obstacles], dtype=np.float32)
            send(
                "swarm/movers",
                times,
                rr.Points2D.columns(
                    positions=np.reshape(movers, (-1, 2)),
                    radii=np.tile(radii, len(ticks)),
                    colors=np.tile(
                        np.array([[150, 110, 80, 255]], dtype=np.uint8), (len(ticks) * n_movers, 1)
                    ),
                ).partition([n_movers] * len(ticks)),
            )
        if events.ticks:
            send(
                "swarm/events",
                self._times(events.ticks, events.walls),
                rr.Points2D.columns(
                    positions=events.joined("pos"),
                    radii=np.full(sum(events.lengths), self.radius * 1.6, dtype=np.float32),
                    colors=events.joined("colours"),
                    labels=events.joined("labels").tolist(),
                ).partition(events.lengths),
            )

    def _link_style(self, a: int, b: int) -> tuple[int, str]:
        """Class id and label of the IR link between robots a and b: a broadcast crosses the
        `ir` stage of the sender and of the receiver, so their delays add and losses compound."""
        fa, fb = self._ir_faults.get(a), self._ir_faults.get(b)
        if fa is None and fb is None:
            return LINK_CLEAN, ""
        both = [f for f in (fa, fb) if f is not None]
        delay = sum(f.delay_ms for f in both)
        jitter = sum(f.jitter_ms for f in both)
        kept = math.prod(1 - f.loss for f in both)
        if kept <= 0:
            return LINK_CUT, "cut"
        parts = [f"+{delay:g}±{jitter:g} ms"] if delay or jitter else []
        if kept < 1:
            parts.append(f"loss {1 - kept:.0%}")
        return (LINK_LOSSY if kept < 1 else LINK_DELAYED), ", ".join(parts)

    def _trails(self, ids: np.ndarray, pos: np.ndarray, fresh: np.ndarray) -> np.ndarray:
        """The trail (TRAIL_TICKS, 2) of every row of a batch: the robot's positions at its last
        TRAIL_TICKS rows, back to its `fresh` row (where its trail began), repeated before that.

        Built per robot for the whole batch: per-tick array work cost more than the rest."""
        out = np.empty((len(ids), TRAIL_TICKS, 2))
        back = np.arange(1 - TRAIL_TICKS, 1)
        for r in np.unique(ids):
            rows = np.flatnonzero(ids == r)
            carried = self._carried.get(r, np.empty((0, 2)))
            path = np.concatenate([carried, pos[rows]])
            begins = np.zeros(len(path), dtype=np.int64)
            marks = np.flatnonzero(fresh[rows]) + len(carried)
            begins[marks] = marks
            begins = np.maximum.accumulate(begins)
            here = np.arange(len(carried), len(path))
            out[rows] = path[np.maximum(here[:, None] + back, begins[here, None])]
            self._carried[r] = path[max(begins[-1], len(path) - TRAIL_TICKS + 1) :]
        return out

    def _send_observed(
        self,
        times: list[rr.TimeColumn],
        counts: list[int],
        ids: list[int],
        xyh: list[tuple[float, float, float]],
        goals: list[float],
        kinds: list[int],
        dists: list[float],
    ) -> None:
        """Targets and IR sectors of the robots observed at each tick."""
        robot_ids = np.asarray(ids, dtype=np.int64)
        tolerance = self.scenario.episode.goal_tolerance
        self.rec.send_columns(
            "swarm/targets",
            times,
            rr.Boxes2D.columns(
                centers=np.asarray(goals, dtype=float).reshape(-1, 2),
                half_sizes=np.full((len(ids), 2), tolerance, dtype=np.float32),
                colors=self.colours[robot_ids],
                radii=np.full(len(ids), self.radius / 6, dtype=np.float32),
                class_ids=robot_ids,
            ).partition(counts),
        )
        here = np.asarray(xyh, dtype=float).reshape(-1, 3)
        sectors = self.sectors
        reach = self.radius + np.asarray(dists, dtype=float).reshape(-1, sectors)
        angle = here[:, 2, None, None] + self._arc[None]
        arc = here[:, None, None, :2] + reach[..., None, None] * np.stack(
            [np.cos(angle), np.sin(angle)], axis=-1
        )
        centre = np.broadcast_to(here[:, None, None, :2], (*arc.shape[:2], 1, 2))
        wedges = np.concatenate([centre, arc, centre], axis=2).reshape(-1, ARC_POINTS + 2, 2)
        self.rec.send_columns(
            "swarm/ir",
            times,
            rr.LineStrips2D.columns(
                strips=wedges,
                class_ids=np.asarray(kinds, dtype=np.int64),
                radii=np.full(len(wedges), self.radius / 10, dtype=np.float32),
            ).partition([c * sectors for c in counts]),
        )

    def _events(self, state: State, wall: float, index: dict[int, int]) -> None:
        """Markers and log lines of the tick's collisions and targets reached."""
        for kind, robot, other in state.events:
            if robot not in index:
                continue
            x, y = state.x[index[robot]], state.y[index[robot]]
            if kind == EVENT_COLLISION:
                self.counters.collision_events += 1
                what = {OTHER_OBSTACLE: "an obstacle", OTHER_WALL: "a wall"}.get(
                    other, f"robot {other}"
                )
                label, text, level = "collision", f"robot {robot} collided with {what}", "WARN"
            elif kind == EVENT_REACHED:
                self.counters.reached_events += 1
                label, text, level = "reached", f"robot {robot} reached its target", "INFO"
            else:
                continue
            self._markers.append((float(x), float(y), kind, f"{label} {robot}"))
            self._text.append(
                (state.tick, wall, f"episode {state.episode}, tick {state.tick}: {text}", level)
            )

    def _tally_outcomes(self, state: State, wall: float) -> None:
        """Each robot's episode outcomes, and since when it has been late with its commands."""
        for robot in state.late:
            t = self.tally[robot]
            if t.late_since is None:
                t.late_since = wall
        for robot, status in zip(state.ids, state.status, strict=True):
            t = self.tally[robot]
            if robot not in state.late:
                t.late_since = None
            if (
                status in (Status.RUNNING, Status.FAILED, Status.ABSENT)
                or t.finished == state.episode
            ):
                continue
            t.finished = state.episode
            if status == Status.REACHED:
                t.reached += 1
            elif status == Status.COLLISION:
                t.collisions += 1
            elif status == Status.TIMEOUT:
                t.timeouts += 1
            self._tally_changed = True

    def _send_merged(self, final: bool) -> None:
        last = self._drawn if final else self._drawn - MERGED_LAG_TICKS
        ticks = sorted(t for t in self._merged if t <= last)
        if final:  # what came for ticks never drawn is not shown
            self.counters.late += sum(
                len(self._merged.pop(t)[1]) for t in set(self._merged) - set(ticks)
            )
        if not ticks:
            return
        walls = []
        reward = np.full((len(ticks), self.n), np.nan)
        action = np.full((len(ticks), self.n), np.nan)
        stale = np.zeros(len(ticks))
        for k, tick in enumerate(ticks):
            wall, row = self._merged.pop(tick)
            walls.append(wall)
            for robot, (r, a, s) in row.items():
                reward[k, robot], action[k, robot] = r, a
                stale[k] += s
            stale[k] /= len(row)
        times = self._times(ticks, walls)
        self.rec.send_columns("robots/reward", times, rr.Scalars.columns(scalars=reward))
        self.rec.send_columns("robots/action", times, rr.Scalars.columns(scalars=action))
        self.rec.send_columns("q/staleness", times, rr.Scalars.columns(scalars=stale))

    def _send_rates(self) -> None:
        if self._episode_rows:
            ticks, walls, rates = zip(*self._episode_rows, strict=True)
            self.rec.send_columns(
                "learning/outcomes",
                self._times(list(ticks), list(walls)),
                rr.Scalars.columns(scalars=np.array(rates)),
            )
            self._episode_rows = []
        if self._q_rows:
            ticks, walls, rates = zip(*self._q_rows, strict=True)
            self.rec.send_columns(
                "q/updates_per_s",
                self._times(list(ticks), list(walls)),
                rr.Scalars.columns(scalars=np.array(rates)),
            )
            self._q_rows = []

    def _send_text(self) -> None:
        if self._text:
            ticks, walls, texts, levels = zip(*self._text, strict=True)
            self.rec.send_columns(
                "events",
                self._times(list(ticks), list(walls)),
                rr.TextLog.columns(text=list(texts), level=list(levels)),
            )
            self._text = []

    def _send_tables(self) -> None:
        for tid, table in self.tables.items():
            version = self.versions[tid]
            if version == self._table_logged[tid]:
                continue
            self._table_logged[tid] = version
            self._at(max(self._drawn, 0), self._latest_wall)
            chunk = "shared" if tid == SHARED_TABLE else str(tid)
            self.rec.log(
                f"q/table/{chunk}",
                rr.Tensor(table.copy(), dim_names=(self.row_name, "action")),
            )
            self.rec.log(f"q/version/{chunk}", rr.Scalars(float(version)))
            self.counters.tables_logged += 1

    def _send_processes(self, now: float) -> None:
        world = self.processes.get("world")
        running = world is not None and world.up
        for name, p in self.processes.items():
            shown = self._status(name, p, now, running)
            if shown != p.shown:
                if p.shown:
                    self._text.append(
                        (
                            max(self._drawn, 0),
                            now,
                            f"{name}: {shown}",
                            "WARN" if shown != "alive" else "INFO",
                        )
                    )
                p.shown = shown
                self._processes_changed = True
        if not self._processes_changed:
            return
        self._processes_changed = False
        lines = ["| process | status | link faults |", "|---|---|---|"]
        lines += [
            f"| {name} | {p.shown} | {self._faults_of(name)} |"
            for name, p in sorted(self.processes.items(), key=_order)
        ]
        self._at(max(self._drawn, 0), now)
        self.rec.log("processes", rr.TextDocument("\n".join(lines), media_type="text/markdown"))
        self._send_text()

    def _faults_of(self, name: str) -> str:
        faults = self.link_faults.get(int(name.split()[1])) if name.startswith("robot ") else None
        return faults.describe() if faults is not None and faults.faults else ""

    def _status(self, name: str, p: Liveness, now: float, running: bool) -> str:
        """alive, paused (alive but silent while it owes something), failed or stopped."""
        if not p.up:
            return "failed" if running and name != "world" else "stopped"
        if name.startswith("robot "):
            since = self.tally[int(name.split()[1])].late_since
            if since is not None and now - since > PAUSE_S:
                return "paused"
        elif p.heard is not None and now - p.heard > PAUSE_S and name in ("world", "qserver"):
            return "paused"
        return "alive"

    def _send_tally(self) -> None:
        if not self._tally_changed:
            return
        self._tally_changed = False
        lines = ["| robot | reached | collided | timed out | reward |", "|---|---|---|---|---|"]
        lines += [
            f"| {i} | {t.reached} | {t.collisions} | {t.timeouts} | {t.reward:.1f} |"
            for i, t in enumerate(self.tally)
        ]
        self._at(max(self._drawn, 0), self._latest_wall)
        self.rec.log(
            "robots/summary", rr.TextDocument("\n".join(lines), media_type="text/markdown")
        )


def _order(item: tuple[str, Liveness]) -> tuple[int, int]:
    name = item[0]
    if name.startswith("robot "):
        return (2, int(name.split()[1]))
    return ({"world": 0, "qserver": 1, "viz": 3}.get(name, 4), 0)


def _closed_outline(obstacle: Outlined) -> list[tuple[float, float]]:
    """The obstacle's outline as a closed line strip."""
    corners = outline(obstacle).tolist()
    return [tuple(c) for c in [*corners, corners[0]]]
