"""Q-learning arithmetic, rewards, epsilon-greedy and the action kinematics, against hand values."""

import math

import numpy as np
import pytest

from robots.learner import Learner
from swarm.config import ConfigError, scenario_from_dict
from swarm.protocol import NO_ACTION, Action, Delta, Obs, Status
from swarm.qlearning import (
    StepSize,
    check_transition,
    check_transitions,
    q_update,
    q_update_rows,
)

SCENARIO = scenario_from_dict(
    {"name": "t", "robots": [{"start": [1, 1], "goal": [3, 1]}]}, source="test"
)


def test_q_update_matches_hand_computation():
    q = np.zeros((4, 4))
    q[2] = [0.0, 1.0, 0.5, -1.0]
    # Q(0,1) = 0 + 0.4 * (-0.1 + 0.9 * 1.0 - 0) = 0.32
    assert q_update(q, (0, 1, -0.1, 2, False), 0.4, 0.9) == pytest.approx(0.32)
    # again: 0.32 + 0.4 * (-0.1 + 0.9 - 0.32) = 0.512
    assert q_update(q, (0, 1, -0.1, 2, False), 0.4, 0.9) == pytest.approx(0.512)
    # terminal: no bootstrap: 0 + 0.4 * (-5 - 0) = -2
    assert q_update(q, (3, 0, -5.0, 2, True), 0.4, 0.9) == pytest.approx(-2.0)
    assert q[3, 0] == pytest.approx(-2.0) and q[0, 1] == pytest.approx(0.512)


def test_transition_checks():
    assert check_transition((0, 0, 2.0, 31, True), (32, 4), (-5, 2)) is None
    assert "state 32" in check_transition((32, 0, 0.0, 1, False), (32, 4), (-5, 2))
    assert "next state -1" in check_transition((0, 0, 0.0, -1, False), (32, 4), (-5, 2))
    assert "action 4" in check_transition((0, 4, 0.0, 1, False), (32, 4), (-5, 2))
    assert "reward 7" in check_transition((0, 0, 7.0, 1, False), (32, 4), (-5, 2))


def obs(tick, x, status=Status.RUNNING, kinds=(0, 0, 0, 0, 0), episode=0, heading=0.0):
    return Obs(tick, episode, int(status), x, 1.0, heading, 0.5, 3.0, 1.0, kinds, (0.5,) * 5, ())


def test_rewards_follow_the_paper():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(0))
    assert lrn.reward(Status.REACHED, 0.0, 1.0) == 2.0
    assert lrn.reward(Status.COLLISION, 0.5, 1.0) == -5.0
    assert lrn.reward(Status.RUNNING, 1.1, 1.0) == pytest.approx(-0.1)
    assert lrn.reward(Status.RUNNING, 0.9, 1.0) == 0.0


def test_step_produces_transitions_with_the_papers_state_bits():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(0))
    cmd, t = lrn.step(obs(0, 1.0), {})
    assert t is None and cmd.action != NO_ACTION
    cmd2, t = lrn.step(
        obs(1, 0.9, kinds=(1, 0, 2, 0, 0)), {}
    )  # moved away; sectors 0 and 2 occupied
    assert t == (0, cmd.action, pytest.approx(-0.1), 0b00101, False)
    _, t = lrn.step(obs(2, 1.0, status=Status.COLLISION), {})
    assert t == (0b00101, cmd2.action, -5.0, 0, True)
    assert lrn.stats.collisions == 1 and lrn.stats.episodes == 1
    # the next episode starts fresh: no transition spans episodes
    _, t = lrn.step(obs(3, 1.0, episode=1), {})
    assert t is None and lrn.stats.episodes == 2


def test_local_update_is_applied_to_the_replica_and_deltas_overwrite():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(0))
    cmd, _ = lrn.step(obs(0, 1.0), {})
    lrn.step(obs(1, 3.0, status=Status.REACHED), {})
    assert lrn.replica[0, cmd.action] == pytest.approx(0.4 * 2.0)
    assert lrn.apply_delta(Delta.of(-1, 0, 3, 1, ((0, cmd.action, 1.5),), ()))
    assert lrn.replica[0, cmd.action] == 1.5 and lrn.version == 3 and lrn.merged_tick == 1
    assert not lrn.apply_delta(
        Delta.of(-1, 5, 6, 2, (), ())
    )  # a gap: the robot must pull the table


