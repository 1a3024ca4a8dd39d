"""Acting with ``mpc=False``: the policy prior instead of planning, in ``predict``, in ``learn`` and after save/load."""

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

import sb3_tdmpc.common.policies
from sb3_tdmpc import TDMPC2
from tests.conftest import DictObsEnv, small_kwargs


def make_env() -> gym.Env:
    """Box observations (4,) and asymmetric Box actions [-1, 1] x [0, 2]."""
    return Monitor(gym.wrappers.FlattenObservation(DictObsEnv()))


@pytest.fixture
def plan_calls(monkeypatch) -> list[int]:
    """Counts the calls of the planner made through the policy."""
    calls: list[int] = []
    real_plan = sb3_tdmpc.common.policies.plan

    def counted_plan(*args, **kwargs):
        calls.append(1)
        return real_plan(*args, **kwargs)

    monkeypatch.setattr(sb3_tdmpc.common.policies, "plan", counted_plan)
    return calls


@pytest.fixture(scope="module")
def model() -> TDMPC2:
    th.manual_seed(0)
    model = TDMPC2("MlpPolicy", make_env(), seed=0, gamma=0.99, **small_kwargs())
    for p in model.policy.world_model.parameters():
        p.data.normal_(0, 0.3)  # a prior whose mean is far from 0 and differs between observations
    return model


def prior_mean_action(model: TDMPC2, obs: np.ndarray) -> np.ndarray:
    """tanh of the prior's Gaussian mean, rescaled to the action bounds, computed step by step."""
    with th.no_grad():
        z = model.policy.world_model.encode(th.as_tensor(obs))
        gaussian_mean, _ = model.policy.world_model.policy_prior(z).chunk(2, dim=-1)
    low, high = model.action_space.low, model.action_space.high
    return low + 0.5 * (np.tanh(gaussian_mean.numpy()) + 1) * (high - low)


def test_predict_without_planning_is_the_prior(model, plan_calls):
    obs = np.random.default_rng(0).normal(size=(5, 4)).astype(np.float32)
    state = np.full((5, 3, 2), 0.5, np.float32)
    action, next_state = model.policy.predict(obs, state=state, deterministic=True, mpc=False)
    np.testing.assert_allclose(action, prior_mean_action(model, obs), rtol=0, atol=1e-6)
    assert np.ptp(action, axis=0).min() > 0.01  # the observations give different actions
    # no plan: the state keeps its shape and comes back as a fresh episode's warm start
    assert next_state.shape == (5, 3, 2) and np.all(next_state == 0)
    assert not plan_calls

    th.manual_seed(3)
    sampled, _ = model.policy.predict(obs, deterministic=False, mpc=False)
    th.manual_seed(3)
    with th.no_grad():
        expected = model.policy.world_model.pi(model.policy.world_model.encode(th.as_tensor(obs))).action.numpy()
    np.testing.assert_allclose(sampled, model.policy.unscale_action(expected), rtol=0, atol=1e-6)
    assert not np.allclose(sampled, action, atol=1e-3)

    single, single_state = model.policy.predict(obs[0], deterministic=True, mpc=False)
    np.testing.assert_allclose(single, action[0], rtol=0, atol=1e-6)
    assert single.shape == (2,) and single_state.shape == (1, 3, 2)
    with pytest.raises(ValueError, match="state has shape"):
        model.policy.predict(obs, state=np.zeros((5, 2, 2)), mpc=False)
    assert not plan_calls


def test_model_mpc_attribute_switches_predict_and_evaluate_policy(model, plan_calls):
    obs = np.random.default_rng(1).normal(size=(3, 4)).astype(np.float32)
    assert model.mpc is True
    planned, _ = model.predict(obs, deterministic=True)
    assert len(plan_calls) == 1
    model.mpc = False
    try:
        prior, _ = model.predict(obs, deterministic=True)
        mean_reward, _ = evaluate_policy(model, make_env(), n_eval_episodes=2, deterministic=True)
    finally:
        model.mpc = True
    assert len(plan_calls) == 1  # neither predict nor evaluate_policy planned
    np.testing.assert_allclose(prior, prior_mean_action(model, obs), rtol=0, atol=1e-6)
    assert not np.allclose(planned, prior, atol=1e-3)
    assert np.isfinite(mean_reward)


def test_training_acts_with_prior_samples_and_records_their_distribution(plan_calls):
    model = TDMPC2(
        "MlpPolicy", make_env(), seed=0, gamma=0.99, mpc=False, policy_constraint=True, **small_kwargs(learning_starts=5)
    )
    world_model = model.policy.world_model
    for p in world_model.parameters():
        p.data.normal_(0, 0.3)
    model._last_obs = np.random.default_rng(2).normal(size=(1, 4)).astype(np.float32)
    model._last_episode_starts = np.array([False])
    model.num_timesteps = 8
    th.manual_seed(5)
    env_action, buffer_action = model._sample_action(learning_starts=5, n_envs=1)
    th.manual_seed(5)
    with th.no_grad():
        prior = world_model.pi(world_model.encode(th.as_tensor(model._last_obs)))
    np.testing.assert_allclose(buffer_action, prior.action.numpy(), rtol=0, atol=1e-6)
    np.testing.assert_allclose(env_action, model.policy.unscale_action(prior.action.numpy()), rtol=0, atol=1e-6)
    planner_mean, planner_std = model._last_planner_stats
    np.testing.assert_allclose(planner_mean, prior.mean.numpy(), rtol=0, atol=1e-6)
    expected_std = prior.log_std.exp().clamp(model.min_std, model.max_std).numpy()
    np.testing.assert_allclose(planner_std, expected_std, rtol=0, atol=1e-6)
    assert not model._plan_times_ms and model._warm_start_mean is None and not plan_calls

    # learn end to end: prior actions after the seed phase, with their statistics in the buffer, and no planning
    model.learn(12)
    assert not plan_calls and not model._plan_times_ms
    stds = model.replay_buffer.planner_stds[5:12, 0]
    assert np.all(stds >= model.min_std) and np.all(stds <= model.max_std)
    assert not np.allclose(stds, model.replay_buffer.random_action_std)


def test_mpc_is_saved_validated_and_overridable_on_load(tmp_path):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", mpc=False, **small_kwargs())
    model.save(tmp_path / "prior")
    assert TDMPC2.load(tmp_path / "prior").mpc is False
    assert TDMPC2.load(tmp_path / "prior", mpc=True).mpc is True
    with pytest.raises(ValueError, match="mpc='no'"):
        TDMPC2("MlpPolicy", "Pendulum-v1", mpc="no", **small_kwargs())
