"""Formations: each one's starts and goals against values worked out by hand, every error naming
the file, the field and why, and a formation scene that is plain robots to everything after."""

import math
from pathlib import Path

import numpy as np
import pytest

from lab.inprocess import run_lockstep
from swarm import seeding
from swarm.config import ConfigError, load_scenario, scenario_from_dict
from world.core import World

SCENARIOS = Path(__file__).parent.parent / "deploy" / "scenarios"


def write(
    tmp_path: Path, text: str, seed: int = 0, width: float = 4.0, height: float = 4.0
) -> Path:
    """A scenario file of `text` (formations, robots) in a `width` x `height` arena."""
    p = tmp_path / "s.toml"
    p.write_text(f"name = 't'\nseed = {seed}\n{text}[arena]\nwidth = {width}\nheight = {height}\n")
    return p


def places(tmp_path: Path, text: str, **head: float) -> list[tuple[tuple, tuple]]:
    s = load_scenario(write(tmp_path, text, **head))
    return [(r.start, r.goal) for r in s.robots]


def pairs(it: object) -> list[tuple[tuple, tuple]]:
    """(start, goal) pairs worked out by hand: places are rounded to the micrometre, so these
    come out exact."""
    return [(tuple(a), tuple(b)) for a, b in it]


CIRCLE4 = "[[formations]]\nkind = 'circle'\nn = 4\ncenter = [2.0, 2.0]\nradius = 1.0\n"


def test_circle_goes_antipodal_or_shifted(tmp_path):
    # Robot k at 90k degrees from +x; its goal the opposite point, or robot k+1's start.
    east, north, west, south = (3.0, 2.0), (2.0, 3.0), (1.0, 2.0), (2.0, 1.0)
    assert places(tmp_path, CIRCLE4) == pairs(
        [(east, west), (north, south), (west, east), (south, north)]
    )
    assert places(tmp_path, CIRCLE4 + "goal_shift = 1\n") == pairs(
        [(east, north), (north, west), (west, south), (south, east)]
    )
    assert places(tmp_path, CIRCLE4 + "goal_shift = -1\n")[0] == (east, south)
    assert places(tmp_path, CIRCLE4 + "start_angle_deg = 90.0\n")[0] == (north, south)


@pytest.mark.parametrize(
    ("paper", "formation"),
    [
        ("crossing3", "n = 3\ncenter = [1.5, 1.5]\nradius = 1.2\nstart_angle_deg = 90.0\n"),
        ("dynamic8", "n = 8\ncenter = [2.0, 2.0]\nradius = 1.6\n"),
    ],
)
def test_circle_is_the_papers_scenes(tmp_path, paper, formation):
    """The paper's circle scenes, which their files list robot by robot to four decimals."""
    listed = load_scenario(SCENARIOS / f"{paper}.toml")
    size = {"width": listed.arena.width, "height": listed.arena.height}
    got = places(tmp_path, "[[formations]]\nkind = 'circle'\n" + formation, **size)
    want = [(r.start, r.goal) for r in listed.robots]
    assert np.allclose(np.array(got), np.array(want), atol=1e-4)


LINE = (
    "[[formations]]\nkind = 'line'\nn = 3\nfirst = [0.5, 1.0]\nlast = [0.5, 3.0]\n"
    "goal_first = [3.5, 1.0]\ngoal_last = [3.5, 3.0]\n"
)


def test_line_assignments(tmp_path):
    starts = [(0.5, 1.0), (0.5, 2.0), (0.5, 3.0)]
    slots = [(3.5, 1.0), (3.5, 2.0), (3.5, 3.0)]
    mirrored = places(tmp_path, LINE)
    assert mirrored == pairs(zip(starts, slots[::-1], strict=True))
    assert places(tmp_path, LINE + "assignment = 'mirrored'\n") == mirrored
    shifted = places(tmp_path, LINE + "assignment = 'shifted'\ngoal_shift = 1\n")
    assert shifted == pairs(zip(starts, [slots[1], slots[2], slots[0]], strict=True))
    across = places(tmp_path, LINE + "assignment = 'shifted'\ngoal_shift = 0\n")
    assert across == pairs(zip(starts, slots, strict=True))
    one = LINE.replace("n = 3", "n = 1")
    assert places(tmp_path, one) == pairs([((0.5, 1.0), (3.5, 1.0))])


