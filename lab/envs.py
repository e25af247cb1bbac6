"""The emulator's world as PettingZoo and Gymnasium environments, for learners from elsewhere.

    from lab.envs import parallel_env
    env = parallel_env("crossing3")
    obs, info = env.reset(seed=0)

`SwarmParallelEnv` drives the world core in process (world/run.py's `World`, as lab/loop.py
does): every robot of the scenario is an agent, and each step is one decision (the
`learning.action_ticks` ticks a robot holds an action for). What an agent sees,
what its action does and what it earns come from the robot's own code (`robots.learner.Learner`:
its map and sub-goal with `[map]`, `motion` for the action's unicycle command, `reward` and
`progress` for the paper's rewards), so a policy trained here meets the same robot in the
multi-process swarm. docs/ENVIRONMENTS.md documents the spaces and names.

`SwarmEnv` is the Gymnasium `Env` of a one-robot scenario; importing this module registers
`swarm/NarrowPassage-v0` (and the other shipped one-robot and swarm scenes) with Gymnasium.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from lab.loop import broadcasts
from robots.learner import Learner
from robots.policy import observation, observation_bounds
from swarm.config import Scenario, load_scenario
from swarm.protocol import NO_ACTION, Cmd, Obs, Status
from world.core import World

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
"""Where a scenario given by name (`"crossing3"`) is looked up."""
OBSERVATION = ("ir_kind", "ir_dist", "speed", "goal_bearing", "goal_distance")
"""The observation vector's parts, in order (each sector's kind and distance: 5 entries each
with the paper's five sectors)."""


def scenario_of(scenario: Scenario | str | Path) -> Scenario:
    """A Scenario as given, or loaded from a path or a shipped scenario's name."""
    if isinstance(scenario, Scenario):
        return scenario
    path = Path(scenario)
    if not path.suffix and not path.exists():
        path = SCENARIOS / f"{scenario}.toml"
    return load_scenario(path)


