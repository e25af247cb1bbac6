"""The viewer's pure core draws hand-made messages into a real recording; `--viz` values are
checked before anything starts."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest
import rerun as rr
from hypothesis import given, settings
from hypothesis import strategies as st

from swarm.args import VizSink, check_viz_sinks, serve_ports, viz_sink, web_viewer_url
from swarm.config import ConfigError, load_scenario
from swarm.faults import make_fault
from swarm.protocol import (
    EVENT_COLLISION,
    IR_FREE,
    IR_ROBOT,
    Delta,
    Episode,
    Merged,
    State,
    Status,
)
from tests.helpers import SCENARIOS, by_tick, read_rrd
from viz.view import LINK_CLEAN, LINK_CUT, LINK_DELAYED, LINK_LOSSY, SwarmView


def state(
    tick: int,
    xs: tuple[float, ...],
    links: tuple[int, ...],
    status: int = Status.RUNNING,
    events: tuple = (),
    late: tuple[int, ...] = (),
) -> State:
    """Robots 0, 1, ... in a row at y = 1, every one sensing, those linked seeing a robot ahead."""
    ids = tuple(range(len(xs)))
    linked = set(links)
    kinds = [
        (IR_FREE, IR_FREE, IR_ROBOT if r in linked else IR_FREE, IR_FREE, IR_FREE) for r in ids
    ]
    k = len(ids)
    return State(
        tick, 0, ids, xs, (1.0,) * k, (0.0,) * k, (status,) * k, (), events,
        ids, (3.0, 3.0) * k, sum(kinds, ()), (0.5,) * 5 * k, links, late,
    )  # fmt: skip


def recorded(scenario, path) -> tuple[SwarmView, rr.RecordingStream]:
    """A view of `scenario` without wall-clock times, recording into the file `path`."""
    rec = rr.RecordingStream("test", recording_id=path.stem)
    rec.set_sinks(rr.FileSink(str(path)))
    return SwarmView(scenario, rec, wall_clock=False), rec


def test_core_draws_ticks_links_sectors_events_and_the_table(tmp_path):
    scenario = load_scenario(SCENARIOS / "crossing3.toml", robots=2)
    path = tmp_path / "core.rrd"
    view, rec = recorded(scenario, path)
    for t in range(4):
        collide = t == 3
        events = ((EVENT_COLLISION, 0, 1), (EVENT_COLLISION, 1, 0)) if collide else ()
        s = state(t, (1.0, 1.3), (0, 1), Status.COLLISION if collide else 0, events)
        assert view.state_fault(s) is None
        view.on_state(s, 10.0 + t)
        view.on_merged(Merged(tuple((r, t, -0.1, 0, 0) for r in (0, 1))), 10.0 + t)
        view.on_delta(Delta.of(-1, t, t + 1, t, ((0, 1, -0.04 * (t + 1)),), ()), 10.0 + t)
    view.on_episode(Episode(0, 3, 4, 0, 2, 0, 0), 14.0)
    view.close(15.0)
    rec.disconnect()  # writes the file's footer
    rows = read_rrd(path)
    assert sorted(by_tick(rows["/swarm/robots"], "Points2D:positions")) == [0, 1, 2, 3]
    links = by_tick(rows["/swarm/links"], "LineStrips2D:strips")
    assert [len(links[t]) for t in range(4)] == [1, 1, 1, 1]  # one line per pair in range
    kinds = by_tick(rows["/swarm/ir"], "LineStrips2D:class_ids")
    assert kinds[0] == [IR_FREE, IR_FREE, IR_ROBOT, IR_FREE, IR_FREE] * 2
    texts = [t for r in rows["/events"] for t in r.get("TextLog:text") or []]
    assert sum(" collided with robot " in t for t in texts) == 2
    assert view.tally[0].collisions == 1 and view.counters.collision_events == 2
    rewards = by_tick(rows["/robots/reward"], "Scalars:scalars")
    assert rewards[2] == pytest.approx([-0.1, -0.1])
    [table] = [r for r in rows["/q/table/shared"] if r.get("Tensor:data")]
    assert table["Tensor:data"][0]["buffer"][1] == pytest.approx(-0.16)


def test_a_batch_merged_after_its_tick_s_rewards_were_sent_is_sent_at_its_tick(tmp_path):
    # A fast lockstep run: the Q service's report of tick 1 for robot 1 comes after 30 more
    # ticks were drawn, when tick 1's row (robot 0's reward alone) has long been sent.
    scenario = load_scenario(SCENARIOS / "crossing3.toml", robots=2)
    path = tmp_path / "late.rrd"
    view, rec = recorded(scenario, path)
    for t in range(32):
        view.on_state(state(t, (1.0, 2.0), ()), float(t))
        view.on_merged(Merged(((0, t, -0.1, 0, 0),)), float(t))
    view.flush(32.0)  # the adapter's periodic flush: tick 1's row goes out
    view.on_merged(Merged(((1, 1, -5.0, 2, 0),)), 32.0)
    view.close(33.0)
    rec.disconnect()
    rows = [r for r in read_rrd(path)["/robots/reward"] if r.get("Scalars:scalars") is not None]
    at_1 = [r["Scalars:scalars"] for r in rows if r["tick"] == 1]
    assert len(at_1) == 2 and np.nansum(at_1, axis=0) == pytest.approx([-0.1, -5.0])
    assert view.counters.late == 0 and view.tally[1].reward == -5.0


def test_ir_links_are_styled_by_the_faults_injected_on_either_robot(tmp_path):
    scenario = load_scenario(SCENARIOS / "crossing3.toml")
    path = tmp_path / "faults.rrd"
    view, rec = recorded(scenario, path)
    for name in ("world", "robot 0", "robot 1", "robot 2"):
        view.on_alive(name, True, 0.0)
    faults = {  # scheduled at tick t: the world holds there, then they come
        1: [make_fault("latency", "robot:0", ("ir",), delay_ms=30, jitter_ms=5)],
        2: [make_fault("loss", "robot:1", ("ir", "q"), loss=0.2)],
        3: [],
        4: [make_fault("heal", "robot:0"), make_fault("latency", "robot:2", ("cmd",), 50)],
        5: [],
    }
    for t, injected in faults.items():
        view.on_hold(t, float(t))
        for fault in injected:
            view.on_fault(int(fault.target.split(":")[1]), fault, float(t))
        if t == 2:  # the world holds at tick 3; its fault overtakes the State of tick 2
            view.on_hold(3, 2.5)
            view.on_fault(0, make_fault("partition", "robot:0", peer="robots"), 2.5)
        view.on_state(state(t, (1.0, 1.3, 1.6), (0, 1, 1, 2)), t)  # a chain: 0 - 1 - 2
    view.flush(5.5)
    view.on_alive("robot 1", False, 6.0)  # a dead robot's faults die with it
    view.close(6.0)
    rec.disconnect()
    rows = read_rrd(path)
    kinds = by_tick(rows["/swarm/links"], "LineStrips2D:class_ids")
    labels = by_tick(rows["/swarm/links"], "LineStrips2D:labels")
    assert kinds == {  # links (0, 1) and (1, 2)
        1: [LINK_DELAYED, LINK_CLEAN],
        2: [LINK_LOSSY, LINK_LOSSY],
        3: [LINK_CUT, LINK_LOSSY],
        4: [LINK_LOSSY, LINK_LOSSY],  # a cmd fault on robot 2 leaves its IR links alone
        5: [LINK_LOSSY, LINK_LOSSY],
    }
    assert labels[1] == ["+30±5 ms", ""]
    assert labels[2] == ["+30±5 ms, loss 20%", "loss 20%"]
    assert labels[3] == ["cut", "loss 20%"]
    assert view.link_faults[0].faults == {} and 1 not in view.link_faults
    assert view.link_faults[2].describe() == "cmd: 50±0 ms, loss 0"
    docs = [r["TextDocument:text"][0] for r in rows["/processes"]]
    robot_1 = [line for d in docs for line in d.splitlines() if line.startswith("| robot 1 |")]
    assert robot_1[0].endswith("| ir: 0±0 ms, loss 0.2; q: 0±0 ms, loss 0.2 |")
    assert robot_1[-1] == "| robot 1 | failed |  |"
    texts = [t for r in rows["/events"] for t in r.get("TextLog:text") or []]
    assert "robot 0: heal: no link faults" in texts


def test_a_delta_that_skips_a_version_asks_for_the_table(tmp_path):
    view, _rec = recorded(load_scenario(SCENARIOS / "crossing3.toml"), tmp_path / "gap.rrd")
    assert view.on_delta(Delta.of(-1, 0, 1, 0, (), ()), 0.0)
    assert not view.on_delta(Delta.of(-1, 5, 6, 0, (), ()), 0.0)
    assert view.counters.table_gaps == 1


@pytest.mark.parametrize(
    ("text", "error"),
    [
        ("show", "expected spawn, connect[=URL], serve[=WEB_PORT:GRPC_PORT] or save[=FILE.rrd]"),
        ("save=", "nothing after '='"),
        ("spawn=1", "spawn takes no value"),
        ("connect=http://x", "expected a rerun gRPC URL"),
        ("serve=9090", "expected two ports WEB_PORT:GRPC_PORT"),
        ("serve=9090:9090", "two different ports"),
    ],
)
def test_bad_viz_values_say_what_is_wrong(text, error):
    with pytest.raises(argparse.ArgumentTypeError, match=error.replace("[", r"\[")):
        viz_sink(text)


def test_viz_values_and_addresses():
    assert viz_sink("save=run.rrd") == VizSink("save", "run.rrd")
    assert serve_ports(viz_sink("serve")) == (9090, 9876)
    assert web_viewer_url(9090, 9876) == (
        "http://127.0.0.1:9090/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A9876%2Fproxy"
    )
    with pytest.raises(ConfigError, match="--viz save given twice"):
        check_viz_sinks([viz_sink("save=a.rrd"), viz_sink("save=b.rrd")])


def test_a_robot_the_world_lists_late_for_long_shows_as_paused(tmp_path):
    scenario = load_scenario(SCENARIOS / "crossing3.toml", robots=2)
    view, _rec = recorded(scenario, tmp_path / "paused.rrd")
    for name in ("world", "robot 0", "robot 1"):
        view.on_alive(name, True, 0.0)
    shown = []
    for t, late in enumerate([(), (1,), (1,), (1,), (1,), (1,), (), ()]):
        view.on_state(state(t, (1.0, 2.0), (), late=late), float(t))
        view.flush(float(t) + 0.5)
        shown.append(view._status("robot 1", view.processes["robot 1"], float(t) + 0.5, True))
        assert view._status("robot 0", view.processes["robot 0"], float(t) + 0.5, True) == "alive"
    view.close(9.0)
    # ticks are drawn LAG_TICKS behind the latest State: late from tick 1 (drawn at 3.5, heard
    # at wall 1), paused once that is PAUSE_S ago (4.5), alive once tick 6 is drawn (at the close)
    assert shown == ["alive"] * 4 + ["paused"] * 4
    assert view._status("robot 1", view.processes["robot 1"], 9.0, True) == "alive"


@pytest.mark.parametrize(
    ("change", "named"),
    [
        ({"x": (1.0,)}, "columns of"),
        ({"goal": (3.0,) * 3}, "sensed columns"),
        ({"ir_kind": (0,) * 9}, "sensed columns"),
        ({"links": (0,)}, "odd number"),
        ({"links": (0, 7)}, "robot 7"),
        ({"late": (2,)}, "robot 2"),
        ({"ids": (0,), "x": (1.0,), "y": (1.0,), "heading": (0.0,), "status": (0,)}, "sensed"),
        (
            {"sensed": (1,), "goal": (3.0,) * 2, "ir_kind": (0,) * 5, "ir_dist": (0.5,) * 5},
            "link from",
        ),
        ({"events": ((1, 5, 0),)}, "an event of a robot"),
    ],
)
def test_a_state_that_does_not_fit_the_scenario_is_named(change, named):
    scenario = load_scenario(SCENARIOS / "crossing3.toml", robots=2)
    view = SwarmView(scenario, rr.RecordingStream("test", recording_id="bad"), wall_clock=False)
    good = state(0, (1.0, 2.0), (0, 1))
    assert view.state_fault(good) is None
    assert named in view.state_fault(dataclasses.replace(good, **change))


def _states(n: int) -> st.SearchStrategy[State]:
    """States of up to n + 1 robots whose columns may or may not fit together."""
    ids = st.lists(st.integers(0, n), max_size=n + 1, unique=True).map(sorted).map(tuple)
    floats = st.floats(-1.0, 5.0)

    def build(k: tuple[int, ...], draw: st.DrawFn) -> State:
        m = draw(st.sampled_from([len(k), max(0, len(k) - 1), len(k) + 1]))
        col = lambda items, size: tuple(draw(st.lists(items, min_size=size, max_size=size)))  # noqa: E731
        sensed = tuple(draw(st.lists(st.integers(0, n), min_size=m, max_size=m)))
        return State(
            draw(st.integers(0, 50)), 0, k, col(floats, len(k)), col(floats, len(k)),
            col(floats, draw(st.sampled_from([len(k), len(k) + 1]))),
            col(st.integers(0, 5), len(k)), (),
            tuple(draw(st.lists(st.tuples(st.integers(1, 2), st.integers(0, n), st.integers(-3, n)), max_size=2))),
            sensed, col(floats, 2 * m), col(st.integers(0, 2), 5 * m), col(st.floats(0.0, 1.0), 5 * m),
            col(st.integers(0, n), draw(st.sampled_from([0, 2, 4, 3]))),
            tuple(draw(st.lists(st.integers(0, n), max_size=2))),
        )  # fmt: skip

    return st.composite(lambda draw: build(draw(ids), draw))()


@settings(max_examples=150, deadline=None)
@given(st.lists(_states(3), min_size=1, max_size=6))
def test_the_view_draws_every_state_it_accepts_and_names_the_rest(tmp_path_factory, states):
    """A State whose columns do not fit the scenario is refused with a reason; every other one is
    drawn without an error, whatever its values."""
    scenario = load_scenario(SCENARIOS / "crossing3.toml")
    view, rec = recorded(scenario, tmp_path_factory.mktemp("fuzz") / "fuzz.rrd")
    for s in states:
        why = view.state_fault(s)
        fits = (
            all(len(c) == len(s.ids) for c in (s.x, s.y, s.heading, s.status))
            and len(s.goal) == 2 * len(s.sensed)
            and len(s.ir_kind) == len(s.ir_dist) == 5 * len(s.sensed)
            and len(s.links) % 2 == 0
            and max((*s.ids, *s.sensed, *s.links, *s.late), default=0) < 3
            and set(s.links[::2]) <= set(s.sensed) <= set(s.ids)
            and all(e[1] < 3 for e in s.events)
        )
        assert (why is None) == fits, (why, s)
        if why is None:
            view.on_state(s, float(s.tick))
            view.on_merged(Merged(tuple((r, s.tick, -0.1, 1, 0) for r in s.sensed)), float(s.tick))
    view.close(100.0)
    rec.disconnect()
