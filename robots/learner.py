"""The robot's learner: rewards, epsilon-greedy Q-learning on a replica, and its actions.

Pure: no zenoh. The adapter in robots/node.py, and lab/inprocess.py in its place, feed it
observations (`act`) and table deltas (`receive`): both run the same step.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from robots.order import ObsOrder
from robots.outbox import Outbox
from robots.policy import Policy, observation, observation_bounds
from swarm import seeding
from swarm.config import Scenario
from swarm.encoders import Encoder, goal_bearing, make_encoder
from swarm.protocol import (
    IR_FREE,
    IR_OBSTACLE,
    IR_ROBOT,
    NO_ACTION,
    Action,
    Cmd,
    Delta,
    Motion,
    Obs,
    Outcome,
    Status,
    Table,
    Transition,
    Update,
    followed_table,
)
from swarm.qlearning import StepSize, delta_arrays, greedy, initial_table, make_q

if TYPE_CHECKING:
    from robots.avoidance import Avoidance, Reciprocal
    from robots.mapping import InternalMap

_STATUS = tuple(Status)
"""Status by value: indexing costs less than the enum's call, which every tick made twice."""


def listens(scenario: Scenario) -> bool:
    """Whether a robot of `scenario` uses its neighbours' motion broadcasts: its encoder reads
    them, its Avoid or ORCA action steers by them, or a policy's observation holds them
    (robots that do not, need not hear them)."""
    steers = {"avoid", "orca"} & set(scenario.learning.actions)
    policy_hears = scenario.learning.policy_neighbours > 0
    return make_encoder(scenario).uses_neighbours or bool(steers) or policy_hears


@dataclass
class RobotStats:
    """What a robot counts about itself (written to the run directory on exit)."""

    ticks: int = 0
    episodes: int = 0
    reached: int = 0
    collisions: int = 0
    timeouts: int = 0
    updates_sent: int = 0
    updates_dropped: int = 0
    """Transitions of batches lost on the way by `learning.update_loss` or an injected link
    fault (never resent)."""
    reward_sum: float = 0.0
    explored: int = 0
    deltas_applied: int = 0
    table_pulls: int = 0
    stale_acts: int = 0
    rejected: int = 0
    obs_out_of_order: int = 0
    """Observations refused because they cannot follow the last one acted on (robots/order.py;
    also counted in `rejected`)."""
    episodes_log: list[RobotEpisode] = field(default_factory=list)
    """One entry per finished episode (not written to the counters file)."""


@dataclass
class RobotEpisode:
    """What a robot saw of one of its episodes."""

    episode: int
    outcome: Outcome
    ticks: int
    reward: float
    table_version: int
    """Version of its replica when the episode ended."""
    decisions: int
    explored: int


