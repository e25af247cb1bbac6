"""The benchmark scripts run end to end, report consistent numbers and leave no process behind."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid

import psutil
import pytest

from tests.helpers import ROOT

pytestmark = pytest.mark.integration  # every test runs a benchmark script, a process of its own
SWARM_PREFIX = "bench-"
"""Every swarm the benchmark starts (emulator and echo) is named bench-<uuid>."""


TAG = "SWARM_SMOKE_RUN"
"""An environment variable each script runs with, set to a name of its own, which every process
it starts inherits: a test tells its processes from those of a test on the other worker."""


def _started_by(p: psutil.Process, run: str) -> bool:
    """Whether `p` or a parent of it carries `run` (a forked robot's own environment is its
    process title's now: setproctitle writes over it, so its fork server's is asked)."""
    try:
        return any(q.environ().get(TAG) == run for q in [p, *p.parents()])
    except psutil.Error:  # gone meanwhile
        return False


def benchmark_processes(run: str) -> list[psutil.Process]:
    """Processes whose command line passes the benchmark a swarm name, started by `run`."""
    found = []
    for p in psutil.process_iter(["cmdline"]):
        cmd = p.info["cmdline"] or []
        names = [cmd[i + 1] for i, arg in enumerate(cmd[:-1]) if arg == "--swarm"]
        ours = p.pid != os.getpid() and any(n.startswith(SWARM_PREFIX) for n in names)
        if ours and _started_by(p, run):
            found.append(p)
    return found


def test_quick_benchmark_reports_both_rates_and_cleans_up() -> None:
    proc = run_swarm_script("benchmarks/lockstep_throughput.py", "--quick", timeout=120)
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    assert doc["machine"]["cpus"] >= 1
    [result] = doc["results"]
    assert result["robots"] == 2
    assert result["emulator_steps_per_s"] > 0
    assert result["echo_steps_per_s"] > 0
    assert result["ratio"] == pytest.approx(
        result["emulator_steps_per_s"] / result["echo_steps_per_s"], rel=1e-3
    )
    assert result["emulator_ticks"] > 0 and result["echo_ticks"] > 0
    # The echo of the emulator's message flow ran too (its robots answered through its Q
    # service's Deltas, or the world would have timed out).
    assert result["flow_echo_steps_per_s"] > 0
    assert result["flow_echo_ratio"] == pytest.approx(
        result["flow_echo_steps_per_s"] / result["echo_steps_per_s"], rel=1e-3
    )
    # And that flow with the robot's step in each robot: every timed answer came after one.
    assert result["flow_step_echo_steps_per_s"] > 0
    assert result["flow_step_echo_answers_after_robot_step"] == 2 * result["echo_ticks"]
    assert result["flow_echo_answers_after_robot_step"] == 0
    for echo in ("flow_echo", "flow_step_echo"):  # every robot sent its CPU with its last answer
        assert all(us > 0 for us in result[f"{echo}_cpu_us_per_robot_step"].values())
    assert result["ratio_to_flow_step_echo"] == pytest.approx(
        result["emulator_steps_per_s"] / result["flow_step_echo_steps_per_s"], rel=1e-3
    )
    # MPE's simple_spread beside it (mpe2 is in the test extras), and each process's CPU.
    assert result["mpe_agent_steps_per_s"] > 0
    assert result["ratio_to_mpe"] == pytest.approx(
        result["emulator_steps_per_s"] / result["mpe_agent_steps_per_s"], rel=1e-3
    )
    assert set(result["cpu_us_per_robot_step"]) == {"world", "qserver", "robot"}
    assert all(us > 0 for us in result["cpu_us_per_robot_step"].values())
    assert all(s > 0 for s in result["cpu_s_before_run"].values())  # imports, sessions


def run_swarm_script(*argv: str, timeout: float = 180) -> subprocess.CompletedProcess:
    """A benchmark script that starts a swarm: in a session of its own, with a deadline, and
    none of the processes it started may outlive it."""
    run = uuid.uuid4().hex
    proc = subprocess.run(
        [sys.executable, *argv],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        start_new_session=True,
        env={**os.environ, TAG: run},
    )
    left = benchmark_processes(run)
    for p in left:  # started by this test: do not let them outlive it
        p.kill()
    assert left == [], f"benchmark processes left running: {[p.info['cmdline'] for p in left]}"
    return proc


def run_script(*argv: str) -> subprocess.CompletedProcess:
    """An in-process benchmark script (no swarm of its own), with a deadline."""
    return subprocess.run(
        [sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=60
    )


def test_world_tick_benchmark_reports_a_time_per_tick() -> None:
    proc = run_script(
        "benchmarks/world_tick.py", *("--robots", "2", "100", "--ticks", "20", "--repeat", "1")
    )
    assert proc.returncode == 0, proc.stderr
    results = json.loads(proc.stdout)["results"]
    assert [r["robots"] for r in results] == [3, 2, 100]
    assert results[2]["arena_m"][0] > 6.0  # above 64 robots the arena grows
    for r in results:
        assert r["ms_per_tick"] > 0 and r["bare_space_step_cpu_ms"] > 0
        assert sum(r["parts_cpu_ms"].values()) == pytest.approx(r["cpu_ms_per_tick"], abs=0.01)
        assert r["target_ms"] is None and r["meets_target"] is None


def test_q_merge_benchmark_merges_every_transition() -> None:
    proc = run_script("benchmarks/q_merge.py", "--batch", "1", "32", "--transitions", "640")
    assert proc.returncode == 0, proc.stderr
    results = json.loads(proc.stdout)["results"]
    assert [(r["batch"], r["transitions"]) for r in results] == [(1, 640), (32, 640)]
    for r in results:
        assert r["merged_per_s"] > 0 and r["bare_update_per_s"] > 0 and r["target"] == 500_000
    bad = run_script("benchmarks/q_merge.py", "--batch", "0")
    assert (
        bad.returncode == 2
        and "--batch, --transitions and --delta-every must be positive" in bad.stderr
    )


def test_robot_step_benchmark_times_every_part() -> None:
    proc = run_script(
        "benchmarks/robot_step.py", "--steps", "50", "--delta-entries", "20", "--turns", "3"
    )
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    parts = doc["cpu_us"]
    assert doc["delta_entries"] == 20 and doc["delta_acks"] == 0
    assert {"decode_obs", "learner_step", "encode_cmd", "decode_delta", "apply_delta"} <= set(parts)
    assert all(v > 0 for v in parts.values()) and doc["echo_answer_us"] > 0
    assert doc["robot_python_us_per_step"] == pytest.approx(sum(parts.values()), abs=0.1)
    # The step in 3 processes taking turns: each of them reported its own figure.
    turns = doc["turns"]
    assert turns["alone_us"] > 0 and set(turns["processes"]) == {"3"}
    three = turns["processes"]["3"]
    assert 0 < three["min_us"] <= three["median_us"] <= three["max_us"]
    assert three["over_alone"] == pytest.approx(three["median_us"] / turns["alone_us"], abs=0.01)
    for argv in (("--steps", "4"), ("--turns", "0")):
        bad = run_script("benchmarks/robot_step.py", *argv)
        assert (
            bad.returncode == 2 and "--steps must be at least 5, --turns at least 1" in bad.stderr
        )


TURN_FAILS = """
import sys
sys.path.insert(0, "benchmarks")
import psutil
import robot_step

