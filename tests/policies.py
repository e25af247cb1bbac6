"""Policies for `--policy tests.policies:NAME` in the tests (robots/policy.py): callables from
the environment's observation (docs/ENVIRONMENTS.md) to a column of `learning.actions`."""

import numpy as np


def veer(obs: np.ndarray) -> int:
    """Ignore (column 0) while the middle sector reads nothing, else TurnR (column 3)."""
    return 3 if obs[2] else 0


def shy(obs: np.ndarray) -> int:
    """With `learning.policy_neighbours` >= 1: turn away from the nearest heard robot while it is
    within 0.6 m and ahead (columns 2 TurnL, 3 TurnR), else as `veer`."""
    present, distance, bearing = obs[13:16]
    if present and distance < 0.6 and abs(bearing) < 1.2:
        return 3 if bearing > 0 else 2
    return veer(obs)


def scores(obs: np.ndarray) -> np.ndarray:
    """One score per column: Follow's (column 1) highest, so the policy takes Follow."""
    return np.array([0.1, 0.9, 0.0, 0.0])


def out_of_range(obs: np.ndarray) -> int:
    return 7


def linear_onnx(path, weights: np.ndarray, bias: np.ndarray) -> None:
    """Write a linear policy as an ONNX model at `path`: scores = obs @ weights + bias, the
    graph a training framework exports for a linear layer (onnx.helper, no framework)."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    n_in, n_out = weights.shape
    graph = helper.make_graph(
        [
            helper.make_node("MatMul", ["obs", "W"], ["xw"]),
            helper.make_node("Add", ["xw", "b"], ["scores"]),
        ],
        "linear_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, [1, n_in])],
        [helper.make_tensor_value_info("scores", TensorProto.FLOAT, [1, n_out])],
        [
            numpy_helper.from_array(weights.astype(np.float32), "W"),
            numpy_helper.from_array(bias.astype(np.float32), "b"),
        ],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
