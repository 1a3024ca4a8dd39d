"""
TDMPC (v1): the official configuration, the TOLD architecture, the losses and schedules against step-by-step
reference computations, and everything TDMPC2 offers in SB3 terms (run, predict, save/load, determinism, callbacks,
vector/Dict/image observations, errors, precision).
"""

import copy
import os

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import CheckpointCallback, EvalCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from torch import nn

import sb3_tdmpc.common.policies
import sb3_tdmpc.common.precision as precision_module
from sb3_tdmpc import TDMPC, TDMPC2
from sb3_tdmpc.common.buffers import SequenceReplayBuffer, SequenceReplayBufferSamples
from sb3_tdmpc.common.layers import Linear
from sb3_tdmpc.common.planner import LinearSchedule
from sb3_tdmpc.common.prioritized import (
    DictPrioritizedSequenceReplayBuffer,
    PrioritizedSequenceReplayBuffer,
    PrioritizedSequenceReplayBufferSamples,
)
from tests.conftest import DictObsEnv, ImageObsEnv, random_windows, small_kwargs, small_tdmpc_kwargs


def leaf_layers(module: nn.Module) -> list[tuple[str, tuple[int, ...]]]:
    """(class, weight shape) of every leaf layer, in order; our Linear counts as a Linear."""
    layers = []
    for layer in module.modules():
        if next(layer.children(), None) is not None:
            continue
        name = "Linear" if isinstance(layer, Linear) else type(layer).__name__
        layers.append((name, tuple(layer.weight.shape) if hasattr(layer, "weight") else ()))
    return layers


def elu_mlp_layers(in_dim: int, out_dim: int, mlp_dim: int = 512) -> list[tuple[str, tuple[int, ...]]]:
    """The official helper.mlp: Linear -> ELU -> Linear -> ELU -> Linear (weights are (out, in))."""
    return [
        ("Linear", (mlp_dim, in_dim)),
        ("ELU", ()),
        ("Linear", (mlp_dim, mlp_dim)),
        ("ELU", ()),
        ("Linear", (out_dim, mlp_dim)),
    ]


def test_defaults_are_the_official_configuration():
    """cfgs/default.yaml of github.com/nicklashansen/tdmpc, setting by setting."""
    model = TDMPC("MlpPolicy", "InvertedPendulum-v5", buffer_size=10_000)
    assert (model.learning_rate, model.batch_size, model.tau, model.gamma) == (1e-3, 512, 0.01, 0.99)
    assert (model.horizon, model.rho, model.grad_clip_norm, model.target_update_interval) == (5, 0.5, 10.0, 2)
    assert (model.consistency_coef, model.reward_coef, model.value_coef) == (2.0, 0.5, 0.1)
    assert model.learning_starts == 5000  # seed_steps (InvertedPendulum: 1000-step episodes)
    config = model.policy.planner_config
    # 512 sampled sequences plus int(0.05 * 512) = 25 from the policy, as the official plan() concatenates them
    assert (config.num_samples, config.num_pi_trajs, config.num_elites, config.iterations) == (537, 25, 64, 6)
    assert (config.temperature, config.momentum, config.min_std, config.max_std) == (0.5, 0.1, 0.05, 2.0)
    assert (config.horizon, config.discount, config.episodic, config.planner) == (5, 0.99, False, "mppi")
    assert model._horizon_schedule == LinearSchedule(1, 5, 25000)
    assert model._std_schedule == LinearSchedule(0.5, 0.05, 25000)
    buffer = model.replay_buffer
    assert type(buffer) is PrioritizedSequenceReplayBuffer and (buffer.alpha, buffer.beta) == (0.6, 0.4)
    for optimizer in (model.policy.optimizer, model.policy.pi_optimizer):
        assert isinstance(optimizer, th.optim.Adam) and optimizer.param_groups[0]["lr"] == 1e-3
    told = model.policy.world_model
    assert (told.latent_dim, told.policy_noise_std, told.policy_noise_clip) == (50, 0.05, 0.3)
    assert sum(p.numel() for p in told.policy_head.parameters()) == sum(
        p.numel() for group in model.policy.pi_optimizer.param_groups for p in group["params"]
    )


