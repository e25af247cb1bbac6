"""Scenario loading: defaults from the paper, and errors that name the file, the field and why."""

import argparse
from pathlib import Path

import pytest

from launch.commands import UP
from swarm.args import scenario_from_args
from swarm.config import ConfigError, load_scenario, scenario_from_dict

SCENARIOS = sorted(Path(__file__).parent.parent.joinpath("deploy", "scenarios").glob("*.toml"))
MINIMAL = 'name = "t"\n[[robots]]\nstart = [1.0, 1.0]\ngoal = [3.0, 3.0]\n'


def write(tmp_path, text):
    p = tmp_path / "s.toml"
    p.write_text(text)
    return p


def test_paper_defaults(tmp_path):
    s = load_scenario(write(tmp_path, MINIMAL))
    lrn = s.learning
    assert (lrn.alpha, lrn.gamma, lrn.epsilon) == (0.4, 0.9, 0.125)
    assert (lrn.reward_reached, lrn.reward_away, lrn.reward_collision) == (2.0, -0.1, -5.0)
    assert s.robot.sensor_angles_deg == (90.0, 45.0, 0.0, -45.0, -90.0)
    assert s.clock.mode == "lockstep" and s.clock.tick_s == 0.05


@pytest.mark.parametrize(
    ("mode", "priority", "yields"),
    [
        ("realtime", "auto", True),
        ("lockstep", "auto", False),
        ("lockstep", "low", True),
        ("realtime", "normal", False),
    ],
)
def test_robots_yield_the_cpu_in_realtime_unless_told(tmp_path, mode, priority, yields):
    """Realtime robots run at low priority, so the world's clock does not wait behind them."""
    text = MINIMAL + f"[clock]\nmode = '{mode}'\nrobot_priority = '{priority}'\n"
    assert load_scenario(write(tmp_path, text)).clock.robots_yield is yields


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_shipped_scenarios_load_and_round_trip(path):
    s = load_scenario(path)
    assert s.n_robots >= 1
    assert scenario_from_dict(s.to_dict(), source="round trip") == s
    assert scenario_from_dict(s.to_dict(drawn=True), source="served", drawn=True) == s


def test_a_served_random_scenario_keeps_its_draw():
    """The world serves the robots it drew; a fetcher takes them as they are (no second draw),
    and refuses a served list that does not match the [random] count."""
    s = load_scenario(Path("deploy/scenarios/random.toml"), robots=12)
    served = s.to_dict(drawn=True)
    assert len(served["robots"]) == 12 and "robots" not in s.to_dict()
    moved = {
        **served,
        "robots": [{**served["robots"][0], "start": [1.0, 1.0]}, *served["robots"][1:]],
    }
    assert scenario_from_dict(moved, source="served", drawn=True).robots[0].start == (1.0, 1.0)
    with pytest.raises(
        ConfigError, match=r"served: robots: expected the 12 robots drawn .* got 11"
    ):
        scenario_from_dict({**served, "robots": served["robots"][1:]}, source="served", drawn=True)
    with pytest.raises(ConfigError, match="either"):
        scenario_from_dict(served, source="file")


def test_the_papers_three_scenarios_are_shipped():
    names = {p.stem for p in SCENARIOS}
    assert {"narrow_passage", "crossing3", "dynamic8", "random"} <= names
    assert load_scenario(Path("deploy/scenarios/dynamic8.toml")).n_robots >= 8
    assert load_scenario(Path("deploy/scenarios/dynamic8.toml")).moving_obstacles


