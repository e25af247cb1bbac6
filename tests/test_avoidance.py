"""The Stop, Avoid and ORCA actions (`learning.actions`, robots/avoidance.py): times to contact
and ORCA's speed before a wall against hand-computed values, what Avoid and ORCA steer round,
and the action sets a scenario may give."""

import math

import numpy as np
import pytest

from qserver.merge import QService
from robots.avoidance import (
    ORCA_MARGIN_M,
    SPREAD,
    STILL_HORIZON_S,
    Avoidance,
    Reciprocal,
    contact_times,
)
from robots.learner import Learner, listens
from swarm.config import ConfigError, Scenario, load_scenario
from swarm.encoders import time_to_contact
from swarm.protocol import IR_FREE, IR_OBSTACLE, IR_ROBOT, Motion, Obs, Status, Update
from tests.helpers import SCENARIOS

FREE5 = (IR_FREE,) * 5
ALL = ["ignore", "follow", "turn_l", "turn_r", "stop", "avoid", "orca"]


def scenario(actions=ALL) -> Scenario:
    return load_scenario(SCENARIOS / "crossing3.toml").replace(learning={"actions": actions})


def obs(x=1.0, y=1.0, heading=0.0, speed=0.5, goal=(3.0, 1.0), kinds=FREE5, dists=(0.5,) * 5):
    return Obs(0, 0, int(Status.RUNNING), x, y, heading, speed, *goal, kinds, dists, ())


def ahead(kind, dist):
    kinds, dists = list(FREE5), [0.5] * 5
    kinds[2], dists[2] = kind, dist
    return {"kinds": tuple(kinds), "dists": tuple(dists)}


def test_contact_times_against_hand_computed_values():
    body, still = np.array([[1.0, 0.0]]), np.zeros((1, 2))
    candidates = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.5, 0.0]])
    # Straight at a still body 1 m off, contact at 0.5 m: 0.5 s at 1 m/s, 1 s at 0.5 m/s.
    t = contact_times(body, still, candidates, np.array([0.5]))[:, 0]
    assert t.tolist() == [0.5, math.inf, math.inf, 1.0]
    # The body coming at 1 m/s: they close at 2 m/s.
    coming = contact_times(body, np.array([[-1.0, 0.0]]), candidates[:1], np.array([0.5]))
    assert coming[0, 0] == pytest.approx(0.25)
    # Off the line by 0.3 m: |(1, 0.3) - (t, 0)| = 0.5 at t = 1 - 0.4.
    oblique = contact_times(np.array([[1.0, 0.3]]), still, candidates[:1], np.array([0.5]))
    assert oblique[0, 0] == pytest.approx(0.6)
    # Within reach already: a contact now when closing, none when moving off or alongside.
    inside = contact_times(np.array([[0.3, 0.0]]), still, candidates[:3], np.array([0.5]))
    assert inside[:, 0].tolist() == [0.0, math.inf, math.inf]


def test_contact_times_agree_with_the_encoders_time_to_contact():
    rng = np.random.default_rng(7)
    offsets, velocities = rng.uniform(-1, 1, (6, 2)), rng.uniform(-0.5, 0.5, (6, 2))
    candidates, reach = rng.uniform(-0.5, 0.5, (9, 2)), np.full(6, 0.2)
    t = contact_times(offsets, velocities, candidates, reach)
    for k, v in enumerate(candidates):
        for n, (d, u) in enumerate(zip(offsets, velocities, strict=True)):
            # time_to_contact takes the second body's velocity relative to the first.
            if np.hypot(*d) > 0.2:
                assert t[k, n] == pytest.approx(time_to_contact(*d, *(u - v), 0.2))


def test_avoid_heads_for_the_target_when_nothing_is_in_the_way():
    s = scenario()
    avoid = Avoidance(s)
    assert avoid.motion(obs(), {}, (3.0, 1.0)) == (0.5, 0.0)
    # A target behind: it turns on the spot, as fast as Ignore may, and does not drive yet.
    speed, rate = avoid.motion(obs(), {}, (-1.0, 1.0))
    assert rate == pytest.approx(math.radians(s.robot.max_turn_rate_deg_s)) and speed == 0.0
    # A target 90 degrees left: one tick's turn, and the speed's projection on the new heading.
    speed, rate = avoid.motion(obs(), {}, (1.0, 3.0))
    left = math.pi / 2 - rate * s.clock.tick_s
    assert speed == pytest.approx(0.5 * math.cos(left)) and rate > 0


def test_avoid_keeps_right_of_a_robot_coming_head_on():
    avoid = Avoidance(scenario())
    coming = {1: Motion(1, 0, 1.5, 1.0, math.pi, 0.5)}
    _, rate = avoid.motion(obs(**ahead(IR_ROBOT, 0.3)), coming, (3.0, 1.0))
    assert rate < 0  # the right: away from the straight line that meets it in 0.25 s
    # The robot's reading is the robot heard: one body, not three points of an obstacle.
    _, _, reach, _ = avoid.bodies(obs(**ahead(IR_ROBOT, 0.3)), coming)
    assert reach.size == 1
    _, velocities, unheard, _ = avoid.bodies(obs(**ahead(IR_ROBOT, 0.3)), {})
    assert unheard.size == 3 and not velocities.any()


def test_a_heard_robot_is_taken_where_it_is_now():
    s = scenario()
    heard = Motion(1, -1, 1.5, 1.0, 0.0, 0.5)  # broadcast a tick ago, driving along x
    offsets, velocities, _, _ = Avoidance(s).bodies(obs(), {1: heard})
    assert offsets[0] == pytest.approx([0.5 + 0.5 * s.clock.tick_s, 0.0])
    assert velocities[0] == pytest.approx([0.5, 0.0])