def test_told_architecture_and_initialisation_are_the_official_ones():
    """helper.enc / mlp / q and TOLD.__init__ of the official code (InvertedPendulum: obs 4, action 1)."""
    told = TDMPC("MlpPolicy", "InvertedPendulum-v5", buffer_size=10_000).policy.world_model
    assert leaf_layers(told.encoder) == [("Linear", (256, 4)), ("ELU", ()), ("Linear", (50, 256))]
    assert leaf_layers(told.dynamics) == elu_mlp_layers(51, 50)
    assert leaf_layers(told.reward_head) == elu_mlp_layers(51, 1)
    assert leaf_layers(told.policy_head) == elu_mlp_layers(50, 1)
    q_layers = [("Linear", (512, 51)), ("LayerNorm", (512,)), ("Tanh", ()), ("Linear", (512, 512)), ("ELU", ())]
    assert leaf_layers(told.q1) == leaf_layers(told.q2) == [*q_layers, ("Linear", (1, 512))]
    # orthogonal weights, zero biases; zero last layers of reward and Q
    for name, layer in told.named_modules():
        if isinstance(layer, nn.Linear):
            weight = layer.weight.detach().double()
            gram = weight @ weight.T if weight.shape[0] <= weight.shape[1] else weight.T @ weight
            last = name in ("reward_head.2", "q1.2", "q2.2")
            expected = th.zeros_like(gram) if last else th.eye(len(gram), dtype=th.float64)
            th.testing.assert_close(gram, expected, rtol=0, atol=1e-5, msg=name)
            assert th.all(layer.bias == 0), name
    z, a = th.randn(7, 50), th.rand(7, 1) * 2 - 1
    assert th.all(told.reward(z, a) == 0) and all(th.all(q == 0) for q in told.Q(z, a))
    # deterministic tanh policy
    th.testing.assert_close(told.pi(z), th.tanh(told.policy_head(z)))


def test_policy_noise_is_clipped_with_a_straight_through_gradient():
    """The official TruncatedNormal.sample(clip=0.3): noise clipped to +-0.3, clamp to (-1, 1) not in the gradient."""
    told = TDMPC("MlpPolicy", "Pendulum-v1", **small_tdmpc_kwargs()).policy.world_model
    for p in told.policy_head.parameters():
        p.data.normal_(0, 0.5)
    z = th.randn(2000, 16)
    mean = told.pi(z)
    noisy = told.pi(z, std=10.0)
    assert th.all((noisy - mean).abs() <= 0.3 + 1e-6) and th.all(noisy.abs() < 1)
    assert (noisy - mean).abs().max() > 0.29  # a large std reaches the clip
    inside = mean.abs() < 0.8  # away from the clamp at +-1
    small = (told.pi(z, std=0.05) - mean)[inside]
    assert small.std().item() == pytest.approx(0.05, rel=0.15)  # the std of the planner's policy samples
    # straight through: the gradient of the clamped noisy action is the gradient of the mean
    (noisy_grad,) = th.autograd.grad(told.pi(z, std=10.0).sum(), told.policy_head[-1].bias)
    (mean_grad,) = th.autograd.grad(th.tanh(told.policy_head(z)).sum(), told.policy_head[-1].bias)
    th.testing.assert_close(noisy_grad, mean_grad)


def test_schedules_against_the_official_linear_schedule():
    """h.linear_schedule: (1 - mix) * init + mix * final, mix = clip(step / duration, 0, 1); horizon int(min(H, .))."""
    model = TDMPC("MlpPolicy", "Pendulum-v1", **small_tdmpc_kwargs())
    for step in (0, 1, 6250, 18749, 25000, 10**6):
        mix = np.clip(step / 25000, 0.0, 1.0)
        model.num_timesteps = step
        model._on_step()
        assert model.policy.planning_horizon == int(min(5, (1 - mix) * 1 + mix * 5)), step
        assert model.policy.planning_min_std == pytest.approx((1 - mix) * 0.5 + mix * 0.05), step
    model.num_timesteps = 18749
    model._on_step()
    assert (model.policy.planning_horizon, model.planning_horizon()) == (3, 3)  # 3.9998 truncated, as int() does
    custom = TDMPC(
        "MlpPolicy", "Pendulum-v1", horizon=4, horizon_schedule="linear(2, 6, 100)", std_schedule=0.2, **small_tdmpc_kwargs()
    )
    custom.num_timesteps = 75
    custom._on_step()
    assert (custom.policy.planning_horizon, custom.policy.planning_min_std) == (4, 0.2)  # min(4, 5.0), constant std
    # a schedule changed on a built model applies from the next learn(), whose step count starts at 0 again
    custom.horizon_schedule = "linear(3, 3, 1)"
    custom.learn(1)
    assert custom.policy.planning_horizon == 3 and custom.num_timesteps == 1
    # the defaults follow horizon and min_std, as the official config's ${horizon} and ${min_std}
    assert TDMPC("MlpPolicy", "Pendulum-v1", horizon=3, min_std=0.1, **small_tdmpc_kwargs())._std_schedule.final == 0.1
    assert LinearSchedule.parse("0.3") == LinearSchedule(0.3, 0.3, 1.0)


