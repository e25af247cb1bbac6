"""examples/fitted_q.py, small: trained with scikit-learn on the ParallelEnv, exported to ONNX,
and run in the multi-process swarm: in lockstep, in realtime, and under 100 ms of latency."""

import json
import subprocess
import sys

import pytest

from tests.helpers import ROOT


@pytest.mark.integration
@pytest.mark.timeout(600)
def test_the_example_trains_exports_and_runs_its_policy_in_the_swarm(tmp_path):
    out = subprocess.run(
        [sys.executable, "examples/fitted_q.py", "--steps", "5000", "--rounds", "3",
         "--iterations", "30", "--episodes", "2", "--out", str(tmp_path)],
        cwd=ROOT, capture_output=True, text=True, timeout=540,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout)
    assert (tmp_path / "policy.onnx").stat().st_size > 0
    # `swarm eval --policy` in lockstep gives the in-process evaluation's episodes exactly.
    assert result["swarm_lockstep"] == result["in_process"]
    assert result["in_process"]["success_rate"] >= 0.5  # it learnt to reach its goal
    for run in ("swarm-realtime", "swarm-realtime-latency"):
        assert json.loads((tmp_path / run / "summary.json").read_text())["eval"]["episodes"] == 2
    assert "verdict" in result["latency_less_realtime"]
    world = json.loads((tmp_path / "swarm-realtime-latency" / "world.json").read_text())
    assert world["command_latency_ms"]["all"]["p50"] >= 100  # the injected delay held the commands