def test_epsilon_greedy_explores_at_the_configured_rate():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(1))
    lrn.replica[0] = [0.0, 0.0, 1.0, 0.0]
    picks = [lrn.choose(0) for _ in range(8000)]
    assert lrn.stats.explored / 8000 == pytest.approx(0.125, abs=0.015)
    assert picks.count(2) / 8000 == pytest.approx(0.875 + 0.125 / 4, abs=0.015)


def test_epsilon_decays_linearly_over_the_robots_episodes():
    scenario = SCENARIO.replace(learning={"epsilon_decay_episodes": 4, "epsilon_final": 0.025})
    lrn = Learner(scenario, 0, np.random.default_rng(0))
    seen = []
    for episode in range(6):
        lrn.step(obs(2 * episode, 1.0, episode=episode), {})  # the episode starts: counted
        seen.append(lrn.epsilon)
        lrn.step(obs(2 * episode + 1, 1.0, status=Status.TIMEOUT, episode=episode), {})
    assert seen == pytest.approx([0.125, 0.1, 0.075, 0.05, 0.025, 0.025])
    assert Learner(SCENARIO, 0, np.random.default_rng(0)).epsilon == 0.125  # the paper: constant


def test_free_space_forward_takes_ignore_where_nothing_is_sensed():
    scenario = SCENARIO.replace(learning={"free_space": "forward", "epsilon": 1.0})
    lrn = Learner(scenario, 0, np.random.default_rng(0))
    lrn.replica[0] = [0.0, 0.0, 1.0, 0.0]  # the table would turn left
    free = [lrn.step(obs(t, 1.0, episode=t), {})[0].action for t in range(50)]
    assert free == [int(Action.IGNORE)] * 50 and lrn.stats.explored == 0
    ref = Learner(SCENARIO.replace(learning={"epsilon": 1.0}), 0, np.random.default_rng(0))
    for t in range(50):
        ref.step(obs(t, 1.0, episode=t), {})
    # Where something is sensed the learner explores, and exactly as it would when learning
    # everywhere: forward overrides the pick but draws the same random numbers.
    sensed = [
        [
            r.step(obs(t, 1.0, kinds=(0, 0, 2, 0, 0), episode=t), {})[0].action
            for t in range(50, 150)
        ]
        for r in (lrn, ref)
    ]
    assert sensed[0] == sensed[1] and set(sensed[0]) == {0, 1, 2, 3}


def test_actions_move_as_documented():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(0))
    o = obs(0, 1.0, heading=math.pi / 2)  # facing +y, goal along +x
    rate = math.radians(SCENARIO.robot.max_turn_rate_deg_s)
    assert lrn.motion(o, o, Action.IGNORE, {}) == (0.5, pytest.approx(-rate))
    assert lrn.motion(o, o, Action.FOLLOW, {}) == (0.25, pytest.approx(-rate))
    assert lrn.motion(o, o, Action.TURN_L, {}) == (0.25, pytest.approx(math.pi))
    assert lrn.motion(o, o, Action.TURN_R, {}) == (0.25, pytest.approx(-math.pi))
    facing = obs(0, 1.0, heading=0.0)
    assert lrn.motion(facing, facing, Action.IGNORE, {}) == (0.5, 0.0)


def test_observations_that_cannot_come_from_this_world_are_named():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(0))
    assert lrn.check(obs(0, 1.0)) is None
    bad_len = Obs(0, 0, 0, 1.0, 1.0, 0.0, 0.0, 3.0, 1.0, (0,) * 7, (0.5,) * 7, ())
    assert "7 IR kinds" in lrn.check(bad_len)
    assert "IR kinds" in lrn.check(obs(0, 1.0, kinds=(0, 9, 0, 0, 0)))
    assert "status 4" in lrn.check(obs(0, 1.0, status=Status.FAILED))