class Fails(robot_step.RobotStep):
    def __init__(self, *args, seed, **kwargs):
        super().__init__(*args, seed=seed, **kwargs)
        self.fails = seed == 1

    def __call__(self, i, clock):
        if self.fails and i == 5:
            raise ValueError("this robot fails")
        return super().__call__(i, clock)

try:
    robot_step.turns(3, 50, make=Fails)
except RuntimeError as exc:
    print("refused:", exc)
print("left:", len(psutil.Process().children(recursive=True)))
"""
"""A ring of 3 processes taking turns whose second fails at its sixth step."""


def test_processes_taking_turns_end_together_when_one_fails() -> None:
    proc = run_script("-c", TURN_FAILS)
    assert proc.returncode == 0, proc.stderr
    assert "ValueError: this robot fails" in proc.stderr  # the failing robot's own traceback
    assert "refused: 0 of the 3 processes taking turns reported" in proc.stdout
    assert "left: 0" in proc.stdout


def test_codec_benchmark_times_each_hot_message_against_msgpack() -> None:
    proc = run_script("benchmarks/codec.py", "--calls", "200", "--repeat", "2")
    assert proc.returncode == 0, proc.stderr
    messages = json.loads(proc.stdout)["messages"]
    assert set(messages) == {"obs", "cmd", "motion", "update", "delta"}
    for m in messages.values():
        assert m["bytes"] > 0
        assert all(m[k] > 0 for k in ("decode_us", "unpack_us", "encode_us", "pack_us"))
        assert m["decode_to_unpack"] == pytest.approx(m["decode_us"] / m["unpack_us"], abs=0.06)
    bad = run_script("benchmarks/codec.py", "--repeat", "0")
    assert bad.returncode == 2 and "--calls and --repeat must be at least 1" in bad.stderr


def test_study_run_benchmark_splits_the_step_and_compares_a_checkout(tmp_path) -> None:
    # Against this checkout itself: the same code must give the same records and tables.
    args = ("--scenes", "narrow_passage", "--episodes", "2", "--repeat", "1", "--against", ROOT)
    proc = run_script("benchmarks/study_run.py", *map(str, args))
    assert proc.returncode == 0, proc.stderr
    (scene,) = json.loads(proc.stdout)["scenes"]
    this = scene["this"]
    assert scene["same_results"] is True and this["robot_steps"] > 0
    assert set(this["parts_cpu_us_per_robot_step"]) == {"world", "robots", "merge", "rest"}
    assert all(v > 0 for k, v in this["parts_cpu_us_per_robot_step"].items() if k != "rest")
    assert (
        this["pymunk_floor_cpu_us_per_robot_step"] > 0 and scene["cpu_ratio_this_over_against"] > 0
    )
    bad = run_script("benchmarks/study_run.py", "--against", str(tmp_path))
    assert bad.returncode == 2 and "not a checkout of this repository" in bad.stderr


def test_bandwidth_benchmark_hears_every_kind_of_key() -> None:
    # 600 ticks (some 5 s): an observer that subscribes late still hears most of them (with 60
    # it once heard none, the run over before its subscription reached the router).
    proc = run_swarm_script("benchmarks/bandwidth.py", "--robots", "3", "--ticks", "600")
    assert proc.returncode == 0, proc.stderr
    (result,) = json.loads(proc.stdout)["results"]
    # The observer subscribes once the router listens, and the world may be ticking by then
    # (it waits for robots and the Q service, not observers): on a loaded machine it hears the
    # later ticks only, and the figures are per tick heard.
    heard = result["ticks_heard"]
    assert result["robots"] == 3 and 1 <= heard <= 600
    per_tick = {k: v["messages_per_tick"] for k, v in result["keys"].items()}
    assert per_tick["world/tick"] == 1.0
    assert per_tick["world/state"] == pytest.approx(1.0, abs=1 / heard + 0.01)
    for kind in ("robot/obs", "robot/cmd", "q/update"):  # one per running robot and tick
        assert 0 < per_tick[kind] <= 3
        assert result["keys"][kind]["bytes_per_robot_per_tick"] > 0


def test_realtime_scale_benchmark_reports_the_clock_and_the_start() -> None:
    # Its waits (for the first tick, half the run, the end) fail the script at --timeout.
    proc = run_swarm_script(
        "benchmarks/realtime_scale.py", "--robots", "3", "--seconds", "3", "--repeat", "2",
        "--timeout", "60", "--echo-ticks", "100",
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    doc = json.loads(proc.stdout)
    r, again = doc["results"]
    (spread,) = doc["spread"]
    assert spread["robots"] == 3 and spread["runs"] == 2
    both = sorted([r["on_time"], again["on_time"]])
    assert [spread["on_time"]["min"], spread["on_time"]["max"]] == both
    assert r["robots"] == 3 and r["hz"] == 20 and r["ticks"] == 60
    assert r["first_tick_s"] > 0 and 0 <= r["on_time"] <= 1 and 0 <= r["answered"] <= 1
    assert r["latency_ms"]["n"] > 0 and r["latency_ms"]["p99"] >= r["latency_ms"]["p50"] > 0
    late = r["tick_lateness_ms"]
    assert late["n"] == r["ticks"] and late["p99"] >= late["p50"] > 0 and late["max"] > 0
    assert r["robot_rss_mb"] > 10 and r["robot_cpu_ms_per_step"] > 0
    assert 0 < r["robot_uss_mb"] <= r["robot_pss_mb"] <= r["robot_rss_mb"]
    # the bare echo's latency with the same robots, once, beside both runs
    assert r["echo_answer_p99_ms"] == again["echo_answer_p99_ms"] > 0
    assert r["latency_p99_to_echo"] == round(r["latency_ms"]["p99"] / r["echo_answer_p99_ms"], 2)
    bad = run_script("benchmarks/realtime_scale.py", "--hz", "0")
    assert bad.returncode == 2 and "--hz and --seconds above 0" in bad.stderr
    # A swarm that cannot start is named with swarm up's own error, not waited for.
    cramped = ("--robots", "50", "--seconds", "1", "--set", "arena.width=1.0")
    bad = run_swarm_script("benchmarks/realtime_scale.py", *cramped)
    assert bad.returncode == 1 and "swarm up exited with 2" in bad.stderr
    assert "cannot place 50 robots" in bad.stderr


def test_scaling_plot_draws_both_benchmarks_and_names_a_bad_file(tmp_path) -> None:
    world = run_script("benchmarks/world_tick.py", "--robots", "2", "80", "--ticks", "5")
    assert world.returncode == 0, world.stderr
    (tmp_path / "world.json").write_text(world.stdout)
    rows = [
        {"robots": n, "emulator_steps_per_s": 100.0 * n, "echo_steps_per_s": 900.0 * n}
        for n in (4, 16)
    ]
    (tmp_path / "before.json").write_text(json.dumps({"results": rows}))
    for r in rows:  # the newer benchmark's columns
        r.update(flow_echo_steps_per_s=500.0 * r["robots"], mpe_agent_steps_per_s=3000.0)
    (tmp_path / "lockstep.json").write_text(json.dumps({"results": rows}))
    png = tmp_path / "scaling.png"
    args = [str(tmp_path / "lockstep.json"), str(tmp_path / "world.json"), "--output", str(png)]
    proc = run_script(
        "benchmarks/scaling_plot.py", *args, "--before", str(tmp_path / "before.json")
    )
    assert proc.returncode == 0, proc.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    bad = run_script("benchmarks/scaling_plot.py", str(tmp_path / "world.json"), *args[1:])
    assert (
        bad.returncode == 1 and "world.json: not the JSON of lockstep_throughput.py" in bad.stderr
    )


def test_env_benchmark_sets_the_parallel_env_beside_mpe() -> None:
    proc = subprocess.run(
        [sys.executable, "benchmarks/env_throughput.py", "--robots", "3", "--agent-steps", "300"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    [row] = json.loads(proc.stdout)["results"]
    assert row["robots"] == 3 and row["env_agent_steps_per_s"] > 0
    assert row["env_over_mpe"] == pytest.approx(
        row["env_agent_steps_per_s"] / row["mpe_agent_steps_per_s"], rel=1e-2
    )
