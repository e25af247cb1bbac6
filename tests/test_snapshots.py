"""Greedy learning curves of `swarm up --eval-every`: where the Q service copies its tables
(episode boundaries, from untrusted Tick and Episode messages), the files it writes, and that a
lockstep run's snapshots and curve are those of the in-process runner."""

import csv
import json
import queue

import numpy as np
import pytest
import zenoh

from cli.main import main as swarm_main
from lab import checkpoints
from lab.inprocess import run_lockstep
from launch import curve
from qserver import snapshots, store
from qserver.merge import LockstepMerger, QService
from qserver.snapshots import Boundaries
from swarm.codec import decode, encode
from swarm.config import load_scenario, scenario_from_dict
from swarm.keys import Keys
from swarm.protocol import SHARED_TABLE, Episode, QStats, Tick, Update
from tests.helpers import CROSSING, free_endpoint, observer, read_json

ROBOTS = [{"start": [1, 1], "goal": [3, 3]}, {"start": [3, 1], "goal": [1, 3]}]


def episode(k, tick, reached=2, ticks=10):
    return Episode(k, tick, ticks, reached, 0, 0, 0)


def heard(b, *ticks):
    """Announce (tick, episode) pairs; the episodes `cross` is given, in order."""
    return [b.heard(t, e).episode for t, e in ticks]


# --- where the boundaries are ----------------------------------------------------------------


