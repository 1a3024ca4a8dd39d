"""Same seed, same run (SB3's tests/test_deterministic.py)."""

import numpy as np
import pytest
import torch as th

from sb3_tdmpc import TDMPC, TDMPC2
from tests.conftest import small_kwargs, small_tdmpc_kwargs

ALGORITHMS = {"tdmpc2": (TDMPC2, small_kwargs), "tdmpc": (TDMPC, small_tdmpc_kwargs)}


def run(algo: str, seed: int) -> tuple[list[np.ndarray], np.ndarray]:
    algorithm, kwargs = ALGORITHMS[algo]
    model = algorithm("MlpPolicy", "Pendulum-v1", seed=seed, **kwargs())
    model.learn(90)
    params = [p.detach().clone().numpy() for p in model.policy.parameters()]
    obs = np.linspace(-1, 1, 9, dtype=np.float32).reshape(3, 3)
    actions, _ = model.predict(obs)
    return params, actions


@pytest.mark.parametrize("algo", list(ALGORITHMS))
def test_same_seed_same_parameters_and_actions(algo):
    th.use_deterministic_algorithms(True)
    try:
        params_a, actions_a = run(algo, 4)
        params_b, actions_b = run(algo, 4)
        params_c, _ = run(algo, 5)
    finally:
        th.use_deterministic_algorithms(False)
    for a, b in zip(params_a, params_b, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(actions_a, actions_b)
    assert any(not np.array_equal(a, c) for a, c in zip(params_a, params_c, strict=True))
