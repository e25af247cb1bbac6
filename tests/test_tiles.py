"""Linear Q over tile coding (`learning.encoder = "tiles"`): the rows a reading activates against
tiles worked out by hand, the update against hand-computed values, and the Q service and a
robot's replica doing the same arithmetic."""

import math

import numpy as np
import pytest

from qserver.merge import QService
from robots.learner import Learner
from swarm.config import ConfigError, load_scenario, tile_sizes
from swarm.encoders import TileEncoder, make_encoder
from swarm.protocol import IR_FREE, IR_OBSTACLE, IR_ROBOT, SHARED_TABLE, Obs, Status, Update
from swarm.qlearning import StepSize, TileQ, make_q
from tests.helpers import SCENARIOS


def scenario(**learning):
    return load_scenario(SCENARIOS / "crossing3.toml").replace(
        learning={"encoder": "tiles", **learning}
    )


def obs(kinds=(IR_FREE,) * 5, dists=(0.5,) * 5, goal=(2.0, 1.0), heading=0.0):
    return Obs(0, 0, int(Status.RUNNING), 1.0, 1.0, heading, 0.0, *goal, kinds, dists, ())


def test_sizes_and_rows_of_a_state():
    enc = make_encoder(scenario())
    assert isinstance(enc, TileEncoder) and enc.uses_neighbours
    assert (enc.n_states, enc.n_rows) == tile_sizes(5, 8, 4) == (2**41, 8 * 5 * 5 * 4 * 8 + 4096)
    rows = enc.active(enc.encode(obs(), {}))
    assert enc.n_active == len(rows) == 41 == len(set(rows.tolist()))
    assert rows.min() >= 0 and rows.max() < enc.n_rows


def test_tiles_against_hand_worked_ones():
    # 2 tilings of 2 tiles across the IR range (0.5 m); the bearing in 4 tiles round the circle.
    enc = make_encoder(scenario(tilings=2, tile_bins=2))
    ir = enc.ir_range
    kinds = (IR_FREE, IR_OBSTACLE, IR_ROBOT, IR_FREE, IR_FREE)
    dists = (ir, 0.3 * ir, 0.8 * ir, ir, ir)
    # The goal 60 degrees to the left: (60 + 180) / 360 of the circle.
    goal = (1.0 + math.cos(math.radians(60)), 1.0 + math.sin(math.radians(60)))
    rows = enc.active(enc.encode(obs(kinds, dists, goal), {})).tolist()
    u, block = 240 / 360, 3 * 4 * 4
    expected = []
    for j in range(2):  # tiling j: offset j / 2 of a tile in distance, 3j / 2 in bearing
        b_tile = math.floor(u * 4 + (3 * j % 2) / 2) % 4
        for i, (kind, d) in enumerate(zip(kinds, dists, strict=True)):
            d_tile = math.floor(min(d / ir, 0.999) * 2 + j / 2)  # a free sector: the last level
            expected.append((j * 5 + i) * block + (d_tile * 4 + kind) * 4 + b_tile)
    pattern = 1 * 4 + 2 * 16  # kind_ttc's state: digit i times 4^i
    quarter = 2 + 1  # ahead is quarter 2; 60 degrees left lies in the next one
    expected.append(2 * 5 * block + pattern * 4 + quarter)
    assert rows == expected


def test_near_readings_share_rows_and_far_ones_do_not():
    enc = make_encoder(scenario())
    ir = enc.ir_range
    at = lambda d: set(enc.active(enc.encode(obs((IR_OBSTACLE,) * 5, (d,) * 5), {})).tolist())  # noqa: E731
    near, a_bit_nearer, far = at(0.50 * ir), at(0.47 * ir), at(0.05 * ir)
    assert len(near & a_bit_nearer) > len(near) // 2  # most tilings put both in one tile
    assert near & far == {max(near)}  # only the pattern of kinds (the same)


PAPER_STEP = StepSize(0.4)


def update(q, table, t, step=PAPER_STEP, visits=None):
    q.update(table, t, step, 0.9, np.zeros(table.shape, np.int64) if visits is None else visits)


def test_update_against_hand_computed_values():
    enc = make_encoder(scenario())
    q = make_q(enc, (-50.0, 20.0))
    assert isinstance(q, TileQ)
    table = np.zeros((enc.n_rows, 4))
    s = enc.encode(obs((IR_OBSTACLE,) * 5, (0.2,) * 5), {})
    s2 = enc.encode(obs((IR_OBSTACLE,) * 5, (0.19,) * 5), {})
    shared = len(set(enc.active(s).tolist()) & set(enc.active(s2).tolist()))
    # A collision from zeros: every row of s moves by 0.4 / 41 * -5, so Q(s, 1) = 0.4 * -5.
    update(q, table, (s, 1, -5.0, s2, True))
    assert q.values(table, s).tolist() == pytest.approx([0, -2.0, 0, 0])
    assert q.values(table, s2)[1] == pytest.approx(-2.0 * shared / 41)
    # A step that bootstraps: target -0.1 + 0.9 * max Q(s2, .) = -0.1 + 0.9 * 0.
    update(q, table, (s2, 0, -0.1, s2, False))
    assert q.values(table, s2)[0] == pytest.approx(0.4 * -0.1)
    # And one whose next state holds the best value: Q(s2, 3) = 0.4 * 2 after reaching.
    update(q, table, (s2, 3, 2.0, s2, True))
    assert q.values(table, s2).max() == pytest.approx(0.8)
    update(q, table, (s, 2, -0.1, s2, False))
    assert q.values(table, s)[2] == pytest.approx(0.4 * (-0.1 + 0.9 * 0.8))


