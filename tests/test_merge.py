"""The Q service core: exactly-once merging, counters, staleness, lockstep ordering, checkpoints."""

import numpy as np
import pytest

from qserver import store
from qserver.merge import LockstepMerger, QService, SeqTracker
from swarm.config import ConfigError, scenario_from_dict
from swarm.protocol import SHARED_TABLE, Update

ROBOTS = [{"start": [1, 1], "goal": [3, 3]}, {"start": [3, 1], "goal": [1, 3]}]


def service(sharing="shared"):
    s = scenario_from_dict(
        {"name": "t", "robots": ROBOTS, "learning": {"sharing": sharing}}, source="test"
    )
    return QService(s)


def test_seq_tracker_watermark_and_gaps():
    t = SeqTracker()
    for seq in (1, 2, 4):
        t.add(seq)
    assert t.watermark == 2 and t.seen(4) and not t.seen(3)
    t.add(3)
    assert t.watermark == 4 and not t.above


def test_apply_is_exactly_once_and_counted():
    q = service()
    u = Update.of(0, 1, 5, 0, ((0, 1, -0.1, 2, False), (2, 0, 2.0, 3, True)))
    assert q.apply(u) is None
    assert q.apply(u) is None  # a resend: dropped as a duplicate
    table = q.tables[SHARED_TABLE]
    assert table[0, 1] == pytest.approx(-0.04) and table[2, 0] == pytest.approx(0.8)
    c = q.robots[0]
    assert (c.updates_received, c.updates_applied, c.duplicates) == (4, 2, 2)
    assert q.totals()["version"] == 1 and q.totals()["nonzero_entries"] == 2


def test_bad_batches_are_rejected_whole_and_the_table_is_untouched():
    q = service()
    before = q.tables[SHARED_TABLE].copy()
    for bad, why in [
        (Update.of(9, 1, 0, 0, ((0, 0, 0.0, 1, False),)), "robot id 9"),
        (Update.of(0, 1, 0, 0, ((0, 0, 0.0, 1, False), (40, 0, 0.0, 1, False))), "state 40"),
        (Update.of(0, 1, 0, 0, ((0, 0, 99.0, 1, False),)), "reward 99"),
        (Update.of(0, 0, 0, 0, ((0, 0, 0.0, 1, False),)), "sequence number 0"),
        (Update(0, 1, 0, 0, (0,), (0, 1), (0.0,), (1,), (False,)), "columns of [1, 2] values"),
    ]:
        assert why in q.apply(bad)
    assert np.array_equal(q.tables[SHARED_TABLE], before)
    assert q.rejected_messages == 5 and q.totals()["updates_applied"] == 0


def test_rewards_the_scenario_never_gives_are_refused():
    """A reward within the bounds is still refused unless the learner could give it: a terminal
    transition carries the collision's or the target's reward, any other the step's or 0."""
    q = service()
    for transition, why in [
        ((0, 0, -1.0, 1, False), "reward -1 on a non-terminal"),
        ((0, 0, -5.0, 1, False), "reward -5 on a non-terminal"),  # a collision that goes on
        ((0, 0, -0.1, 1, True), "reward -0.1 on a terminal"),
        ((0, 0, 0.0, 1, True), "reward 0 on a terminal"),
    ]:
        assert why in q.apply(Update.of(0, 1, 0, 0, (transition,)))
    assert q.robots[0].rejected == 4 and q.totals()["updates_applied"] == 0
    for seq, transition in enumerate(
        [
            (0, 0, -5.0, 1, True),
            (0, 0, 2.0, 1, True),
            (0, 0, -0.1, 1, False),
            (0, 0, 0.0, 1, False),
        ],
        start=1,
    ):
        assert q.apply(Update.of(0, seq, 0, 0, (transition,))) is None


