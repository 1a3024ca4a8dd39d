"""predict(): shapes, state (warm start) handling, bounds, and SB3 evaluation helpers."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.planner import plan
from tests.conftest import small_kwargs


@pytest.fixture(scope="module")
def model():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs())
    model.learn(60)
    return model


def test_single_observation(model):
    obs, _ = gym.make("Pendulum-v1").reset(seed=0)
    action, state = model.predict(obs)
    assert action.shape == (1,)
    assert state.shape == (1, 3, 1)
    assert -2.0 <= action[0] <= 2.0  # Pendulum bounds


def test_batched_observations(model):
    obs = np.random.default_rng(0).normal(size=(7, 3)).astype(np.float32)
    actions, state = model.predict(obs)
    assert actions.shape == (7, 1)
    assert state.shape == (7, 3, 1)
    actions, state = model.predict(obs, state=state, episode_start=np.zeros(7, bool))
    assert actions.shape == (7, 1)


def test_deterministic_is_repeatable(model):
    obs = np.random.default_rng(1).normal(size=(4, 3)).astype(np.float32)
    a1, s1 = model.predict(obs, deterministic=True)
    a2, s2 = model.predict(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    np.testing.assert_array_equal(s1, s2)


def test_state_is_the_shifted_mean_and_reset_by_episode_start(model):
    obs = np.random.default_rng(2).normal(size=(2, 3)).astype(np.float32)
    state = np.full((2, 3, 1), 0.5, np.float32)
    # the last step of the returned warm start is always zero (the mean is shifted by one step)
    _, next_state = model.predict(obs, state=state, deterministic=True)
    np.testing.assert_array_equal(next_state[:, -1], 0.0)
    # episode_start resets the warm start of that env only: env 1 behaves as with a zero state
    starts = np.array([False, True])
    mixed, _ = model.predict(obs, state=state, episode_start=starts, deterministic=True)
    zero, _ = model.predict(obs, state=np.zeros_like(state), deterministic=True)
    policy = model.policy
    with th.no_grad():
        z = policy.world_model.encode(th.as_tensor(obs))
        generator = th.Generator().manual_seed(0)
        reference = plan(policy.world_model, z, th.tensor([[[0.5]] * 3, [[0.0]] * 3]), policy.planner_config, False, generator)
    np.testing.assert_allclose(mixed, policy.unscale_action(reference.action.numpy()), atol=1e-6)
    assert not np.allclose(mixed, zero) or np.allclose(state, 0)
    assert state[1, 0, 0] == 0.5, "predict must not modify the caller's state in place"


def test_evaluate_policy_keeps_state_per_env(model):
    env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
    mean_reward, _std_reward = evaluate_policy(model, env, n_eval_episodes=2, deterministic=True)
    assert np.isfinite(mean_reward) and mean_reward < 0  # Pendulum rewards are negative


def test_planning_uses_policy_prior_only_rollouts():
    # With num_pi_trajs = num_samples - 1 nearly all sequences come from the policy prior.
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs(num_samples=8, num_pi_trajs=7, num_elites=8))
    actions, _ = model.predict(np.zeros((3, 3), np.float32))
    assert actions.shape == (3, 1)
