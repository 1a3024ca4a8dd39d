"""TD-MPC2's multitask model: task embedding, action masks in the prior and the planner, per-task discounts."""

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.buffers import DictSequenceReplayBufferSamples
from sb3_tdmpc.common.distributional import soft_ce, two_hot_inv
from sb3_tdmpc.common.planner import MPPIConfig, estimate_value, plan, rollout_return
from sb3_tdmpc.tdmpc2.world_model import TaskConditionedModel, WorldModel
from sb3_tdmpc.envs import make_multitask_vec_env
from tests.conftest import small_kwargs
from tests.test_math import BINS, reference_q_head

TASKS = ["Pendulum-v1", "Reacher-v5"]
# Three tasks of 1, 2 and 3 action entries out of 3.
MASKS = th.tensor([[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 1.0, 1.0]])


def multitask_world_model(task_dim: int = 4, episodic: bool = False) -> WorldModel:
    encoder = th.nn.Identity()
    return WorldModel(
        encoder, 5 + task_dim, 3, latent_dim=16, mlp_dim=32, num_q=2, episodic=episodic, action_masks=MASKS, task_dim=task_dim
    )


def test_task_embedding_rows_are_renormalised_to_norm_at_most_one():
    world_model = multitask_world_model()
    with th.no_grad():
        world_model.task_embedding.weight.fill_(10.0)  # norm 20 per row
    z = th.zeros(2, 16)
    with_task = world_model.with_task(z, th.tensor([0, 2]))
    norms = world_model.task_embedding.weight.norm(dim=-1)
    # the looked-up rows are scaled back to norm 1 (max_norm); task 1 was not looked up and keeps its norm
    th.testing.assert_close(norms[[0, 2]], th.ones(2), rtol=0, atol=1e-5)
    assert norms[1].item() == pytest.approx(20.0)
    th.testing.assert_close(with_task[:, 16:], th.full((2, 4), 0.5), rtol=0, atol=1e-5)


def test_task_index_is_required_by_a_multitask_model_and_refused_by_a_single_task_one():
    world_model = multitask_world_model()
    with pytest.raises(ValueError, match="needs the task index"):
        world_model.next(th.zeros(2, 16), th.zeros(2, 3))
    single_task = WorldModel(th.nn.Identity(), 5, 3, latent_dim=16, mlp_dim=32, num_q=2)
    with pytest.raises(ValueError, match="single-task"):
        single_task.next(th.zeros(2, 16), th.zeros(2, 3), th.tensor([0, 1]))
    # the encoder too (its input is the observation, with the embedding in multitask mode)
    with pytest.raises(ValueError, match="needs the task index"):
        world_model.encode(th.zeros(2, 5))
    with pytest.raises(ValueError, match="single-task"):
        single_task.encode(th.zeros(2, 5), th.tensor([0, 1]))
    assert world_model.encode(th.zeros(2, 5), th.tensor([0, 1])).shape == single_task.encode(th.zeros(2, 5)).shape == (2, 16)


def test_networks_read_the_embedding_of_the_task():
    world_model = multitask_world_model()
    z, action = th.rand(2, 16), th.rand(2, 3)
    same_task, other_task = th.tensor([1, 1]), th.tensor([1, 2])
    next_same = world_model.next(z, action, same_task)
    next_other = world_model.next(z, action, other_task)
    assert th.equal(next_same[0], next_other[0]) and not th.allclose(next_same[1], next_other[1])
    # a task (B,) broadcasts against latents (H, B, latent)
    windows = world_model.next(z.expand(4, 2, 16), action.expand(4, 2, 3), other_task)
    th.testing.assert_close(windows, next_other.expand(4, 2, 16))


def test_pi_masks_padded_entries_and_scales_entropy_by_the_task_action_dim():
    world_model = multitask_world_model()
    z, task = th.rand(6, 16), th.tensor([0, 1, 2, 0, 1, 2])
    sample = world_model.pi(z, th.Generator().manual_seed(3), task)
    padded = MASKS[task] == 0
    for statistic in (sample.action, sample.mean, sample.log_std):
        assert th.all(statistic[padded] == 0)
    assert th.all(sample.action[~padded] != 0)

    # by hand, each row on its task's own entries only
    embedding = world_model.task_embedding.weight[task]
    mean, raw_log_std = world_model.policy_prior(th.cat([z, embedding], -1)).chunk(2, dim=-1)
    log_std = -10.0 + 0.5 * 12.0 * (th.tanh(raw_log_std) + 1)
    eps = th.randn(6, 3, generator=th.Generator().manual_seed(3))
    for row in range(6):
        dims = int(MASKS[task[row]].sum())
        own_eps, own_log_std = eps[row, :dims], log_std[row, :dims]
        log_prob = (-0.5 * own_eps.pow(2) - own_log_std - 0.5 * math.log(2 * math.pi)).sum()
        assert sample.scaled_entropy[row, 0].item() == pytest.approx(-log_prob.item() * dims, rel=1e-5)
        action = th.tanh(mean[row, :dims] + own_eps * own_log_std.exp())
        th.testing.assert_close(sample.action[row, :dims], action)


