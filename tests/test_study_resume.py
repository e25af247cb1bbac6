"""A study killed in the middle and resumed gives the results of one that ran through (every
run is deterministic for its seed), and a resume refuses another study or other flags."""

import contextlib
import csv
import os
import signal
import subprocess
import sys

import pytest

from lab.report import read_runs
from tests.helpers import ROOT, SCENARIOS

STUDY = """
name = "resume"
scenario = "{scenario}"
seeds = [0, 1, 2, 3, 4, 5, 6, 7]
episodes = 400
eval_episodes = 100
window = {window}

[[axes]]
field = "learning.sharing"
values = ["shared", "independent"]
"""
FLAGS = ["--seeds", "0-2", "--episodes", "6", "--eval-episodes", "2"]
"""The file's sizes overridden: 2 cells x 3 seeds, 6 runs."""
WALL = {"wall_s", "wall_s_to_target"}


def study_file(tmp_path, window=2):
    path = tmp_path / f"resume-{window}.toml"
    path.write_text(STUDY.format(scenario=SCENARIOS / "crossing3.toml", window=window))
    return path


def swarm_study(*args):
    return subprocess.run(
        [sys.executable, "-m", "cli", "study", *map(str, args)],
        cwd=ROOT, capture_output=True, text=True, timeout=300, start_new_session=True,
    )  # fmt: skip


def rows(run_dir):
    with (run_dir / "results.csv").open() as f:
        return [{k: v for k, v in r.items() if k not in WALL} for r in csv.DictReader(f)]


@pytest.fixture(scope="module")
def through(tmp_path_factory):
    """The study run without a stop."""
    tmp = tmp_path_factory.mktemp("through")
    done = swarm_study(study_file(tmp), *FLAGS, "--jobs", "2", "--run-dir", tmp / "out")
    assert done.returncode == 0, done.stderr
    return tmp / "out"


@pytest.mark.integration
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_a_study_killed_in_the_middle_resumes_to_the_same_results(through, tmp_path, sig):
    path, out = study_file(tmp_path), tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "cli", "study", str(path), *FLAGS, "--jobs", "2",
         "--run-dir", str(out)],
        cwd=ROOT, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )  # fmt: skip
    try:
        for line in proc.stderr:  # printed once the run's row is in results.csv
            if "[1/6]" in line:
                break
        os.killpg(proc.pid, sig)  # the study and its workers, mid-run
        assert proc.wait(timeout=30) != 0
    finally:
        with contextlib.suppress(ProcessLookupError):  # whatever of its group is left
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
        proc.stderr.close()
    kept = len(read_runs(out))  # whole rows: the kill may have cut one short
    assert 1 <= kept < 6 and not (out / "report.md").exists()
    left = (out / "results.csv").read_bytes()

    other = swarm_study(study_file(tmp_path, window=3), *FLAGS, "--resume", out)
    assert other.returncode == 2
    assert "is not the study it was started with" in other.stderr and "window" in other.stderr
    fewer = swarm_study(path, "--seeds", "0-1", "--episodes", "6", "--eval-episodes", "2",
                        "--resume", out)  # fmt: skip
    assert fewer.returncode == 2
    assert (
        "it was started with --seeds 0,1,2 --episodes 6 --eval-episodes 2, not --seeds 0,1 "
        "--episodes 6 --eval-episodes 2" in fewer.stderr
    )
    assert (out / "results.csv").read_bytes() == left  # refused: nothing changed

    resumed = swarm_study(path, *FLAGS, "--jobs", "2", "--resume", out)
    assert resumed.returncode == 0, resumed.stderr
    assert f"resuming: {kept} done, {6 - kept} to run" in resumed.stderr
    assert resumed.stderr.count("greedy success") == 6 - kept
    assert rows(out) == rows(through)
    assert (out / "curves.csv").read_text() == (through / "curves.csv").read_text()
    assert (out / "report.md").is_file()


def test_resume_refuses_a_directory_no_study_started(tmp_path):
    done = swarm_study(study_file(tmp_path), *FLAGS, "--resume", tmp_path / "nothing")
    assert done.returncode == 2
    assert "not the run directory of a study that can be resumed" in done.stderr
