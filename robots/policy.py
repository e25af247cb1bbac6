"""A policy of one's own in place of the table: what it sees, and how one is loaded.

The observation is lab/envs.py's (docs/ENVIRONMENTS.md): each IR sector's kind and distance,
the robot's speed, and the bearing and distance of its goal (or its map's sub-goal), as float32.
A policy trained on the environment therefore sees in a robot process what it saw there.

`--policy SPEC` names it: `module:callable` (a Python callable, imported from the working
directory or the installed packages), or a `.onnx` file run
with onnxruntime (the `policy` extra; ONNX is what every training framework exports). Either
takes the observation and gives an action: a column of `learning.actions` (an integer), or one
score per column, of which the highest is taken.
"""

from __future__ import annotations

import importlib
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np

from swarm.config import ConfigError, Scenario
from swarm.encoders import goal_bearing
from swarm.protocol import Obs

Policy = Callable[[np.ndarray], int]
"""An observation (float32, `observation_bounds`' shape) -> a column of `learning.actions`."""


def observation_bounds(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """The observation's low and high bounds (float32): kinds 0..2, distances 0..ir_range,
    speed 0..max_speed, bearing -pi..pi, distance 0..the arena's diagonal."""
    rc = scenario.robot
    n = len(rc.sensor_angles_deg)
    diagonal = math.hypot(scenario.arena.width, scenario.arena.height)
    low = np.array([0] * n + [0.0] * n + [0.0, -math.pi, 0.0], dtype=np.float32)
    high = np.array(
        [2] * n + [rc.ir_range] * n + [rc.max_speed, math.pi, diagonal], dtype=np.float32
    )
    return low, high


def observation(heading_for: Obs, bounds: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """What a policy sees of `heading_for` (the Obs with its goal or sub-goal), clipped to
    `bounds` (`observation_bounds` of its scenario, worked out once by the caller)."""
    values = [
        *heading_for.ir_kind,
        *heading_for.ir_dist,
        heading_for.speed,
        goal_bearing(heading_for),
        math.hypot(heading_for.goal_x - heading_for.x, heading_for.goal_y - heading_for.y),
    ]
    return np.clip(np.asarray(values, dtype=np.float32), *bounds)


def load_policy(spec: str, scenario: Scenario) -> Policy:
    """The policy `spec` names, checked on a zero observation; a ConfigError naming the spec
    and what is wrong otherwise."""
    if spec.endswith(".onnx"):
        act = _onnx(spec)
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

    low, _ = observation_bounds(scenario)
    try:
        policy(np.zeros_like(low))
    except Exception as exc:
        raise ConfigError(f"--policy {spec}: on a zero observation: {exc}") from None
    return policy


def _onnx(spec: str) -> Callable[[np.ndarray], np.ndarray]:
    """An ONNX model's first output for the observation as its first input, batch of one."""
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
    name = session.get_inputs()[0].name

    def run(obs: np.ndarray) -> np.ndarray:
        return session.run(None, {name: obs.reshape(1, -1).astype(np.float32)})[0]

    return run