SIX = LINE.replace("n = 3", "n = 6").replace("last = [0.5, 3.0]", "last = [0.5, 3.5]")
SIX = SIX.replace("goal_last = [3.5, 3.0]", "goal_last = [3.5, 3.5]")


def test_a_shuffled_assignment_comes_from_the_seed_alone(tmp_path):
    shuffled = SIX + "assignment = 'shuffled'\n"
    slots = [g for _, g in places(tmp_path, SIX + "assignment = 'shifted'\ngoal_shift = 0\n")]
    goals = [g for _, g in places(tmp_path, shuffled)]
    assert goals == [slots[k] for k in seeding.formation(0, 0).permutation(6)]
    assert places(tmp_path, shuffled) == places(tmp_path, shuffled)
    draws = {tuple(g for _, g in places(tmp_path, shuffled, seed=s)) for s in range(4)}
    assert len(draws) > 1
    # One stream per formation: a second one, shuffled too, leaves the first one's draw alone.
    second = SIX.replace("0.5,", "1.5,").replace("3.5,", "2.5,") + "assignment = 'shuffled'\n"
    both = places(tmp_path, shuffled + second)
    assert [g for _, g in both[:6]] == goals
    second_slots = [(x - 1.0, y) for x, y in slots]
    assert [g for _, g in both[6:]] == [
        second_slots[k] for k in seeding.formation(0, 1).permutation(6)
    ]


GRID = (
    "[[formations]]\nkind = 'grid'\nrows = 2\ncols = 3\nspacing = 0.5\ncenter = [2.0, 1.0]\n"
    "goal_center = [2.0, 3.0]\n"
)


def test_grid_is_numbered_row_by_row_from_the_lower_left(tmp_path):
    offsets = [(-0.5, -0.25), (0.0, -0.25), (0.5, -0.25), (-0.5, 0.25), (0.0, 0.25), (0.5, 0.25)]
    starts = [(2.0 + dx, 1.0 + dy) for dx, dy in offsets]
    slots = [(2.0 + dx, 3.0 + dy) for dx, dy in offsets]
    assert places(tmp_path, GRID) == pairs(zip(starts, slots[::-1], strict=True))
    shifted = places(tmp_path, GRID + "assignment = 'shifted'\ngoal_shift = 2\n")
    assert shifted == pairs(zip(starts, slots[2:] + slots[:2], strict=True))
    one = "[[formations]]\nkind = 'grid'\nrows = 1\ncols = 1\nspacing = 1.0\n"
    one += "center = [1.0, 1.0]\ngoal_center = [3.0, 3.0]\n"
    assert places(tmp_path, one) == pairs([((1.0, 1.0), (3.0, 3.0))])


GROUPS = (
    "[[formations]]\nkind = 'groups'\nrows = 1\ncols = 2\nspacing = 0.4\n"
    "centers = [[1.0, 1.0], [3.0, 3.0]]\n"
)


def test_groups_swap_places(tmp_path):
    a, b = [(0.8, 1.0), (1.2, 1.0)], [(2.8, 3.0), (3.2, 3.0)]
    assert places(tmp_path, GROUPS) == pairs(zip(a + b, b + a, strict=True))
    three = GROUPS.replace("[3.0, 3.0]]", "[3.0, 3.0], [1.0, 3.0]]")
    c = [(0.8, 3.0), (1.2, 3.0)]
    # Three blocks: by default block i goes to block i + 3 // 2 = i + 1.
    assert places(tmp_path, three) == pairs(zip(a + b + c, b + c + a, strict=True))
    back = places(tmp_path, three + "goal_shift = 2\n")
    assert back == pairs(zip(a + b + c, c + a + b, strict=True))


