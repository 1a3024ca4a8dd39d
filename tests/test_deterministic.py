"""Same seed, same run (SB3's tests/test_deterministic.py)."""

import numpy as np
import torch as th

from sb3_tdmpc import TDMPC2
from tests.conftest import small_kwargs


def run(seed: int) -> tuple[list[np.ndarray], np.ndarray]:
    model = TDMPC2("MlpPolicy", "Pendulum-v1", seed=seed, **small_kwargs())
    model.learn(90)
    params = [p.detach().clone().numpy() for p in model.policy.parameters()]
    obs = np.linspace(-1, 1, 9, dtype=np.float32).reshape(3, 3)
    actions, _ = model.predict(obs)
    return params, actions


def test_same_seed_same_parameters_and_actions():
    th.use_deterministic_algorithms(True)
    try:
        params_a, actions_a = run(4)
        params_b, actions_b = run(4)
        params_c, _ = run(5)
    finally:
        th.use_deterministic_algorithms(False)
    for a, b in zip(params_a, params_b, strict=True):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(actions_a, actions_b)
    assert any(not np.array_equal(a, c) for a, c in zip(params_a, params_c, strict=True))