class QuadraticRewardModel:
    """Reward -(a - 0.5)^2 on every entry and zero values: an unmasked planner moves every entry to 0.5."""

    action_dim = 3

    def predicted_reward(self, z, a):
        return -((a - 0.5) ** 2).sum(-1, keepdim=True)

    def next(self, z, a):
        return z.expand(*a.shape[:-1], z.shape[-1])

    def policy_action(self, z, generator=None):
        return th.zeros(*z.shape[:-1], self.action_dim)

    def terminal_value(self, z, generator=None):
        return th.zeros(*z.shape[:-1], 1)


@pytest.mark.parametrize("iterations", [1, 6])
def test_planning_never_moves_masked_action_dimensions(iterations):
    # With 1 iteration the executed action is one of the samples around the warm start (nonzero on padded entries
    # unless masked); no policy sequences, whose zero actions would be the elites.
    config = MPPIConfig(horizon=3, iterations=iterations, num_samples=128, num_elites=16, num_pi_trajs=0)
    task = th.tensor([0, 1, 2])
    warm_start = th.full((3, 3, 3), 0.3)  # nonzero on the padded entries too
    result = plan(
        QuadraticRewardModel(),
        th.zeros(3, 4),
        warm_start,
        config,
        explore=True,
        generator=th.Generator().manual_seed(0),
        action_mask=MASKS[task],
    )
    padded = MASKS[task] == 0
    for planned in (result.action, result.mean, result.std):
        assert th.all(planned[padded] == 0)
    assert th.all(result.warm_start_mean[padded.unsqueeze(1).expand(3, 3, 3)] == 0)
    if iterations > 1:
        th.testing.assert_close(result.mean[~padded], th.full((6,), 0.5), rtol=0, atol=0.05)
    assert th.all(result.std[~padded] >= config.min_std)


def test_planning_a_multitask_world_model_keeps_padded_entries_at_zero():
    world_model = multitask_world_model(episodic=True)
    task = th.tensor([0, 1, 2, 0])
    config = MPPIConfig(horizon=3, iterations=2, num_samples=16, num_elites=4, num_pi_trajs=4, episodic=True)
    z = world_model.encode(th.rand(4, 5), task)
    result = plan(
        TaskConditionedModel(world_model, task),
        z,
        th.zeros(4, 3, 3),
        config,
        explore=True,
        generator=th.Generator().manual_seed(0),
        action_mask=world_model.action_masks[task],
        discount=th.rand(4),
    )
    padded = MASKS[task] == 0
    for planned in (result.action, result.mean, result.std):
        assert th.all(planned[padded] == 0)
    assert th.all(result.std[~padded] >= config.min_std)


def test_task_conditioned_model_gives_each_env_its_task():
    world_model = multitask_world_model(episodic=True)
    task = th.tensor([2, 0, 1])
    conditioned = TaskConditionedModel(world_model, task)
    z, actions = world_model.encode(th.rand(3, 5), task).unsqueeze(1), th.rand(3, 4, 3) * 2 - 1  # (n_envs, k, ...)
    next_z = conditioned.next(z, actions)
    for env in range(3):
        env_task = task[env : env + 1]
        th.testing.assert_close(next_z[env], world_model.next(z[env].expand(4, -1), actions[env], env_task))
        th.testing.assert_close(
            conditioned.predicted_reward(z, actions)[env], world_model.predicted_reward(z[env], actions[env], env_task)
        )
        th.testing.assert_close(conditioned.termination(next_z)[env], world_model.termination(next_z[env], env_task))
    policy_actions = conditioned.policy_action(next_z, th.Generator().manual_seed(0))
    expected = world_model.policy_action(next_z, th.Generator().manual_seed(0), task.view(3, 1))
    th.testing.assert_close(policy_actions, expected)
    assert th.all(policy_actions[1, :, 1:] == 0) and th.all(policy_actions[2, :, 2] == 0)
    values = conditioned.terminal_value(next_z, th.Generator().manual_seed(0))
    th.testing.assert_close(values, world_model.terminal_value(next_z, th.Generator().manual_seed(0), task.view(3, 1)))