def test_a_sequence_number_no_honest_robot_sends_is_refused_and_counted():
    """An honest robot numbers no batch more than max_unacked past its last acknowledged one,
    so a forged 10**9 must not be applied (nor make the robot's real batches duplicates)."""
    q = service()
    window = q.scenario.learning.max_unacked
    t = ((0, 0, 0.0, 1, False),)
    assert "more than" in q.apply(Update.of(0, 10**9, 0, 0, t))
    assert "more than" in q.apply(Update.of(0, window + 1, 0, 0, t))
    assert q.apply(Update.of(0, window, 0, 0, t)) is None  # in the window: a gap below it
    assert q.apply(Update.of(0, 1, 0, 0, t)) is None and q.robots[0].duplicates == 0
    c = q.robots[0]
    assert (c.rejected, c.updates_applied, q.rejected_messages) == (2, 2, 2)


def test_staleness_counts_versions_applied_since_the_robot_acted():
    q = service()
    q.apply(Update.of(0, 1, 0, 0, ((0, 0, 0.0, 1, False),)))
    q.apply(
        Update.of(1, 1, 0, 0, ((0, 0, 0.0, 1, False),))
    )  # acted on version 0; one batch came first
    assert dict(q.robots[0].staleness) == {0: 1} and dict(q.robots[1].staleness) == {1: 1}


def test_deltas_carry_changed_entries_and_acks():
    q = service()
    q.apply(Update.of(1, 1, 0, 0, ((3, 2, 2.0, 4, True),)))
    (d,) = q.take_deltas()
    assert (d.base_version, d.version, d.entries, d.acks) == (
        0,
        1,
        ((3, 2, pytest.approx(0.8)),),
        ((1, 1),),
    )
    (d2,) = q.take_deltas()
    assert d2.entries == () and d2.base_version == d2.version == 1
    assert d2.acks == ()  # only acknowledgements that moved: robot 1's is unchanged
    q.apply(Update.of(0, 1, 1, 1, ((3, 2, 2.0, 4, True),)))
    (d3,) = q.take_deltas()
    assert d3.acks == ((0, 1),) and q.snapshot(SHARED_TABLE).acks == ((0, 1), (1, 1))


def test_independent_tables_do_not_share():
    q = service("independent")
    q.apply(Update.of(0, 1, 0, 0, ((0, 0, 2.0, 1, True),)))
    assert q.tables[0][0, 0] == pytest.approx(0.8) and q.tables[1][0, 0] == 0.0
    deltas = {d.table: d for d in q.take_deltas()}
    assert deltas[0].acks == ((0, 1),) and deltas[1].acks == ()


def test_lockstep_merges_a_tick_in_robot_id_order_once_complete():
    q = service()
    m = LockstepMerger(q, timeout_s=1.0)
    m.on_tick(0, [0, 1], now=0.0)
    # robot 1 arrives first, but robot 0's update must be applied first
    m.on_update(Update.of(1, 1, 0, 0, ((0, 0, -0.1, 0, False),)))
    assert m.merge_next(0.1) is None and q.totals()["version"] == 0
    m.on_update(Update.of(0, 1, 0, 0, ((0, 0, -0.1, 0, False),)))
    assert m.merge_next(0.2) == 0 and q.merged_tick == 0
    # robot 0 first: -0.04; then robot 1 on top (max of row 0 is now 0): -0.04 + 0.4 * (-0.1 + 0.04)
    assert q.tables[SHARED_TABLE][0, 0] == pytest.approx(-0.064)
    assert dict(q.robots[1].staleness) == {1: 1}


def test_lockstep_deadline_and_lost_robots():
    q = service()
    m = LockstepMerger(q, timeout_s=1.0)
    m.on_tick(0, [0, 1], now=0.0)
    m.on_update(Update.of(0, 0, 0, 0, ()))
    assert m.merge_next(0.5) is None
    assert m.merge_next(1.5) == 0 and m.incomplete_ticks == 1
    m.on_tick(1, [0, 1], now=1.5)
    m.on_update(Update.of(0, 0, 1, 0, ()))
    m.on_robot_lost(1)
    assert m.merge_next(1.6) == 1
    m.on_update(Update.of(1, 1, 0, 0, ((0, 0, 0.0, 1, False),)))  # a late batch is applied at once
    assert m.late_batches == 1 and q.totals()["updates_applied"] == 1


