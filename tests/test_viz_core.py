"""The viewer's pure core draws hand-made messages into a real recording; `--viz` values are
checked before anything starts."""

from __future__ import annotations

import argparse

import pytest
import rerun as rr

from swarm.cli import VizSink, check_viz_sinks, serve_ports, viz_sink, web_viewer_url
from swarm.config import ConfigError, load_scenario
from swarm.protocol import (
    EVENT_COLLISION,
    IR_FREE,
    IR_ROBOT,
    Delta,
    Episode,
    Obs,
    State,
    Status,
    Update,
)
from tests.conftest import SCENARIOS
from tests.test_viz_recording import by_tick, read_rrd
from viz.view import SwarmView


def obs(tick: int, x: float, peers: tuple[int, ...], status: int = Status.RUNNING) -> Obs:
    kinds = (IR_FREE, IR_FREE, IR_ROBOT if peers else IR_FREE, IR_FREE, IR_FREE)
    return Obs(tick, 0, status, x, 1.0, 0.0, 0.5, 3.0, 3.0, kinds, (0.5,) * 5, peers)


def test_core_draws_ticks_links_sectors_events_and_the_table(tmp_path):
    scenario = load_scenario(SCENARIOS / "crossing3.toml", robots=2)
    path = tmp_path / "core.rrd"
    rec = rr.RecordingStream("test", recording_id="core")
    rec.set_sinks(rr.FileSink(str(path)))
    view = SwarmView(scenario, rec, wall_clock=False)
    for t in range(4):
        collide = t == 3
        for r, x in ((0, 1.0), (1, 1.3)):
            view.on_obs(r, obs(t, x, (1 - r,), Status.COLLISION if collide else 0), 10.0 + t)
            view.on_update(Update(r, t + 1, t, t, ((0, 1, -0.1, 0, False),)), 10.0 + t)
        events = ((EVENT_COLLISION, 0, 1), (EVENT_COLLISION, 1, 0)) if collide else ()
        state = State(t, 0, (0, 1), (1.0, 1.3), (1.0, 1.0), (0.0, 0.0), (0, 0), (), events)
        view.on_state(state, 10.0 + t)
        view.on_delta(Delta(-1, t, t + 1, t, ((0, 1, -0.04 * (t + 1)),), ()), 10.0 + t)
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


def test_a_delta_that_skips_a_version_asks_for_the_table(tmp_path):
    rec = rr.RecordingStream("test", recording_id="gap")
    rec.set_sinks(rr.FileSink(str(tmp_path / "gap.rrd")))
    view = SwarmView(load_scenario(SCENARIOS / "crossing3.toml"), rec, wall_clock=False)
    assert view.on_delta(Delta(-1, 0, 1, 0, (), ()), 0.0)
    assert not view.on_delta(Delta(-1, 5, 6, 0, (), ()), 0.0)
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