def test_plans_use_the_scheduled_horizon_and_std_floor(monkeypatch):
    model = TDMPC("MlpPolicy", "Pendulum-v1", horizon_schedule="linear(1, 5, 100)", **small_tdmpc_kwargs())
    for p in model.policy.world_model.parameters():
        p.data.normal_(0, 0.3)
    calls = []
    real_plan = sb3_tdmpc.common.policies.plan

    def recorded_plan(*args, **kwargs):
        calls.append(kwargs)
        return real_plan(*args, **kwargs)

    monkeypatch.setattr(sb3_tdmpc.common.policies, "plan", recorded_plan)
    obs = np.random.default_rng(0).normal(size=(3, 3)).astype(np.float32)
    model.num_timesteps = 50
    model._on_step()
    _, state = model.predict(obs, deterministic=True)
    assert calls[-1]["horizon"] == 3 and calls[-1]["min_std"] == pytest.approx(0.5 - 0.45 * 50 / 25000)
    # the state keeps the longest horizon; the plan's shifted mean fills its first horizon - 1 steps
    assert state.shape == (3, 5, 1) and np.all(state[:, 2:] == 0) and np.all(state[:, :2] != 0)


def make_batch(horizon: int, batch_size: int, large_values: bool = True) -> PrioritizedSequenceReplayBufferSamples:
    """Random windows, with a termination, importance weights and (large_values) errors beyond the clamps at 1e4."""
    windows = random_windows(horizon, batch_size)
    observations, rewards, terminations = windows.observations.clone(), windows.rewards.clone(), windows.terminations.clone()
    if large_values:
        rewards[0, 0] = 2e4  # sample 0: its value error and squared reward error exceed 1e4
        observations[1:, 2] *= 1e4  # sample 2: far-away next latents, a consistency error beyond 1e4
    terminations[-1, 1] = 1.0  # the window of sample 1 ends with a termination
    weights = th.tensor(np.random.default_rng(1).uniform(0.2, 1.0, size=(batch_size, 1)), dtype=th.float32)
    windows = windows._replace(observations=observations, rewards=rewards, terminations=terminations)
    return PrioritizedSequenceReplayBufferSamples(*windows, weights=weights, indices=np.arange(batch_size))