def test_batches_before_the_first_tick_heard_are_merged_in_their_own_tick():
    """The Q service's subscription may reach the world after its first Tick went out."""
    q = service()
    m = LockstepMerger(q, timeout_s=1.0)
    m.on_update(Update.of(1, 1, 0, 0, ((0, 0, -0.1, 0, False),)))
    m.on_update(Update.of(0, 1, 0, 0, ((0, 0, -0.1, 0, False),)))
    assert q.totals()["version"] == 0  # held, not applied out of order
    m.on_tick(1, [0, 1], now=0.0)
    assert m.merge_next(0.0) == 0 and q.merged_tick == 0 and m.late_batches == 0
    assert q.tables[SHARED_TABLE][0, 0] == pytest.approx(-0.064)  # robot 0 first, as in a tick
    assert m.merge_next(0.0) is None  # tick 1 waits for its batches


def test_checkpoint_round_trip_and_damage_is_refused(tmp_path):
    q = service()
    q.apply(Update.of(0, 1, 0, 0, ((1, 1, 2.0, 1, True),)))
    q.apply(Update.of(0, 3, 0, 0, ((1, 1, 2.0, 1, True),)))
    path = tmp_path / "q.npz"
    store.save(q, path)
    fresh = service()
    store.load(fresh, path, resume=True)
    assert np.array_equal(fresh.tables[SHARED_TABLE], q.tables[SHARED_TABLE])
    assert fresh.versions == q.versions
    assert fresh.seqs[0].watermark == 1 and fresh.seqs[0].seen(3) and not fresh.seqs[0].seen(2)
    store.load(fresh := service(), path, resume=False)
    assert fresh.seqs == {}
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(store.CheckpointError, match="damaged"):
        store.load(service(), path, resume=True)
    with pytest.raises(store.CheckpointError, match="holds tables"):
        store.save(service("independent"), tmp_path / "i.npz")
        store.load(service(), tmp_path / "i.npz", resume=True)


def test_forged_tick_announcements_are_refused():
    m = LockstepMerger(service(), timeout_s=1.0)
    assert m.check_tick(0, [0, 1], n_robots=2) is None
    m.on_tick(0, [0, 1], now=0.0)
    assert "outside [0, 2)" in m.check_tick(1, [0, 5], n_robots=2)
    assert "not within 1000 ticks" in m.check_tick(10**9, [0], n_robots=2)
    assert "not within" in m.check_tick(-3, [0], n_robots=2)


def service_with(**learning):
    s = scenario_from_dict({"name": "t", "robots": ROBOTS, "learning": learning}, source="test")
    return QService(s)


def test_td_delta_merge_adds_what_robots_computed_on_their_replicas():
    q = service_with(merge="td_delta")
    q.tables[SHARED_TABLE][0, 1] = 1.0
    # robot 0 computed its delta on a stale replica; the server adds it as it is (Hogwild-like)
    assert q.apply(Update.of(0, 1, 0, 0, ((0, 1, -0.1, 2, False),), (0.3,))) is None
    assert q.tables[SHARED_TABLE][0, 1] == pytest.approx(1.3)
    assert "1 TD deltas for 2" in q.apply(
        Update.of(1, 1, 0, 0, ((0, 1, 0.0, 2, False),) * 2, (0.1,))
    )
    assert "beyond the largest possible" in q.apply(
        Update.of(1, 1, 0, 0, ((0, 1, 0.0, 2, False),), (99.0,))
    )
    assert "TD deltas with merge = 'q_learning'" in service().apply(
        Update.of(0, 1, 0, 0, ((0, 1, 0.0, 2, False),), (0.1,))
    )