class Learner:
    """One robot's controller: picks one of the paper's actions per tick and learns from rewards.

    Models a disc robot with unicycle actuators (speed in m/s, turn rate in rad/s). The episode
    of the robot ends (terminated) when it reaches its target or collides, or is truncated
    (timeout) by the world; terminal transitions do not bootstrap, truncated ones do.
    """

    @classmethod
    def for_robot(cls, scenario: Scenario, robot: int) -> Learner:
        """Robot `robot`'s learner, drawing from its seed's streams (`swarm.seeding`)."""
        return cls(scenario, robot, seeding.robot(scenario.seed, robot))

    def __init__(
        self,
        scenario: Scenario,
        robot: int,
        rng: np.random.Generator,
        loss_rng: np.random.Generator | None = None,
        jitter_rng: np.random.Generator | None = None,
    ) -> None:
        self.scenario = scenario
        self.robot = robot
        self.lockstep = scenario.clock.mode == "lockstep"
        self.table_id = followed_table(scenario.learning.sharing, robot)
        """The table it acts on, pulls and takes the deltas of."""
        self.rng = rng
        self.loss_rng = loss_rng or seeding.update_loss(scenario.seed, robot)
        """Draws the emulated update loss, apart from `rng` so exploration does not change."""
        self.jitter_rng = jitter_rng or seeding.sync_jitter(scenario.seed, robot)
        """Draws the emulated jitter of the merges' arrival (`learning.sync_jitter_ticks`)."""
        self._arrived = -1
        """With jitter: the last merged tick that has reached this robot."""
        self._next_arrival: tuple[int, int] | None = None
        """With jitter: the next merged tick and the tick it reaches this robot."""
        self.encoder: Encoder = make_encoder(scenario)
        self.actions = tuple(Action[name.upper()] for name in scenario.learning.actions)
        """What each column of the table does (`learning.actions`)."""
        self.n_actions = len(self.actions)
        self.free_action = self.actions.index(Action.IGNORE) if Action.IGNORE in self.actions else 0
        """The column `learning.free_space = "forward"` takes: Ignore, or the first action."""
        self.steering: dict[Action, Avoidance | Reciprocal] = {}
        """The motion of each of the Avoid and ORCA actions the robot has."""
        if {Action.AVOID, Action.ORCA} & set(self.actions):
            from robots.avoidance import Avoidance, Reciprocal

            kinds = {Action.AVOID: Avoidance, Action.ORCA: Reciprocal}
            self.steering = {a: kinds[a](scenario) for a in self.actions if a in kinds}
        self.replica = initial_table(scenario.learning, self.encoder)
        self.q = make_q(self.encoder, scenario.learning.value_bounds)
        """The Q arithmetic on the replica: a table's, or linear over tiles (`encoder = "tiles"`)."""
        self.step_size = StepSize.of(scenario.learning)
        self.visits = np.zeros(self.replica.shape, dtype=np.int64)
        """The robot's own updates of each (row, action), which set its local step size
        under `learning.alpha_schedule = "visits"` (the Q service counts every robot's)."""
        self.version = 0
        """Server version the replica reflects (the last delta or table applied)."""
        self.merged_tick = -1
        """Lockstep: the last tick the Q service had merged in what the replica holds."""
        self.pending: list[Delta] = []
        """Deltas received and not yet applied (lockstep applies them only when they are due)."""
        self.batch: list[Transition] = []
        self.batch_deltas: list[float] = []
        self.batch_age = 0
        self.outbox = Outbox(robot, scenario.learning.max_unacked)
        """Its batches' sequence numbers, and those not acknowledged yet."""
        self.stats = RobotStats()
        self._episode = RobotEpisode(-1, "", 0, 0.0, 0, 0, 0)
        self._prev: tuple[int, int, int, float, int, float, float] | None = None
        """The decision in force: episode, state, action, distance at decision, ticks held, and
        the position it was taken at."""
        self.map: InternalMap | None = None
        """The robot's own occupancy map and way round (`map.memory`), or None."""
        if scenario.map.memory != "off":
            from robots.mapping import InternalMap  # its extensions: only in robots that map

            self.map = InternalMap(scenario)
        self.order = ObsOrder(scenario.episode.max_ticks)
        """The episode and tick acted on last, which the next observation must follow."""
        self.policy: Policy | None = None
        """A policy of one's own (`--policy`, robots/policy.py) that chooses in place of the
        table: the robot then learns nothing (its Updates carry no transitions)."""
        self.observation_bounds = observation_bounds(scenario)
        """What the policy's observation is clipped to."""

    # --- the table replica ------------------------------------------------------------------

    def needed_tick(self, tick: int) -> int:
        """Lockstep: acting at `tick` uses the table merged up to this tick: the tick before,
        `sync_delay_ticks` earlier, and with `sync_jitter_ticks` the last merge that has
        arrived, each one a further 0..j ticks late but never before the one ahead of it."""
        lrn = self.scenario.learning
        if not lrn.sync_jitter_ticks:
            return tick - 1 - lrn.sync_delay_ticks
        while True:
            if self._next_arrival is None:
                merged = self._arrived + 1
                late = int(self.jitter_rng.integers(0, lrn.sync_jitter_ticks + 1))
                self._next_arrival = (merged, merged + 1 + lrn.sync_delay_ticks + late)
            merged, at = self._next_arrival
            if at > tick:
                return self._arrived
            self._arrived, self._next_arrival = merged, None

    def has_table_for(self, tick: int) -> bool:
        """Lockstep: whether the deltas needed to act at `tick` are here."""
        have = max([self.merged_tick, *(d.tick for d in self.pending)])
        return have >= self.needed_tick(tick)

    def sync(self, tick: int | None) -> bool:
        """Apply the pending deltas due to act at `tick` (all of them if None), in version order.

        False if a version was missed: the caller pulls the whole table.
        """
        # needed_tick first, pending or not: with sync_jitter_ticks it draws the jitter stream.
        need = None if tick is None else self.needed_tick(tick)
        if not self.pending:
            return True
        due = sorted(
            (d for d in self.pending if need is None or d.tick <= need), key=lambda d: d.version
        )
        self.pending = [d for d in self.pending if need is not None and d.tick > need]
        return all(self.apply_delta(d) for d in due)

    def world_lost(self) -> None:
        """The world vanished: a world that comes back starts new episodes, so no transition
        may span the gap."""
        self._prev = None
        self.order.forget()

    def receive(self, delta: Delta) -> str | None:
        """Take in a delta of the followed table: its acknowledgements at once, its entries at
        the step it is due (`sync`); or why it is refused, counted in `rejected`."""
        why = self.check_delta(delta)
        if why:
            self.stats.rejected += 1
            return why
        self.outbox.take_acks(delta.acks)
        self.pending.append(delta)
        return None

    def check_delta(self, delta: Delta) -> str | None:
        """Why this delta cannot come from the Q service of this scenario, or None."""
        # Most ticks' deltas are empty. Builtins on packed columns: every robot checks every delta.
        if delta.states or delta.actions or delta.values:
            states, actions, values = delta.columns()
            n = self.replica.shape[0]
            k = self.n_actions
            if max(states) >= n or max(actions) >= k:
                pairs = zip(states, actions, strict=True)
                s, a = next((s, a) for s, a in pairs if s >= n or a >= k)
                return f"entry ({s}, {a}) outside the {n} x {k} table"
            low, high = self.value_bounds
            # Summed TD deltas of several robots may overshoot a bound; the Q-learning merge may not.
            if self.scenario.learning.merge != "q_learning":
                low, high = -math.inf, math.inf
            if not (low <= min(values) and max(values) <= high and all(map(math.isfinite, values))):
                bad = next(v for v in values if not (low <= v <= high and math.isfinite(v)))
                return f"value {bad:g} outside [{low:g}, {high:g}]"
        if delta.base_version > delta.version:
            return f"base version {delta.base_version} after version {delta.version}"
        return None

    @functools.cached_property
    def value_bounds(self) -> tuple[float, float]:
        """Bounds no Q-value of this scenario's rewards can leave (`LearningConfig.value_bounds`)."""
        return self.scenario.learning.value_bounds

    def apply_delta(self, delta: Delta) -> bool:
        """Overwrite the entries the server changed; False if a version was missed (pull the table)."""
        if delta.version <= self.version:
            return True
        if delta.base_version != self.version:
            return False
        if delta.actions:
            states, actions, values = delta_arrays(delta)
            self.replica[states, actions] = values
        self.version = delta.version
        self.merged_tick = max(self.merged_tick, delta.tick)
        self.stats.deltas_applied += 1
        return True

    def load_table(self, table: Table, resume: bool = False) -> None:
        """Take the whole table and its acknowledgements (`Outbox.take_acks`, which `resume`
        passes on); ValueError if it does not fit this scenario."""
        values = np.frombuffer(table.values, dtype="<f8")
        if (
            table.n_states != self.replica.shape[0]
            or table.n_actions != self.n_actions
            or values.size != self.replica.size
        ):
            raise ValueError(
                f"table of {table.n_states} x {table.n_actions} does not fit the scenario's "
                f"{self.replica.shape[0]} x {self.n_actions} (encoder, learning.actions)"
            )
        if not np.all(np.isfinite(values)):
            raise ValueError("table holds non-finite values")
        self.replica[:] = values.reshape(self.replica.shape)
        self.version = table.version
        self.pending = [d for d in self.pending if d.version > table.version]
        self.merged_tick = max(self.merged_tick, table.tick)
        self.stats.table_pulls += 1
        self.outbox.take_acks(table.acks, resume)

    # --- one tick ---------------------------------------------------------------------------

    def check(self, obs: Obs) -> str | None:
        """Why this observation cannot come from the world of this scenario, or cannot follow the
        last one acted on (counted in `obs_out_of_order`), or None."""
        n = len(self.scenario.robot.sensor_angles_deg)
        if len(obs.ir_kind) != n or len(obs.ir_dist) != n:
            return f"{len(obs.ir_kind)} IR kinds and {len(obs.ir_dist)} distances, expected {n}"
        if any(k not in (IR_FREE, IR_OBSTACLE, IR_ROBOT) for k in obs.ir_kind):
            return f"IR kinds {obs.ir_kind} outside {{0, 1, 2}}"
        if obs.status not in (Status.RUNNING, Status.REACHED, Status.COLLISION, Status.TIMEOUT):
            return f"status {obs.status} is not one a robot is sent"
        why = self.order.refuse(obs.episode, obs.tick)
        if why:
            self.stats.obs_out_of_order += 1
        return why

    def act(
        self,
        obs: Obs,
        neighbours: Mapping[int, Motion],
        pull: Callable[[], object],
        lose: Callable[[], bool] | None = None,
    ) -> tuple[Cmd, Update | None]:
        """One tick of the robot, on a checked observation (`check`): apply the deltas due,
        pulling the whole table through `pull` if a version was missed; learn and choose
        (`step`); and the batch to send now, if any (`send`, which asks `lose`)."""
        if not self.sync(obs.tick if self.lockstep else None):
            pull()
        cmd, _ = self.step(obs, neighbours)
        # A robot whose episode ended acts no more until the next one: its batch goes now.
        return cmd, self.send(obs.tick, obs.status != Status.RUNNING, lose)

    def send(
        self, tick: int, flush: bool = False, lose: Callable[[], bool] | None = None
    ) -> Update | None:
        """The batch to send now (`outgoing`). `lose`, asked only when there is a batch, says
        whether an injected link fault loses it (the adapter's faults draw only then)."""
        lost = lose is not None and bool(self.batch) and lose()
        return self.outgoing(tick, self.lockstep, flush, lost)

    def reward(self, status: Status, distance: float, prev_distance: float) -> float:
        """The paper's rewards: reaching, colliding, or a step that took the robot further."""
        lrn = self.scenario.learning
        if status is Status.COLLISION:
            return lrn.reward_collision
        if status is Status.REACHED:
            return lrn.reward_reached
        return lrn.reward_away if distance > prev_distance else 0.0

    def step(self, obs: Obs, neighbours: Mapping[int, Motion]) -> tuple[Cmd, Transition | None]:
        """Learn from the last action's outcome and choose the next one.

        An action is held for `learning.action_ticks` ticks; the transition of a decision is
        made at the next decision or when the episode ends for the robot. Returns the command
        for this tick and that transition (None on ticks without one).
        """
        lrn = self.scenario.learning
        status = _STATUS[obs.status]
        self.order.acted(obs.episode, obs.tick)
        prev = self._prev if self._prev is not None and self._prev[0] == obs.episode else None
        if prev is None:
            self.begin_episode(obs.episode)
        self.stats.ticks += 1
        self._episode.ticks += 1
        if self.map is not None:
            self.map.sense(obs)
        if prev is not None and not status.finished and prev[4] < lrn.action_ticks:
            self._prev = (*prev[:4], prev[4] + 1, *prev[5:])
            speed, turn = self.motion(obs, self.heading_for(obs), prev[2], neighbours)
            return Cmd(self.robot, obs.tick, prev[2], speed, turn), None
        if self.map is not None:
            self.map.plan(obs)
        heading_for = self.heading_for(obs)
        state = self.encoder.encode(heading_for, neighbours)
        distance = math.hypot(obs.goal_x - obs.x, obs.goal_y - obs.y)
        transition: Transition | None = None
        if prev is not None:
            _, s0, a0, d0, _, x0, y0 = prev
            r = self.reward(status, *self.progress(obs, distance, d0, x0, y0))
            terminal = status in (Status.REACHED, Status.COLLISION)
            transition = (s0, a0, r, state, terminal)
            self.learn(transition)
        if status.finished:
            self.end_episode(status)
            return Cmd(self.robot, obs.tick, NO_ACTION, 0.0, 0.0), transition
        if self.policy is not None:
            seen = observation(heading_for, self.observation_bounds, neighbours, self.scenario)
            action = self.policy(seen)
        else:
            action = self.choose(state, free=all(k == IR_FREE for k in obs.ir_kind))
        self._prev = (obs.episode, state, action, distance, 1, obs.x, obs.y)
        speed, turn = self.motion(obs, heading_for, action, neighbours)
        return Cmd(self.robot, obs.tick, action, speed, turn), transition

    def learn(self, transition: Transition) -> None:
        """Take a decision's outcome: into its reward sums, and unless the table is frozen or a
        policy chooses, into the batch for the Q service (and the replica, with
        `learning.local_updates`). lab/tabular.py's learner over the environment calls it too."""
        lrn = self.scenario.learning
        r = transition[2]
        self.stats.reward_sum += r
        self._episode.reward += r
        if lrn.frozen or self.policy is not None:
            return
        self.batch.append(transition)
        if lrn.merge == "td_delta":  # a constant step size (the config says so)
            self.batch_deltas.append(
                self.q.td_delta(self.replica, transition, lrn.alpha, lrn.gamma)
            )
        if lrn.local_updates:
            self.q.update(self.replica, transition, self.step_size, lrn.gamma, self.visits)

    def heading_for(self, obs: Obs) -> Obs:
        """The observation as the encoder and the actions take it: with a map, its goal is the
        sub-goal on the way round (`InternalMap.subgoal`); without one, the goal itself."""
        if self.map is None:
            return obs
        x, y = self.map.subgoal(obs)
        return dataclasses.replace(obs, goal_x=x, goal_y=y)

    def progress(
        self, obs: Obs, distance: float, d0: float, x0: float, y0: float
    ) -> tuple[float, float]:
        """The distances to the goal now and at the last decision that the away reward compares:
        straight ones, or with `map.progress = "path"` both ways' lengths on the current map
        (the straight ones if the map has no way from either place)."""
        if self.map is None or self.scenario.map.progress == "straight":
            return distance, d0
        now, then = self.map.path_distance(obs.x, obs.y), self.map.path_distance(x0, y0)
        if math.isfinite(now) and math.isfinite(then):
            return now, then
        return distance, d0

    def outgoing(
        self, tick: int, lockstep: bool, flush: bool = False, lost: bool = False
    ) -> Update | None:
        """The batch to send now, if any: in lockstep one per tick (empty ones too, so the Q
        service can close the tick); otherwise every `learning.batch_ticks` ticks, or on `flush`.

        A batch lost on the way (`lost`, an injected link fault, or `learning.update_loss`), or
        one beyond `learning.max_unacked` unacknowledged ones (`Outbox.number`), is counted in
        `updates_dropped` and takes no sequence number, so nothing waits for it."""
        self.batch_age += 1
        due = flush or self.batch_age >= self.scenario.learning.batch_ticks
        if not lockstep and (not self.batch or not due):
            return None
        seq: int | None = 0
        if self.batch:
            self.stats.updates_sent += len(self.batch)
            if (
                lost
                or (
                    self.scenario.learning.update_loss
                    and self.loss_rng.random() < self.scenario.learning.update_loss
                )
                or (seq := self.outbox.number()) is None
            ):
                self.stats.updates_dropped += len(self.batch)
                self.batch, self.batch_deltas, self.batch_age = [], [], 0
                return Update.of(self.robot, 0, tick, self.version, ()) if lockstep else None
        update = Update.of(
            self.robot, seq, tick, self.version, tuple(self.batch), tuple(self.batch_deltas)
        )
        self.batch = []
        self.batch_deltas = []
        self.batch_age = 0
        return update

    def begin_episode(self, episode: int) -> None:
        """The robot's first tick of `episode`: counted, and its log begun."""
        self.stats.episodes += 1
        self._episode = RobotEpisode(episode, "", 0, 0.0, self.version, 0, 0)

    def end_episode(self, status: Status) -> None:
        """The robot's episode ended with `status`: counted and logged, no decision in force."""
        self._episode.outcome = status.outcome
        if status is Status.REACHED:
            self.stats.reached += 1
        elif status is Status.COLLISION:
            self.stats.collisions += 1
        elif status is Status.TIMEOUT:
            self.stats.timeouts += 1
        self._prev = None
        self._episode.table_version = self.version
        self.stats.episodes_log.append(self._episode)

    @property
    def epsilon(self) -> float:
        """The exploration ratio now: `learning.epsilon`, decayed over the robot's episodes."""
        lrn = self.scenario.learning
        if lrn.frozen:
            return 0.0
        if not lrn.epsilon_decay_episodes:
            return lrn.epsilon
        done = min(1.0, (self.stats.episodes - 1) / lrn.epsilon_decay_episodes)
        return lrn.epsilon + (lrn.epsilon_final - lrn.epsilon) * done

    def choose(self, state: int, free: bool = False) -> int:
        """Epsilon-greedy (Forward in free space if `learning.free_space` says so); always draws
        twice so the random stream does not depend on the table."""
        explore = self.rng.random() < self.epsilon
        random_action = int(self.rng.integers(self.n_actions))
        self._episode.decisions += 1
        if free and self.scenario.learning.free_space == "forward":
            return self.free_action
        if explore:
            self.stats.explored += 1
            self._episode.explored += 1
            return random_action
        return greedy(self.q.values(self.replica, state))

    def motion(
        self, obs: Obs, heading_for: Obs, column: int, neighbours: Mapping[int, Motion]
    ) -> tuple[float, float]:
        """The unicycle command (speed m/s, turn rate rad/s) that carries out the action of
        `column` for one tick, on `obs` heading for the goal of `heading_for`."""
        cfg = self.scenario.robot
        action = self.actions[column]
        if action is Action.STOP:
            return 0.0, 0.0
        steering = self.steering.get(action)
        if steering is not None:
            return steering.motion(obs, neighbours, (heading_for.goal_x, heading_for.goal_y))
        if action in (Action.TURN_L, Action.TURN_R):
            rate = math.radians(cfg.turn_rate_deg_s)
            return cfg.max_speed * cfg.turn_speed_factor, rate if action is Action.TURN_L else -rate
        bearing = goal_bearing(heading_for)
        max_rate = math.radians(cfg.max_turn_rate_deg_s)
        turn = max(-max_rate, min(max_rate, bearing / self.scenario.clock.tick_s))
        speed = cfg.max_speed * (1.0 if action is Action.IGNORE else cfg.follow_speed_factor)
        return speed, turn
