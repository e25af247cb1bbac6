"""The hand-written reactive baseline: its rule, its table, and that `swarm eval` can load it."""

import numpy as np
import pytest

from lab import reactive
from lab.inprocess import run_lockstep
from qserver import store
from qserver.merge import QService
from swarm.config import PAPER_ACTIONS, load_scenario
from swarm.encoders import make_encoder
from swarm.protocol import SHARED_TABLE, Action
from tests.helpers import SCENARIOS


def test_rule_goes_straight_when_the_front_is_free_and_turns_away_otherwise():
    assert reactive.rule([True, False, False, False, True]) is Action.IGNORE
    assert reactive.rule([False, False, True, False, False]) is Action.TURN_L  # a tie
    assert reactive.rule([False, True, False, False, False]) is Action.TURN_R
    assert reactive.rule([False, False, False, True, False]) is Action.TURN_L
    assert reactive.rule([True, False, True, True, False]) is Action.TURN_L  # 1 against 2
    assert reactive.rule([True, True, True, False, True]) is Action.TURN_R


@pytest.mark.parametrize("encoder", ["paper", "kind", "kind_side", "kind_bands"])
def test_the_table_holds_the_rule_in_every_state(encoder):
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(learning={"encoder": encoder})
    enc = make_encoder(scenario)
    q = reactive.table(enc)
    assert q.shape == (enc.n_states, len(PAPER_ACTIONS)) and np.all(q.sum(axis=1) == 1)
    assert q[0].argmax() == Action.IGNORE  # nothing sensed
    ahead = enc.radix**2  # the first non-free reading of the sector ahead
    assert q[ahead].argmax() == Action.TURN_L
    assert q[ahead + enc.n_sector_states * (enc.n_states // enc.n_sector_states - 1)].argmax() == (
        Action.TURN_L
    )  # the same sectors with the last value of whatever else the state holds


def test_swarm_eval_loads_it_and_it_drives_robots(tmp_path):
    out = tmp_path / "rule.npz"
    assert reactive.main([str(out), "--encoder", "kind"]) == 0
    scenario = load_scenario(SCENARIOS / "crossing3.toml").replace(learning={"frozen": True})
    service = QService(scenario)
    store.load(service, out, resume=False)  # what `swarm qserver --table` does
    assert service.tables[SHARED_TABLE].argmax(axis=1).tolist() == (
        reactive.table(make_encoder(scenario)).argmax(axis=1).tolist()
    )
    run = run_lockstep(scenario, episodes=2, tables=dict(service.tables))
    assert {r.outcome for r in run.records} <= {"reached", "collision", "timeout"}
    assert len(run.records) == 2 * scenario.n_robots


def test_an_unknown_encoder_is_refused_by_name(tmp_path, capsys):
    with pytest.raises(SystemExit):
        reactive.main([str(tmp_path / "x.npz"), "--encoder", "nope"])
    assert "invalid choice" in capsys.readouterr().err
