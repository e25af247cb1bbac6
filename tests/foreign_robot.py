"""A robot written from docs/PROTOCOL.md alone, with `zenoh`, `msgpack` and the standard library.

It imports nothing of the project (tests/test_foreign_client.py checks this file's imports, and
the modules it had loaded when it exits), so it shows what a stranger needs of the docs to take
part in a swarm: the session setup, the messages, the scenario of the Config reply, the state
numbering, what one transition is, the lockstep order of a tick, and the sequence numbers and
acknowledgements that make every transition count once across a Q service restart.

    python tests/foreign_robot.py ID --swarm NAME --connect ENDPOINT --out COUNTERS.json

It drives robot ID of a lockstep swarm: epsilon-greedy Watkins Q-learning on its own replica of
the shared table, the paper's four actions as unicycle commands, one Update per observation.
It reads no IR broadcasts, so as a robot it takes only the encoders that read none; the state
functions of all eight are here (the test checks them against the docs' worked examples). On
SIGTERM or SIGINT it waits (at most 5 s) for its batches to be acknowledged, writes its
counters to COUNTERS.json and closes its session.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import queue
import random
import signal
import struct
import sys
import time
from collections import OrderedDict, namedtuple
from typing import ClassVar

import msgpack
import zenoh

SCHEMA_VERSION = 3
OBS, CMD, MOTION, UPDATE, DELTA, TABLE, CONFIG = 1, 2, 3, 4, 5, 6, 9
RUNNING, REACHED, COLLISION, TIMEOUT = 0, 1, 2, 3
IGNORE, FOLLOW, TURN_L, TURN_R = 0, 1, 2, 3
N_ACTIONS = 4
NO_ACTION = -1
FREE = 0
ACK_WAIT_S = 5.0
READS_NO_BROADCASTS = ("paper", "goal", "bands", "kind", "kind_bands", "kind_side")

Obs = namedtuple(
    "Obs",
    "tick episode status x y heading speed goal_x goal_y ir_kind ir_dist ir_peers",
)
"""The Obs message's fields, in wire order."""
Motion = namedtuple("Motion", "robot tick x y heading speed")
"""The Motion message's fields, in wire order."""
Transition = namedtuple("Transition", "state action reward next_state terminal")


# --- the wire ---------------------------------------------------------------------------------


def pack(kind: int, *fields) -> bytes:
    """One message: the array [schema version, kind, field, ...]."""
    return msgpack.packb([SCHEMA_VERSION, kind, *fields])


def unpack(data: bytes, kind: int, arity: int) -> list:
    """The fields of a message of `kind`; ValueError if it is not one."""
    try:
        raw = msgpack.unpackb(data, raw=False, strict_map_key=False)
    except Exception as exc:
        raise ValueError(f"not MessagePack: {exc}") from None
    if not isinstance(raw, list) or raw[:2] != [SCHEMA_VERSION, kind] or len(raw) != 2 + arity:
        raise ValueError(f"not a version {SCHEMA_VERSION} message of kind {kind}")
    return raw[2:]


ZENOH_CONFIG = """{
  mode: "peer",
  connect: { endpoints: ["tcp/127.0.0.1:7447"], timeout_ms: 5000, exit_on_failure: true },
  listen: { endpoints: ["tcp/127.0.0.1:0"] },
  scouting: {
    multicast: { enabled: false },
    gossip: { autoconnect: { router: [], peer: ["router"], client: ["router"] } },
  },
  transport: { link: { tx: { lease: 2000, keep_alive: 4 } }, shared_memory: { enabled: false } },
}"""
"""PROTOCOL.md's minimal config of a robot that reads no broadcasts, as a peer."""


def zenoh_config_json5(endpoint: str) -> str:
    """The minimal config, linked to the router at `endpoint` instead of the default one."""
    return ZENOH_CONFIG.replace('"tcp/127.0.0.1:7447"', json.dumps(endpoint))


# --- state encoders ---------------------------------------------------------------------------


def goal_bearing(obs: Obs) -> float:
    """The goal's bearing in [-pi, pi], positive to the robot's left."""
    return math.remainder(
        math.atan2(obs.goal_y - obs.y, obs.goal_x - obs.x) - obs.heading, math.tau
    )