def test_deltas_that_cannot_come_from_the_q_service_are_named():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(0))
    low, high = lrn.value_bounds  # rewards -5 .. 2, gamma 0.9
    assert (low, high) == pytest.approx((-50.0, 20.0))
    assert lrn.check_delta(Delta.of(-1, 0, 1, 0, ((0, 1, high),), ())) is None
    assert "outside the 32 x 4" in lrn.check_delta(Delta.of(-1, 0, 1, 0, ((32, 0, 0.0),), ()))
    assert "outside the 32 x 4" in lrn.check_delta(Delta.of(-1, 0, 1, 0, ((0, 4, 0.0),), ()))
    assert "value 21" in lrn.check_delta(Delta.of(-1, 0, 1, 0, ((0, 0, 21.0),), ()))
    assert "value nan" in lrn.check_delta(
        Delta.of(-1, 0, 1, 0, ((0, 0, 1.0), (1, 0, math.nan)), ())
    )
    assert "base version 5" in lrn.check_delta(Delta.of(-1, 5, 1, 0, (), ()))


def test_the_merge_arithmetic_of_a_batch_is_that_of_each_transition_in_turn():
    """The Q service's batch loop and checks give what q_update and check_transition give one
    transition at a time: the same float64 values, bit for bit, and the first fault's reason."""
    rng = np.random.default_rng(5)
    n = 12
    batch = tuple(
        (int(rng.integers(n)), int(rng.integers(4)), float(rng.choice([2.0, -0.1, -5.0, 0.0])),
         int(rng.integers(n)), bool(rng.random() < 0.2))
        for _ in range(500)
    )  # fmt: skip
    one = [[0.0] * 4 for _ in range(n)]
    for t in batch:
        q_update(one, t, 0.4, 0.9)
    rows = [[0.0] * 4 for _ in range(n)]
    q_update_rows(rows, batch, StepSize(0.4), 0.9)
    assert rows == one
    columns = tuple(zip(*batch, strict=True))
    assert check_transitions(columns, (n, 4), (-5, 2)) is None
    assert check_transitions(((),) * 5, (n, 4), (-5, 2)) is None
    for bad in ((n, 0, 0.0, 1, False), (0, 4, 0.0, 1, False), (0, 0, 7.0, 1, False)):
        faulty = (*batch[:100], bad, *batch[100:], (0, 0, -9.0, 1, False))
        faulty_columns = tuple(zip(*faulty, strict=True))
        assert check_transitions(faulty_columns, (n, 4), (-5, 2)) == check_transition(
            bad, (n, 4), (-5, 2)
        )


class _Scripted:
    """A generator whose integers() returns the given lates, in turn."""

    def __init__(self, lates: list[int]) -> None:
        self.lates = iter(lates)

    def integers(self, low: int, high: int) -> int:
        late = next(self.lates)
        assert low <= late < high
        return late


def test_jittered_merges_arrive_late_and_in_order():
    """Merged tick m arrives at m + 1 + delay + late(m), but never before merged tick m - 1."""
    scenario = SCENARIO.replace(learning={"sync_jitter_ticks": 3})
    lrn = Learner(
        scenario, 0, np.random.default_rng(0), jitter_rng=_Scripted([2, 0, 0, 3] + [0] * 9)
    )
    # Arrivals: m=0 at 3, m=1 at 2 -> 3, m=2 at 3, m=3 at 7, m=4..6 at 5..7 -> 7, m=7 at 8.
    assert [lrn.needed_tick(t) for t in range(9)] == [-1, -1, -1, 2, 2, 2, 2, 6, 7]
    assert lrn.needed_tick(8) == 7  # asking again draws nothing


def test_jitter_keeps_the_needed_tick_within_delay_and_delay_plus_jitter():
    scenario = SCENARIO.replace(learning={"sync_delay_ticks": 2, "sync_jitter_ticks": 4})
    lrn = Learner(scenario, 0, np.random.default_rng(0))
    needed = [lrn.needed_tick(t) for t in range(300)]
    assert needed == sorted(needed)
    lags = [t - 1 - n for t, n in enumerate(needed) if t > 10]
    assert min(lags) >= 2 and max(lags) <= 2 + 4 and len(set(lags)) > 2