def reference_update(model: TDMPC, batch: PrioritizedSequenceReplayBufferSamples) -> dict[str, th.Tensor]:
    """
    The official TDMPC.update and update_pi, written as their loops over the horizon, on a copy of the model (the
    policy noise is clipped to 0 in these tests, so that the values do not depend on the order of random draws).
    """
    policy = copy.deepcopy(model.policy)
    told, target, gamma, rho = policy.world_model, policy.target_world_model, model.gamma, model.rho
    horizon = batch.actions.shape[0]
    z = told.encode(batch.observations[0])
    zs = [z.detach()]
    consistency_loss, reward_loss, value_loss, priority_loss = 0, 0, 0, 0
    for t in range(horizon):
        q1, q2 = told.Q(z, batch.actions[t])
        z, reward_pred = told.next(z, batch.actions[t]), told.reward(z, batch.actions[t])
        with th.no_grad():
            next_obs = batch.observations[t + 1]
            next_z = target.encode(next_obs)
            online_next_z = told.encode(next_obs)
            next_q = th.min(*target.Q(online_next_z, told.pi(online_next_z, 0.05)))
            td_target = batch.rewards[t] + gamma * (1 - batch.terminations[t]) * next_q
        zs.append(z.detach())
        consistency_loss += rho**t * th.mean((z - next_z) ** 2, dim=1, keepdim=True)
        reward_loss += rho**t * (reward_pred - batch.rewards[t]) ** 2
        value_loss += rho**t * ((q1 - td_target) ** 2 + (q2 - td_target) ** 2)
        priority_loss += rho**t * ((q1 - td_target).abs() + (q2 - td_target).abs())
    total_loss = 2 * consistency_loss.clamp(max=1e4) + 0.5 * reward_loss.clamp(max=1e4) + 0.1 * value_loss.clamp(max=1e4)
    weighted_loss = (total_loss.squeeze(1) * batch.weights.squeeze(1)).mean()
    (weighted_loss * (1 / horizon)).backward()  # the official gradient hook
    grad_norm = th.stack([p.grad.norm() for p in told.world_model_parameters() if p.grad is not None]).norm()
    pi_loss = 0
    for t, z in enumerate(zs):
        pi_loss += -th.min(*told.Q(z, told.pi(z, 0.05))).mean() * rho**t
    return {
        "consistency_loss": consistency_loss.mean(),
        "reward_loss": reward_loss.mean(),
        "value_loss": value_loss.mean(),
        "total_loss": total_loss.mean(),
        "weighted_loss": weighted_loss,
        "grad_norm": grad_norm,
        "pi_loss": pi_loss,
        "priorities": priority_loss.clamp(max=1e4),
        "unclamped_errors": th.cat([consistency_loss, reward_loss, value_loss], dim=1),
    }


@pytest.fixture
def perturbed_model() -> TDMPC:
    """A small TDMPC whose networks give non-zero rewards and values, with a target that differs from the model."""
    th.manual_seed(0)
    architecture = dict(latent_dim=8, mlp_dim=16, enc_dim=16, policy_noise_clip=0.0)
    model = TDMPC("MlpPolicy", "Pendulum-v1", gamma=0.9, buffer_size=1000, policy_kwargs=architecture)
    for p in model.policy.world_model.parameters():
        p.data.normal_(0, 0.3)
    for p in model.policy.target_world_model.parameters():
        p.data.normal_(0, 0.3)
    return model


def test_update_matches_the_official_loop(perturbed_model):
    model = perturbed_model
    batch = make_batch(horizon=5, batch_size=6)
    expected = reference_update(model, batch)
    # the world-model step would change Q before the policy loss: lr 0 keeps the model as the reference saw it
    model.policy.optimizer.param_groups[0]["lr"] = 0.0
    sent = {}
    model.replay_buffer.update_priorities = lambda indices, priorities: sent.update(indices=indices, priorities=priorities)
    model.policy.set_training_mode(True)
    logged = model._update(batch)
    for name in ("consistency_loss", "reward_loss", "value_loss", "total_loss", "weighted_loss", "grad_norm", "pi_loss"):
        th.testing.assert_close(logged[name], expected[name].detach(), rtol=1e-4, atol=1e-5, msg=name)
    np.testing.assert_array_equal(sent["indices"], batch.indices)
    th.testing.assert_close(sent["priorities"], expected["priorities"].detach(), rtol=1e-4, atol=1e-5)
    # every clamp was reached (samples 0 and 2), so the comparison covers them
    assert expected["priorities"].max() == 1e4 and th.all(expected["unclamped_errors"].max(dim=0).values > 1e4)


def test_terminations_and_the_uniform_buffer(perturbed_model):
    """A termination cuts the TD target; a uniformly drawn batch is not weighted and sets no priorities."""
    model = perturbed_model
    batch = make_batch(horizon=5, batch_size=6, large_values=False)
    plain = batch._replace(weights=th.ones(6, 1))
    expected = reference_update(model, plain)
    model.policy.optimizer.param_groups[0]["lr"] = 0.0
    model.replay_buffer.update_priorities = lambda *args: pytest.fail("a uniform batch has no priorities to update")
    logged = model._update(SequenceReplayBufferSamples(*batch[:6]))
    for name in ("value_loss", "weighted_loss"):
        th.testing.assert_close(logged[name], expected[name].detach(), rtol=1e-4, atol=1e-5, msg=name)
    # without the termination the TD target of sample 1's last step would bootstrap: another value loss
    no_termination = reference_update(model, plain._replace(terminations=th.zeros(5, 6, 1)))
    assert not th.isclose(no_termination["value_loss"], expected["value_loss"], rtol=1e-2)


