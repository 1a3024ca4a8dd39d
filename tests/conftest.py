"""Shared settings of the test suite: a tiny TD-MPC2 and TD-MPC so that every test runs in seconds on a CPU."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

# A tiny model and planner; the published defaults are for users, not for a 2-core CI machine.
SMALL_KWARGS = dict(
    policy_kwargs=dict(model_size=1, latent_dim=16, mlp_dim=32, enc_dim=32, num_q=2),
    num_samples=16,
    num_elites=4,
    num_pi_trajs=2,
    iterations=2,
    learning_starts=50,
    batch_size=8,
    buffer_size=2000,
)


def small_kwargs(**overrides):
    """SMALL_KWARGS with some entries replaced."""
    return {**SMALL_KWARGS, **overrides}


# The same for TD-MPC; 40 samples so that int(0.05 * 40) = 2 policy sequences are planned besides.
SMALL_TDMPC_KWARGS = dict(
    policy_kwargs=dict(latent_dim=16, mlp_dim=32, enc_dim=32),
    num_samples=40,
    num_elites=4,
    iterations=2,
    learning_starts=50,
    batch_size=8,
    buffer_size=2000,
)


def small_tdmpc_kwargs(**overrides):
    """SMALL_TDMPC_KWARGS with some entries replaced."""
    return {**SMALL_TDMPC_KWARGS, **overrides}


class DictObsEnv(gym.Env):
    """A point that must move to a goal; Dict observation (position, goal), asymmetric Box actions."""

    def __init__(self, max_steps: int = 20):
        self.observation_space = spaces.Dict(
            {
                "position": spaces.Box(-5, 5, (2,), np.float32),
                "goal": spaces.Box(-5, 5, (2,), np.float32),
            }
        )
        self.action_space = spaces.Box(np.array([-1.0, 0.0], np.float32), np.array([1.0, 2.0], np.float32))
        self.max_steps = max_steps

    def _obs(self) -> dict[str, np.ndarray]:
        return {"position": self.position.copy(), "goal": self.goal.copy()}

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.position = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        self.goal = self.np_random.uniform(-1, 1, 2).astype(np.float32)
        self.steps = 0
        return self._obs(), {}

    def step(self, action):
        self.position = np.clip(self.position + 0.1 * (np.asarray(action, np.float32) - [0.0, 1.0]), -5, 5).astype(np.float32)
        self.steps += 1
        reward = -float(np.linalg.norm(self.position - self.goal))
        return self._obs(), reward, False, self.steps >= self.max_steps, {}


@pytest.fixture
def pendulum() -> gym.Env:
    return gym.make("Pendulum-v1")


class ImageObsEnv(gym.Env):
    """A 1-D point rendered as a bright column in a 40x40 RGB image (channel-last, like most pixel envs)."""

    observation_space = spaces.Box(0, 255, (40, 40, 3), np.uint8)
    action_space = spaces.Box(-1, 1, (1,), np.float32)

    def _obs(self) -> np.ndarray:
        image = np.zeros((40, 40, 3), np.uint8)
        image[:, int(np.clip(self.position, 0, 39))] = 255
        return image

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.position, self.steps = float(self.np_random.integers(0, 40)), 0
        return self._obs(), {}

    def step(self, action):
        self.position = float(np.clip(self.position + 2 * float(action[0]), 0, 39))
        self.steps += 1
        return self._obs(), -abs(self.position - 20) / 20, False, self.steps >= 25, {}
