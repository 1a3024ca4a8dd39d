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


class PixelObservation(gym.Wrapper):
    """
    Replace the observation by the last ``frame_stack`` rendered frames, each ``(3, height, width)`` uint8 (channel
    first), concatenated along the channels from the oldest to the newest: the pixel observations of the TD-MPC and
    TD-MPC2 papers. At reset the first frame fills the whole stack, as both papers' frame stacks do.

    A frame is rendered after each agent step (after the action repeat, when ``env`` repeats actions).

    :param env: Environment with ``render_mode="rgb_array"``, whose ``render()`` returns ``(height, width, 3)`` uint8
    :param frame_stack: Number of frames per observation (the papers: 3)
    """

    def __init__(self, env: gym.Env, frame_stack: int = 3) -> None:
        if isinstance(frame_stack, bool) or not isinstance(frame_stack, int | np.integer) or frame_stack < 1:
            raise ValueError(f"frame_stack must be an integer >= 1 (frames per observation), got {frame_stack!r}.")
        if env.render_mode != "rgb_array":
            raise ValueError(f"PixelObservation needs an env with render_mode='rgb_array', got {env.render_mode!r}.")
        super().__init__(env)
        self.frame_stack = int(frame_stack)
        self._frames: list[np.ndarray] = []
        frame = self._render_frame()
        self.observation_space = spaces.Box(0, 255, (3 * self.frame_stack, *frame.shape[1:]), dtype=np.uint8)

    def _render_frame(self) -> np.ndarray:
        image = self.env.render()
        if not (isinstance(image, np.ndarray) and image.ndim == 3 and image.shape[-1] == 3):
            raise ValueError(
                f"PixelObservation: render() returned {getattr(image, 'shape', type(image).__name__)}, expected an "
                "RGB image of shape (height, width, 3)."
            )
        return np.ascontiguousarray(image.transpose(2, 0, 1), dtype=np.uint8)

    def _observation(self) -> np.ndarray:
        return np.concatenate(self._frames, axis=0)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        _, info = self.env.reset(seed=seed, options=options)
        self._frames = [self._render_frame()] * self.frame_stack
        return self._observation(), info

    def step(self, action: Any) -> tuple[np.ndarray, SupportsFloat, bool, bool, dict[str, Any]]:
        _, reward, terminated, truncated, info = self.env.step(action)
        self._frames = [*self._frames[1:], self._render_frame()]
        return self._observation(), reward, terminated, truncated, info
