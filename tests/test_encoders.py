"""State encoders: the paper's bits, and the richer readings of the same sensing."""

import math

import pytest

from swarm.config import scenario_from_dict
from swarm.encoders import ENCODERS, goal_bin, make_encoder, time_to_contact
from swarm.protocol import Motion, Obs


def scenario(encoder):
    return scenario_from_dict(
        {
            "name": "t",
            "robots": [{"start": [1, 1], "goal": [3, 1]}],
            "learning": {"encoder": encoder},
        },
        source="test",
    )


def obs(kinds=(0, 0, 0, 0, 0), dists=(0.5,) * 5, heading=0.0, goal=(3.0, 1.0), speed=0.5):
    return Obs(0, 0, 0, 1.0, 1.0, heading, speed, goal[0], goal[1], kinds, dists, ())


@pytest.mark.parametrize(
    ("name", "n"),
    [
        ("paper", 32),
        ("goal", 128),
        ("bands", 243),
        ("kind", 243),
        ("kind_bands", 3125),
        ("motion", 243),
        ("motion_goal", 972),
        ("kind_ttc", 1024),
    ],
)
def test_state_counts(name, n):
    assert make_encoder(scenario(name)).n_states == n


def test_every_state_is_in_range():
    for name in ENCODERS:
        enc = make_encoder(scenario(name))
        for kinds in [(0,) * 5, (2, 1, 2, 1, 2), (1,) * 5]:
            for heading in (0.0, 2.0, -2.5, math.pi):
                assert 0 <= enc.encode(obs(kinds, (0.1,) * 5, heading), {}) < enc.n_states


def test_paper_bits_follow_the_sector_order():
    enc = make_encoder(scenario("paper"))
    assert enc.encode(obs((1, 0, 0, 0, 0)), {}) == 1  # 90 degrees (left) is bit 0
    assert enc.encode(obs((0, 0, 2, 0, 0)), {}) == 4  # ahead is bit 2
    assert enc.encode(obs((0, 0, 0, 0, 1)), {}) == 16  # -90 degrees (right) is bit 4


def test_goal_bins():
    assert goal_bin(obs(goal=(3.0, 1.0))) == 0  # ahead
    assert goal_bin(obs(goal=(1.0, 3.0))) == 1  # left
    assert goal_bin(obs(goal=(1.0, -1.0))) == 2  # right
    assert goal_bin(obs(goal=(-1.0, 1.0))) == 3  # behind
    enc = make_encoder(scenario("goal"))
    assert enc.encode(obs((1, 0, 0, 0, 0), goal=(1.0, 3.0)), {}) == 1 + 32 * 1


def test_kind_tells_robots_from_obstacles():
    enc = make_encoder(scenario("kind"))
    assert enc.encode(obs((0, 0, 1, 0, 0)), {}) == 1 * 9  # an obstacle ahead (sector 2)
    assert enc.encode(obs((0, 0, 2, 0, 0)), {}) == 2 * 9  # a robot ahead
    assert enc.encode(obs((2, 0, 0, 0, 1)), {}) == 2 + 1 * 81
    paper = make_encoder(scenario("paper"))
    assert paper.encode(obs((0, 0, 1, 0, 0)), {}) == paper.encode(obs((0, 0, 2, 0, 0)), {})


def test_bands_split_near_from_far():
    enc = make_encoder(scenario("bands"))
    assert enc.encode(obs((0, 0, 1, 0, 0), (0.5, 0.5, 0.4, 0.5, 0.5)), {}) == 1 * 9
    assert enc.encode(obs((0, 0, 1, 0, 0), (0.5, 0.5, 0.1, 0.5, 0.5)), {}) == 2 * 9


def test_motion_marks_only_approaching_robots_in_their_sector():
    enc = make_encoder(scenario("motion"))
    ahead = obs((0, 0, 2, 0, 0))
    coming = {7: Motion(7, 0, 1.5, 1.0, math.pi, 0.5)}  # ahead, driving towards us
    leaving = {7: Motion(7, 0, 1.5, 1.0, 0.0, 0.9)}  # ahead, driving away faster than we follow
    assert enc.encode(ahead, coming) == 2 * 9
    assert enc.encode(ahead, leaving) == 1 * 9
    left = {7: Motion(7, 0, 1.0, 1.5, -math.pi / 2, 0.5)}  # on our left, coming down at us
    assert enc.encode(obs((2, 0, 0, 0, 0)), left) == 2


@pytest.mark.parametrize(
    ("offset", "velocity", "expected"),
    [
        ((0.4, 0.0), (-0.8, 0.0), 0.25),  # head-on: the 0.2 m gap closes at 0.8 m/s
        ((0.3, 0.4), (-0.3, -0.4), 0.6),  # 0.5 m apart, 0.3 m to close at 0.5 m/s
        ((0.4, 0.0), (0.0, 0.5), math.inf),  # crossing clear ahead of us, never nearer
        ((0.4, 0.0), (0.8, 0.0), math.inf),  # moving away
        ((0.15, 0.0), (0.8, 0.0), 0.0),  # touching already
        ((0.4, 0.3), (-0.8, 0.0), math.inf),  # passes 0.3 m abeam: never within 0.2 m
    ],
)
def test_time_to_contact_is_the_first_root(offset, velocity, expected):
    assert time_to_contact(*offset, *velocity, 0.2) == pytest.approx(expected)


def test_kind_ttc_marks_robots_on_collision_course_within_the_horizon():
    enc = make_encoder(scenario("kind_ttc"))
    ahead = obs((0, 0, 2, 0, 0), speed=0.0)  # standing at (1, 1), facing +x
    coming = {7: Motion(7, 0, 1.5, 1.0, math.pi, 0.5)}  # 0.3 m to close at 0.5 m/s: 0.6 s
    slow = {7: Motion(7, 0, 1.5, 1.0, math.pi, 0.2)}  # 1.5 s: beyond the horizon
    assert enc.encode(ahead, coming) == 3 * 16
    assert enc.encode(ahead, slow) == 2 * 16
    assert enc.encode(obs((1, 0, 0, 0, 0)), {}) == 1  # an obstacle stays an obstacle


def test_kind_bands_tell_kind_and_distance_apart():
    enc = make_encoder(scenario("kind_bands"))  # IR range 0.5 m: near is closer than 0.25 m
    far, near = (0.5, 0.5, 0.4, 0.5, 0.5), (0.5, 0.5, 0.1, 0.5, 0.5)
    assert enc.encode(obs((0, 0, 1, 0, 0), far), {}) == 1 * 25  # an obstacle far ahead
    assert enc.encode(obs((0, 0, 1, 0, 0), near), {}) == 2 * 25
    assert enc.encode(obs((0, 0, 2, 0, 0), far), {}) == 3 * 25  # a robot far ahead
    assert enc.encode(obs((0, 0, 2, 0, 0), near), {}) == 4 * 25
    assert enc.encode(obs((2, 0, 0, 0, 1), (0.1,) * 5), {}) == 4 + 2 * 625
