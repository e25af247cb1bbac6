"""The project's tabular Q-learning trained through the PettingZoo environment, as an outside
learner would train on it.

Each agent chooses with its robot's own `Learner` (lab/envs.py `SwarmParallelEnv.robot`: its
encoder, epsilon-greedy choice and replica), and one Q service merges every agent's
transitions, tick by tick in robot order, with the replicas taking each merge before their next
decision, as the lockstep swarm does. So with the same seed it leaves the table and the
episodes `swarm up --mode lockstep` leaves (tests/test_envs.py): the environment adds nothing
of its own to what a robot knows, does or earns.
"""

from __future__ import annotations

from collections import defaultdict

from lab.envs import SwarmParallelEnv
from qserver.merge import QService
from robots.learner import Learner
from swarm.config import ConfigError
from swarm.protocol import IR_FREE, Status

UNSUPPORTED = ("sync_delay_ticks", "sync_jitter_ticks")
"""Settings of `learning` whose emulated staleness this learner does not model: every merge
reaches the replicas before their next decision."""


def train(env: SwarmParallelEnv, seed: int, episodes: int) -> QService:
    """Train on `env` for `episodes` episodes from `reset(seed=seed)`; the Q service, with its
    tables and counters. The agents' Learners (`env.robot`) keep their statistics."""
    lrn = env.scenario.learning
    given = [f"learning.{name}" for name in UNSUPPORTED if getattr(lrn, name)]
    if lrn.merge == "average":
        given.append("learning.merge = average")
    if given:
        raise ConfigError(
            f"{', '.join(given)}: the tabular learner over the environment merges at once"
        )
    service = QService(env.scenario)
    env.reset(seed=seed)
    for episode in range(episodes):
        if episode:
            env.reset()
        chosen = {a: _begin(env, a, service) for a in env.agents}
        while env.agents:
            acting = list(env.agents)
            _, rewards, terminated, truncated, infos = env.step({a: chosen[a][1] for a in acting})
            by_tick: dict[int, list[str]] = defaultdict(list)
            for a in acting:
                by_tick[infos[a]["tick"]].append(a)
            for tick in sorted(by_tick):
                for a in sorted(by_tick[tick], key=lambda a: env.robot(a).robot):
                    done = terminated[a] or truncated[a]
                    state = _learn(env, a, service, chosen[a], rewards[a], terminated[a])
                    if done:
                        env.robot(a).end_episode(Status[infos[a]["status"].upper()])
                    else:  # at the step's last tick: the agent decides again
                        chosen[a] = (state, _choose(env, a, state))
                _merge(env, service, tick, by_tick[tick])
    return service


def _begin(env: SwarmParallelEnv, agent: str, service: QService) -> tuple[int, int]:
    """An agent's first decision of an episode: (state, action)."""
    learner = env.robot(agent)
    _sync(learner, service)
    obs, heard = env.message(agent)
    learner.begin_episode(obs.episode)
    state = learner.encoder.encode(learner.heading_for(obs), heard)
    return state, _choose(env, agent, state)


def _choose(env: SwarmParallelEnv, agent: str, state: int) -> int:
    obs, _ = env.message(agent)
    return env.robot(agent).choose(state, free=all(k == IR_FREE for k in obs.ir_kind))


def _learn(
    env: SwarmParallelEnv,
    agent: str,
    service: QService,
    decided: tuple[int, int],
    reward: float,
    terminal: bool,
) -> int:
    """The transition of an agent's decision into its batch; the state it is in now."""
    learner = env.robot(agent)
    _sync(learner, service)
    obs, heard = env.message(agent)
    state = learner.encoder.encode(learner.heading_for(obs), heard)
    learner.learn((*decided, reward, state, terminal))
    return state


def _merge(env: SwarmParallelEnv, service: QService, tick: int, agents: list[str]) -> None:
    """The batches of a tick's agents, merged in robot order; the deltas to every replica."""
    for agent in sorted(agents, key=lambda a: env.robot(a).robot):
        update = env.robot(agent).outgoing(tick, lockstep=True, flush=True)
        if update is not None:
            service.apply(update)
    service.merged_tick = tick
    learners = [env.robot(a) for a in env.possible_agents]
    for delta in service.take_deltas():
        for learner in learners:
            if delta.table == learner.table_id:
                learner.receive(delta)


def _sync(learner: Learner, service: QService) -> None:
    """The deltas received into the replica; the whole table if one was missed."""
    if not learner.sync(None):
        learner.load_table(service.snapshot(learner.table_id))