class ConstantRewardModel(QuadraticRewardModel):
    """Reward 1 at every step, terminal value 1."""

    def predicted_reward(self, z, a):
        return th.ones(*a.shape[:-1], 1)

    def terminal_value(self, z, generator=None):
        return th.ones(*z.shape[:-1], 1)


def test_returns_are_discounted_with_each_env_s_discount():
    config = MPPIConfig(discount=0.99)
    discount = th.tensor([0.5, 0.9])
    actions = th.zeros(3, 2, 4, 3)  # (H, n_envs, k, A)
    value, _, _ = rollout_return(ConstantRewardModel(), th.zeros(2, 1, 4), actions, config, discount.view(2, 1, 1))
    th.testing.assert_close(value, th.tensor([1.75, 2.71]).view(2, 1, 1).expand(2, 4, 1))
    total = estimate_value(ConstantRewardModel(), th.zeros(2, 1, 4), actions, config, discount=discount.view(2, 1, 1))
    th.testing.assert_close(total, th.tensor([1.875, 3.439]).view(2, 1, 1).expand(2, 4, 1))
    # without per-env discounts, config.discount
    single, _, _ = rollout_return(ConstantRewardModel(), th.zeros(2, 1, 4), actions, config)
    th.testing.assert_close(single, th.full((2, 4, 1), 1 + 0.99 + 0.99**2))


class AlwaysTerminatingModel(ConstantRewardModel):
    """Reward 1 at every step, and every predicted state terminal."""

    def termination(self, z):
        return th.full((*z.shape[:-1], 1), 5.0)


def test_only_the_episodic_tasks_plans_stop_at_predicted_terminations():
    config = MPPIConfig(discount=0.5, episodic=True)
    actions = th.zeros(3, 2, 4, 3)  # (H, n_envs, k, A)
    episodic = th.tensor([True, False]).view(2, 1, 1)
    value, alive, _ = rollout_return(AlwaysTerminatingModel(), th.zeros(2, 1, 4), actions, config, episodic=episodic)
    # env 0 terminates after its first step (reward 1, then nothing); env 1 collects 1 + 0.5 + 0.25
    th.testing.assert_close(value[:, 0, 0], th.tensor([1.0, 1.75]))
    th.testing.assert_close(alive[:, 0, 0], th.tensor([0.0, 1.0]))
    everyone, _, _ = rollout_return(AlwaysTerminatingModel(), th.zeros(2, 1, 4), actions, config)
    th.testing.assert_close(everyone[:, 0, 0], th.tensor([1.0, 1.0]))
    # the flags only matter when the model is episodic
    off, _, _ = rollout_return(
        AlwaysTerminatingModel(), th.zeros(2, 1, 4), actions, MPPIConfig(discount=0.5), episodic=episodic
    )
    th.testing.assert_close(off[:, 0, 0], th.tensor([1.75, 1.75]))


def test_episodic_is_set_per_task():
    env = make_multitask_vec_env(["Pendulum-v1", "InvertedPendulum-v5"], seed=0)  # time limit only; terminates
    model = TDMPC2("MultiInputPolicy", env, seed=0, **small_kwargs())
    assert model.task_episodic == [False, True] and model.episodic
    assert model.policy.world_model.termination_head is not None
    assert model.policy.planner_config.task_episodic == (False, True)
    problem = model.policy.planning_problem(model.policy.obs_to_tensor(env.reset())[0])
    assert problem.episodic.tolist() == [False, True]
    # the plan of each env gets its task's flag: a termination head that always fires cuts only InvertedPendulum's
    with th.no_grad():
        model.policy.world_model.termination_head[-1].bias.fill_(50.0)
    _, alive, _ = rollout_return(
        problem.model,
        problem.z.unsqueeze(1),
        th.zeros(2, 2, 3, 1),
        model.planner_config(),
        episodic=problem.episodic.view(2, 1, 1),
    )
    assert alive[:, 0, 0].tolist() == [1.0, 0.0]
    chosen = TDMPC2("MultiInputPolicy", env, seed=0, episodic=[True, False], **small_kwargs())
    assert chosen.task_episodic == [True, False] and chosen.planner_config().task_episodic == (True, False)
    none = TDMPC2("MultiInputPolicy", env, seed=0, episodic=False, **small_kwargs())
    assert none.task_episodic == [False, False] and none.policy.world_model.termination_head is None
    assert none.planner_config().task_episodic is None
    with pytest.raises(ValueError, match="one flag per task"):
        TDMPC2("MultiInputPolicy", env, episodic=[True], **small_kwargs())
    with pytest.raises(ValueError, match="needs a multitask env"):
        TDMPC2("MlpPolicy", "Pendulum-v1", episodic=[True], **small_kwargs())
    with pytest.raises(ValueError, match="a list of one bool per task"):
        TDMPC2("MultiInputPolicy", env, episodic=["yes", False], **small_kwargs())
    env.close()