def test_boundaries_every_k_episodes_from_the_ticks_and_the_last_from_the_episode_message():
    b = Boundaries(2, n_robots=2, max_ticks=100)
    crossed = []
    # Episodes 0..4 of three ticks each, as the world numbers them (ticks count on across).
    for tick in range(15):
        e = b.heard(tick, tick // 3).episode
        crossed.append(b.cross(e))
    assert [(t, c) for t, c in enumerate(crossed) if c is not None] == [(0, 0), (6, 2), (12, 4)]
    assert b.final() is None  # no Episode message: the run may have stopped mid-episode
    assert b.on_episode(episode(4, 14)) is None
    assert b.final() == 5  # after the last episode, due or not
    b.cross(4)
    assert b.final() == 5


def test_a_service_that_comes_in_mid_run_copies_from_the_next_boundary():
    b = Boundaries(1, n_robots=2, max_ticks=100)
    assert b.cross(b.heard(40, 7).episode) is None  # where in episode 7 is unknown
    assert b.cross(b.heard(41, 7).episode) is None
    assert b.cross(b.heard(42, 8).episode) == 8


def test_ticks_that_cannot_follow_say_nothing_of_episodes():
    b = Boundaries(1, n_robots=2, max_ticks=100)
    assert heard(b, (10, 2), (11, 1), (12, 5), (2000, 3), (10, 3), (10, 2), (13, 3)) == [
        2,
        None,  # the episode went back (a restarted world counts anew)
        None,  # three episodes in one tick
        None,  # a tick too far ahead
        None,  # tick 10 again, of another episode
        None,  # tick 10 again, as it was: not counted
        3,
    ]
    assert b.ignored_ticks == 4 and b.latest == (13, 3)


@pytest.mark.parametrize(
    ("msg", "why"),
    [
        (Episode(3, 20, 10, 2, 1, 0, 0), "3 robot outcomes, of 2 robots"),
        (Episode(3, 20, 101, 2, 0, 0, 0), "101 ticks, beyond episode.max_ticks 100"),
        (episode(2, 15), "episode 2 repeated"),
        (episode(4, 21), "ahead of the world's tick 20 of episode 3"),  # a tick not announced
        (episode(4, 20), "ahead of the world's tick 20 of episode 3"),  # an episode not begun
        (episode(9, 10**9), "ahead of the world's tick 20"),
        (episode(3, 18), "episode 3 ended at tick 18, yet tick 20 is of it"),
    ],
)
def test_episode_messages_that_cannot_be_true_are_refused(msg, why):
    b = Boundaries(1, n_robots=2, max_ticks=100)
    heard(b, (15, 2), (16, 3), (20, 3))
    assert b.on_episode(episode(2, 15)) is None  # a late but true one is taken
    refused = b.on_episode(msg)
    assert refused is not None and why in refused
    assert b.final() is None  # none of them stands for the end of the run


def test_an_episode_message_before_any_tick_is_refused():
    assert "before any tick" in Boundaries(1, 2, 100).on_episode(episode(0, 5))


def test_an_episode_a_later_tick_contradicts_is_refused_then_and_the_true_end_taken():
    b = Boundaries(1, n_robots=2, max_ticks=100)
    b.cross(b.heard(0, 0).episode)
    b.heard(1, 0)
    assert b.on_episode(episode(0, 1)) is None  # plausible: the latest tick, of its episode
    refuted = b.heard(2, 0)
    assert refuted.episode == 0 and "episode 0 did not end at tick 1" in refuted.refuted
    assert b.final() is None
    assert b.on_episode(episode(0, 2)) is None  # the true end is no repeat
    assert b.final() == 1


def test_snapshot_file_names():
    assert snapshots.file_name(6) == "episode-00006.npz"
    assert snapshots.file_name(123456) == "episode-123456.npz"
    for e in (0, 6, 99999, 123456):
        assert snapshots.episode_of(snapshots.file_name(e)) == e
    for name in ("episode-6.npz", "episode-000006.npz", "episode-00006.npz.tmp", "qtable.npz"):
        assert snapshots.episode_of(name) is None


def test_the_merge_calls_before_each_tick_of_a_known_episode_after_the_earlier_ticks():
    s = scenario_from_dict({"name": "t", "robots": ROBOTS}, source="test")
    q = QService(s)
    m = LockstepMerger(q, timeout_s=60.0)
    b = Boundaries(1, n_robots=2, max_ticks=100)
    seen, copied = [], []

    def before(tick, e):
        applied = q.totals()["updates_applied"]
        seen.append((tick, e, applied))
        if (boundary := b.cross(e)) is not None:
            copied.append((boundary, applied, q.tables[SHARED_TABLE].copy()))

    m.before_merge = before
    for tick, e in [(0, 0), (1, 0), (2, 1), (3, 1)]:
        m.on_tick(tick, [0, 1], 0.0, b.heard(tick, e).episode)
    m.on_tick(4, [0, 1], 0.0)  # an announcement without an episode: no call
    for tick in range(5):
        for robot in (1, 0):
            m.on_update(Update.of(robot, tick + 1, tick, 0, ((tick, robot, -0.1, 1, False),)))
    while m.merge_next(0.0) is not None:
        pass
    assert seen == [(0, 0, 0), (1, 0, 2), (2, 1, 4), (3, 1, 6)]
    assert [(e, n) for e, n, _ in copied] == [(0, 0), (1, 4)]
    assert not copied[0][2].any() and copied[1][2][1, 0] != 0 and copied[1][2][2, 0] == 0


@pytest.mark.parametrize("sharing", ["shared", "independent"])
def test_a_snapshot_file_loads_as_the_tables_of_its_boundary(tmp_path, sharing):
    scenario = load_scenario(CROSSING).replace(seed=1, learning={"sharing": sharing})
    run = run_lockstep(scenario, episodes=2)
    arrays = store.snapshot(run.service)
    arrays["episode"] = np.array(2)
    store.write(arrays, tmp_path / snapshots.file_name(2))
    loaded = curve.load(curve.greedy(scenario), tmp_path / snapshots.file_name(2), 2)
    assert loaded.episode == 2
    assert loaded.transitions == run.service.totals()["updates_applied"] > 0
    assert loaded.tables.keys() == run.service.tables.keys()
    assert all(np.array_equal(loaded.tables[t], v) for t, v in run.service.tables.items())
    assert len(loaded.tables) == (3 if sharing == "independent" else 1)


def test_the_curve_takes_the_final_checkpoint_only_for_a_last_episode_not_copied(tmp_path):
    scenario = load_scenario(CROSSING).replace(seed=1)
    run = run_lockstep(scenario, episodes=3, snapshot_every=2)
    (tmp_path / "snapshots").mkdir()
    for snap in run.snapshots[:2]:  # 0 and 2, as the Q service writes them
        run.service.tables[SHARED_TABLE][:] = snap.tables[SHARED_TABLE]
        store.save(run.service, tmp_path / "snapshots" / snapshots.file_name(snap.episode))
    store.save(run.service, tmp_path / "snapshots" / snapshots.file_name(9))  # after the run
    (tmp_path / "snapshots" / "episode-2.npz").write_bytes(b"not a name of ours")
    final = tmp_path / "qtable.npz"
    store.save(run_lockstep(scenario, episodes=3).service, final)
    g = curve.greedy(scenario)
    got = curve.load_snapshots(tmp_path, g, 3, final)
    assert [s.episode for s in got] == [0, 2, 3]
    assert np.array_equal(got[2].tables[SHARED_TABLE], run.snapshots[2].tables[SHARED_TABLE])
    assert got[2].transitions == run.snapshots[2].transitions
    assert [s.episode for s in curve.load_snapshots(tmp_path, g, 3, None)] == [0, 2]
    assert [s.episode for s in curve.load_snapshots(tmp_path, g, 2, final)] == [0, 2]
    (tmp_path / "snapshots" / snapshots.file_name(0)).write_bytes(b"damaged")
    assert [s.episode for s in curve.load_snapshots(tmp_path, g, 3, None)] == [2]


def test_the_greedy_evaluation_jitters_at_least_as_the_training_did():
    scenario = load_scenario(CROSSING)
    g = curve.greedy(scenario.replace(episode={"start_jitter": 0.3, "heading_jitter_deg": 4.0}))
    assert (g.episode.start_jitter, g.episode.heading_jitter_deg) == (0.3, 10.0)
    assert g.learning.frozen


# --- the flags, before anything starts -------------------------------------------------------


def test_eval_episodes_without_eval_every_is_refused(capsys):
    assert swarm_main(["up", CROSSING, "--eval-episodes", "3", "--swarm", "nostart"]) == 2
    err = capsys.readouterr().err
    assert "--eval-episodes" in err and "--eval-every" in err


@pytest.mark.parametrize(
    "flags", [["--eval-every", "0"], ["--eval-every", "2", "--eval-episodes", "0"]]
)
def test_eval_flags_below_one_are_refused(capsys, flags):
    with pytest.raises(SystemExit) as exc:
        swarm_main(["up", CROSSING, *flags, "--swarm", "nostart"])
    assert exc.value.code == 2 and "expected a number >= 1" in capsys.readouterr().err


def test_snapshot_every_needs_a_run_dir(capsys):
    assert swarm_main(["qserver", "--snapshot-every", "2", "--swarm", "nostart"]) == 2
    assert "--run-dir" in capsys.readouterr().err


# --- the multi-process swarm -----------------------------------------------------------------


def bad_episodes(n_robots: int, max_ticks: int) -> list[bytes]:
    """Episode messages the Q service must refuse, whatever the run's state."""
    return [
        b"\x93not msgpack",
        encode(Tick(3, 0, ())),  # another message's kind on the key
        encode(Episode(10**6, 10**9, 5, 1, 0, 0, 0)),  # from the future
        encode(Episode(0, 0, 5, n_robots + 1, 0, 0, 0)),  # more outcomes than robots
        encode(Episode(0, 0, max_ticks + 1, 1, 0, 0, 0)),  # longer than an episode lasts
    ]


def send_bad_episodes(endpoint: str, keys: Keys, scenario, sent: list[int]) -> None:
    """Once the world has ended its first episode: the bad messages, and that episode's message
    again (a repeat), then wait until the Q service's stats count them all."""
    with observer(endpoint) as session:
        episodes: queue.SimpleQueue = queue.SimpleQueue()
        stats: queue.SimpleQueue = queue.SimpleQueue()
        subs = [
            session.declare_subscriber(keys.episode, lambda s: episodes.put(s.payload.to_bytes())),
            session.declare_subscriber(keys.qstats, lambda s: stats.put(s.payload.to_bytes())),
        ]
        first = episodes.get(timeout=60)
        pub = session.declare_publisher(
            keys.episode, congestion_control=zenoh.CongestionControl.BLOCK
        )
        for payload in [*bad_episodes(scenario.n_robots, scenario.episode.max_ticks), first]:
            pub.put(payload)
            sent[0] += 1
        while decode(stats.get(timeout=60), QStats).rejected < sent[0]:
            pass
        pub.undeclare()
        for s in subs:
            s.undeclare()


CASES = {
    # name: (sharing, stop flags, expected boundaries)
    "shared": ("shared", ("--episodes", "6"), [0, 2, 4, 6]),
    "independent": ("independent", ("--episodes", "6"), [0, 2, 4, 6]),
    "odd-end": ("shared", ("--episodes", "5"), [0, 2, 4, 5]),
    "ticks": ("shared", ("--ticks", "330"), None),  # stops mid-episode
}


@pytest.mark.integration
@pytest.mark.parametrize("case", CASES)
def test_lockstep_snapshots_and_curve_are_the_in_process_ones(procs, tmp_path, case):
    sharing, stop, expected = CASES[case]
    run_dir = tmp_path / "run"
    endpoint = free_endpoint()
    p = procs.start(
        "up", CROSSING, *stop, "--seed", "3", "--eval-every", "2", "--eval-episodes", "2",
        "--set", f'learning.sharing="{sharing}"', "--swarm", procs.swarm, "--listen", endpoint,
        "--run-dir", str(run_dir), "--quiet", log=tmp_path / "up.out",
    )  # fmt: skip
    scenario = load_scenario(CROSSING).replace(seed=3, learning={"sharing": sharing})
    sent = [0]
    if case == "shared":
        send_bad_episodes(endpoint, Keys(procs.swarm), scenario, sent)
    assert p.wait(timeout=100) == 0, (tmp_path / "up.out").read_text()

    limit = {"--episodes": "episodes", "--ticks": "ticks"}[stop[0]]
    run = run_lockstep(scenario, snapshot_every=2, **{limit: int(stop[1])})
    episodes = [s.episode for s in run.snapshots]
    if expected is not None:
        assert episodes == expected
    written = sorted(
        e
        for f in (run_dir / "snapshots").iterdir()
        if (e := snapshots.episode_of(f.name)) is not None
    )
    q = read_json(run_dir / "qserver.json")
    assert q["snapshots"]["written"] == written and q["snapshots"]["ignored_ticks"] == 0
    if case == "ticks":  # the last one is the Q service's final checkpoint, labelled by the world
        assert written == episodes[:-1] and episodes[-1] % 2 == 1
    else:
        assert written == episodes

    g = curve.greedy(scenario)
    loaded = curve.load_snapshots(run_dir, g, run.episodes, run_dir / "qtable.npz")
    assert [s.episode for s in loaded] == episodes
    for mine, theirs in zip(loaded, run.snapshots, strict=True):
        assert mine.transitions == theirs.transitions
        assert mine.tables.keys() == theirs.tables.keys()
        assert len(mine.tables) == (3 if sharing == "independent" else 1)
        for t, values in theirs.tables.items():
            assert np.array_equal(mine.tables[t], values), (mine.episode, t)
    for e in written:  # each file as the Q service wrote it, before any loading
        with np.load(run_dir / "snapshots" / snapshots.file_name(e)) as z:
            assert int(z["episode"]) == e

    expected_curve = [pt.row() for pt in checkpoints.curve(g, run.snapshots, 2)]
    with (run_dir / "greedy_curve.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert rows == [{k: str(v) for k, v in r.items()} for r in expected_curve]
    summary = read_json(run_dir / "summary.json")
    assert summary["greedy_curve"] == json.loads(json.dumps(expected_curve))

    key = Keys(procs.swarm).episode
    assert q["rejected"] == sent[0] and q["rejected_by_sender"].get(key, 0) == sent[0]
    assert q["updates_applied"] == run.service.totals()["updates_applied"]


@pytest.mark.integration
def test_realtime_snapshots_are_taken_at_the_boundaries_heard(procs, tmp_path):
    """Realtime: approximate, but every boundary and the last are there, in order, growing."""
    run_dir = tmp_path / "run"
    result = procs.run(
        "up", CROSSING, "--mode", "realtime", "--episodes", "2", "--seed", "1", "--eval-every", "1",
        "--eval-episodes", "1", "--swarm", procs.swarm, "--listen", free_endpoint(),
        "--run-dir", str(run_dir), "--quiet",
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    q = read_json(run_dir / "qserver.json")
    assert q["snapshots"]["written"] == [0, 1, 2] and q["rejected"] == 0
    with (run_dir / "greedy_curve.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["episode"]) for r in rows] == [0, 1, 2]
    transitions = [int(r["transitions"]) for r in rows]
    assert transitions[0] == 0 and transitions == sorted(transitions)
    assert transitions[-1] == q["updates_applied"]
    assert "greedy success" in result.stderr


def test_a_forged_tick_far_ahead_does_not_silence_the_boundaries_after_it():
    """A forged Tick may carry an episode one ahead at most (its boundary is taken early: no
    Tick is signed); the honest ticks after it are followed again after `RESYNC` of them, and
    every boundary after that is taken."""
    b = Boundaries(1, n_robots=2, max_ticks=100)

    def crossed(*ticks):
        return [b.cross(e) if e is not None else "ignored" for e in heard(b, *ticks)]

    assert crossed((10, 2), (11, 2)) == [None, None]
    assert crossed((900, 898)) == ["ignored"]  # many episodes at once
    assert crossed((901, 3)) == [3]  # one ahead: taken, and the honest ticks now look old
    assert crossed((12, 2), (13, 2), (14, 2)) == ["ignored"] * 3
    assert b.latest == (14, 2)  # followed again
    assert crossed((15, 2), (16, 3), (17, 3), (18, 4)) == [None, None, None, 4]