def test_policy_update_freezes_the_q_functions(perturbed_model):
    model = perturbed_model
    told = model.policy.world_model
    zs = th.randn(6, 4, 8)
    model._update_policy(zs, 0.5 ** th.arange(6.0)[:, None, None])
    assert all(p.grad is None for q in (told.q1, told.q2) for p in q.parameters())
    assert all(p.grad is not None for p in told.policy_head.parameters())
    assert all(p.requires_grad for q in (told.q1, told.q2) for p in q.parameters())  # unfrozen afterwards


def test_target_model_ema_every_update_freq_updates(perturbed_model):
    """h.ema(model, model_target, tau) when step % update_freq == 0: the whole model, encoder and policy included."""
    model = perturbed_model
    policy = model.policy
    batch = make_batch(horizon=5, batch_size=6)
    model.replay_buffer.update_priorities = lambda indices, priorities: None
    policy.set_training_mode(True)
    for n_updates, moved in ((0, True), (1, False), (2, True)):
        model._n_updates = n_updates
        before = copy.deepcopy(policy.target_world_model.state_dict())
        model._update(batch)
        online = policy.world_model.state_dict()
        for name, value in policy.target_world_model.state_dict().items():
            expected = before[name] + 0.01 * (online[name] - before[name]) if moved else before[name]
            th.testing.assert_close(value, expected, rtol=1e-6, atol=1e-7, msg=f"{n_updates} {name}")


def test_learn_pendulum_updates_parameters_and_priorities():
    model = TDMPC("MlpPolicy", "Pendulum-v1", seed=0, **small_tdmpc_kwargs())
    before = [p.detach().clone() for p in model.policy.world_model.parameters()]
    target_before = [p.detach().clone() for p in model.policy.target_world_model.parameters()]
    model.learn(120)
    assert model.num_timesteps == 120
    assert model._n_updates == 50 + (120 - 51)  # the seed burst, then one update per env step
    assert any(not th.equal(b, p) for b, p in zip(before, model.policy.world_model.parameters(), strict=True))
    assert any(not th.equal(b, p) for b, p in zip(target_before, model.policy.target_world_model.parameters(), strict=True))
    priorities = model.replay_buffer.priorities[np.arange(model.replay_buffer.buffer_size)][:100]
    assert np.all(priorities > 0) and len(np.unique(priorities)) > 10
    assert TDMPC("MlpPolicy", "Pendulum-v1", **small_tdmpc_kwargs(learning_starts="auto")).learning_starts == 2000


def test_predict_shapes_state_and_episode_start():
    model = TDMPC("MlpPolicy", "Pendulum-v1", seed=0, horizon_schedule=3, **small_tdmpc_kwargs())
    obs, _ = gym.make("Pendulum-v1").reset(seed=0)
    action, state = model.predict(obs)
    assert action.shape == (1,) and state.shape == (1, 5, 1) and -2 <= action[0] <= 2
    batch = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    actions, state = model.predict(batch, deterministic=True)
    assert actions.shape == (4, 1) and state.shape == (4, 5, 1)
    again, _ = model.predict(batch, deterministic=True)
    np.testing.assert_array_equal(actions, again)
    # episode_start resets the warm start of that env only
    warm = np.full((4, 5, 1), 0.7, np.float32)
    mixed, _ = model.predict(batch, state=warm, episode_start=np.array([0, 1, 0, 1], bool), deterministic=True)
    reset, _ = model.predict(batch, state=np.zeros_like(warm), deterministic=True)
    np.testing.assert_array_equal(mixed[[1, 3]], reset[[1, 3]])
    with pytest.raises(ValueError, match=r"TDMPC predict: state has shape \(4, 3, 1\), expected \(4, 5, 1\)"):
        model.predict(batch, state=np.zeros((4, 3, 1), np.float32))
    mean_reward, _ = evaluate_policy(model, make_vec_env("Pendulum-v1", n_envs=2, seed=1), n_eval_episodes=2)
    assert np.isfinite(mean_reward)


