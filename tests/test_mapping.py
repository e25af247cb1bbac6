"""The robot's internal map (robots/mapping.py): what a reading puts in it, the way round it plans,
and how the learner heads for it."""

import math

import numpy as np
import pytest

from robots.learner import Learner
from robots.mapping import HIT, MISS, Grid, InternalMap
from swarm.config import ConfigError, Scenario, load_scenario
from swarm.protocol import IR_FREE, IR_OBSTACLE, IR_ROBOT, Action, Obs, Status
from tests.helpers import SCENARIOS

FREE5 = (IR_FREE,) * 5


def scenario(**map_fields) -> Scenario:
    """The narrow passage's robot, mapping as `map_fields` say."""
    return load_scenario(SCENARIOS / "narrow_passage.toml").replace(
        map={"memory": "episode", **map_fields}
    )


def obs(
    x=1.0, y=1.0, heading=0.0, kinds=FREE5, dists=(0.5,) * 5, goal=(3.0, 1.0), episode=0, tick=0
):
    return Obs(tick, episode, int(Status.RUNNING), x, y, heading, 0.0, *goal, kinds, dists, ())


def ahead(kind, dist):
    """The five sectors free but the middle one (0 degrees), which reads `kind` at `dist`."""
    kinds, dists = list(FREE5), [0.5] * 5
    kinds[2], dists[2] = kind, dist
    return tuple(kinds), tuple(dists)


def cell_at(m: InternalMap, x: float, y: float) -> tuple[int, int]:
    cell = m.grid.cell_of(x, y)
    assert cell is not None
    return cell


def test_the_grid_covers_start_and_goal_with_its_margin_on_multiples_of_a_cell():
    g = Grid.around([(1.03, 2.0), (3.6, 0.55)], margin=0.5, cell=0.1)
    assert (g.x0, g.y0) == pytest.approx((0.5, 0.0))
    assert g.x0 + g.cols * g.cell >= 4.1 and g.y0 + g.rows * g.cell >= 2.5
    bigger = g.union(Grid.around([(5.0, 5.0)], margin=0.5, cell=0.1))
    assert bigger.offset(g) == (0, 0) and bigger.cols > g.cols and bigger.rows > g.rows


def test_an_obstacle_reading_marks_its_arc_occupied_and_the_cone_before_it_free():
    m = InternalMap(scenario())
    m.sense(obs(kinds=ahead(IR_OBSTACLE, 0.2)[0], dists=ahead(IR_OBSTACLE, 0.2)[1]))
    # The robot's edge is 0.1 m from its centre: the reading lies 0.3 m ahead, at x = 1.3.
    assert m.log_odds[cell_at(m, 1.32, 1.02)] == pytest.approx(HIT)
    assert m.log_odds[cell_at(m, 1.15, 1.02)] == pytest.approx(-MISS)
    assert m.occupied.sum() >= 1 and not m.occupied[:, : cell_at(m, 1.25, 1.0)[1]].any()
    # A sector that read nothing clears out to its range; nothing behind a reading is touched.
    assert m.log_odds[cell_at(m, 1.02, 1.55)] == pytest.approx(-MISS)
    assert m.log_odds[cell_at(m, 1.55, 1.02)] == 0.0


def test_with_a_narrower_hit_arc_only_the_middle_of_the_arc_is_marked():
    kinds, dists = ahead(IR_OBSTACLE, 0.2)
    whole, narrow = InternalMap(scenario()), InternalMap(scenario(hit_arc=0.2))
    for m in (whole, narrow):
        m.sense(obs(kinds=kinds, dists=dists))
        # On the sector's middle, 0.3 m ahead: marked either way; the cone before it cleared.
        assert m.log_odds[cell_at(m, 1.32, 1.02)] == pytest.approx(HIT)
        assert m.log_odds[cell_at(m, 1.15, 1.02)] == pytest.approx(-MISS)
    # 0.3 m out at the cone's edge (22.5 degrees: y = 1 + 0.3 sin 22.5 = 1.115): only the whole
    # arc reaches it; a beam of 0.2 of the cone (4.5 degrees) stays within 0.03 m of y = 1. The
    # free 45-degree sector's cone clears the cell in both.
    assert whole.log_odds[cell_at(whole, 1.25, 1.15)] == pytest.approx(HIT - MISS)
    assert narrow.log_odds[cell_at(narrow, 1.25, 1.15)] == pytest.approx(-MISS)
    assert (narrow.log_odds > 0).sum() < (whole.log_odds > 0).sum()
    # hit_arc 0 still marks the middle sample's cells.
    none = InternalMap(scenario(hit_arc=0.0))
    none.sense(obs(kinds=kinds, dists=dists))
    assert none.occupied[cell_at(none, 1.32, 1.02)]


def test_a_robot_reading_takes_no_cell_and_repeated_views_clear_a_moved_obstacle():
    m = InternalMap(scenario())
    kinds, dists = ahead(IR_ROBOT, 0.2)
    m.sense(obs(kinds=kinds, dists=dists))
    assert not m.occupied.any()
    kinds, dists = ahead(IR_OBSTACLE, 0.2)
    m.sense(obs(kinds=kinds, dists=dists))
    assert m.occupied[cell_at(m, 1.32, 1.02)]
    for _ in range(3):  # the obstacle moved on: the sector now reads free through its place
        m.sense(obs())
    assert not m.occupied.any()