def test_avoid_drives_on_to_a_goal_before_a_wall_but_not_into_a_wall_before_its_goal():
    avoid = Avoidance(scenario())
    wall = ahead(IR_OBSTACLE, 0.2)  # a wall 0.3 m from the centre, contact in 0.3 s
    assert avoid.motion(obs(goal=(1.12, 1.0), **wall), {}, (1.12, 1.0)) == (0.5, 0.0)
    assert avoid.motion(obs(**wall), {}, (3.0, 1.0)) != (0.5, 0.0)


def test_avoid_passes_between_obstacles_read_some_way_off():
    # Four sectors read obstacles 0.34-0.49 m off, the goal beyond them (dynamic8, seed 0, a
    # robot that stood there to its timeout while still points counted 2 s ahead).
    avoid = Avoidance(load_scenario(SCENARIOS / "dynamic8.toml"))
    kinds, dists = (IR_FREE, *[IR_OBSTACLE] * 4), (0.5, 0.34, 0.49, 0.37, 0.35)
    stuck = obs(x=2.17, y=2.68, heading=math.radians(-27), speed=0.0, goal=(3.62, 1.99),
                kinds=kinds, dists=dists)  # fmt: skip
    speed, _ = avoid.motion(stuck, {}, (3.62, 1.99))
    assert speed == 0.5


def test_orca_heads_for_the_target_when_nothing_is_in_the_way():
    orca = Reciprocal(scenario(["orca"]))
    assert orca.velocity(obs(), {}, (3.0, 1.0)) == (0.5, 0.0)
    assert orca.motion(obs(), {}, (3.0, 1.0)) == (0.5, 0.0)


@pytest.mark.parametrize("dist", [0.1, 0.2, 0.3])
def test_orca_slows_before_a_wall_to_reach_it_in_the_obstacle_horizon(dist):
    # The reading is a wall across the middle half of the cone, (radius + dist) * cos(w / 4)
    # ahead; ORCA's velocity towards it is what closes the gap to the widened body in 0.5 s.
    s = scenario(["orca"])
    gap = (s.robot.radius + dist) * math.cos(SPREAD * math.radians(s.robot.sensor_half_width_deg))
    expected = (gap - s.robot.radius - ORCA_MARGIN_M) / STILL_HORIZON_S
    vx, vy = Reciprocal(s).velocity(obs(**ahead(IR_OBSTACLE, dist)), {}, (3.0, 1.0))
    assert vx == pytest.approx(expected, abs=1e-6) and vy == pytest.approx(0.0, abs=1e-6)


def test_orca_turns_away_from_a_robot_heard_coming_head_on():
    orca = Reciprocal(scenario(["orca"]))
    reading = ahead(IR_ROBOT, 0.3)  # the robot heard: an agent, not a wall as well
    for side in (1, -1):
        coming = {1: Motion(1, 0, 1.5, 1.0 + 0.02 * side, math.pi, 0.5)}
        vx, vy = orca.velocity(obs(**reading), coming, (3.0, 1.0))
        assert 0 < vx < 0.5 and vy * side < 0  # slower, and to the side it is not on
        assert orca.motion(obs(**reading), coming, (3.0, 1.0))[1] * side < 0
    # The same reading unheard is a wall: ORCA then slows straight on.
    vx, vy = orca.velocity(obs(**reading), {}, (3.0, 1.0))
    assert vx < 0.5 and vy == pytest.approx(0.0, abs=1e-6)


def test_orca_without_rvo2_is_refused_by_name(monkeypatch):
    monkeypatch.setattr("swarm.config.find_spec", lambda name: None)
    with pytest.raises(ConfigError, match=r"learning\.actions.*pyrvo.*baselines"):
        scenario(["ignore", "orca"])


def test_stop_stands_still_and_free_space_takes_ignore_or_the_first_action():
    s = scenario(["avoid", "stop", "ignore"]).replace(learning={"free_space": "forward"})
    learner = Learner.for_robot(s, 0)
    assert learner.motion(obs(), obs(), 1, {}) == (0.0, 0.0)
    assert learner.free_action == 2 and learner.replica.shape[1] == 3
    assert Learner.for_robot(scenario(["stop", "avoid"]), 0).free_action == 0
    # Avoid and ORCA steer by the neighbours' broadcasts: their robots listen to them.
    assert listens(scenario(["avoid"])) and listens(scenario(["orca"]))
    assert not listens(scenario(["ignore", "stop"]))


@pytest.mark.parametrize(
    ("actions", "says"),
    [
        ([], "at least one action"),
        (["stop", "stop"], "none twice"),
        (["ignore", "jump"], "expected one of"),
    ],
)
def test_bad_action_sets_are_refused_by_name(actions, says):
    with pytest.raises(ConfigError, match=says) as err:
        scenario(actions)
    assert "learning.actions" in str(err.value)


def test_the_q_service_takes_actions_within_the_scenarios_set():
    paper = QService(load_scenario(SCENARIOS / "crossing3.toml"))
    seven = QService(scenario())
    update = Update.of(0, 1, 0, 0, ((0, 6, 0.0, 1, False),))
    assert "action 6 outside [0, 4)" in (paper.check(update) or "")
    assert seven.check(update) is None
    assert seven.snapshot(-1).n_actions == 7
