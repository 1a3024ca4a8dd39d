"""
Shared settings of the test suite: a tiny TD-MPC2 and TD-MPC so that every test runs in seconds on a CPU; with
pytest-xdist (``-n auto``), the cores shared among the workers and the longest tests started first.
"""

import os
import signal

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces

from sb3_tdmpc.common.buffers import SequenceReplayBufferSamples

# Tests that take minutes on a 2-core machine (the README's and the manual's commands and Python blocks, the manual's
# build, the device-check dry run): collected first, so that a pytest-xdist worker starts on them while the others
# share out the short ones.
LONGEST_FIRST = (
    "tests/test_readme.py::",
    "tests/test_docs.py::test_commands_run",
    "tests/test_docs.py::test_python_blocks_run",
    "tests/test_docs.py::test_manual_builds_without_warnings",
    "tests/test_benchmarks.py::test_device_check_dry_run_on_cpu",
)


def threads_per_worker() -> int | None:
    """
    Torch threads of one pytest-xdist worker: the machine's cores shared out among the workers (None outside xdist).
    Several workers each with torch's default of one thread per core oversubscribe the cores, and OpenMP's spinning
    threads then make small products many times slower.
    """
    workers = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "0"))
    if workers < 1:
        return None
    return max(1, (os.cpu_count() or 1) // workers)


if (_threads := threads_per_worker()) is not None:
    os.environ["OMP_NUM_THREADS"] = str(_threads)  # for the commands and benchmarks the tests start as subprocesses
    th.set_num_threads(_threads)


def pytest_collection_modifyitems(config, items):
    """Run the longest tests first (see ``LONGEST_FIRST``); the others keep their order."""
    items.sort(key=lambda item: not item.nodeid.startswith(LONGEST_FIRST))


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


# The same for TD-MPC (which has no num_pi_trajs: 40 samples plan int(0.05 * 40) = 2 policy sequences besides).
SMALL_TDMPC_KWARGS = {
    **{name: value for name, value in SMALL_KWARGS.items() if name != "num_pi_trajs"},
    "policy_kwargs": dict(latent_dim=16, mlp_dim=32, enc_dim=32),
    "num_samples": 40,
}


def small_tdmpc_kwargs(**overrides):
    """SMALL_TDMPC_KWARGS with some entries replaced."""
    return {**SMALL_TDMPC_KWARGS, **overrides}


def random_windows(horizon: int, batch_size: int, seed: int = 0) -> SequenceReplayBufferSamples:
    """A batch of random Pendulum-shaped windows (obs 3, action 1) without terminations, for the update tests."""
    rng = np.random.default_rng(seed)
    return SequenceReplayBufferSamples(
        observations=th.tensor(rng.normal(size=(horizon + 1, batch_size, 3)), dtype=th.float32),
        actions=th.tensor(rng.uniform(-1, 1, size=(horizon, batch_size, 1)), dtype=th.float32),
        rewards=th.tensor(rng.normal(size=(horizon, batch_size, 1)), dtype=th.float32),
        terminations=th.zeros(horizon, batch_size, 1),
        planner_means=th.zeros(horizon, batch_size, 1),
        planner_stds=th.ones(horizon, batch_size, 1),
    )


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


@pytest.fixture(autouse=True)
def ctrl_c_raises_keyboard_interrupt():
    """
    Ctrl-C (SIGINT) raises KeyboardInterrupt in every test, as in an interactive run, also where the suite was started
    in the background (``nohup ... &``), where Python inherits SIGINT ignored and installs no handler.
    """
    inherited = signal.getsignal(signal.SIGINT)
    if inherited is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    if inherited is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.SIG_IGN)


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
