"""Which observations may follow the last one a robot acted on (robots/order.py), by hand."""

from robots.order import RESYNC, ObsOrder


def test_the_first_observation_and_one_after_a_lost_world_are_taken_as_they_come():
    order = ObsOrder(max_ticks=10)
    assert order.refuse(7, 1000) is None
    order.acted(7, 1000)
    order.forget()
    assert order.refuse(0, 0) is None  # a restarted world counts from 0 again


def test_ticks_and_episodes_go_forward_within_what_an_episode_allows():
    order = ObsOrder(max_ticks=10)  # an episode: at most 11 ticks, its reset included
    order.acted(3, 100)
    assert order.refuse(3, 101) is None and order.refuse(3, 111) is None
    assert order.refuse(4, 101) is None  # the next episode, a tick later
    assert order.refuse(5, 112) is None  # a robot that sat out an episode
    assert "episode 2 after episode 3" in order.refuse(2, 101)
    assert "tick 99 after tick 100" in order.refuse(3, 99)
    assert "more than an episode" in order.refuse(3, 112)
    assert "5 episodes in 1 ticks" in order.refuse(8, 101)  # the fuzzer's episode jump
    assert "more than 2 episodes" in order.refuse(4, 100 + 2 * 11 + 1)
    assert "more than an episode" in order.refuse(3, 100 + 10**6)  # a tick 10**6 ahead


def test_refused_observations_that_follow_each_other_are_the_world_gone_on():
    """A robot away for longer than an episode (paused) follows the world again after RESYNC
    observations in a row, each after the one before; scattered forgeries never get there."""
    assert RESYNC == 3
    order = ObsOrder(max_ticks=10)
    order.acted(3, 100)
    assert order.refuse(9, 5000) and order.refuse(9, 5001)  # one after the other: 2 of 3
    assert order.refuse(3, 10**6)  # a forgery breaks the run
    assert order.refuse(9, 5003) and order.refuse(9, 5004)  # a new run: 2 of 3
    assert order.refuse(9, 5005) is None  # the third: the world went on; follow it
    order.acted(9, 5005)
    assert order.refuse(9, 5006) is None
    assert order.refuse(9, 5005) is None  # the same tick again: the node drops it, uncounted
