"""`python -m lab.trace`: a greedy evaluation tick by tick, the same episodes as without it."""

import csv
from collections import Counter

from lab import reactive, trace
from lab.inprocess import run_lockstep
from qserver import store
from qserver.merge import QService
from swarm.config import load_scenario
from swarm.evaluation import greedy_scenario
from tests.helpers import SCENARIOS


def test_a_trace_has_a_row_per_robot_and_tick_and_changes_nothing(tmp_path, capsys):
    table = tmp_path / "rule.npz"
    assert reactive.main([str(table), "--encoder", "kind"]) == 0
    out = tmp_path / "trace.csv"
    argv = [str(SCENARIOS / "crossing3.toml"), "--table", str(table), "--episodes", "2"]
    assert trace.main([*argv, "--seed", "3", "--out", str(out)]) == 0
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == list(trace.COLUMNS)
    # The same episodes without the trace: every robot's ticks, outcome and path.
    greedy = greedy_scenario(load_scenario(SCENARIOS / "crossing3.toml").replace(seed=3), 0.1)
    service = QService(greedy)
    store.load(service, table, resume=False)
    plain = run_lockstep(greedy, episodes=2, tables=service.tables)
    per_run = Counter((int(r["episode"]), int(r["robot"])) for r in rows)
    assert per_run == {(r.episode, r.robot): r.ticks + 1 for r in plain.records}
    last = {(int(r["episode"]), int(r["robot"])): r for r in rows}
    assert all(last[(r.episode, r.robot)]["action"] == "none" for r in plain.records)
    printed = capsys.readouterr().out
    for r in plain.records:
        assert f"episode {r.episode} robot {r.robot}: {r.outcome.value}, {r.ticks} ticks" in printed
    assert {r["action"] for r in rows} <= set(trace.action_names(greedy).values())
    assert all(len(r["ir_kinds"]) == 5 and set(r["ir_kinds"]) <= set("012") for r in rows)


def test_a_missing_or_foreign_table_is_named(tmp_path, capsys):
    argv = [str(SCENARIOS / "crossing3.toml"), "--out", str(tmp_path / "t.csv")]
    assert trace.main([*argv, "--table", str(tmp_path / "none.npz")]) == 2
    assert "none.npz: no such table" in capsys.readouterr().err
    paper = tmp_path / "paper.npz"
    assert reactive.main([str(paper), "--encoder", "paper"]) == 0
    assert trace.main([*argv, "--table", str(paper)]) == 2
    assert "encoder 'paper'" in capsys.readouterr().err
    assert trace.main([*argv, "--table", str(paper), "--jitter", "-1"]) == 2
    assert "--jitter and --heading-jitter must be >= 0" in capsys.readouterr().err


def test_the_action_column_names_the_scenarios_own_columns():
    s = load_scenario(SCENARIOS / "crossing3.toml").replace(learning={"actions": ["avoid", "stop"]})
    assert trace.action_names(s) == {-1: "none", 0: "avoid", 1: "stop"}
