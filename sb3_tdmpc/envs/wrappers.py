"""Small Gymnasium wrappers that implement the TD-MPC2 paper's environment protocol."""

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class ActionRepeat(gym.Wrapper):
    """
    Repeat each action ``n_repeats`` times and sum the rewards (the paper uses 2 on DMControl and Meta-World).

    Stops early when the wrapped env terminates or truncates, so an episode never steps past its end.

    :param env: Environment to wrap.
    :param n_repeats: Number of simulator steps per agent step.
    """

    def __init__(self, env: gym.Env, n_repeats: int = 2) -> None:
        if n_repeats < 1:
            raise ValueError(f"n_repeats must be >= 1, got {n_repeats}")
        super().__init__(env)
        self.n_repeats = n_repeats

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        total_reward = 0.0
        for _ in range(self.n_repeats):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total_reward += float(reward)
            if terminated or truncated:
                break
        return obs, total_reward, terminated, truncated, info


class MetaWorldAdapter(gym.Wrapper):
    """
    Make a Meta-World env look like any other SB3 task.

    - observations are float32 in an unbounded Box: Meta-World v3 declares zero bounds for the goal
      coordinates even when the goal is observable, so its own bounds are wrong;
    - ``info["is_success"]`` mirrors Meta-World's ``info["success"]`` (SB3's ``EvalCallback`` and
      ``Monitor(info_keywords=("is_success",))`` read that key at the end of an episode).

    :param env: Meta-World environment to wrap.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        shape = env.observation_space.shape
        assert shape is not None
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=shape, dtype=np.float32)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        return obs.astype(np.float32), info

    def step(self, action: np.ndarray) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info["is_success"] = bool(info.get("success", 0.0))
        return obs.astype(np.float32), reward, terminated, truncated, info