def test_save_load_same_actions_schedules_and_learning_after_load(tmp_path):
    model = TDMPC("MlpPolicy", "Pendulum-v1", seed=1, horizon_schedule="linear(1, 5, 100)", **small_tdmpc_kwargs())
    model.learn(80)
    assert model.policy.planning_horizon == 4  # int(1 + 4 * 0.8)
    model.save(tmp_path / "tdmpc")
    loaded = TDMPC.load(tmp_path / "tdmpc", env=make_vec_env("Pendulum-v1", n_envs=1, seed=2))
    assert (loaded.policy.planning_horizon, loaded.policy.planning_min_std) == (4, model.policy.planning_min_std)
    obs = np.random.default_rng(0).normal(size=(5, 3)).astype(np.float32)
    state = np.random.default_rng(1).uniform(-1, 1, size=(5, 5, 1)).astype(np.float32)
    for a, b in zip(
        model.predict(obs, state, deterministic=True), loaded.predict(obs, state, deterministic=True), strict=True
    ):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6)
    for (name, p), q in zip(model.policy.state_dict().items(), loaded.policy.state_dict().values(), strict=True):
        assert th.equal(p, q), name  # the target model included
    assert any(name.startswith("target_world_model.") for name in model.policy.state_dict())
    for optimizer in ("optimizer", "pi_optimizer"):
        for key, value in getattr(model.policy, optimizer).state_dict()["state"].items():
            assert th.equal(value["exp_avg"], getattr(loaded.policy, optimizer).state_dict()["state"][key]["exp_avg"])
    assert (loaded.learning_starts, loaded._n_updates, loaded.seed_updates_completed) == (50, model._n_updates, 50)
    before = [p.detach().clone() for p in loaded.policy.world_model.parameters()]
    loaded.learn(30, reset_num_timesteps=False)
    assert loaded.num_timesteps == 110 and loaded.policy.planning_horizon == 5
    assert any(not th.equal(b, p) for b, p in zip(before, loaded.policy.world_model.parameters(), strict=True))
    # the policy alone keeps its planner and schedule values
    model.policy.save(tmp_path / "policy.pth")
    policy = type(model.policy).load(tmp_path / "policy.pth")
    assert policy.planner_config == model.policy.planner_config and policy.planning_horizon == 4
    np.testing.assert_allclose(policy.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    assert TDMPC.load(tmp_path / "tdmpc", learning_starts=7).learning_starts == 7


def test_callbacks_tensorboard_and_train_metrics(tmp_path):
    pytest.importorskip("tensorboard")
    evaluation = EvalCallback(
        make_vec_env("Pendulum-v1", n_envs=2, seed=1), eval_freq=40, n_eval_episodes=2, log_path=str(tmp_path / "eval")
    )
    checkpoint = CheckpointCallback(save_freq=50, save_path=str(tmp_path / "ckpt"), save_replay_buffer=True)
    model = TDMPC("MlpPolicy", "Pendulum-v1", tensorboard_log=str(tmp_path / "tb"), **small_tdmpc_kwargs())
    model.learn(100, callback=[evaluation, checkpoint])
    model.learn(20, reset_num_timesteps=False)
    assert sorted(os.listdir(tmp_path / "tb")) == ["TDMPC_1"]
    np.testing.assert_array_equal(np.load(tmp_path / "eval" / "evaluations.npz")["timesteps"], [40, 80])
    assert "rl_model_replay_buffer_100_steps.pkl" in os.listdir(tmp_path / "ckpt")
    restored = TDMPC.load(tmp_path / "ckpt" / "rl_model_100_steps.zip")
    restored.load_replay_buffer(tmp_path / "ckpt" / "rl_model_replay_buffer_100_steps.pkl")
    assert isinstance(restored.replay_buffer, PrioritizedSequenceReplayBuffer)
    assert restored.replay_buffer.priorities.root > 0
    logged = model.logger.name_to_value
    for key in ("consistency_loss", "reward_loss", "value_loss", "total_loss", "weighted_loss", "grad_norm", "pi_loss"):
        assert f"train/{key}" in logged, key
    for key in ("pi_grad_norm", "planning_horizon", "planning_min_std", "plan_time_ms", "update_time_ms", "learning_rate"):
        assert f"train/{key}" in logged, key


def test_vector_envs_dict_and_image_observations_and_the_uniform_buffer():
    model = TDMPC(
        "MlpPolicy", make_vec_env("Pendulum-v1", n_envs=2, seed=0), gradient_steps=-1, **small_tdmpc_kwargs(learning_starts=30)
    )
    model.learn(60)
    assert model.replay_buffer.n_envs == 2 and model._n_updates == 30 + 2 * (60 // 2 - 15 - 1)
    dict_model = TDMPC("MultiInputPolicy", DictObsEnv(), seed=0, **small_tdmpc_kwargs(learning_starts=30))
    assert isinstance(dict_model.replay_buffer, DictPrioritizedSequenceReplayBuffer)
    dict_model.learn(45)
    assert dict_model.predict(DictObsEnv().reset(seed=0)[0], deterministic=True)[0].shape == (2,)
    image_model = TDMPC("CnnPolicy", ImageObsEnv(), **small_tdmpc_kwargs(learning_starts=20, batch_size=4, buffer_size=200))
    image_model.learn(30)
    assert image_model._n_updates > 20
    uniform = TDMPC("MlpPolicy", "Pendulum-v1", replay_buffer_class=SequenceReplayBuffer, **small_tdmpc_kwargs())
    uniform.learn(60)
    assert type(uniform.replay_buffer) is SequenceReplayBuffer and uniform._n_updates == 50 + 9


def test_acting_with_the_policy_alone(monkeypatch):
    """mpc=False: learn executes the noisy policy and stores its distribution, predict the deterministic tanh(pi(z))."""
    model = TDMPC("MlpPolicy", "Pendulum-v1", mpc=False, seed=0, **small_tdmpc_kwargs(learning_starts=20))
    monkeypatch.setattr(sb3_tdmpc.common.policies, "plan", lambda *args, **kwargs: pytest.fail("planned with mpc=False"))
    model.learn(40)
    np.testing.assert_array_equal(model.replay_buffer.planner_stds[20:40, 0], np.float32(0.05))  # the policy noise
    obs = np.random.default_rng(0).normal(size=(4, 3)).astype(np.float32)
    action, state = model.predict(obs, state=np.ones((4, 5, 1), np.float32), deterministic=True)
    told = model.policy.world_model
    with th.no_grad():
        expected = model.policy.unscale_action(told.pi(told.encode(th.as_tensor(obs))).numpy())
    np.testing.assert_allclose(action, expected, rtol=1e-6, atol=1e-6)
    assert np.all(state == 0)


def test_episodic_env_runs_with_terminations():
    model = TDMPC("MlpPolicy", "InvertedPendulum-v5", seed=1, **small_tdmpc_kwargs(learning_starts=60))
    model.learn(100)
    buffer = model.replay_buffer
    assert (buffer.dones[: buffer.pos] * (1 - buffer.timeouts[: buffer.pos])).sum() > 0  # terminations were stored
    assert model._n_updates > 60


def test_precision_bfloat16_where_native(monkeypatch):
    monkeypatch.setattr(precision_module, "native_bfloat16", lambda device: True)
    model = TDMPC("MlpPolicy", "Pendulum-v1", precision="bfloat16", **small_tdmpc_kwargs())
    for told in (model.policy.world_model, model.policy.target_world_model):
        assert all(layer.matmul_dtype == th.bfloat16 for layer in told.modules() if isinstance(layer, Linear))
    action, _ = model.predict(np.zeros((2, 3), np.float32), deterministic=True)
    assert action.dtype == np.float32 and model.policy.precision == "bfloat16"
    model.set_precision("float32")
    assert all(layer.matmul_dtype == th.float32 for layer in model.policy.modules() if isinstance(layer, Linear))
    monkeypatch.setattr(precision_module, "native_bfloat16", lambda device: False)
    assert TDMPC("MlpPolicy", "Pendulum-v1", precision="auto", **small_tdmpc_kwargs()).policy.precision == "float32"


class DiscreteActionEnv(gym.Env):
    observation_space = spaces.Box(-1, 1, (3,), np.float32)
    action_space = spaces.Discrete(3)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(horizon_schedule="exp(1, 5, 100)"), r"schedule 'exp\(1, 5, 100\)': use 'linear\(initial, final, duration\)'"),
        (dict(horizon_schedule="linear(0, 5, 100)"), "planning horizon must stay >= 1"),
        (dict(std_schedule="linear(3, 0.05, 100)"), r"std floor must stay in \(0, max_std=2.0\]"),
        (dict(std_schedule="linear(0.5, 0.05, 0)"), "duration must be > 0"),
        (dict(target_update_interval=0), "target_update_interval=0 must be an integer >= 1"),
        (dict(mixture_coef=1.0), r"mixture_coef=1.0 must be in \[0, 1\)"),
        (dict(gamma=1.5), r"gamma=1.5: use a number in \(0, 1\]"),
        (dict(learning_starts=-3), r"learning_starts=-3: use 'auto' or an integer >= 0"),
        (dict(policy_kwargs=dict(policy_noise_std=0.1)), "Set policy_noise_std on TDMPC itself"),
        (dict(num_elites=600), "num_elites=600 must be between 1 and num_samples=42"),
    ],
)
def test_clear_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        TDMPC("MlpPolicy", "Pendulum-v1", **small_tdmpc_kwargs(**kwargs))