@pytest.fixture(scope="module")
def multitask_env():
    env = make_multitask_vec_env(TASKS, seed=0)
    yield env
    env.close()


def test_gamma_auto_gives_each_task_the_discount_of_its_episode_length(multitask_env):
    model = TDMPC2("MultiInputPolicy", multitask_env, seed=0, **small_kwargs())
    # Pendulum: 200 steps, (40 - 1) / 40; Reacher: 50 steps, (10 - 1) / 10 = 0.9 clipped to 0.95
    assert model.task_gammas == pytest.approx([0.975, 0.95])
    assert model.policy.planner_config.task_discounts == pytest.approx((0.975, 0.95))
    # the planner gets the discount and the action mask of each env's task
    obs_tensor, _ = model.policy.obs_to_tensor(multitask_env.reset())
    problem = model.policy.planning_problem(obs_tensor)
    assert problem.discount.tolist() == pytest.approx([0.975, 0.95])
    assert problem.action_mask.tolist() == [[1.0, 0.0], [1.0, 1.0]]
    fixed = TDMPC2("MultiInputPolicy", multitask_env, seed=0, gamma=0.9, **small_kwargs())
    assert fixed.task_gammas == [0.9, 0.9]


def test_multitask_auto_picks_the_multitask_model_for_multitask_envs_only(multitask_env):
    model = TDMPC2("MultiInputPolicy", multitask_env, seed=0, **small_kwargs())
    world_model = model.policy.world_model
    assert model.multitask and world_model.task_embedding.num_embeddings == 2
    assert world_model.task_embedding.embedding_dim == 96
    th.testing.assert_close(world_model.action_masks, th.tensor([[1.0, 0.0], [1.0, 1.0]]))
    small_embedding = small_kwargs()
    small_embedding["policy_kwargs"] = {**small_embedding["policy_kwargs"], "task_dim": 8}
    assert TDMPC2("MultiInputPolicy", multitask_env, **small_embedding).policy.world_model.task_embedding.embedding_dim == 8
    single_task = TDMPC2("MlpPolicy", "Pendulum-v1", seed=0, **small_kwargs())
    assert not single_task.multitask and single_task.policy.world_model.task_embedding is None
    one_hot = TDMPC2("MultiInputPolicy", multitask_env, seed=0, multitask=False, **small_kwargs())
    assert one_hot.policy.world_model.task_embedding is None and one_hot.task_gammas is None
    with pytest.raises(ValueError, match="make_multitask_vec_env"):
        TDMPC2("MlpPolicy", "Pendulum-v1", multitask=True, **small_kwargs())
    with pytest.raises(ValueError, match="multitask="):
        TDMPC2("MultiInputPolicy", multitask_env, multitask="yes", **small_kwargs())


def task_windows(task: int, horizon: int = 3, batch_size: int = 8, seed: int = 0) -> DictSequenceReplayBufferSamples:
    """Random windows of one task of the Pendulum/Reacher env (padded obs 10, actions 2)."""
    rng = np.random.default_rng(seed)
    return DictSequenceReplayBufferSamples(
        observations={
            "observation": th.tensor(rng.normal(size=(horizon + 1, batch_size, 10)), dtype=th.float32),
            "task": th.full((horizon + 1, batch_size, 1), task),
        },
        actions=th.tensor(rng.uniform(-1, 1, size=(horizon, batch_size, 2)), dtype=th.float32),
        rewards=th.tensor(rng.normal(size=(horizon, batch_size, 1)), dtype=th.float32),
        terminations=th.zeros(horizon, batch_size, 1),
        planner_means=th.zeros(horizon, batch_size, 2),
        planner_stds=th.ones(horizon, batch_size, 2),
    )