def test_formation_robots_follow_the_listed_ones_in_order(tmp_path):
    listed = "[[robots]]\nstart = [3.5, 0.5]\ngoal = [3.5, 3.5]\n"
    got = places(tmp_path, listed + GROUPS + CIRCLE4.replace("radius = 1.0", "radius = 0.5"))
    assert got[0] == ((3.5, 0.5), (3.5, 3.5))
    assert got[1:5] == places(tmp_path, GROUPS)
    assert len(got) == 9 and got[5] == ((2.5, 2.0), (1.5, 2.0))


def test_starts_face_their_goals(tmp_path):
    s = load_scenario(write(tmp_path, CIRCLE4))
    assert all(r.heading_deg is None for r in s.robots)
    world = World.for_scenario(s)
    for i in range(s.n_robots):
        world.join(i)
    obs = world.reset().obs
    for i, r in enumerate(s.robots):
        facing = math.atan2(r.goal[1] - r.start[1], r.goal[0] - r.start[0])
        assert math.remainder(obs[i].heading - facing, math.tau) == pytest.approx(0.0, abs=1e-9)


def test_a_formation_scene_is_plain_robots_after_loading(tmp_path):
    """The served config and the round trip know no formations; --robots takes the first N."""
    path = write(tmp_path, SIX + "assignment = 'shuffled'\n" + GROUPS, seed=3)
    s = load_scenario(path)
    assert s.n_robots == 10
    for drawn in (False, True):
        d = s.to_dict(drawn=drawn)
        assert "formations" not in d and len(d["robots"]) == 10
        assert scenario_from_dict(d, source="round trip", drawn=drawn) == s
    assert load_scenario(path, robots=4).robots == s.robots[:4] == s.with_robots(4).robots
    with pytest.raises(ConfigError, match="--robots 11 asks for more robots than the 10"):
        load_scenario(path, robots=11)
    # Set after loading, a seed changes the run's streams, not the scene as loaded.
    assert s.replace(seed=4).robots == s.robots


def test_a_formation_scene_runs_in_process():
    s = load_scenario(SCENARIOS / "circle16.toml")
    assert s.n_robots == 16
    run = run_lockstep(s, episodes=1)
    assert run.episodes == 1 and len(run.records) == 16


def test_circle16_is_a_circle_swap():
    s = load_scenario(SCENARIOS / "circle16.toml")
    centre = np.array([s.arena.width, s.arena.height]) / 2
    starts = np.array([r.start for r in s.robots])
    goals = np.array([r.goal for r in s.robots])
    assert np.allclose(starts + goals, 2 * centre)  # every goal the opposite point
    gaps = np.hypot(*(starts[:, None] - starts[None]).transpose(2, 0, 1))
    assert gaps[~np.eye(16, dtype=bool)].min() > 2 * s.robot.radius + s.robot.ir_range / 2
    margin = min(starts.min(), (np.array([s.arena.width, s.arena.height]) - starts).min())
    assert margin > s.robot.radius + s.robot.ir_range  # the walls are out of IR range


