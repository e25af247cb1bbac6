"""Train a policy on the swarm's PettingZoo environment with scikit-learn, export it to ONNX,
and run it in the multi-process swarm under 100 ms of injected latency.

    pip install -e '.[example]'
    python examples/fitted_q.py --scene crossing3 --out runs/fitted-q

The learner is fitted Q iteration (Ernst, Geurts & Wehenkel, 2005) with a linear model on
quadratic features of the observation (scikit-learn's StandardScaler, PolynomialFeatures and
Ridge, one Ridge per action), on transitions that every agent of `lab.envs.parallel_env`
collects, first acting at random, then epsilon-greedy on the model so far. The fitted
model, one score per action, goes to ONNX with skl2onnx; `--policy FILE.onnx` runs it in each
robot process (robots/policy.py takes the action of the highest score).

The greedy evaluation runs four ways with the same seed and start jitter: in process (the
in-process swarm, as `swarm eval` runs in lockstep); by `swarm eval --policy` in lockstep,
which gives the same episodes; in realtime; and in realtime with every link of every robot
delayed by `--latency-ms`. It prints one JSON object: the four summaries, and the success
differences realtime - in process and latency - realtime, paired by episode (the same starts
and goals), with 95 % bootstrap intervals (lab/stats.py).
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from skl2onnx import to_onnx
from sklearn.linear_model import Ridge
from sklearn.pipeline import Pipeline, make_pipeline
from sklearn.preprocessing import PolynomialFeatures, StandardScaler

from lab.envs import SCENARIOS, SwarmParallelEnv, parallel_env
from lab.inprocess import run_lockstep
from lab.stats import mean_difference, verdict
from robots.policy import load_policy
from swarm.evaluation import greedy_scenario, outcome_rates
from swarm.transport import free_endpoint

RATES = ("success_rate", "collision_rate", "timeout_rate", "mean_time_to_goal")
"""What the comparison prints of each summary (README's `swarm eval` section defines them)."""


@dataclass
class Batch:
    """Transitions of every agent: observation, action, reward, next observation, terminated."""

    obs: list[np.ndarray]
    actions: list[int]
    rewards: list[float]
    next_obs: list[np.ndarray]
    terminal: list[bool]

    @classmethod
    def empty(cls) -> Batch:
        return cls([], [], [], [], [])


def collect(
    env: SwarmParallelEnv, model: Pipeline | None, steps: int, epsilon: float, seed: int
) -> Batch:
    """`steps` agent-steps of transitions, random actions or epsilon-greedy on `model`."""
    rng = np.random.default_rng(seed)
    n = env.action_space(env.possible_agents[0]).n
    batch = Batch.empty()
    obs, _ = env.reset(seed=seed)
    while len(batch.actions) < steps:
        if not env.agents:
            obs, _ = env.reset()
        agents = list(env.agents)
        greedy = greedy_actions(model, np.array([obs[a] for a in agents]), n)
        actions = {
            a: int(rng.integers(n)) if rng.random() < epsilon else int(g)
            for a, g in zip(agents, greedy, strict=True)
        }
        nxt, rewards, terminated, _, _ = env.step(actions)
        for a in agents:
            batch.obs.append(obs[a])
            batch.actions.append(actions[a])
            batch.rewards.append(rewards[a])
            batch.next_obs.append(nxt[a])
            batch.terminal.append(terminated[a])
        obs = nxt
    return batch


def greedy_actions(model: Pipeline | None, obs: np.ndarray, n: int) -> np.ndarray:
    """Each row's highest-scoring action (all 0 without a model: the caller explores)."""
    if model is None:
        return np.zeros(len(obs), dtype=int)
    return np.argmax(model.predict(obs), axis=1)


def fitted_q(batch: Batch, n: int, gamma: float, iterations: int) -> Pipeline:
    """Fitted Q iteration: each round regresses r + gamma * max_a' Q(s', a') (r at a
    termination) on each action's observations; one pipeline with one score per action."""
    obs, nxt = np.asarray(batch.obs), np.asarray(batch.next_obs)
    actions, rewards = np.asarray(batch.actions), np.asarray(batch.rewards)
    terminal = np.asarray(batch.terminal)
    features = make_pipeline(StandardScaler(), PolynomialFeatures(2)).fit(obs)
    x, x_next = features.transform(obs), features.transform(nxt)
    coef = np.zeros((n, x.shape[1]))
    intercept = np.zeros(n)
    for _ in range(iterations):
        best = np.max(x_next @ coef.T + intercept, axis=1)
        target = rewards + gamma * np.where(terminal, 0.0, best)
        for a in range(n):
            mine = actions == a
            if mine.any():
                fit = Ridge(alpha=1.0).fit(x[mine], target[mine])
                coef[a], intercept[a] = fit.coef_, fit.intercept_
    head = Ridge()  # the n per-action fits as one linear model with n outputs, for the export
    head.coef_, head.intercept_, head.n_features_in_ = coef, intercept, x.shape[1]
    return Pipeline([*features.steps, ("q", head)])


def train(scene: str, steps: int, rounds: int, iterations: int, seed: int) -> Pipeline:
    """`rounds` rounds of collecting `steps` agent-steps and refitting on all of them."""
    env = parallel_env(scene)
    lrn = env.scenario.learning
    n = lrn.n_actions
    batch, model = Batch.empty(), None
    for r in range(rounds):
        more = collect(env, model, steps, 1.0 if model is None else 0.2, seed + r)
        for field in vars(batch):
            getattr(batch, field).extend(getattr(more, field))
        model = fitted_q(batch, n, lrn.gamma, iterations)
    assert model is not None
    return model


def export(model: Pipeline, width: int, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    onnx = to_onnx(model, np.zeros((1, width), dtype=np.float32), target_opset=17)
    path.write_bytes(onnx.SerializeToString())


def latency_schedule(n_robots: int, ms: float, path: Path) -> None:
    """A fault schedule (docs/FAULTS.md) delaying every link of every robot from tick 0."""
    faults = [
        f'[[fault]]\nat = 0\naction = "latency"\ntarget = "robot:{i}"\nms = {ms:g}\n'
        for i in range(n_robots)
    ]
    path.write_text("\n".join(faults))


def swarm_eval(
    scenario: Path, policy: Path, run_dir: Path, episodes: int, seed: int, *extra: str
) -> tuple[dict, list[dict]]:
    """`swarm eval --policy` of the ONNX policy: its summary's evaluation, and its episodes."""
    command = [
        sys.executable, "-m", "cli", "eval", str(scenario), "--policy", str(policy),
        "--episodes", str(episodes), "--seed", str(seed), "--run-dir", str(run_dir),
        "--swarm", f"example-{run_dir.name}", "--listen", free_endpoint(), "--quiet", *extra,
    ]  # fmt: skip
    subprocess.run(command, check=True)
    with (run_dir / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    return json.loads((run_dir / "summary.json").read_text())["eval"], rows


def success_by_episode(rows: list[dict]) -> list[float]:
    """Each episode's share of robots that reached their goal, in episode order: episodes of
    two runs with the same seed have the same starts and goals, so they pair."""
    reached: dict[int, list[bool]] = defaultdict(list)
    for r in rows:
        reached[int(r["episode"])].append(r["outcome"] == "reached")
    return [float(np.mean(reached[e])) for e in sorted(reached)]


def paired(a: list[dict], b: list[dict], what: str) -> dict:
    """Success of `a` less that of `b`, paired by episode, with its bootstrap interval."""
    d = mean_difference(success_by_episode(a), success_by_episode(b), paired=True)
    return {"difference": d.value, "ci": [d.lo, d.hi], "verdict": verdict(d, 0.0, what)}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="crossing3", help="a shipped scenario's name")
    ap.add_argument("--out", type=Path, default=Path("runs/fitted-q"), help="where files go")
    ap.add_argument("--steps", type=int, default=20_000, help="agent-steps collected per round")
    ap.add_argument("--rounds", type=int, default=3, help="collect-and-fit rounds")
    ap.add_argument("--iterations", type=int, default=40, help="fitted Q iterations per fit")
    ap.add_argument("--episodes", type=int, default=20, help="greedy evaluation episodes")
    ap.add_argument("--latency-ms", type=float, default=100.0, help="latency on every link")
    ap.add_argument("--seed", type=int, default=0)
    ns = ap.parse_args(argv)
    scenario_file = SCENARIOS / f"{ns.scene}.toml"
    model = train(ns.scene, ns.steps, ns.rounds, ns.iterations, ns.seed)
    env = parallel_env(ns.scene)
    policy_file = ns.out / "policy.onnx"
    export(model, env.observation_space(env.possible_agents[0]).shape[0], policy_file)

    eval_seed = ns.seed + 1000  # not a seed the training saw
    greedy = greedy_scenario(env.scenario.replace(seed=eval_seed), 0.1)
    run = run_lockstep(greedy, episodes=ns.episodes, policy=load_policy(str(policy_file), greedy))
    rows = {"in_process": [{k: str(v) for k, v in vars(r).items()} for r in run.records]}
    summaries = {"in_process": outcome_rates([vars(r) for r in run.records], greedy)}
    faults = ns.out / "latency.toml"
    latency_schedule(env.scenario.n_robots, ns.latency_ms, faults)
    for name, extra in (
        ("swarm_lockstep", ()),
        ("swarm_realtime", ("--mode", "realtime")),
        ("swarm_realtime_latency", ("--mode", "realtime", "--faults", str(faults))),
    ):
        run_dir = ns.out / name.replace("_", "-")
        summaries[name], rows[name] = swarm_eval(
            scenario_file, policy_file, run_dir, ns.episodes, eval_seed, *extra
        )
    report = {
        "scene": ns.scene,
        "policy": str(policy_file),
        "transitions": ns.steps * ns.rounds,
        "episodes": ns.episodes,
        "latency_ms": ns.latency_ms,
        **{k: {r: v[r] for r in RATES} for k, v in summaries.items()},
        "realtime_less_in_process": paired(
            rows["swarm_realtime"], rows["in_process"], "realtime - in process"
        ),
        "latency_less_realtime": paired(
            rows["swarm_realtime_latency"], rows["swarm_realtime"], "latency - realtime"
        ),
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