def updater(model: TDMPC2):
    """A function doing one update of ``model`` from its present state (parameters and optimizers) on a batch."""
    policy = model.policy
    states = copy.deepcopy((policy.state_dict(), policy.optimizer.state_dict(), policy.pi_optimizer.state_dict()))

    def update(batch: DictSequenceReplayBufferSamples) -> dict[str, float]:
        policy_state, optimizer_state, pi_optimizer_state = copy.deepcopy(states)
        policy.load_state_dict(policy_state)
        policy.optimizer.load_state_dict(optimizer_state)
        policy.pi_optimizer.load_state_dict(pi_optimizer_state)
        th.manual_seed(0)
        return {name: value.item() for name, value in model._update(batch).items()}

    return update


def test_td_targets_use_the_discount_of_the_window_s_task(multitask_env):
    model = TDMPC2("MultiInputPolicy", multitask_env, seed=0, **small_kwargs())
    world_model = model.policy.world_model
    with th.no_grad():  # nonzero target values, and predictions whose cross-entropy depends on the target
        world_model.target_q.output_linear.weight.normal_()
        world_model.q_ensemble.output_linear.weight.normal_()
    update = updater(model)

    def value_loss(task_gammas: list[float]) -> float:
        model.task_gammas = task_gammas
        return update(task_windows(task=1))["value_loss"]

    reference = value_loss([0.975, 0.95])
    assert value_loss([0.5, 0.95]) == reference  # task 0's discount does not enter task 1's windows
    assert value_loss([0.975, 0.5]) != pytest.approx(reference, rel=1e-3)


def test_the_task_of_a_window_is_that_of_its_first_step(multitask_env):
    model = TDMPC2("MultiInputPolicy", multitask_env, seed=0, **small_kwargs())
    update = updater(model)
    reference = update(task_windows(task=1))
    later_steps_relabelled = task_windows(task=1)
    later_steps_relabelled.observations["task"][1:] = 0
    assert update(later_steps_relabelled) == reference
    first_step_relabelled = task_windows(task=1)
    first_step_relabelled.observations["task"][0] = 0
    assert update(first_step_relabelled)["consistency_loss"] != pytest.approx(reference["consistency_loss"], rel=1e-4)


def test_learn_then_save_load_reproduces_deterministic_predict(multitask_env, tmp_path):
    model = TDMPC2("MultiInputPolicy", multitask_env, seed=0, **small_kwargs(learning_starts=30))
    model.learn(60)
    assert model._n_updates > 0
    obs = multitask_env.reset()
    actions, state = model.predict(obs, deterministic=True)
    # Pendulum (column 0) has one action entry: the padded one is never planned
    assert actions[0, 1] == 0 and state[0, :, 1].tolist() == [0.0] * 3
    model.mpc = False
    prior_actions, _ = model.predict(obs, deterministic=True)
    assert prior_actions[0, 1] == 0
    model.mpc = True
    model.save(tmp_path / "multitask.zip")
    loaded = TDMPC2.load(tmp_path / "multitask.zip")
    assert loaded.multitask and loaded.task_gammas == model.task_gammas
    loaded_actions, loaded_state = loaded.predict(obs, deterministic=True)
    np.testing.assert_array_equal(loaded_actions, actions)
    np.testing.assert_array_equal(loaded_state, state)


def test_prior_actor_of_a_multitask_policy_equals_predict_without_planning(multitask_env, tmp_path):
    from sb3_tdmpc.export import export_torchscript

    model = TDMPC2("MultiInputPolicy", multitask_env, seed=0, **small_kwargs())
    th.manual_seed(0)
    for parameter in model.policy.world_model.parameters():  # far from the initialisation: embeddings of norm > 1
        parameter.data.normal_(0, 0.3)
    assert th.all(model.policy.world_model.task_embedding.weight.norm(dim=-1) > 1)
    actor = model.policy.make_actor()
    export_torchscript(model, tmp_path / "actor.pt")
    traced = th.jit.load(str(tmp_path / "actor.pt"))
    obs = {
        "observation": np.random.default_rng(0).normal(size=(4, 10)).astype(np.float32),
        "task": np.array([0, 1, 1, 0]),
    }
    expected = model.policy.predict(obs, deterministic=True, mpc=False)[0]
    assert np.all(expected[[0, 3], 1] == 0) and np.all(expected[[1, 2], 1] != 0)
    actions = actor({key: th.as_tensor(value) for key, value in obs.items()}).numpy()
    np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-5)
    np.testing.assert_allclose(traced({key: th.as_tensor(value) for key, value in obs.items()}).numpy(), expected, atol=1e-5)