def test_learner_sends_the_td_delta_of_its_replica():
    from robots.learner import Learner
    from swarm.protocol import Obs, Status

    s = scenario_from_dict(
        {"name": "t", "robots": ROBOTS, "learning": {"merge": "td_delta"}}, source="test"
    )
    lrn = Learner(s, 0, np.random.default_rng(0))
    o = Obs(0, 0, 0, 1.0, 1.0, 0.0, 0.5, 3.0, 3.0, (0,) * 5, (0.5,) * 5, ())
    cmd, _ = lrn.step(o, {})
    lrn.replica[0, cmd.action] = 0.5
    lrn.step(
        Obs(1, 0, int(Status.COLLISION), 1.0, 1.0, 0.0, 0.5, 3.0, 3.0, (0,) * 5, (0.5,) * 5, ()), {}
    )
    upd = lrn.outgoing(1, lockstep=True)
    assert upd.deltas == (pytest.approx(0.4 * (-5.0 - 0.5)),)  # terminal: no bootstrap


def test_average_merge_learns_apart_then_averages_into_the_shared_table():
    q = service_with(merge="average", average_ticks=2)
    q.apply(Update.of(0, 1, 0, 0, ((0, 0, 2.0, 1, True),)))  # robot 0's own table: 0.8
    q.apply(Update.of(1, 1, 0, 0, ((1, 1, -5.0, 1, True),)))  # robot 1's own table: -2
    assert q.tables[SHARED_TABLE][0, 0] == 0.0 and q.tables[0][0, 0] == pytest.approx(0.8)
    (d,) = q.take_deltas()
    assert d.table == SHARED_TABLE and d.entries == () and d.acks == ((0, 1), (1, 1))
    assert not q.due_average(0) and q.due_average(1)
    q.average()
    for t in (SHARED_TABLE, 0, 1):
        assert q.tables[t][0, 0] == pytest.approx(0.4) and q.tables[t][1, 1] == pytest.approx(-1.0)
    (d,) = q.take_deltas()
    assert len(d.entries) == q.n_states * 4 and d.version == 1
    q.apply(
        Update.of(0, 2, 0, 0, ((0, 0, 0.0, 0, False),))
    )  # acted on version 0: one averaging missed
    assert dict(q.robots[0].staleness) == {0: 1, 1: 1}


def test_lockstep_merger_averages_on_schedule():
    q = service_with(merge="average", average_ticks=2)
    m = LockstepMerger(q, timeout_s=1.0)
    for t in range(4):
        m.on_tick(t, [0], now=0.0)
        m.on_update(Update.of(0, t + 1, t, 0, ((0, 0, 2.0, 1, True),)))
        assert m.merge_next(0.0) == t
    assert q.versions[SHARED_TABLE] == 2  # after ticks 1 and 3


def test_average_and_td_delta_need_sharing_and_local_updates():
    with pytest.raises(
        ConfigError, match=r"learning\.merge: expected .q_learning. with independent"
    ):
        scenario_from_dict(
            {
                "name": "t",
                "robots": ROBOTS,
                "learning": {"merge": "average", "sharing": "independent"},
            },
            source="t",
        )
    with pytest.raises(ConfigError, match=r"learning\.local_updates: expected true"):
        scenario_from_dict(
            {
                "name": "t",
                "robots": ROBOTS,
                "learning": {"merge": "average", "local_updates": False},
            },
            source="t",
        )


def test_a_batch_no_announcement_can_reach_is_not_held_forever():
    """A forged observation's tick must not park a robot's batch (and its acks) for good."""
    from qserver.merge import MAX_TICK_GAP

    q = service()
    m = LockstepMerger(q, timeout_s=1.0)
    m.on_tick(0, [0, 1], now=0.0)
    m.on_update(Update.of(0, 1, MAX_TICK_GAP + 1, 0, ((0, 0, 0.0, 1, False),)))
    assert m.early_batches == 1 and q.acks() == ((0, 1),)
    m.on_update(Update.of(1, 1, 5, 0, ((0, 0, 0.0, 1, False),)))  # held: tick 5 may come
    m.on_update(Update.of(0, 1, 7, 0, ((0, 0, 0.0, 1, False),)))  # a resend, held as well
    assert q.acks() == ((0, 1),)
    m.apply_held()  # at exit: ticks 5 and 7 were never announced
    assert q.acks() == ((0, 1), (1, 1)) and m.early_batches == 3 and not m.pending
    assert q.totals()["duplicates"] == 1 and q.totals()["updates_applied"] == 2
