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
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from lab.loop import broadcasts
from robots.learner import Learner
from robots.policy import observation, observation_bounds
from swarm.config import Scenario, load_scenario
from swarm.protocol import NO_ACTION, Cmd, Motion, Obs, Status
from world.core import StepResult, World

if TYPE_CHECKING:
    import rerun

    from viz.view import SwarmView

SCENARIOS = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
"""Where a scenario given by name (`"crossing3"`) is looked up."""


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
    `[map]`; then, with `neighbours` (`learning.policy_neighbours`) K, the K nearest robots
    it hears over its IR links (robots/policy.py `NEIGHBOUR`). Action: a column of
    `learning.actions` (Discrete; the paper's four by default), turned into the command as the
    robot process does; with `continuous`, the command itself,
    (speed m/s, turn rate rad/s) within the robot's limits. Reward: the paper's, every step
    (`learning.reward_*`). Reaching the goal and colliding terminate an agent; the episode's
    tick limit truncates it.
    """

    metadata: ClassVar[dict[str, Any]] = {
        "name": "swarm_v0",
        "render_modes": ["rerun"],
        "is_parallelizable": True,
    }

    def __init__(
        self,
        scenario: Scenario | str | Path,
        continuous: bool = False,
        neighbours: int | None = None,
        render_mode: str | None = None,
        recording: rerun.RecordingStream | None = None,
    ) -> None:
        """`render_mode="rerun"` draws every tick with the swarm viewer's own view
        (viz/view.py, as `swarm viz` draws a running swarm) into `recording`, or into a
        native viewer it spawns; `render()` sends what is drawn so far."""
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode {render_mode!r}: expected None or 'rerun'")
        self.render_mode = render_mode
        self._recording = recording
        self._view: SwarmView | None = None
        changes: dict[str, Any] = {"clock": {"mode": "lockstep"}}
        if neighbours is not None:
            changes["learning"] = {"policy_neighbours": neighbours}
        self.scenario = scenario_of(scenario).replace(**changes)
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
        self._heard_at_end: dict[int, dict[int, Motion]] = {}
        """What each robot whose episode ended heard at its last tick."""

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
        self._heard_at_end.clear()
        self._draw(result)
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
            self._draw(result)
            over = result.episode_over
            for i, o in result.obs.items():
                self._take(i, o)
                if i in acting and i not in ended and Status(o.status).finished:
                    ended[i] = Status(o.status)
                    self._heard_at_end[i] = broadcasts(self._obs, sorted(o.ir_peers))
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
            infos[agent] = {"status": status.name.lower(), "tick": o.tick}
        self.agents = [a for a in self.agents if not (terminated[a] or truncated[a])]
        return obs, rewards, terminated, truncated, infos

    def render(self) -> None:
        """Send the ticks drawn so far to the recording (`render_mode="rerun"`)."""
        if self._view is not None:
            self._view.flush(time.monotonic())

    def close(self) -> None:
        """Send everything drawn, and wait for the recording to take it."""
        if self._view is not None:
            self._view.close(time.monotonic())
            self._view.rec.flush()
            self._view = None

    def _draw(self, result: StepResult) -> None:
        """The tick's State into the view, when rendering: what the world process publishes."""
        if self.render_mode is None:
            return
        assert self._world is not None
        if self._view is None:
            import rerun as rr  # only when rendering

            from viz.view import APP_ID, SwarmView, blueprint

            layout = blueprint(self.scenario)
            rec = self._recording
            if rec is None:
                rec = rr.RecordingStream(APP_ID)
                rec.spawn(default_blueprint=layout)
            else:
                rec.send_blueprint(layout)
            self._view = SwarmView(self.scenario, rec, wall_clock=False)
        self._view.on_state(self._world.state(result.events, result.obs), wall=0.0)

    def robot(self, agent: str) -> Learner:
        """The agent's robot controller that the environment acts through (its encoder, map,
        motion and rewards), for a learner that needs more than the observation vector: the
        project's own tabular learner (lab/tabular.py)."""
        return self._learners[_robot(agent)]

    def message(self, agent: str) -> tuple[Obs, dict[int, Motion]]:
        """The agent's last observation, as the robot process receives it, and the motion
        broadcasts of the robots it hears at that tick (its IR links)."""
        i = _robot(agent)
        return self._obs[i], self._heard(i)

    def _heard(self, i: int) -> dict[int, Motion]:
        if i in self._heard_at_end:  # what it heard as it ended, not what the others did since
            return self._heard_at_end[i]
        return broadcasts(self._obs, sorted(self._obs[i].ir_peers))

    def _command(self, i: int, action: Any) -> Cmd:
        """Robot `i`'s command this tick for `action` (None: standing still)."""
        o, learner = self._obs[i], self._learners[i]
        if action is None:
            return Cmd(i, o.tick, NO_ACTION, 0.0, 0.0)
        if self.continuous:
            speed, turn = (float(v) for v in np.asarray(action, dtype=float))
            return Cmd(i, o.tick, NO_ACTION, speed, turn)
        column = int(action)
        speed, turn = learner.motion(o, learner.heading_for(o), column, self._heard(i))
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
        obs, heard = self.message(agent)
        heading_for = self._learners[i].heading_for(obs)
        return observation(heading_for, (box.low, box.high), heard, self.scenario)


def _robot(agent: str) -> int:
    return int(agent.rpartition("_")[2])


def parallel_env(scenario: Scenario | str | Path, **options: Any) -> SwarmParallelEnv:
    """The PettingZoo parallel environment of a scenario (a Scenario, a path, or a shipped
    scenario's name such as "crossing3"); `options` are SwarmParallelEnv's: `continuous`,
    `neighbours` (`learning.policy_neighbours`, the heard robots each observation holds),
    `render_mode` and `recording`."""
    return SwarmParallelEnv(scenario, **options)


class SwarmEnv(gymnasium.Env):
    """The Gymnasium environment of a one-robot scenario: `SwarmParallelEnv`'s one agent."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rerun"]}

    def __init__(self, scenario: Scenario | str | Path, **options: Any) -> None:
        """`options` are SwarmParallelEnv's (`continuous`, `render_mode`, `recording`)."""
        self.parallel = SwarmParallelEnv(scenario, **options)
        self.render_mode = self.parallel.render_mode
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

    def render(self) -> None:
        self.parallel.render()

    def close(self) -> None:
        self.parallel.close()


SCENES = tuple(sorted(p.stem for p in SCENARIOS.glob("*.toml")))
"""The shipped scenarios `parallel_env` takes by name."""
REGISTERED = {
    "swarm/NarrowPassage-v0": {"scenario": "narrow_passage"},
    "swarm/NarrowPassageContinuous-v0": {"scenario": "narrow_passage", "continuous": True},
    "swarm/NarrowPassageMap-v0": {
        "scenario": load_scenario(SCENARIOS / "narrow_passage.toml").replace(
            map={"memory": "kept", "hit_arc": 0.5, "no_way": "nearest"}
        )
    },
}
"""Gymnasium names of the shipped one-robot scene: its own actions; the command itself
(continuous); its actions heading for the sub-goal of a map the robot keeps (issue 22's)."""
for _name, _kwargs in REGISTERED.items():
    if _name not in gymnasium.registry:
        gymnasium.register(_name, entry_point=SwarmEnv, kwargs=_kwargs)