def test_update_losses_match_the_official_multitask_loop(multitask_env):
    """
    The batched multitask update computes the losses of the official multitask update written step by step: the task
    embedding concatenated to the input of every network, the TD targets discounted with each window's task discount.
    """
    policy_kwargs = dict(model_size=1, latent_dim=16, mlp_dim=32, enc_dim=32, num_q=3, dropout=0.0, task_dim=8)
    model = TDMPC2("MultiInputPolicy", multitask_env, seed=0, **small_kwargs(policy_kwargs=policy_kwargs))
    world_model = model.policy.world_model
    th.manual_seed(0)
    for parameter in world_model.parameters():
        parameter.data.normal_(0, 0.3)
    world_model.target_q.load_state_dict(world_model.q_ensemble.state_dict())
    H, B = 3, 6
    task = th.tensor([0, 1, 1, 0, 1, 0])
    batch = task_windows(task=0, horizon=H, batch_size=B)
    batch.observations["task"][:] = task[None, :, None]
    with th.no_grad():
        world_model.task_embedding(th.arange(2))  # renormalises the rows (norm <= 1) as the update's lookups do
    embedding = world_model.task_embedding.weight.detach()[task]  # (B, task_dim)
    model.task_gammas = [0.9, 0.5]  # far apart, so that a wrong task's discount shows
    gamma = th.tensor([0.9, 0.5])[task][:, None]
    rho = model.rho
    th.manual_seed(5)
    with th.no_grad():
        observations = batch.observations["observation"]
        next_z = world_model.encoder(th.cat([observations[1:], embedding.expand(H, B, 8)], -1))
        pi_next = world_model.pi(next_z, task=task).action
        members = th.randperm(world_model.num_q)[:2]
        q_input = th.cat([next_z, embedding.expand(H, B, 8), pi_next], -1).view(-1, 16 + 8 + 2)
        q_next = two_hot_inv(world_model.target_q(q_input, members), BINS)
        td_target = batch.rewards + gamma * q_next.view(2, H, B, 1).min(0).values
        z = world_model.encoder(th.cat([observations[0], embedding], -1))
        consistency, reward_loss, value_loss = 0.0, 0.0, 0.0
        for t in range(H):
            zea = th.cat([z, embedding, batch.actions[t]], -1)
            reward_loss += rho**t * soft_ce(world_model.reward_head(zea), batch.rewards[t], 101, -10, 10).mean()
            for head in range(world_model.num_q):
                logits = reference_q_head(world_model.q_ensemble, head, zea)
                value_loss += rho**t * soft_ce(logits, td_target[t], 101, -10, 10).mean()
            z = world_model.dynamics(zea)
            consistency += rho**t * F.mse_loss(z, next_z[t])
    th.manual_seed(5)
    model.policy.set_training_mode(True)
    logged = model._update(batch)
    assert logged["consistency_loss"].item() == pytest.approx(consistency.item() / H, rel=1e-4)
    assert logged["reward_loss"].item() == pytest.approx(reward_loss.item() / H, rel=1e-4)
    assert logged["value_loss"].item() == pytest.approx(value_loss.item() / (H * world_model.num_q), rel=1e-4)


class TaskDictEnv(gym.Env):
    """The observations of a multitask env, without a MultitaskVecEnv's tasks and action masks."""

    observation_space = gym.spaces.Dict({"observation": gym.spaces.Box(-1, 1, (3,)), "task": gym.spaces.Discrete(2)})
    action_space = gym.spaces.Box(-1, 1, (1,))

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


def test_multitask_needs_the_tasks_of_a_multitask_vec_env():
    with pytest.raises(ValueError, match="or pass multitask=False"):
        TDMPC2("MultiInputPolicy", DummyVecEnv([TaskDictEnv]), gamma=0.9, **small_kwargs())
    one_hot = TDMPC2("MultiInputPolicy", DummyVecEnv([TaskDictEnv]), gamma=0.9, multitask=False, **small_kwargs())
    assert not one_hot.multitask and one_hot.policy.world_model.task_embedding is None