def test_on_an_empty_map_the_way_is_the_octile_distance():
    m = InternalMap(scenario(cell=0.1))
    o = obs(x=1.05, y=1.05, goal=(1.35, 1.25))  # three cells right, two up: 1 straight, 2 diagonal
    m.sense(o)
    m.plan(o)
    assert m.dist[cell_at(m, 1.05, 1.05)] == pytest.approx(0.1 * (1 + 2 * math.sqrt(2)))
    # From a point, the way may start with a straight step to any cell near it: here the goal's.
    assert m.path_distance(1.05, 1.05) == pytest.approx(math.hypot(0.3, 0.2))
    assert m.path_distance(1.35, 1.25) == pytest.approx(0.0)


def wall_map(memory="episode", no_way="goal") -> tuple[InternalMap, Obs]:
    """A map with a wall of obstacle cells at x = 2.0 .. 2.1 from y = 0.6 to 1.4, across the straight
    way from (1, 1) to (3, 1)."""
    m = InternalMap(scenario(memory=memory, clearance=0.1, no_way=no_way))
    o = obs()
    m.sense(o)
    r0, c = cell_at(m, 2.05, 0.65)
    r1, _ = cell_at(m, 2.05, 1.35)
    m.log_odds[r0 : r1 + 1, c] = 3.0
    return m, o


def test_the_way_round_a_wall_goes_round_its_end_and_the_subgoal_commits_to_that_side():
    m, o = wall_map()
    m.plan(o)
    straight = 2.0
    assert m.path_distance(1.0, 1.0) > straight + 0.2
    sub = m.subgoal(o)
    # At least the lookahead away, at most a diagonal step and the way in from the robot more.
    assert 0.4 <= math.hypot(sub[0] - 1.0, sub[1] - 1.0) <= 0.4 + 0.15
    side = math.copysign(1.0, sub[1] - 1.0)
    # Walk the sub-goals: every one stays on the side first chosen until the wall is passed.
    x, y = 1.0, 1.0
    for _ in range(20):
        sx, sy = m.subgoal(obs(x=x, y=y))
        step = 0.1 / math.hypot(sx - x, sy - y)
        x, y = x + (sx - x) * step, y + (sy - y) * step
        if x < 2.2:
            assert math.copysign(1.0, y - 1.0) == side or abs(y - 1.0) < 1e-9
        assert not (1.9 < x < 2.2 and abs(y - 1.0) < 0.45), (x, y)
    assert x > 2.2


def test_a_plan_is_searched_again_only_when_the_map_or_the_goal_changed():
    m, o = wall_map()
    m.plan(o)
    m.plan(o)
    assert m.plans == 1
    m.plan(obs(goal=(3.0, 1.5)))
    assert m.plans == 2


def test_a_goal_walled_in_on_the_map_is_still_headed_for():
    m, o = wall_map()
    m.log_odds[:, :] = 3.0
    m.plan(o)
    # No cell but the goal's has a way: the robot heads straight for it.
    assert m.subgoal(o) == pytest.approx((3.0, 1.0), abs=m.grid.cell)
    assert m.path_distance(1.0, 1.0) == pytest.approx(2.0, abs=m.grid.cell)


def test_an_episode_map_starts_empty_and_a_kept_one_grows_and_remembers():
    m, _ = wall_map(memory="episode")
    m.sense(obs(episode=1))
    assert not m.occupied.any()
    kept, _ = wall_map(memory="kept")
    before = kept.occupied.sum()
    kept.sense(obs(episode=1, goal=(6.0, 1.0)))
    assert kept.grid.cols > wall_map()[0].grid.cols and kept.occupied.sum() == before


@pytest.mark.parametrize(
    ("fields", "reason"),
    [
        ({"memory": "always"}, "map.memory"),
        ({"cell": 0.0}, "map.cell"),
        ({"lookahead": -1.0}, "map.lookahead"),
        ({"clearance": -0.1}, "map.clearance"),
        ({"hit_arc": 1.5}, "map.hit_arc"),
        ({"progress": "euclid"}, "map.progress"),
        ({"no_way": "wait"}, "map.no_way"),
    ],
)
def test_bad_map_options_are_refused_by_name(fields, reason):
    with pytest.raises(ConfigError, match=reason):
        scenario(**fields)