def test_the_step_size_of_each_row_counts_its_own_visits():
    enc = make_encoder(scenario())
    q = make_q(enc, (-50.0, 20.0))
    table, visits = np.zeros((enc.n_rows, 4)), np.zeros((enc.n_rows, 4), np.int64)
    step = StepSize(0.4, visits=True, decay=1.0, floor=0.01)
    s = enc.encode(obs((IR_OBSTACLE,) * 5, (0.2,) * 5), {})
    rows = enc.active(s)
    update(q, table, (s, 0, -5.0, s, True), step, visits)
    update(q, table, (s, 0, -5.0, s, True), step, visits)
    # First: 0.4 * -5 = -2; then alpha 0.4 / 2 of the error -5 - (-2).
    assert q.values(table, s)[0] == pytest.approx(-2.0 + 0.2 * -3.0)
    assert visits[rows, 0].tolist() == [2] * 41 and visits.sum() == 82


def test_weights_stay_within_the_value_bounds():
    enc = make_encoder(scenario())
    q = make_q(enc, (-0.05, 1.0))  # a bound below -5 / 41: each row's share of Q = -5
    table = np.zeros((enc.n_rows, 4))
    s = enc.encode(obs(), {})
    for _ in range(5):
        update(q, table, (s, 3, -5.0, s, True), StepSize(1.0))
    assert table.min() == -0.05 and table[enc.active(s), 3].tolist() == [-0.05] * 41


def transitions(sc, n=60, seed=4):
    enc = make_encoder(sc)
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        kinds = tuple(int(v) for v in rng.integers(0, 3, 5))
        dists = tuple(float(v) for v in rng.uniform(0, sc.robot.ir_range, 5))
        s = enc.encode(obs(kinds, dists, goal=tuple(rng.uniform(0, 3, 2))), {})
        out.append((s, int(rng.integers(4)), [-0.1, 0.0, -5.0, 2.0][k % 4], s, k % 4 >= 2))
    for k in range(n - 1):  # chain them: each next state the state of the one after
        s, a, r, _, term = out[k]
        out[k] = (s, a, r, out[k + 1][0], term)
    return out


@pytest.mark.parametrize("schedule", ["constant", "visits"])
def test_the_q_service_and_a_robots_replica_do_the_same_arithmetic(schedule):
    sc = scenario(alpha_schedule=schedule)
    service, learner = QService(sc), Learner.for_robot(sc, 0)
    batch = transitions(sc)
    for t in batch:
        learner.q.update(learner.replica, t, learner.step_size, sc.learning.gamma, learner.visits)
    assert service.apply(Update.of(0, 1, 0, 0, tuple(batch))) is None
    assert np.array_equal(service.tables[SHARED_TABLE], learner.replica)
    # The robots follow the service by its deltas: the rows changed, with their values.
    learner2 = Learner.for_robot(sc, 0)
    (delta,) = service.take_deltas()
    assert learner2.check_delta(delta) is None and learner2.apply_delta(delta)
    assert np.array_equal(learner2.replica, service.tables[SHARED_TABLE])


def test_td_deltas_go_into_every_row_of_the_state():
    sc = scenario(merge="td_delta", alpha_schedule="constant")
    service = QService(sc)
    s = make_encoder(sc).encode(obs(), {})
    upd = Update.of(0, 1, 0, 0, ((s, 2, -0.1, s, False),), (-0.04,))
    assert service.apply(upd) is None
    assert service.q.values(service.tables[SHARED_TABLE], s)[2] == pytest.approx(-0.04)
    assert len(service.take_deltas()[0].actions) == 41


def test_a_state_beyond_the_encoders_is_refused_and_counted():
    sc = scenario()
    service = QService(sc)
    n = make_encoder(sc).n_states
    why = service.apply(Update.of(1, 1, 0, 0, ((n, 0, 0.0, 0, False),)))
    assert why == f"state {n} outside [0, {n})"
    assert service.robots[1].rejected == 1


@pytest.mark.parametrize(
    ("learning", "robot", "field"),
    [
        ({"tilings": 0}, {}, "learning.tilings"),
        ({"tile_bins": 9}, {}, "learning.tile_bins"),
        ({}, {"sensor_angles_deg": list(range(-90, 91, 15))}, "learning.encoder"),
    ],
)
def test_bad_tilings_are_refused_by_name(learning, robot, field):
    base = load_scenario(SCENARIOS / "crossing3.toml")
    with pytest.raises(ConfigError, match=field):
        base.replace(learning={"encoder": "tiles", **learning}, robot=robot)