def test_random_scenario_takes_any_n_deterministically():
    a = load_scenario("deploy/scenarios/random.toml", robots=16)
    b = load_scenario("deploy/scenarios/random.toml", robots=16)
    assert a.n_robots == 16 and a.robots == b.robots
    assert a.replace(seed=a.seed + 1).robots != a.robots


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "name = 't'\n[[robots]]\nstart = [1.0, 1.0]\n",
            "robots[0].goal: required field is missing",
        ),
        (MINIMAL + "[learning]\nalpha = 'fast'\n", "learning.alpha: expected a number, got 'fast'"),
        (MINIMAL + "[learning]\nalpha = 1.5\n", "learning.alpha: expected a number in (0, 1]"),
        (MINIMAL + "[learning]\nepsilon = -0.1\n", "learning.epsilon: expected a probability"),
        (MINIMAL + "[learning]\nencoder = 'magic'\n", "learning.encoder: expected one of"),
        (
            MINIMAL + "[learning]\nepsilon_final = 2.0\n",
            "learning.epsilon_final: expected a probability",
        ),
        (
            MINIMAL + "[learning]\nepsilon_decay_episodes = -3\n",
            "learning.epsilon_decay_episodes: expected a non-negative integer",
        ),
        (
            MINIMAL + "[learning]\nfree_space = 'ignore'\n",
            "learning.free_space: expected one of 'learn', 'forward'",
        ),
        (
            MINIMAL + "[clock]\nmode = 'fast'\n",
            "clock.mode: expected one of 'lockstep', 'realtime'",
        ),
        (MINIMAL + "[arena]\nwidht = 3.0\n", "arena.widht: unknown field"),
        (
            MINIMAL + "[[obstacles]]\nkind = 'blob'\n",
            "obstacles[0].kind: expected one of 'circle', 'box', 'segment', 'polygon'",
        ),
        (
            MINIMAL + "[[obstacles]]\nkind = 'circle'\ncenter = [1.0]\nradius = 1\n",
            "obstacles[0].center: expected 2 numbers",
        ),
        (
            "name = 't'\n[[robots]]\nstart = [9.0, 1.0]\ngoal = [3.0, 3.0]\n",
            "robots[0].start: expected a point",
        ),
        ("name = 't'\n", "robots: expected at least one"),
        (
            "name = 't'\n[random]\ncount = 500\nmin_separation = 1.0\n",
            "random: cannot place 500 robots",
        ),
        ("name = [", "not valid TOML"),
    ],
)
def test_errors_name_file_field_and_expectation(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_scenario(path)
    assert str(path) in str(err.value)
    assert message in str(err.value)


def test_missing_file_and_too_many_robots(tmp_path):
    with pytest.raises(ConfigError, match="no such scenario file"):
        load_scenario(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="--robots 5 asks for more robots than the 1"):
        load_scenario(write(tmp_path, MINIMAL), robots=5)


def up_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="swarm up")
    UP.add_args(p)
    return p


def test_robots_are_placed_in_the_arena_the_command_line_sets():
    """`--robots N` comes after every `--set`: a larger arena is where N random robots go."""
    random_toml = str(Path(__file__).parent.parent / "deploy" / "scenarios" / "random.toml")
    args = [random_toml, "--robots", "150"]
    with pytest.raises(ConfigError, match=r"--robots 150: .*cannot place 150 robots"):
        scenario_from_args(up_parser().parse_args(args))
    wide = ["--set", "arena.width=7.5", "--set", "arena.height=7.5"]
    s = scenario_from_args(up_parser().parse_args([*args, *wide]))
    assert s.n_robots == 150 and s.arena.width == 7.5
    assert all(0 < r.start[0] < 7.5 and 0 < r.goal[1] < 7.5 for r in s.robots)
    assert max(r.start[0] for r in s.robots) > 6.0  # the whole arena is used


def test_set_flags_are_checked_together_in_any_order():
    """crossing3 ships the visit-count step size, which td_delta refuses: the two --set flags
    that change both are one change, whichever comes first; either alone is refused by name."""
    crossing = str(Path(__file__).parent.parent / "deploy" / "scenarios" / "crossing3.toml")
    merge = ["--set", 'learning.merge="td_delta"']
    constant = ["--set", 'learning.alpha_schedule="constant"']
    for flags in ([*merge, *constant], [*constant, *merge]):
        lrn = scenario_from_args(up_parser().parse_args([crossing, *flags])).learning
        assert (lrn.merge, lrn.alpha_schedule) == ("td_delta", "constant")
    with pytest.raises(ConfigError, match=r"--set learning\.merge: learning\.alpha_schedule"):
        scenario_from_args(up_parser().parse_args([crossing, *merge]))