BAD = [
    ("[[formations]]\nkind = 'blob'\n", "formations[0].kind: expected one of 'circle', 'line'"),
    ("[[formations]]\nkind = [1]\n", "formations[0].kind: expected one of"),
    ("[[formations]]\nn = 3\n", "formations[0].kind: expected one of"),
    ("formations = 3\n", "formations: expected an array"),
    ("formations = [1]\n", "formations[0]: expected a table"),
    (CIRCLE4.replace("radius = 1.0\n", ""), "formations[0].radius: required field is missing"),
    (CIRCLE4 + "centre = [1.0, 1.0]\n", "formations[0].centre: unknown field"),
    (CIRCLE4.replace("n = 4", "n = 'four'"), "formations[0].n: expected an integer"),
    (CIRCLE4.replace("[2.0, 2.0]", "[2.0]"), "formations[0].center: expected 2 numbers"),
    (CIRCLE4.replace("n = 4", "n = 0"), "formations[0].n: expected at least one robot, got 0"),
    (CIRCLE4.replace("1.0\n", "0.0\n"), "formations[0].radius: expected a positive number"),
    (CIRCLE4 + "goal_shift = 8\n", "formations[0].goal_shift: expected a shift that moves"),
    (LINE.replace("n = 3", "n = 0"), "formations[0].n: expected at least one robot, got 0"),
    (LINE + "assignment = 'random'\n", "formations[0].assignment: expected one of 'mirrored'"),
    (
        LINE + "assignment = 'shifted'\n",
        "formations[0].goal_shift: required with assignment = 'shifted'",
    ),
    (LINE + "goal_shift = 1\n", "formations[0].goal_shift: only with assignment = 'shifted'"),
    (GRID.replace("rows = 2", "rows = 0"), "formations[0].rows: expected at least one row"),
    (GRID.replace("cols = 3", "cols = -1"), "formations[0].cols: expected at least one column"),
    (GRID.replace("0.5\n", "0.0\n"), "formations[0].spacing: expected a positive number"),
    (
        GROUPS.replace(", [3.0, 3.0]]", "]"),
        "formations[0].centers: expected at least two blocks",
    ),
    (GROUPS + "goal_shift = 2\n", "formations[0].goal_shift: expected a shift that moves"),
    (
        CIRCLE4.replace("radius = 1.0", "radius = 1.95"),
        "formations[0] (center, radius): robots[0]'s start (3.95, 2): expected a point at least "
        "one robot radius (0.1 m) inside the 4 x 4 arena",
    ),
    (
        LINE.replace("goal_last = [3.5, 3.0]", "goal_last = [4.5, 3.0]"),
        "formations[0] (goal_first, goal_last): robots[0]'s goal (4.5, 3): expected a point",
    ),
    (
        CIRCLE4.replace("n = 4", "n = 40"),
        "formations[0] (center, radius): robots[1]'s start is 0.1569 m from robots[0]'s: "
        "expected at least two robot radii (0.2 m) between starts",
    ),
    (
        LINE.replace("goal_last = [3.5, 3.0]", "goal_last = [3.5, 1.3]"),
        "formations[0] (goal_first, goal_last): robots[1]'s goal is 0.15 m from robots[0]'s",
    ),
    (
        GRID.replace("0.5\n", "0.19\n"),
        "formations[0] (center, spacing): robots[1]'s start is 0.19 m from robots[0]'s",
    ),
    (
        "[[robots]]\nstart = [0.9, 1.1]\ngoal = [3.5, 3.5]\n" + GROUPS,
        "formations[0] (centers, spacing): robots[1]'s start is 0.1414 m from robots[0]'s",
    ),
    (
        GROUPS + GROUPS.replace("1.0, 1.0", "1.1, 1.0").replace("3.0, 3.0", "3.5, 0.5"),
        "formations[1] (centers, spacing): robots[4]'s start is 0.1 m from robots[0]'s",
    ),
    (
        LINE.replace("[3.5", "[0.5") + "assignment = 'shifted'\ngoal_shift = 0\n",
        "formations[0] (goal_first, goal_last, assignment): robots[0] has its goal at its own "
        "start (0.5, 1): expected a goal place that moves it",
    ),
    (
        "[random]\ncount = 3\n" + CIRCLE4,
        "give either [[formations]] or [random], not both",
    ),
]


@pytest.mark.parametrize(("text", "message"), BAD, ids=[m for _, m in BAD])
def test_errors_name_file_field_and_why(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert str(err.value).startswith(f"{path}: ")
    assert message in str(err.value)
