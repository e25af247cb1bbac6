"""Walls (`segment`) and polygons as obstacles: their TOML, its errors, their outlines, and that
the world's bodies, the IR sensing, ORCA's roadmap, the viewer and the Config reply take them."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr

from swarm.config import (
    ConfigError,
    PolygonObstacle,
    Scenario,
    SegmentObstacle,
    load_scenario,
    scenario_from_dict,
)
from swarm.geometry import convex_pieces, outline, outline_edges, turns
from swarm.protocol import (
    EVENT_COLLISION,
    IR_FREE,
    IR_OBSTACLE,
    OTHER_OBSTACLE,
    Action,
    Cmd,
    Obs,
)
from tests.helpers import read_rrd
from viz.view import SwarmView
from world.core import World

HEADER = """name = "walls"
[[robots]]
start = [0.5, 0.5]
goal = [3.5, 3.5]
"""

WALL = {"kind": "segment", "start": [2.0, 1.0], "end": [2.0, 3.0], "thickness": 0.1}
"""A wall across the way of a robot driving east along y = 2, its west face at x = 1.95."""

CUP = [
    [2.0, 1.0], [3.0, 1.0], [3.0, 3.0], [2.0, 3.0],
    [2.0, 2.6], [2.6, 2.6], [2.6, 1.4], [2.0, 1.4],
]  # fmt: skip
"""A cup open to the west, its hollow x in [2, 2.6], y in [1.4, 2.6]; its convex hull would
fill the hollow."""

TRAP = [
    [1.6, 1.2], [2.4, 1.2], [2.4, 2.8], [1.6, 2.8],
    [1.6, 2.5], [2.1, 2.5], [2.1, 1.5], [1.6, 1.5],
]  # fmt: skip
"""A cup open to the west across the way east along y = 2: ORCA alone drives into it and stays."""


def scenario(
    obstacles: list[dict[str, Any]],
    start: tuple[float, float] = (1.0, 2.0),
    goal: tuple[float, float] = (3.5, 2.0),
    **sections: Any,
) -> Scenario:
    """One robot at `start` bound for `goal` in the default 4 x 4 arena, with `obstacles`."""
    raw = {"name": "t", "robots": [{"start": list(start), "goal": list(goal)}], **sections}
    return scenario_from_dict({**raw, "obstacles": obstacles}, source="t")


def area(corners: np.ndarray) -> float:
    nxt = np.roll(corners, -1, axis=0)
    return float(np.sum(corners[:, 0] * nxt[:, 1] - nxt[:, 0] * corners[:, 1]) / 2)


# --- the TOML and its errors --------------------------------------------------------------------


def test_a_file_gives_walls_and_polygons(tmp_path: Path) -> None:
    path = tmp_path / "walls.toml"
    path.write_text(
        HEADER
        + """
[[obstacles]]
kind = "segment"
start = [1, 2]
end = [3.0, 2.0]
thickness = 0.05

