"""A policy of one's own in place of the table: what it sees, and how one is loaded.

The observation is lab/envs.py's (docs/ENVIRONMENTS.md): each IR sector's kind and distance,
the robot's speed, the bearing and distance of its goal (or its map's sub-goal), and with
`learning.policy_neighbours` the nearest robots it hears, as float32. A policy trained on the
environment therefore sees in a robot process what it saw there.

`--policy SPEC` names it: `module:callable` (a Python callable, imported from the working
directory or the installed packages), or a `.onnx` file run with onnxruntime (the `policy` extra; ONNX is what every training framework exports). Either
takes the observation and gives an action: a column of `learning.actions` (an integer), or one
score per column, of which the highest is taken.
"""

from __future__ import annotations

import importlib
import math
import os
import sys
from collections.abc import Callable, Mapping
from pathlib import Path

import numpy as np

from robots.avoidance import heard_now
from swarm.config import ConfigError, Scenario
from swarm.encoders import goal_bearing
from swarm.protocol import Motion, Obs

Policy = Callable[[np.ndarray], int]
"""An observation (float32, `observation_bounds`' shape) -> a column of `learning.actions`."""


NEIGHBOUR = ("present", "distance", "bearing", "heading", "speed")
"""What the observation holds of each heard robot (`learning.policy_neighbours` of them)."""


def observation_bounds(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The observation's low and high bounds (float32): kinds 0..2, distances 0..ir_range,
    speed 0..max_speed, bearing -pi..pi, distance 0..the arena's diagonal; then per heard
    robot: present 0..1, distance 0..the diagonal, bearing and heading -pi..pi, speed."""
    rc = scenario.robot
    n = len(rc.sensor_angles_deg)
    diagonal = math.hypot(scenario.arena.width, scenario.arena.height)
    k = scenario.learning.policy_neighbours
    low = [0] * n + [0.0] * n + [0.0, -math.pi, 0.0] + [0.0, 0.0, -math.pi, -math.pi, 0.0] * k
    high = [2] * n + [rc.ir_range] * n + [rc.max_speed, math.pi, diagonal]
    high += [1.0, diagonal, math.pi, math.pi, rc.max_speed] * k
    return np.array(low, dtype=np.float32), np.array(high, dtype=np.float32)


def observation(
    heading_for: Obs,
    bounds: tuple[np.ndarray, np.ndarray],
    heard: Mapping[int, Motion],
    scenario: Scenario,
) -> np.ndarray:
    """What a policy sees of `heading_for` (the Obs with its goal or sub-goal) and of the robots
    `heard` over its IR links, clipped to `bounds` (`observation_bounds` of its scenario, worked
    out once by the caller). A heard robot is placed where its broadcast, moved on along its
    heading to the observation's tick, puts it (as the Avoid action places it); the nearest
    `learning.policy_neighbours` are given, nearest first, then zeros."""
    values = [
        *heading_for.ir_kind,
        *heading_for.ir_dist,
        heading_for.speed,
        goal_bearing(heading_for),
        math.hypot(heading_for.goal_x - heading_for.x, heading_for.goal_y - heading_for.y),
    ]
    k = scenario.learning.policy_neighbours
    if k:
        values += _neighbours(heading_for, heard, scenario, k)
    return np.clip(np.asarray(values, dtype=np.float32), *bounds)


def _neighbours(obs: Obs, heard: Mapping[int, Motion], scenario: Scenario, k: int) -> list[float]:
    """The `k` nearest heard robots' five values each, in the robot's frame; zeros after them."""
    offsets, _ = heard_now(obs, heard, scenario.clock.tick_s)
    distances = np.hypot(offsets[:, 0], offsets[:, 1])
    motions = list(heard.values())
    values: list[float] = []
    for j in np.argsort(distances, kind="stable")[:k].tolist():
        m = motions[j]
        bearing = math.atan2(offsets[j, 1], offsets[j, 0]) - obs.heading
        heading = m.heading - obs.heading
        values += [1.0, float(distances[j]), math.remainder(bearing, math.tau)]
        values += [math.remainder(heading, math.tau), m.speed]
    return values + [0.0] * (len(NEIGHBOUR) * k - len(values))


def load_policy(spec: str, scenario: Scenario) -> Policy:
    """The policy `spec` names, checked on a zero observation; a ConfigError naming the spec
    and what is wrong otherwise."""
    low, _ = observation_bounds(scenario)
    if spec.endswith(".onnx"):
        act = _onnx(spec, scenario, low.size)
    else:
        module, sep, name = spec.partition(":")
        if not sep or not module or not name:
            raise ConfigError(f"--policy {spec}: expected module:callable or a .onnx file")
        if os.getcwd() not in sys.path:  # the module is looked for where `python -m` would
            sys.path.insert(0, os.getcwd())
        try:
            act = getattr(importlib.import_module(module), name)
        except ModuleNotFoundError as exc:
            raise ConfigError(f"--policy {spec}: no module {exc.name!r}") from None
        except AttributeError:
            raise ConfigError(f"--policy {spec}: module {module!r} has no {name!r}") from None
        if not callable(act):
            raise ConfigError(f"--policy {spec}: {name!r} is not callable")
    n = scenario.learning.n_actions

    def policy(obs: np.ndarray) -> int:
        out = np.asarray(act(obs))
        column = int(np.argmax(out)) if out.size > 1 else int(out.reshape(-1)[0])
        if not 0 <= column < n:
            raise ValueError(f"action {column} outside [0, {n}) (learning.actions)")
        return column

    try:
        policy(np.zeros_like(low))
    except Exception as exc:
        raise ConfigError(f"--policy {spec}: on a zero observation: {exc}") from None
    return policy


def _onnx(spec: str, scenario: Scenario, width: int) -> Callable[[np.ndarray], np.ndarray]:
    """An ONNX model's first output for the observation (`width` values) as its first input,
    batch of one."""
    path = Path(spec)
    if not path.is_file():
        raise ConfigError(f"--policy {spec}: no such file")
    try:
        import onnxruntime
    except ModuleNotFoundError:
        raise ConfigError(
            f"--policy {spec}: ONNX needs onnxruntime: pip install -e '.[policy]'"
        ) from None
    try:
        session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise ConfigError(f"--policy {spec}: not an ONNX model onnxruntime runs: {exc}") from None
    given = session.get_inputs()[0]
    takes = given.shape[-1] if given.shape else None
    if isinstance(takes, int) and takes != width:
        k = scenario.learning.policy_neighbours
        raise ConfigError(
            f"--policy {spec}: the model takes {takes} values, the observation has {width} "
            f"(learning.policy_neighbours = {k})"
        )
    name = given.name

    def run(obs: np.ndarray) -> np.ndarray:
        return session.run(None, {name: obs.reshape(1, -1).astype(np.float32)})[0]

    return run