class SwarmParallelEnv(ParallelEnv):
    """Every robot of a scenario as a PettingZoo parallel agent, one decision a step.

    Observation (float32 Box): each IR sector's kind (0 free, 1 obstacle or wall, 2 robot),
    each sector's distance read (m, `ir_range` when free), the robot's speed (m/s), and the
    bearing (rad, left positive) and distance (m) of the goal, or of the map's sub-goal with
    `[map]`. Action: a column of `learning.actions` (Discrete; the paper's four by default),
    turned into the command as the robot process does; with `continuous`, the command itself,
    (speed m/s, turn rate rad/s) within the robot's limits. Reward: the paper's, every step
    (`learning.reward_*`). Reaching the goal and colliding terminate an agent; the episode's
    tick limit truncates it.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "swarm_v0",
        "render_modes": [],
        "is_parallelizable": True,
    }

    def __init__(self, scenario: Scenario | str | Path, continuous: bool = False) -> None:
        self.scenario = scenario_of(scenario).replace(clock={"mode": "lockstep"})
        self.continuous = continuous
        self.possible_agents = [f"robot_{i}" for i in range(self.scenario.n_robots)]
        self.agents: list[str] = []
        rc = self.scenario.robot
        self._observation_space = spaces.Box(*observation_bounds(self.scenario), dtype=np.float32)
        self._max_rate = math.radians(rc.max_turn_rate_deg_s)
        if continuous:
            self._action_space: spaces.Space = spaces.Box(
                np.array([0.0, -self._max_rate], dtype=np.float32),
                np.array([rc.max_speed, self._max_rate], dtype=np.float32),
                dtype=np.float32,
            )
        else:
            self._action_space = spaces.Discrete(self.scenario.learning.n_actions)
        self._world: World | None = None
        self._learners: dict[int, Learner] = {}
        self._obs: dict[int, Obs] = {}
        self._decided: dict[int, tuple[float, float, float]] = {}

    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_space

    def action_space(self, agent: str) -> spaces.Space:
        return self._action_space

    def reset(
        self, seed: int | None = None, options: dict | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        """A new episode; with `seed`, a new world whose start and goal jitter that seed draws
        (the scenario's `seed`, as `swarm up --seed` gives it)."""
        if seed is not None or self._world is None:
            scenario = self.scenario if seed is None else self.scenario.replace(seed=seed)
            self._world = World.for_scenario(scenario)
            for i in range(scenario.n_robots):
                self._world.join(i)
            self._learners = {i: Learner.for_robot(scenario, i) for i in range(scenario.n_robots)}
        result = self._world.reset()
        for i, o in result.obs.items():
            self._take(i, o)
            if self._learners[i].map is not None:
                self._learners[i].map.plan(o)
        self.agents = [f"robot_{i}" for i in sorted(result.obs)]
        return {a: self._observe(a) for a in self.agents}, {a: {} for a in self.agents}

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """One decision of every agent: its action held for `learning.action_ticks` ticks, or
        until its episode ends, as the robot process holds it (Ignore, Follow, Avoid and ORCA
        work their command out anew each tick); the reward is the decision's, as the robot's."""
        world = self._world
        assert world is not None, "reset() first"
        acting = {_robot(a): actions.get(a) for a in self.agents}
        for i in acting:
            o = self._obs[i]
            self._decided[i] = (math.hypot(o.goal_x - o.x, o.goal_y - o.y), o.x, o.y)
        ended: dict[int, Status] = {}
        over = False
        for _ in range(self.scenario.learning.action_ticks):
            commands = {i: self._command(i, a) for i, a in acting.items() if i not in ended}
            result = world.step(commands)
            over = result.episode_over
            for i, o in result.obs.items():
                self._take(i, o)
                if i in acting and i not in ended and Status(o.status).finished:
                    ended[i] = Status(o.status)
            if over or len(ended) == len(acting):
                break
        obs, rewards, terminated, truncated, infos = {}, {}, {}, {}, {}
        for agent in self.agents:
            i = _robot(agent)
            o, learner = self._obs[i], self._learners[i]
            if learner.map is not None and i not in ended:
                learner.map.plan(o)  # a decision's end: the robot plans there
            status = Status(o.status)
            d0, x0, y0 = self._decided[i]
            distance = math.hypot(o.goal_x - o.x, o.goal_y - o.y)
            rewards[agent] = float(
                learner.reward(status, *learner.progress(o, distance, d0, x0, y0))
            )
            terminated[agent] = status in (Status.REACHED, Status.COLLISION)
            truncated[agent] = not terminated[agent] and (status is Status.TIMEOUT or over)
            obs[agent] = self._observe(agent)
            infos[agent] = {"status": status.name.lower()}
        self.agents = [a for a in self.agents if not (terminated[a] or truncated[a])]
        return obs, rewards, terminated, truncated, infos

    def _command(self, i: int, action: Any) -> Cmd:
        """Robot `i`'s command this tick for `action` (None: standing still)."""
        o, learner = self._obs[i], self._learners[i]
        if action is None:
            return Cmd(i, o.tick, NO_ACTION, 0.0, 0.0)
        if self.continuous:
            speed, turn = (float(v) for v in np.asarray(action, dtype=float))
            return Cmd(i, o.tick, NO_ACTION, speed, turn)
        column = int(action)
        neighbours = broadcasts(self._obs, sorted(o.ir_peers))
        speed, turn = learner.motion(o, learner.heading_for(o), column, neighbours)
        return Cmd(i, o.tick, column, speed, turn)

    def _take(self, i: int, o: Obs) -> None:
        """Robot `i`'s new observation, into its map if it has one: sensed every tick, planned on
        where the robot decides or its episode ends (the robot process's own order)."""
        self._obs[i] = o
        learner = self._learners[i]
        if learner.map is not None:
            learner.map.sense(o)
            if Status(o.status).finished:
                learner.map.plan(o)

    def _observe(self, agent: str) -> np.ndarray:
        i = _robot(agent)
        box = self._observation_space
        return observation(self._learners[i].heading_for(self._obs[i]), (box.low, box.high))


def _robot(agent: str) -> int:
    return int(agent.rpartition("_")[2])


def parallel_env(scenario: Scenario | str | Path, continuous: bool = False) -> SwarmParallelEnv:
    """The PettingZoo parallel environment of a scenario (a Scenario, a path, or a shipped
    scenario's name such as "crossing3")."""
    return SwarmParallelEnv(scenario, continuous)


class SwarmEnv(gymnasium.Env):
    """The Gymnasium environment of a one-robot scenario: `SwarmParallelEnv`'s one agent."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}

    def __init__(self, scenario: Scenario | str | Path, continuous: bool = False) -> None:
        self.parallel = SwarmParallelEnv(scenario, continuous)
        if self.parallel.scenario.n_robots != 1:
            raise ValueError(
                f"{self.parallel.scenario.name}: a Gymnasium env takes a one-robot scenario, "
                f"this one has {self.parallel.scenario.n_robots} (use parallel_env)"
            )
        self.agent = self.parallel.possible_agents[0]
        self.observation_space = self.parallel.observation_space(self.agent)
        self.action_space = self.parallel.action_space(self.agent)

    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        obs, infos = self.parallel.reset(seed=seed, options=options)
        return obs[self.agent], infos[self.agent]

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        obs, rewards, terminated, truncated, infos = self.parallel.step({self.agent: action})
        a = self.agent
        return obs[a], rewards[a], terminated[a], truncated[a], infos[a]


REGISTERED = {"swarm/NarrowPassage-v0": "narrow_passage"}
"""Gymnasium names of the shipped one-robot scenes."""
for _name, _scene in REGISTERED.items():
    if _name not in gymnasium.registry:
        gymnasium.register(_name, entry_point=SwarmEnv, kwargs={"scenario": _scene})