def goal_bin(obs: Obs) -> int:
    """0 ahead (|b| <= pi/4), 3 behind (|b| >= 3pi/4), else 1 left or 2 right."""
    b = goal_bearing(obs)
    if abs(b) <= math.pi / 4:
        return 0
    if abs(b) >= 3 * math.pi / 4:
        return 3
    return 1 if b > 0 else 2


def goal_side(obs: Obs) -> int:
    """0 when the goal is to the left or straight ahead, 1 to the right."""
    return 0 if goal_bearing(obs) >= 0 else 1


def contact_time(dx: float, dy: float, vx: float, vy: float, reach: float) -> float:
    """When |(dx, dy) + (vx, vy) t| first equals reach: 0 if it is below already, inf never."""
    if math.hypot(dx, dy) <= reach:
        return 0.0
    a, b = vx * vx + vy * vy, 2 * (dx * vx + dy * vy)
    c = dx * dx + dy * dy - reach * reach
    disc = b * b - 4 * a * c
    if b >= 0 or disc < 0:
        return math.inf
    return (-b - math.sqrt(disc)) / (2 * a)


class Encoder:
    """Sector digits, digit 0 the first sensor (90 degrees: the left), optionally times a goal
    factor: state = sum d_i * radix**i + radix**n * g."""

    RADIX: ClassVar[dict[str, int]] = {
        "paper": 2,
        "goal": 2,
        "bands": 3,
        "kind": 3,
        "kind_bands": 5,
        "kind_side": 3,
        "motion": 3,
        "motion_goal": 3,
        "kind_ttc": 4,
        "tiles": 4,
    }
    FACTOR: ClassVar[dict] = {"goal": goal_bin, "motion_goal": goal_bin, "kind_side": goal_side}
    VALUES: ClassVar[dict] = {goal_bin: 4, goal_side: 2}

    def __init__(self, name: str, robot: dict, learning: dict | None = None) -> None:
        if name not in self.RADIX:
            raise ValueError(f"unknown encoder {name!r}")
        self.name = name
        self.ir_range = robot["ir_range"]
        self.radix = self.RADIX[name]
        self.angles = [math.radians(a) for a in robot["sensor_angles_deg"]]
        self.half_width = math.radians(robot["sensor_half_width_deg"])
        self.near = robot["ir_range"] / 2
        self.radius = robot["radius"]
        self.sectors = self.radix ** len(self.angles)
        self.factor = self.FACTOR.get(name)
        self.n_states = self.sectors * (self.VALUES[self.factor] if self.factor else 1)
        if name == "tiles":  # PROTOCOL.md, "Tiles"
            n = len(self.angles)
            self.tilings, self.bins = learning["tilings"], learning["tile_bins"]
            self.levels = self.tilings * self.bins
            self.n_states = self.levels**n * 4**n * 2 * self.levels

    def digits(self, obs: Obs, heard: list[Motion]) -> list[int]:
        kinds, dists = obs.ir_kind, obs.ir_dist
        if self.name in ("paper", "goal"):
            return [0 if k == FREE else 1 for k in kinds]
        if self.name == "bands":
            return [
                0 if k == FREE else 2 if d < self.near else 1
                for k, d in zip(kinds, dists, strict=True)
            ]
        if self.name in ("kind", "kind_side"):
            return list(kinds)
        if self.name == "kind_bands":
            return [
                0 if k == FREE else 2 * k - 1 + (d < self.near)
                for k, d in zip(kinds, dists, strict=True)
            ]
        ttc = self.name in ("kind_ttc", "tiles")
        digits = list(kinds) if ttc else [0 if k == FREE else 1 for k in kinds]
        vx, vy = obs.speed * math.cos(obs.heading), obs.speed * math.sin(obs.heading)
        for m in heard:
            dx, dy = m.x - obs.x, m.y - obs.y
            ux, uy = m.speed * math.cos(m.heading), m.speed * math.sin(m.heading)
            if ttc:
                if contact_time(dx, dy, ux - vx, uy - vy, 2 * self.radius) > 1.0:
                    continue  # no contact within the horizon, 1 s
            elif (ux - vx) * dx + (uy - vy) * dy >= 0:
                continue  # motion, motion_goal: not approaching
            bearing = math.atan2(dy, dx) - obs.heading
            for i, angle in enumerate(self.angles):
                if abs(math.remainder(bearing - angle, math.tau)) <= self.half_width:
                    digits[i] = 3 if ttc else 2
        return digits

    def state(self, obs: Obs, heard: list[Motion] = ()) -> int:
        if self.name == "tiles":
            return self.tile_state(obs, self.digits(obs, list(heard)))
        sectors = sum(d * self.radix**i for i, d in enumerate(self.digits(obs, list(heard))))
        return sectors + (self.sectors * self.factor(obs) if self.factor else 0)

    def tile_state(self, obs: Obs, digits: list[int]) -> int:
        """bearing level + B * (digits' number + 4**n * distance levels' number), sector 0 the
        least significant digit of both."""
        levels = 0
        for i, (k, d) in enumerate(zip(digits, obs.ir_dist, strict=True)):
            x = 1.0 if k == FREE else min(1.0, max(0.0, d / self.ir_range))
            levels += min(int(x * self.levels), self.levels - 1) * self.levels**i
        pattern = sum(k * 4**i for i, k in enumerate(digits))
        b = 2 * self.levels
        u = (goal_bearing(obs) + math.pi) / math.tau
        return min(int(u * b), b - 1) + b * (pattern + 4 ** len(digits) * levels)

    def tile_rows(self, state: int) -> list[int]:
        """The rows a tiles state activates: per tiling j and sector i, then the pattern's."""
        n, k, m = len(self.angles), self.tilings, self.bins
        b = 2 * self.levels
        rest, bearing = divmod(state, b)
        rest, pattern = divmod(rest, 4**n)
        digits = [pattern // 4**i % 4 for i in range(n)]
        levels = [rest // self.levels**i % self.levels for i in range(n)]
        block = (m + 1) * 4 * 2 * m
        rows = []
        for j in range(k):
            b_tile = (bearing + 3 * j % k) // k % (2 * m)
            for i in range(n):
                d_tile = (levels[i] + j % k) // k
                rows.append((j * n + i) * block + (d_tile * 4 + digits[i]) * 2 * m + b_tile)
        quarter = (4 * bearing + b // 2) // b % 4
        return [*rows, k * n * block + pattern * 4 + quarter]


# --- deciding and learning --------------------------------------------------------------------


class Brain:
    """Decisions held for `action_ticks` Obs, one transition per decision, epsilon-greedy on the
    replica, Watkins updates on it, the actions as unicycle commands (PROTOCOL.md, "Decisions,
    transitions and rewards")."""

    def __init__(self, scenario: dict, rng: random.Random) -> None:
        self.robot = scenario["robot"]
        self.learning = scenario["learning"]
        self.tick_s = scenario["clock"]["tick_s"]
        self.encoder = Encoder(self.learning["encoder"], self.robot)
        self.q = [[0.0] * N_ACTIONS for _ in range(self.encoder.n_states)]
        self.visits: dict[tuple[int, int], int] = {}
        """This robot's own updates of each (state, action): its local step size."""
        self.rng = rng
        self.decision: tuple[int, int, int, float, int] | None = None
        """episode, state, action, distance at the decision, Obs it has been held for."""
        self.episodes = 0
        self.decisions = 0
        self.explored = 0

    def forget(self) -> None:
        """The world went away: no transition spans its restart."""
        self.decision = None

    @property
    def epsilon(self) -> float:
        lrn = self.learning
        if lrn["frozen"]:
            return 0.0
        if not lrn["epsilon_decay_episodes"]:
            return lrn["epsilon"]
        done = min(1.0, (self.episodes - 1) / lrn["epsilon_decay_episodes"])
        return lrn["epsilon"] + (lrn["epsilon_final"] - lrn["epsilon"]) * done

    def reward(self, status: int, distance: float, at_decision: float) -> float:
        if status == COLLISION:
            return self.learning["reward_collision"]
        if status == REACHED:
            return self.learning["reward_reached"]
        return self.learning["reward_away"] if distance > at_decision else 0.0

    def command(self, obs: Obs, action: int) -> tuple[float, float]:
        """(speed m/s, turn rate rad/s) of `action` at this Obs."""
        r = self.robot
        if action in (TURN_L, TURN_R):
            rate = math.radians(r["turn_rate_deg_s"])
            return r["max_speed"] * r["turn_speed_factor"], rate if action == TURN_L else -rate
        limit = math.radians(r["max_turn_rate_deg_s"])
        turn = max(-limit, min(limit, goal_bearing(obs) / self.tick_s))
        factor = 1.0 if action == IGNORE else r["follow_speed_factor"]
        return r["max_speed"] * factor, turn

    def learn(self, t: Transition) -> float:
        """Q(s,a) += alpha * (target - Q(s,a)) on the replica (if local updates); the TD delta.
        alpha is `learning.alpha`, or under the "visits" schedule max(alpha_min, alpha (1 + n)
        ** -alpha_decay), n this robot's earlier updates of (s, a)."""
        lrn = self.learning
        q = self.q[t.state][t.action]
        target = t.reward if t.terminal else t.reward + lrn["gamma"] * max(self.q[t.next_state])
        n = self.visits.get((t.state, t.action), 0)
        self.visits[t.state, t.action] = n + 1
        alpha = lrn["alpha"]
        if lrn["alpha_schedule"] == "visits":
            alpha = max(lrn["alpha_min"], alpha * (1.0 + n) ** -lrn["alpha_decay"])
        delta = alpha * (target - q)
        if lrn["local_updates"]:
            self.q[t.state][t.action] = q + delta
        return delta

    def choose(self, state: int, free: bool) -> int:
        self.decisions += 1
        if free and self.learning["free_space"] == "forward":
            return IGNORE
        if self.rng.random() < self.epsilon:
            self.explored += 1
            return self.rng.randrange(N_ACTIONS)
        row = self.q[state]
        return row.index(max(row))  # the first of the highest

    def step(self, obs: Obs, heard: list[Motion] = ()):
        """(action, speed, turn rate, the transition this Obs completed or None, its TD delta)."""
        k = self.learning["action_ticks"]
        final = obs.status != RUNNING
        held = self.decision if self.decision and self.decision[0] == obs.episode else None
        if held is None:
            self.episodes += 1
        if held is not None and not final and held[4] < k:
            self.decision = (*held[:4], held[4] + 1)
            return (held[2], *self.command(obs, held[2]), None, None)
        state = self.encoder.state(obs, heard)
        distance = math.hypot(obs.goal_x - obs.x, obs.goal_y - obs.y)
        transition = delta = None
        if held is not None:
            _, s0, a0, d0, _ = held
            r = self.reward(obs.status, distance, d0)
            transition = Transition(s0, a0, r, state, obs.status in (REACHED, COLLISION))
            if not self.learning["frozen"]:
                delta = self.learn(transition)
        if final:
            self.decision = None
            return NO_ACTION, 0.0, 0.0, transition, delta
        action = self.choose(state, free=all(k == FREE for k in obs.ir_kind))
        self.decision = (obs.episode, state, action, distance, 1)
        return (action, *self.command(obs, action), transition, delta)


# --- the process ------------------------------------------------------------------------------


class Robot:
    """One robot of a lockstep swarm, on its own zenoh session."""

    def __init__(self, robot: int, swarm: str, session: zenoh.Session) -> None:
        self.id = robot
        self.root = f"swarm/{swarm}"
        self.session = session
        self.inbox: queue.SimpleQueue = queue.SimpleQueue()
        self.stopping = False
        self.decls: list = []
        self.counters = dict.fromkeys(
            (
                "ticks",
                "sent",
                "dropped",
                "resends",
                "dropped_overflow",
                "stale_acts",
                "table_pulls",
                "deltas_applied",
                "rejected",
            ),
            0,
        )
        self.batches: list[tuple[int, int, int]] = []
        """(seq, tick, transitions) of every numbered batch, in the order sent."""
        self.seq = 0
        self.acked = 0
        self.unacked: OrderedDict[int, bytes] = OrderedDict()
        self.version = 0
        self.merged_tick = -1
        self.pending: list[tuple[int, int, int, tuple, bytes, tuple]] = []
        """Deltas held: (base_version, version, tick, states, actions, values)."""
        self.qserver_alive = False
        self.last_tick: int | None = None
        self.waiting: tuple[Obs, float] | None = None

    def log(self, text: str) -> None:
        print(f"foreign robot {self.id}: {text}", file=sys.stderr, flush=True)

    def key(self, rest: str) -> str:
        return f"{self.root}/{rest}"

    def enqueue(self, tag: str):
        return lambda sample: self.inbox.put((tag, sample))

    # --- start-up, in PROTOCOL.md's order ------------------------------------------------------

    def fetch_scenario(self, wait_s: float) -> dict:
        """Wait for the world's token, then get its Config."""
        deadline = time.monotonic() + wait_s
        tokens: queue.SimpleQueue = queue.SimpleQueue()
        sub = self.session.liveliness().declare_subscriber(
            self.key("alive/world"),
            lambda s: tokens.put(s.kind == zenoh.SampleKind.PUT),
            history=True,
        )
        try:
            up = False
            while time.monotonic() < deadline:
                with contextlib.suppress(queue.Empty):  # up, but no answer yet: ask again
                    up = tokens.get(timeout=0.5 if up else max(0.0, deadline - time.monotonic()))
                if not up:
                    continue
                for reply in self.session.get(self.key("world/config"), timeout=1.0):
                    if reply.ok is not None:
                        (scenario,) = unpack(reply.ok.payload.to_bytes(), CONFIG, 1)
                        return scenario
            raise SystemExit(f"error: no world answered on {self.key('world/config')}")
        finally:
            sub.undeclare()

    def start(self, scenario: dict) -> None:
        self.scenario = scenario
        lrn, clock = scenario["learning"], scenario["clock"]
        if clock["mode"] != "lockstep":
            raise SystemExit("error: this robot runs lockstep swarms only")
        if lrn["encoder"] not in READS_NO_BROADCASTS:
            raise SystemExit(
                f"error: encoder {lrn['encoder']!r} reads broadcasts; this robot reads none"
            )
        if not 0 <= self.id < len(scenario["robots"]):
            raise SystemExit(f"error: robot {self.id} is not in the scenario")
        self.brain = Brain(scenario, random.Random(f"{scenario['seed']}/{self.id}"))
        self.n_states = self.brain.encoder.n_states
        self.table = str(self.id) if lrn["sharing"] == "independent" else "shared"
        self.table_id = self.id if lrn["sharing"] == "independent" else -1
        lo = min(lrn["reward_collision"], lrn["reward_away"], lrn["reward_reached"], 0.0)
        hi = max(lrn["reward_collision"], lrn["reward_away"], lrn["reward_reached"], 0.0)
        k = 1.0 / (1.0 - lrn["gamma"])
        self.value_bounds = (
            (min(0.0, lo * k), max(0.0, hi * k)) if lrn["merge"] == "q_learning" else None
        )
        self.link_range = scenario["robot"]["ir_range"] + 2 * scenario["robot"]["radius"]
        block = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
        self.pub_cmd = self.session.declare_publisher(self.key(f"robot/{self.id}/cmd"), **block)
        self.pub_update = self.session.declare_publisher(self.key(f"q/update/{self.id}"), **block)
        self.decls += [self.pub_cmd, self.pub_update]
        for key, tag in ((f"robot/{self.id}/obs", "obs"), (f"q/delta/{self.table}", "delta")):
            self.decls.append(self.session.declare_subscriber(self.key(key), self.enqueue(tag)))
        for who in ("qserver", "world"):
            self.decls.append(
                self.session.liveliness().declare_subscriber(
                    self.key(f"alive/{who}"), self.enqueue(who), history=True
                )
            )
        self.qserver_alive = self.pull_table(start=True)
        self.log(f"seq continues after {self.seq}; table version {self.version}")
        self.decls.append(
            self.session.liveliness().declare_token(self.key(f"alive/robot/{self.id}"))
        )

    # --- the table -------------------------------------------------------------------------------

    def pull_table(self, start: bool = False) -> bool:
        for reply in self.session.get(self.key(f"q/table/{self.table}"), timeout=2.0):
            if reply.ok is None:
                continue
            try:
                table, version, tick, n_states, n_actions, values, acks = unpack(
                    reply.ok.payload.to_bytes(), TABLE, 7
                )
                if (n_states, n_actions) != (self.n_states, N_ACTIONS) or table != self.table_id:
                    raise ValueError(f"a table of {n_states} x {n_actions}")
                flat = struct.unpack(f"<{n_states * n_actions}d", values)
                if not all(map(math.isfinite, flat)):
                    raise ValueError("non-finite values")
            except (ValueError, struct.error) as exc:
                self.counters["rejected"] += 1
                self.log(f"refused a table: {exc}")
                continue
            self.brain.q = [
                list(flat[s * N_ACTIONS : (s + 1) * N_ACTIONS]) for s in range(n_states)
            ]
            self.version = version
            self.merged_tick = max(self.merged_tick, tick)
            self.pending = [d for d in self.pending if d[1] > version]
            self.take_acks(acks, start)
            self.counters["table_pulls"] += 1
            return True
        return False

    def take_acks(self, acks, start: bool = False) -> None:
        for robot, seq in acks:
            if robot != self.id:
                continue
            if start:
                self.seq = max(self.seq, seq)
            if self.acked < seq <= self.seq:
                self.acked = seq
                while self.unacked and next(iter(self.unacked)) <= seq:
                    self.unacked.popitem(last=False)

    def on_delta(self, sample) -> None:
        try:
            table, base, version, tick, states, actions, values, acks = unpack(
                sample.payload.to_bytes(), DELTA, 8
            )
            n = len(actions)
            if table != self.table_id or len(states) != 4 * n or len(values) != 8 * n:
                raise ValueError("columns that do not pair up, or another table")
            states, values = struct.unpack(f"<{n}I", states), struct.unpack(f"<{n}d", values)
            if any(s >= self.n_states for s in states) or any(a >= N_ACTIONS for a in actions):
                raise ValueError("an entry outside the table")
            low, high = self.value_bounds or (-math.inf, math.inf)
            if not all(math.isfinite(v) and low <= v <= high for v in values) or base > version:
                raise ValueError("a value out of bounds, or a base after its version")
        except (ValueError, TypeError, struct.error) as exc:
            self.counters["rejected"] += 1
            self.log(f"refused a delta: {exc}")
            return
        self.take_acks(acks)
        self.pending.append((base, version, tick, states, actions, values))

    def apply_due(self, tick: int) -> None:
        """Apply the held deltas due to act at `tick`, in version order; pull on a gap."""
        need = tick - 1 - self.scenario["learning"]["sync_delay_ticks"]
        due = sorted((d for d in self.pending if d[2] <= need), key=lambda d: d[1])
        self.pending = [d for d in self.pending if d[2] > need]
        for base, version, dtick, states, actions, values in due:
            if version <= self.version:
                self.merged_tick = max(self.merged_tick, dtick)  # its content is in already
                continue
            if base != self.version:
                self.log(f"missed a version after {self.version}: pulling the table")
                self.pull_table()
                return
            for s, a, v in zip(states, actions, values, strict=True):
                self.brain.q[s][a] = v
            self.version = version
            self.merged_tick = max(self.merged_tick, dtick)
            self.counters["deltas_applied"] += 1

    def table_ready(self, obs: Obs) -> bool:
        if not self.qserver_alive or self.scenario["learning"]["frozen"]:
            return True
        need = obs.tick - 1 - self.scenario["learning"]["sync_delay_ticks"]
        return max([self.merged_tick, *(d[2] for d in self.pending)]) >= need

    # --- the inbox ---------------------------------------------------------------------------

    def handle(self, item) -> None:
        tag, sample = item
        if tag == "stop":
            self.stopping = True
        elif tag == "obs":
            self.on_obs(sample)
        elif tag == "delta":
            self.on_delta(sample)
        elif tag == "qserver":
            up = sample.kind == zenoh.SampleKind.PUT
            if up and not self.qserver_alive:
                self.qserver_alive = True
                self.log(f"Q service up: pulling the table, resending {len(self.unacked)} batches")
                self.pull_table()
                for payload in list(self.unacked.values()):
                    self.pub_update.put(payload)
                    self.counters["resends"] += 1
            elif not up and self.qserver_alive:
                self.qserver_alive = False
                self.log("Q service gone: keeping my batches")
        elif tag == "world" and sample.kind != zenoh.SampleKind.PUT:
            self.brain.forget()
            self.waiting = None

    def on_obs(self, sample) -> None:
        try:
            fields = unpack(sample.payload.to_bytes(), OBS, 12)
            obs = Obs(*fields[:9], tuple(fields[9]), tuple(fields[10]), tuple(fields[11]))
            n = len(self.scenario["robot"]["sensor_angles_deg"])
            if len(obs.ir_kind) != n or len(obs.ir_dist) != n:
                raise ValueError("IR arrays of another length")
            if any(k not in (0, 1, 2) for k in obs.ir_kind) or obs.status not in (0, 1, 2, 3):
                raise ValueError("an IR kind or a status no world sends")
        except (ValueError, TypeError) as exc:
            self.counters["rejected"] += 1
            self.log(f"refused an observation: {exc}")
            return
        if obs.tick == self.last_tick or (self.waiting and self.waiting[0].tick == obs.tick):
            return
        L = self.link_range
        cell = f"{math.floor(obs.x / L)}/{math.floor(obs.y / L)}"
        motion = pack(MOTION, self.id, obs.tick, obs.x, obs.y, obs.heading, obs.speed)
        self.session.put(self.key(f"ir/{cell}/{self.id}"), motion)
        self.waiting = (obs, time.monotonic() + self.scenario["clock"]["q_wait_s"])

    # --- one tick ----------------------------------------------------------------------------

    def act(self, obs: Obs) -> None:
        self.last_tick, self.waiting = obs.tick, None
        self.counters["ticks"] += 1
        self.apply_due(obs.tick)
        action, speed, turn, t, delta = self.brain.step(obs)
        self.pub_cmd.put(pack(CMD, self.id, obs.tick, action, speed, turn))
        lrn = self.scenario["learning"]
        if t is not None and not lrn["frozen"] and self.seq - self.acked >= lrn["max_unacked"]:
            self.counters["dropped_overflow"] += 1  # as many numbered batches wait already
            self.counters["dropped"] += 1
            t = None
        if t is None or lrn["frozen"]:
            columns = [[], [], [], [], [], []]
            self.pub_update.put(pack(UPDATE, self.id, 0, obs.tick, self.version, *columns))
            return
        self.seq += 1
        deltas = [delta] if lrn["merge"] == "td_delta" else []
        payload = pack(
            UPDATE,
            self.id,
            self.seq,
            obs.tick,
            self.version,
            [t.state],
            [t.action],
            [t.reward],
            [t.next_state],
            [t.terminal],
            deltas,
        )
        self.unacked[self.seq] = payload
        self.counters["sent"] += 1
        self.batches.append((self.seq, obs.tick, 1))
        self.pub_update.put(payload)

    def run(self) -> None:
        while not self.stopping:
            if self.waiting is not None:
                obs, deadline = self.waiting
                ready = self.table_ready(obs)
                if ready or time.monotonic() >= deadline:
                    self.counters["stale_acts"] += not ready
                    self.act(obs)
                    continue
                try:
                    self.handle(self.inbox.get(timeout=max(0.0, deadline - time.monotonic())))
                except queue.Empty:
                    continue
            else:
                self.handle(self.inbox.get())
            while not self.stopping:  # take in what has come before acting
                try:
                    self.handle(self.inbox.get_nowait())
                except queue.Empty:
                    break

    def drain(self) -> None:
        """Wait, bounded, for the acknowledgement of every batch (lockstep sends each at once)."""
        deadline = time.monotonic() + ACK_WAIT_S
        while self.unacked and self.qserver_alive and time.monotonic() < deadline:
            try:
                tag, sample = self.inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                break
            if tag in ("delta", "qserver"):
                self.handle((tag, sample))
        if self.unacked:
            self.log(f"{len(self.unacked)} batches not acknowledged at exit")

    def close(self) -> None:
        for d in reversed(self.decls):
            d.undeclare()
        self.decls.clear()

    def summary(self) -> dict:
        return {
            "robot": self.id,
            **self.counters,
            "seq": self.seq,
            "acked": self.acked,
            "unacked": len(self.unacked),
            "batches": self.batches,
            "episodes": self.brain.episodes,
            "decisions": self.brain.decisions,
            "explored": self.brain.explored,
            "n_states": self.n_states,
            "table_version": self.version,
            "nonzero_entries": sum(v != 0.0 for row in self.brain.q for v in row),
            "modules": sorted({m.split(".")[0] for m in sys.modules}),
        }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("id", type=int)
    p.add_argument("--swarm", required=True)
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--out", required=True)
    p.add_argument("--wait", type=float, default=60.0)
    ns = p.parse_args(argv)
    stops = (signal.SIGTERM, signal.SIGINT)
    # Blocked until every subscriber is declared: the threads zenoh starts (its own, and those
    # of its Python callbacks) inherit the mask, so a signal reaches the main thread, whose
    # waits it ends; one sent before is delivered when the mask is lifted.
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, stops)
    session = zenoh.open(zenoh.Config.from_json5(zenoh_config_json5(ns.connect)))
    try:
        robot = Robot(ns.id, ns.swarm, session)
        for sig in stops:
            signal.signal(sig, lambda *_: robot.inbox.put(("stop", None)))
        robot.start(robot.fetch_scenario(ns.wait))
        robot.log(f"joined: encoder {robot.brain.encoder.name}, {robot.n_states} states")
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        robot.run()
        robot.drain()
        robot.close()
        with open(ns.out, "w", encoding="utf-8") as f:
            json.dump(robot.summary(), f)
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