[[obstacles]]
kind = "polygon"
points = [[2.0, 0.5], [3.0, 0.5], [3.0, 1.5], [2.6, 1.5], [2.6, 0.9], [2.0, 0.9]]
""",
        encoding="utf-8",
    )
    wall, poly = load_scenario(path).obstacles
    assert wall == SegmentObstacle(start=(1.0, 2.0), end=(3.0, 2.0), thickness=0.05)
    assert poly.points[3] == (2.6, 1.5) and len(poly.points) == 6
    assert poly.area == pytest.approx(1.0 * 0.4 + 0.4 * 0.6)


def toml_obstacle(body: str) -> str:
    return HEADER + "[[obstacles]]\n" + body


@pytest.mark.parametrize(
    ("body", "error"),
    [
        (
            "kind = 'wall'\n",
            "obstacles[0].kind: expected one of 'circle', 'box', 'segment', 'polygon', got 'wall'",
        ),
        (
            "kind = 'segment'\nfrom = [1.0, 1.0]\nto = [2.0, 1.0]\nthickness = 0.1\n",
            "obstacles[0].from: unknown field (expected one of: end, start, thickness)",
        ),
        (
            "kind = 'segment'\nstart = [1.0, 1.0]\nend = [2.0, 1.0]\n",
            "obstacles[0].thickness: required field is missing",
        ),
        (
            "kind = 'segment'\nstart = [1.0, 1.0]\nend = [2.0]\nthickness = 0.1\n",
            "obstacles[0].end: expected 2 numbers, got [2.0]",
        ),
        (
            "kind = 'segment'\nstart = [1.0, 1.0]\nend = [2.0, 1.0]\nthickness = 0.0\n",
            "obstacles[0].thickness: expected a positive number, got 0.0",
        ),
        (
            "kind = 'segment'\nstart = [1.0, 1.0]\nend = [1.0, 1.0]\nthickness = 0.1\n",
            "obstacles[0].end: expected a point other than start, got (1.0, 1.0)",
        ),
        (  # its south side 0.02 m past the arena's wall
            "kind = 'segment'\nstart = [1.0, 0.03]\nend = [2.0, 0.03]\nthickness = 0.1\n",
            "obstacles[0].start: expected an end whose wall (half the thickness either side) lies "
            "inside the 4.0 x 4.0 arena, got (1.0, 0.03)",
        ),
        (
            "kind = 'segment'\nstart = [1.0, 1.0]\nend = [3.0, 3.98]\nthickness = 0.1\n",
            "obstacles[0].end: expected an end whose wall (half the thickness either side) lies "
            "inside the 4.0 x 4.0 arena, got (3.0, 3.98)",
        ),
        (
            "kind = 'polygon'\npoints = [[1.0, 1.0], [2.0, 1.0]]\n",
            "obstacles[0].points: expected at least 3 points, got ((1.0, 1.0), (2.0, 1.0))",
        ),
        (
            "kind = 'polygon'\npoints = [[1.0, 1.0], [2.0], [2.0, 2.0]]\n",
            "obstacles[0].points[1]: expected 2 numbers, got [2.0]",
        ),
        (
            "kind = 'polygon'\npoints = [[1.0, 1.0], [4.5, 1.0], [2.0, 2.0]]\n",
            "obstacles[0].points[1]: expected a point inside the 4.0 x 4.0 arena, got (4.5, 1.0)",
        ),
        (
            "kind = 'polygon'\npoints = [[1.0, 1.0], [2.0, 1.0], [2.0, 1.0], [2.0, 2.0]]\n",
            "obstacles[0].points[2]: expected a point other than points[1], got (2.0, 1.0)",
        ),
        (
            "kind = 'polygon'\npoints = [[1.0, 1.0], [2.0, 1.0], [2.0, 2.0], [1.0, 1.0]]\n",
            "obstacles[0].points[3]: expected a point other than points[0] (the last point joins "
            "the first by itself), got (1.0, 1.0)",
        ),
        (  # a bow tie
            "kind = 'polygon'\npoints = [[1.0, 1.0], [2.0, 2.0], [2.0, 1.0], [1.0, 2.0]]\n",
            "obstacles[0].points: expected a simple polygon, but its edge points[0]-points[1] "
            "meets its edge points[2]-points[3]",
        ),
        (  # a vertex on another edge
            "kind = 'polygon'\npoints = [[1.0, 1.0], [3.0, 1.0], [3.0, 3.0], [2.0, 1.0], "
            "[1.0, 3.0]]\n",
            "obstacles[0].points: expected a simple polygon, but its edge points[0]-points[1] "
            "meets its edge points[2]-points[3]",
        ),
        (  # a spike folding back along itself
            "kind = 'polygon'\npoints = [[1.0, 1.0], [3.0, 1.0], [2.0, 1.0], [2.0, 2.0]]\n",
            "obstacles[0].points: expected a simple polygon, but its edge points[0]-points[1] "
            "meets its edge points[1]-points[2]",
        ),
        (  # points on one line
            "kind = 'polygon'\npoints = [[1.0, 1.0], [2.0, 1.0], [3.0, 1.0]]\n",
            "obstacles[0].points: expected a simple polygon, but its edge points[0]-points[1] "
            "meets its edge points[2]-points[0]",
        ),
        (
            "kind = 'polygon'\npoints = [[1.0, 1.0], [1.001, 1.0], [1.0, 1.001]]\n",
            "obstacles[0].points: expected a polygon enclosing at least 1e-06 m², got 5e-07 m²",
        ),
    ],
)
def test_a_bad_wall_or_polygon_names_the_file_the_field_and_what_is_wrong(
    tmp_path: Path, body: str, error: str
) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(toml_obstacle(body), encoding="utf-8")
    with pytest.raises(ConfigError) as caught:
        load_scenario(path)
    assert str(caught.value) == f"{path}: {error}"


def test_a_wall_may_run_flush_with_the_arena_and_a_polygon_touch_it() -> None:
    s = scenario(
        [
            {"kind": "segment", "start": [0.0, 3.0], "end": [4.0, 3.0], "thickness": 0.2},
            {"kind": "polygon", "points": [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]},
        ]
    )
    assert len(s.obstacles) == 2


# --- outlines -----------------------------------------------------------------------------------


def test_a_wall_is_the_rectangle_round_its_midline() -> None:
    wall = SegmentObstacle(start=(1.0, 1.0), end=(1.0 + 0.6, 1.0 + 0.8), thickness=0.2)
    # Unit direction (0.6, 0.8), its left normal (-0.8, 0.6), half a thickness 0.1.
    expected = [(1.08, 0.94), (1.68, 1.74), (1.52, 1.86), (0.92, 1.06)]
    assert outline(wall) == pytest.approx(np.array(expected))
    assert area(outline(wall)) == pytest.approx(1.0 * 0.2)


def test_a_polygon_outline_goes_counter_clockwise_whichever_way_it_was_given() -> None:
    ccw = PolygonObstacle(points=tuple(map(tuple, CUP)))
    cw = PolygonObstacle(points=tuple(map(tuple, CUP[::-1])))
    assert cw.area == pytest.approx(-ccw.area) and ccw.area > 0
    assert outline(cw).tolist() == outline(ccw).tolist() == CUP
    assert outline_edges(outline(ccw))[-1].tolist() == [2.0, 1.4, 2.0, 1.0]


def test_a_concave_polygon_is_cut_into_convex_pieces_that_tile_it() -> None:
    corners = outline(PolygonObstacle(points=tuple(map(tuple, CUP))))
    assert (turns(corners) < 0).sum() == 2
    pieces = convex_pieces(corners)
    assert len(pieces) == len(CUP) - 2  # triangles
    assert all(np.all(turns(p) >= 0) and area(p) > 0 for p in pieces)
    assert sum(area(p) for p in pieces) == pytest.approx(area(corners))
    box = outline(PolygonObstacle(points=((1.0, 1.0), (2.0, 1.0), (2.0, 2.0), (1.0, 2.0))))
    assert [p.tolist() for p in convex_pieces(box)] == [box.tolist()]


def test_convex_pieces_tile_random_star_shaped_polygons() -> None:
    rng = np.random.default_rng(0)
    for _ in range(200):
        n = int(rng.integers(4, 30))
        angle = np.sort(rng.uniform(0, 2 * np.pi, n))
        if np.max(np.diff(angle, append=angle[0] + 2 * np.pi)) >= np.pi:
            continue  # star-shaped round the centre only with every gap below a half turn
        r = rng.uniform(0.1, 1.5, n)
        corners = np.column_stack([2 + r * np.cos(angle), 2 + r * np.sin(angle)])
        pieces = convex_pieces(corners)
        assert all(np.all(turns(p) >= 0) and area(p) > 0 for p in pieces)
        assert sum(area(p) for p in pieces) == pytest.approx(area(corners), abs=1e-12)


# --- the world: bodies and sensing --------------------------------------------------------------


def drive_east(s: Scenario) -> tuple[World, float]:
    """Drive robot 0 east at full speed until its episode ends; where it was when it did."""
    world = World(s, np.random.default_rng(0))
    world.join(0)
    result = world.reset()
    x = result.obs[0].x
    while not result.episode_over:
        result = world.step({0: Cmd(0, world.tick + 1, int(Action.IGNORE), 0.5, 0.0)})
        x = result.obs[0].x
        if result.events:
            assert result.events == [(EVENT_COLLISION, 0, OTHER_OBSTACLE)]
    return world, x


def test_a_robot_driven_into_a_wall_collides_with_an_obstacle_at_its_face() -> None:
    world, x = drive_east(scenario([WALL]))
    [record] = world.records
    assert (record.outcome, record.hit) == ("collision", "obstacle")
    assert 1.95 - 0.1 - 0.03 < x < 1.95 - 0.1 + 0.03  # touching the face, within a step


def test_a_robot_drives_into_a_concave_polygon_s_hollow_and_collides_at_its_bottom() -> None:
    world, x = drive_east(scenario([{"kind": "polygon", "points": CUP}]))
    [record] = world.records
    assert (record.outcome, record.hit) == ("collision", "obstacle")
    # The hollow's bottom is at x = 2.6: past the mouth at x = 2.0, where the hull would stop it.
    assert 2.6 - 0.1 - 0.03 < x < 2.6 - 0.1 + 0.03


def first_obs(s: Scenario) -> Obs:
    world = World(s, np.random.default_rng(0))
    world.join(0)
    return world.reset().obs[0]


def test_ir_reads_a_wall_exactly() -> None:
    """A robot at (1, 2) facing east, a wall whose west face is the line x = 1.35."""
    obs = first_obs(
        scenario([{"kind": "segment", "start": [1.4, 1.0], "end": [1.4, 3.0], "thickness": 0.1}])
    )
    assert obs.ir_kind == (IR_FREE, IR_OBSTACLE, IR_OBSTACLE, IR_OBSTACLE, IR_FREE)
    ahead = 0.35 - 0.1  # the face's nearest point, straight ahead, less the body's radius
    # The ±45° sectors meet the face first on their boundary radii at ±22.5°.
    side = 0.35 / math.cos(math.radians(22.5)) - 0.1
    assert obs.ir_dist[2] == pytest.approx(ahead, abs=1e-12)
    assert obs.ir_dist[1] == pytest.approx(side, abs=1e-12)
    assert obs.ir_dist[3] == pytest.approx(side, abs=1e-12)


def test_ir_reads_a_slanted_polygon_edge_exactly() -> None:
    """A robot at (1, 2) facing east; the polygon's nearest edge runs from P = (1.4, 1.6) to
    Q = (1.6, 2.4), given clockwise, its reflex corner (2, 2) out of range."""
    points = [[1.4, 1.6], [1.6, 2.4], [2.4, 2.4], [2.0, 2.0], [2.4, 1.6]]
    obs = first_obs(scenario([{"kind": "polygon", "points": points}]))
    assert obs.ir_kind == (IR_FREE, IR_FREE, IR_OBSTACLE, IR_OBSTACLE, IR_FREE)
    # Ahead: the foot of the perpendicular from (1, 2) on PQ, at -14° (in the ±22.5° sector):
    # |(Q - P) x (C - P)| / |Q - P| = |0.2 * 0.4 - 0.8 * (-0.4)| / sqrt(0.68).
    assert obs.ir_dist[2] == pytest.approx(0.4 / math.sqrt(0.68) - 0.1, abs=1e-12)
    # At -45° (-67.5° to -22.5°): where the -22.5° boundary radius crosses PQ, s along it:
    # (1, 2) + s (cos, -sin)(22.5°) = P + t (0.2, 0.8).
    cos, sin = math.cos(math.radians(22.5)), math.sin(math.radians(22.5))
    s, _ = np.linalg.solve([[cos, -0.2], [-sin, -0.8]], [0.4, -0.4])
    assert obs.ir_dist[3] == pytest.approx(s - 0.1, abs=1e-12)


# --- ORCA ---------------------------------------------------------------------------------------


def _distance_to_outline(point: tuple[float, float], corners: np.ndarray) -> float:
    a, b = corners, np.roll(corners, -1, axis=0)
    e = b - a
    t = np.clip(np.sum((np.asarray(point) - a) * e, axis=1) / np.sum(e * e, axis=1), 0, 1)
    return float(np.min(np.hypot(*(a + t[:, None] * e - point).T)))


@pytest.mark.parametrize(
    "obstacle",
    [
        WALL,
        {"kind": "polygon", "points": TRAP},
    ],
    ids=["segment", "polygon"],
)
def test_the_orca_roadmap_goes_round_walls_and_polygons(obstacle: dict[str, Any]) -> None:
    pytest.importorskip("pyrvo")
    from lab import orca

    s = scenario([obstacle], start=(0.8, 2.0), goal=(3.2, 2.0), episode={"max_ticks": 300})
    driver = orca.OrcaDriver(s, np.random.default_rng(0))
    body = s.robot.radius + orca.MARGIN
    corners = outline(s.obstacles[0])
    convex = int((turns(corners) > 0).sum())
    assert len(driver.roadmap.nodes) == convex  # one node per convex corner, none inside
    for node in driver.roadmap.nodes:
        assert _distance_to_outline(node, corners) == pytest.approx(2 * body)
    assert all(math.isfinite(d) for d in driver.roadmap.to_goal((3.2, 2.0)))
    assert [r.outcome for r in orca.run(s, episodes=1)] == ["reached"]
    assert [r.outcome for r in orca.run(s, episodes=1, roadmap=False)] == ["timeout"]


# --- the viewer and the Config reply ------------------------------------------------------------


def test_the_viewer_draws_walls_and_polygons(tmp_path: Path) -> None:
    s = scenario([WALL, {"kind": "polygon", "points": CUP}])
    path = tmp_path / "obstacles.rrd"
    rec = rr.RecordingStream("test", recording_id="obstacles")
    rec.set_sinks(rr.FileSink(str(path)))
    SwarmView(s, rec, wall_clock=False).close(0.0)
    rec.disconnect()
    rows = read_rrd(path)
    [[wall]] = [r["LineStrips2D:strips"] for r in rows["/swarm/obstacles/segments"]]
    assert np.asarray(wall) == pytest.approx(np.vstack([outline(s.obstacles[0])] * 2)[:5])
    [[cup]] = [r["LineStrips2D:strips"] for r in rows["/swarm/obstacles/polygons"]]
    assert len(cup) == len(CUP) + 1 and cup[0] == cup[-1]


def test_the_config_reply_round_trips_every_kind() -> None:
    s = scenario(
        [
            {"kind": "circle", "center": [3.0, 3.0], "radius": 0.2},
            {"kind": "box", "center": [1.0, 3.0], "size": [0.3, 0.2], "angle_deg": 10.0},
            WALL,
            {"kind": "polygon", "points": CUP[::-1]},
        ]
    )
    d = s.to_dict()
    assert [o["kind"] for o in d["obstacles"]] == ["circle", "box", "segment", "polygon"]
    assert d["obstacles"][2] == WALL
    assert d["obstacles"][3] == {"kind": "polygon", "points": CUP[::-1]}
    assert scenario_from_dict(d, source="config") == s