def test_act_applies_the_due_deltas_and_pulls_the_table_after_a_missed_version():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(0))  # lockstep: acts at t on tick t-1's merge
    pulls = []
    assert lrn.receive(Delta.of(-1, 0, 1, 0, ((0, 1, 0.5),), ())) is None
    assert lrn.receive(Delta.of(-1, 1, 2, 1, ((0, 2, 0.7),), ())) is None
    cmd, update = lrn.act(obs(1, 1.0), {}, lambda: pulls.append(1))
    assert lrn.version == 1 and lrn.replica[0, 1] == 0.5 and lrn.replica[0, 2] == 0.0
    assert pulls == [] and cmd.tick == 1 and update.seq == 0  # the tick closes, empty
    lrn.receive(Delta.of(-1, 5, 6, 2, (), ()))  # versions 2..5 never came
    _, update = lrn.act(obs(3, 0.9), {}, lambda: pulls.append(1))
    assert pulls == [1] and lrn.version == 2
    assert update.seq == 1 and update.states == (0,)  # the first transition, numbered


def test_receive_takes_acknowledgements_and_refuses_what_cannot_be_a_delta():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(0))
    lrn.step(obs(0, 1.0), {})
    lrn.step(obs(1, 0.9), {})
    assert lrn.outgoing(1, lockstep=True).seq == 1
    assert "outside the 32 x 4" in lrn.receive(Delta.of(-1, 0, 1, 0, ((32, 0, 0.0),), ((0, 1),)))
    assert lrn.stats.rejected == 1 and lrn.pending == [] and lrn.outbox.acked == 0
    assert lrn.receive(Delta.of(-1, 0, 1, 0, (), ((1, 4), (0, 1)))) is None
    assert lrn.outbox.acked == 1 and len(lrn.pending) == 1


def test_a_batch_lost_to_an_injected_fault_is_counted_and_takes_no_number():
    lrn = Learner(SCENARIO, 0, np.random.default_rng(0))
    asked = []

    def lose() -> bool:
        asked.append(1)
        return True

    _, update = lrn.act(obs(0, 1.0), {}, lambda: None, lose)  # no transition yet: not asked
    assert asked == [] and update.seq == 0
    _, update = lrn.act(obs(1, 0.9), {}, lambda: None, lose)
    assert asked == [1] and update.seq == 0 and update.states == ()  # lockstep: still closes
    assert lrn.stats.updates_sent == 1 and lrn.stats.updates_dropped == 1
    _, update = lrn.act(obs(2, 1.0), {}, lambda: None)
    assert update.seq == 1 and lrn.outbox.seq == 1


def test_initial_values_start_every_table_and_keep_the_first_column_until_it_does_worse():
    from qserver.merge import QService

    s = SCENARIO.replace(learning={"initial_q": -1.0, "epsilon": 0.0})  # greedy choices
    service, lrn = QService(s), Learner(s, 0, np.random.default_rng(0))
    assert np.all(service.tables[-1] == -1.0) and np.all(lrn.replica == -1.0)
    assert np.all(QService(SCENARIO).tables[-1] == 0.0)  # the paper: zeros
    # A step of no progress: -1 + 0.4 * (0 + 0.9 * -1 - -1) = -0.96, above the untried -1.
    assert q_update(lrn.replica, (0, 0, 0.0, 1, False), 0.4, 0.9) == pytest.approx(-0.96)
    assert lrn.choose(0) == 0
    # Moving away for ever is worth exactly -1 (-0.1 + 0.9 * -1): no reason to leave it.
    assert q_update(lrn.replica, (2, 0, -0.1, 1, False), 0.4, 0.9) == pytest.approx(-1.0)
    # A collision: -1 + 0.4 * (-5 + 1) = -2.6, and the untried columns win.
    q_update(lrn.replica, (3, 0, -5.0, 1, True), 0.4, 0.9)
    assert lrn.replica[3, 0] == pytest.approx(-2.6) and lrn.choose(3) == 1
    with pytest.raises(ConfigError, match=r"learning.initial_q: expected a value in \[-50, 20\]"):
        SCENARIO.replace(learning={"initial_q": -51.0})