def test_spaces_and_foreign_files_are_clear_errors(tmp_path):
    with pytest.raises(AssertionError, match=r"only supports.*Box.*Discrete\(3\)"):
        TDMPC("MlpPolicy", DiscreteActionEnv(), **small_tdmpc_kwargs())
    with pytest.raises(ValueError, match="TDMPC 'MultiInputPolicy' needs a Dict observation space"):
        TDMPC("MultiInputPolicy", "Pendulum-v1", **small_tdmpc_kwargs())
    TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs()).save(tmp_path / "tdmpc2")
    with pytest.raises(ValueError, match="is not a TDMPC policy"):
        TDMPC.load(tmp_path / "tdmpc2")


def test_update_of_dict_observations_rolls_out_from_the_first_step_of_each_window():
    """TD-MPC's consistency loss of Dict windows: step 0 of every key encoded and rolled out, against the target
    encoder's steps 1..H (a sum over the window's steps, rho-weighted, averaged over the windows)."""
    th.manual_seed(0)
    model = TDMPC("MultiInputPolicy", DictObsEnv(), gamma=0.95, **small_tdmpc_kwargs())
    model.policy.target_world_model.load_state_dict(model.policy.world_model.state_dict())
    for p in model.policy.target_world_model.parameters():
        p.data.add_(0.1 * th.randn_like(p))  # a target encoder of its own
    H, B = 3, 5
    rng = np.random.default_rng(0)
    observations = {key: th.tensor(rng.normal(size=(H + 1, B, 2)), dtype=th.float32) for key in ("goal", "position")}
    actions = th.tensor(rng.uniform(0, 1, size=(H, B, 2)), dtype=th.float32)
    batch = random_windows(H, B)._replace(
        observations=observations, actions=actions, planner_means=th.zeros(H, B, 2), planner_stds=th.ones(H, B, 2)
    )
    model_, target = model.policy.world_model, model.policy.target_world_model
    with th.no_grad():
        target_next_z = target.encode({key: value[1:] for key, value in observations.items()})
        z = model_.encode({key: value[0] for key, value in observations.items()})
        consistency = th.zeros(B)
        for t in range(H):
            z = model_.next(z, actions[t])
            consistency += model.rho**t * (z - target_next_z[t]).pow(2).mean(-1)
    model.policy.set_training_mode(True)
    logged = model._update(batch)
    assert logged["consistency_loss"].item() == pytest.approx(consistency.mean().item(), rel=1e-4)


def test_discrete_observations_are_one_hot_in_the_update():
    """Windows of Discrete observations are one-hot encoded over their two leading dimensions (time, window)."""
    space = spaces.Discrete(4, start=1)
    env = gym.wrappers.TransformObservation(gym.make("Pendulum-v1"), lambda obs: space.sample(), space)
    model = TDMPC("MlpPolicy", env, seed=0, **small_tdmpc_kwargs(learning_starts=40))
    model.learn(60)
    assert model._n_updates > 0
    windows = model.replay_buffer.sample(5)
    horizon = windows.actions.shape[0]
    assert model.policy.preprocess(windows.observations, leading_dims=2).shape == (horizon + 1, 5, 4)