def test_with_a_map_ignore_heads_for_the_subgoal_and_progress_is_measured_along_the_way():
    s = load_scenario(SCENARIOS / "narrow_passage.toml").replace(map={"memory": "episode"})
    learner = Learner.for_robot(s, 0)
    start = obs(x=1.4, y=2.0, goal=(3.6, 2.0))
    learner.step(start, {})
    assert learner.map is not None and learner.map.plans == 1
    m = learner.map
    r0, c = cell_at(m, 2.45, 1.45)
    r1, _ = cell_at(m, 2.45, 2.55)
    m.log_odds[r0 : r1 + 1, c] = 3.0
    m.plan(start)
    sub = learner.heading_for(start)
    assert (sub.goal_x, sub.goal_y) == m.subgoal(start) and abs(sub.goal_y - 2.0) > 0.1
    _, turn = learner.motion(start, sub, Action.IGNORE, {})
    assert math.copysign(1.0, turn) == math.copysign(1.0, sub.goal_y - 2.0)
    # A step sideways, towards the end of the boxes the way round passes, is progress on the
    # map, though it takes the robot further from the goal in a straight line.
    side = 2.0 + math.copysign(0.2, sub.goal_y - 2.0)
    now, then = learner.progress(obs(x=1.9, y=side, goal=(3.6, 2.0)), 0.0, 0.0, 1.9, 2.0)
    assert now < then
    assert math.hypot(3.6 - 1.9, side - 2.0) > 3.6 - 1.9
    straight = learner.progress(obs(x=1.9, y=side, goal=(3.6, 2.0)), 1.0, 2.0, 1.9, 2.0)
    assert straight != (1.0, 2.0)


def test_each_cell_leads_to_the_neighbour_on_its_shortest_way():
    m = InternalMap(scenario(cell=0.1))
    dist = np.array([[0.0, 0.1, 0.2], [0.1, 0.1 * math.sqrt(2), np.inf]])
    pred = m._descent(dist).reshape(dist.shape)
    assert pred[0, 0] == -1 and pred[1, 2] == -1  # the goal, and a cell with no way
    assert pred[0, 2] == 1 and pred[1, 1] == 0  # the diagonal step is the shorter


def test_a_robot_already_too_near_an_obstacle_is_led_away_from_it():
    m, _ = wall_map()
    o = obs(x=1.88, y=1.0)  # its edge 0.02 m from the wall's mapped cells
    m.plan(o)
    assert math.isfinite(m.path_distance(o.x, o.y))
    sx, _ = m.subgoal(o)
    assert sx < 1.88


def corridor_map(no_way: str) -> tuple[InternalMap, Obs]:
    """The robot at (1, 1) between two walls of obstacle cells 0.4 m apart (x = 0.8 .. 0.9 and
    1.2 .. 1.3, from y = 0.6 to 1.4), its goal at (3, 1) beyond the one ahead: no cell of the
    corridor keeps the 0.1 m clearance (their centres are 0.2 m from the walls' at most; a way
    needs 0.1 + 0.1 + half a cell), every one keeps the robot's radius and half a cell."""
    m = InternalMap(scenario(clearance=0.1, no_way=no_way))
    o = obs()
    m.sense(o)
    r0, _ = cell_at(m, 1.0, 0.65)
    r1, _ = cell_at(m, 1.0, 1.35)
    for x in (0.85, 1.25):
        m.log_odds[r0 : r1 + 1, cell_at(m, x, 1.0)[1]] = 3.0
    return m, o


def test_with_no_way_near_it_the_robot_heads_for_the_goal_or_squeezes_out_along_the_corridor():
    m, o = corridor_map("goal")
    m.plan(o)
    # No cell near the robot has a way: the whole map's least way plus straight step is the
    # goal's own cell, so it heads straight at the wall ahead.
    assert m.subgoal(o) == pytest.approx((3.0, 1.0), abs=m.grid.cell)
    assert m.plans == 1
    m, o = corridor_map("nearest")
    m.plan(o)
    # Searched again without the clearance: the corridor has a way, out of one of its ends.
    assert m.plans == 2 and m.clear[cell_at(m, 1.05, 1.05)] == pytest.approx(0.2)
    sx, sy = m.subgoal(o)
    assert 0.9 < sx < 1.2 and abs(sy - 1.0) >= 0.3
    assert m.path_distance(1.0, 1.0) > 2.0 + 0.4  # round a wall's end, not through it
    m.plan(o)
    assert m.plans == 2  # the squeezed plan stands while the map and the goal do


def test_with_no_way_even_squeezed_the_robot_heads_for_the_nearest_cells_with_one():
    walled = {}
    for no_way in ("goal", "nearest"):
        m, o = wall_map(no_way=no_way)
        r, c = cell_at(m, 1.0, 1.0)
        m.log_odds[r - 2 : r + 3, c - 2 : c + 3] = 3.0  # the robot stands in an obstacle block
        m.log_odds[r, c] = 0.0
        m.plan(o)
        entry, _ = m._entry(1.0, 1.0)
        ex, ey = m.grid.centre(*divmod(entry, m.grid.cols))
        walled[no_way] = math.hypot(ex - 1.0, ey - 1.0)
    assert walled["goal"] == pytest.approx(2.0, abs=m.grid.cell)  # the goal's own cell
    # Out of the block first: the block's edge is 0.25 m off, the first cells with a way (0.15
    # m from it, the radius and half a cell) 0.4 m; within `reach` (3) cells of those.
    assert 0.4 <= walled["nearest"] <= 0.4 + 3 * m.grid.cell + 1e-9
