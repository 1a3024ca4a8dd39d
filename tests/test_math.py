"""The math of TD-MPC2 pinned against straightforward reference computations on fixed inputs."""

import math

import numpy as np
import pytest
import torch as th
import torch.nn.functional as F

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.distributional import soft_ce, symexp, symlog, two_hot, two_hot_inv
from sb3_tdmpc.common.env_util import discount_from_episode_length
from sb3_tdmpc.common.layers import QEnsemble, SimNorm
from sb3_tdmpc.common.planner import MPPIConfig, estimate_value, plan
from sb3_tdmpc.common.prioritized import PrioritizedSequenceReplayBufferSamples
from sb3_tdmpc.tdmpc2.world_model import WorldModel, percentile
from tests.conftest import random_windows, small_kwargs

BINS = th.linspace(-10, 10, 101)


def test_symlog_symexp_inverse():
    x = th.tensor([-1e4, -3.0, -1e-3, 0.0, 0.5, 7.0, 1e4])
    th.testing.assert_close(symexp(symlog(x)), x, rtol=1e-5, atol=1e-6)
    assert symlog(th.tensor(math.e - 1)).item() == pytest.approx(1.0)


def test_two_hot_expectation_and_clamping():
    # symexp(+-9.9): halfway between the two outermost bins at either end
    x = th.tensor([[0.0], [1.0], [-3.5], [123.0], [1e9], [-1e9], [math.expm1(9.9)], [-math.expm1(9.9)]])
    target = two_hot(x, 101, -10.0, 10.0)
    th.testing.assert_close(target.sum(-1), th.ones(8))
    assert (target > 0).sum(-1).max() <= 2
    expected = symlog(x).clamp(-10, 10).squeeze(-1)
    th.testing.assert_close(target @ BINS, expected, rtol=1e-5, atol=1e-5)
    th.testing.assert_close(target[6, 99:], th.tensor([0.5, 0.5]), rtol=1e-3, atol=1e-3)
    th.testing.assert_close(target[7, :2], th.tensor([0.5, 0.5]), rtol=1e-3, atol=1e-3)
    # two_hot_inv of log(two_hot) recovers the (clamped) value
    th.testing.assert_close(two_hot_inv(th.log(target + 1e-12), BINS).squeeze(-1), symexp(expected), rtol=1e-3, atol=1e-3)


def test_soft_ce_is_cross_entropy_with_two_hot_target():
    logits = th.randn(4, 101)
    target = th.tensor([[0.3], [-2.0], [50.0], [0.0]])
    expected = -(two_hot(target, 101, -10, 10) * th.log_softmax(logits, -1)).sum(-1, keepdim=True)
    th.testing.assert_close(soft_ce(logits, target, 101, -10, 10), expected)
    # minimised by the two-hot distribution itself: equals its entropy
    probs = two_hot(target, 101, -10, 10)
    best = soft_ce(th.log(probs + 1e-12), target, 101, -10, 10)
    assert th.all(best <= soft_ce(logits, target, 101, -10, 10))


def test_simnorm_groups_sum_to_one():
    x = th.randn(5, 32)
    y = SimNorm(8)(x)
    th.testing.assert_close(y.view(5, 4, 8).sum(-1), th.ones(5, 4))
    th.testing.assert_close(y[:, :8], th.softmax(x[:, :8], -1))


def reference_q_head(q: QEnsemble, head: int, x: th.Tensor) -> th.Tensor:
    """One Q head computed the plain way: Linear -> LayerNorm -> Mish, ..., Linear (dropout off)."""
    for linear, norm in zip(q.hidden_linears, q.hidden_norms, strict=True):
        x = x @ linear.weight[head] + linear.bias[head]
        x = F.mish(F.layer_norm(x, x.shape[-1:], norm.weight[head, 0], norm.bias[head, 0]))
    return x @ q.output_linear.weight[head] + q.output_linear.bias[head]


def test_q_ensemble_matches_per_head_mlps():
    th.manual_seed(0)
    q = QEnsemble(num_q=5, in_dim=7, hidden_dims=[16, 16], num_bins=11, dropout=0.01).eval()
    for p in q.parameters():
        p.data.normal_()
    x = th.randn(9, 7)
    all_heads = q(x)
    assert all_heads.shape == (5, 9, 11)
    for head in range(5):
        th.testing.assert_close(all_heads[head], reference_q_head(q, head, x), rtol=1e-4, atol=1e-4)
    subset = q(x, th.tensor([3, 1]))
    th.testing.assert_close(subset, all_heads[[3, 1]])
    # detach: gradient reaches the input, not the parameters
    x.requires_grad_(True)
    q(x, th.tensor([0, 2]), detach=True).sum().backward()
    assert x.grad is not None and all(p.grad is None for p in q.parameters())


def test_discount_heuristic():
    assert discount_from_episode_length(1000) == pytest.approx(0.995)
    assert discount_from_episode_length(500) == pytest.approx(0.99)
    assert discount_from_episode_length(200) == pytest.approx(0.975)
    assert discount_from_episode_length(100) == pytest.approx(0.95)
    assert discount_from_episode_length(10) == pytest.approx(0.95)
    assert discount_from_episode_length(100_000) == pytest.approx(0.995)


@pytest.fixture
def model():
    th.manual_seed(0)
    model = TDMPC2(
        "MlpPolicy",
        "Pendulum-v1",
        **small_kwargs(policy_kwargs=dict(model_size=1, latent_dim=16, mlp_dim=32, enc_dim=32, num_q=3, dropout=0.0)),
    )
    for p in model.policy.world_model.parameters():
        p.data.normal_(0, 0.3)
    model.policy.world_model.target_q.load_state_dict(model.policy.world_model.q_ensemble.state_dict())
    return model


def test_initial_reward_and_q_are_zero():
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    world_model = model.policy.world_model
    z = world_model.encode(th.randn(4, 3))
    a = th.rand(4, 1) * 2 - 1
    th.testing.assert_close(two_hot_inv(world_model.reward(z, a), world_model.bins), th.zeros(4, 1), atol=1e-5, rtol=0)
    th.testing.assert_close(world_model.Q(z, a, "avg"), th.zeros(4, 1), atol=1e-5, rtol=0)


def test_policy_prior_statistics(model):
    world_model = model.policy.world_model
    z = world_model.encode(th.randn(6, 3))
    th.manual_seed(1)
    sample = world_model.pi(z)
    assert th.all(sample.log_std >= -10) and th.all(sample.log_std <= 2)
    assert th.all(sample.action.abs() <= 1)
    # scaled entropy = -(Gaussian log-prob before tanh) * action_dim
    mean, _raw_log_std = world_model.policy_prior(z).chunk(2, -1)
    th.manual_seed(1)
    eps = th.randn(mean.shape)
    pre_tanh = mean + eps * sample.log_std.exp()
    log_prob = th.distributions.Normal(mean, sample.log_std.exp()).log_prob(pre_tanh).sum(-1, keepdim=True)
    th.testing.assert_close(sample.scaled_entropy, -log_prob * 1, rtol=1e-4, atol=1e-4)
    th.testing.assert_close(sample.action, th.tanh(pre_tanh))


def test_policy_prior_log_probabilities_of_sequences_of_several_action_entries():
    """Gaussian and tanh-squashed log-probs against torch.distributions, for (H, B, latent) inputs and 3 actions."""
    th.manual_seed(0)
    world_model = WorldModel(th.nn.Identity(), 5, 3, latent_dim=16, mlp_dim=32, num_q=2)
    for parameter in world_model.parameters():
        parameter.data.normal_(0, 0.3)
    last = [module for module in world_model.policy_prior.modules() if isinstance(module, th.nn.Linear)][-1]
    last.bias.data[0] = 40.0  # the first action entry saturates: tanh is exactly 1, 1 - a^2 is 0
    z = world_model.encode(th.randn(4, 6, 5))
    sample = world_model.pi(z, generator=th.Generator().manual_seed(3))
    mean, _raw_log_std = world_model.policy_prior(z).chunk(2, -1)
    eps = th.randn(mean.shape, generator=th.Generator().manual_seed(3))
    th.testing.assert_close(sample.action, th.tanh(mean + eps * sample.log_std.exp()))
    th.testing.assert_close(sample.mean, th.tanh(mean))
    # the reference in float64 (a mean of 40 leaves float32 little precision for pre_tanh - mean)
    mean, std, eps = mean.double(), sample.log_std.double().exp(), eps.double()
    pre_tanh = mean + eps * std
    gaussian = th.distributions.Normal(mean, std).log_prob(pre_tanh).sum(-1, keepdim=True)
    action = sample.action.double()  # exactly 1 where saturated, as th.tanh(pre_tanh) in float64 is not
    squashed = gaussian - th.log(th.relu(1 - action**2) + 1e-6).sum(-1, keepdim=True)
    assert sample.scaled_entropy.shape == sample.entropy.shape == (4, 6, 1)
    assert th.all(sample.action[..., 0] == 1.0)
    th.testing.assert_close(sample.scaled_entropy.double(), -gaussian * 3, rtol=1e-5, atol=1e-4)
    th.testing.assert_close(sample.entropy.double(), -squashed, rtol=1e-5, atol=1e-4)
    assert th.isfinite(sample.entropy).all()


def test_estimate_value_matches_loop(model):
    world_model, config = model.policy.world_model, model.policy.planner_config
    z0 = world_model.encode(th.randn(5, 3))
    actions = th.rand(3, 5, 1) * 2 - 1
    value = estimate_value(world_model, z0, actions, config, th.Generator().manual_seed(7))
    expected = []
    for i in range(5):
        z, total = z0[i : i + 1], 0.0
        for t in range(3):
            total += config.discount**t * two_hot_inv(world_model.reward(z, actions[t, i : i + 1]), BINS).item()
            z = world_model.next(z, actions[t, i : i + 1])
        expected.append(total)
    # terminal value: the same policy noise and Q heads as the batched call
    z_h = z0
    for t in range(3):
        z_h = world_model.next(z_h, actions[t])
    generator = th.Generator().manual_seed(7)
    terminal_action = world_model.pi(z_h, generator).action
    members = th.randperm(world_model.num_q, generator=generator)[:2]
    q_heads = two_hot_inv(world_model.q_ensemble(th.cat([z_h, terminal_action], -1), members), BINS)
    expected_value = th.tensor(expected).unsqueeze(-1) + config.discount**3 * q_heads.mean(0)
    th.testing.assert_close(value, expected_value, rtol=1e-4, atol=1e-4)


class QuadraticRewardModel:
    """A world model whose reward is -(a - goal)^2 and whose values are 0: the planner must find `goal`."""

    def __init__(self, goal: th.Tensor):
        self.goal = goal
        self.action_dim = goal.shape[-1]

    def predicted_reward(self, z, a):
        return -((a - self.goal) ** 2).sum(-1, keepdim=True)

    def next(self, z, a):
        return z

    def policy_action(self, z, generator=None):
        return th.zeros(*z.shape[:-1], self.action_dim)

    def terminal_value(self, z, generator=None):
        return th.zeros(*z.shape[:-1], 1)


def test_mppi_finds_the_best_action_sequence_per_env():
    goal = th.tensor([0.5, -0.3])
    config = MPPIConfig(horizon=3, iterations=8, num_samples=256, num_elites=32, num_pi_trajs=8, discount=0.9)
    result = plan(
        QuadraticRewardModel(goal),
        th.zeros(2, 4),
        th.zeros(2, 3, 2),
        config,
        explore=False,
        generator=th.Generator().manual_seed(0),
    )
    th.testing.assert_close(result.mean, goal.expand(2, 2), atol=0.05, rtol=0)
    th.testing.assert_close(result.action, goal.expand(2, 2), atol=0.15, rtol=0)
    th.testing.assert_close(result.warm_start_mean[:, :2], goal.expand(2, 2, 2), atol=0.05, rtol=0)
    assert th.all(result.warm_start_mean[:, -1] == 0)
    assert th.all(result.std >= config.min_std) and th.all(result.std <= config.max_std)


def reference_td_targets(world_model, batch, gamma: float) -> tuple[th.Tensor, th.Tensor]:
    """
    The official update's TD targets of Pendulum-shaped windows: ``r + gamma * (1 - terminated) * Q'``, with Q' the
    smaller of two random target heads at (z', pi(z')), drawn from the global random stream as the update draws them.

    :return: the encoded next observations (H, B, latent) and the TD targets (H, B, 1)
    """
    H, B = batch.actions.shape[:2]
    with th.no_grad():
        next_z = world_model.encode(batch.observations[1:])
        pi_next = world_model.pi(next_z).action
        members = th.randperm(world_model.num_q)[:2]
        q_next = two_hot_inv(world_model.target_q(th.cat([next_z, pi_next], -1).view(-1, 17), members), BINS)
        return next_z, batch.rewards + gamma * (1 - batch.terminations) * q_next.view(2, H, B, 1).min(0).values


@pytest.mark.parametrize("prioritized", [False, True])
def test_update_losses_match_reference(model, prioritized):
    """
    The batched update computes the losses of TD-MPC2's update written step by step (official loop form); from a
    prioritized buffer, each window's losses weighted by its importance weight and its priority its value error.
    """
    world_model = model.policy.world_model
    H, B = 3, 6
    batch = random_windows(H, B)
    w, sent = th.ones(B), {}
    if prioritized:
        w = th.tensor(np.random.default_rng(1).uniform(0.1, 1.0, size=B), dtype=th.float32)
        batch = PrioritizedSequenceReplayBufferSamples(*batch, weights=w[:, None], indices=np.arange(B))
        model.replay_buffer.update_priorities = lambda indices, priorities: sent.update(indices=indices, priorities=priorities)
    rho, gamma = model.rho, model.gamma
    th.manual_seed(5)
    next_z, td_target = reference_td_targets(world_model, batch, gamma)
    with th.no_grad():
        z = world_model.encode(batch.observations[0])
        consistency, reward_loss, value_loss, value_errors = 0.0, 0.0, 0.0, th.zeros(B)
        for t in range(H):
            za = th.cat([z, batch.actions[t]], -1)
            reward_loss += rho**t * (w * soft_ce(world_model.reward_head(za), batch.rewards[t], 101, -10, 10)[:, 0]).mean()
            for head in range(world_model.num_q):
                logits = reference_q_head(world_model.q_ensemble, head, za)
                value_loss += rho**t * (w * soft_ce(logits, td_target[t], 101, -10, 10)[:, 0]).mean()
                value_errors += rho**t * (two_hot_inv(logits, BINS)[:, 0] - td_target[t, :, 0]).abs() / world_model.num_q
            z = world_model.next(z, batch.actions[t])
            consistency += rho**t * (w * F.mse_loss(z, next_z[t], reduction="none").mean(-1)).mean()
    th.manual_seed(5)
    model.policy.set_training_mode(True)
    logged = model._update(batch)
    assert logged["consistency_loss"].item() == pytest.approx(consistency.item() / H, rel=1e-4)
    assert logged["reward_loss"].item() == pytest.approx(reward_loss.item() / H, rel=1e-4)
    assert logged["value_loss"].item() == pytest.approx(value_loss.item() / (H * world_model.num_q), rel=1e-4)
    expected_total = 20 * consistency.item() / H + 0.1 * reward_loss.item() / H + 0.1 * value_loss.item() / (3 * H)
    assert logged["total_loss"].item() == pytest.approx(expected_total, rel=1e-4)
    if prioritized:
        np.testing.assert_array_equal(sent["indices"], np.arange(B))
        th.testing.assert_close(sent["priorities"][:, 0], value_errors, rtol=1e-4, atol=1e-5)


def test_episodic_update_stops_td_targets_at_terminations_and_moves_the_target_heads_by_tau():
    """
    Episodic: the TD target of a terminal step is its reward alone, the termination head's binary cross-entropy joins
    the total loss, the TD targets read the target Q heads (not the online ones), and the update ends by moving each
    target parameter by tau towards the updated online one.
    """
    th.manual_seed(0)
    kwargs = small_kwargs(policy_kwargs=dict(model_size=1, latent_dim=16, mlp_dim=32, enc_dim=32, num_q=3, dropout=0.0))
    model = TDMPC2("MlpPolicy", "Pendulum-v1", episodic=True, termination_coef=0.7, tau=0.2, **kwargs)
    world_model = model.policy.world_model
    for p in world_model.parameters():
        p.data.normal_(0, 0.3)  # the target heads too: they differ from the online ones
    H, B = 3, 6
    terminations = th.zeros(H, B, 1)
    terminations[H - 1, ::2] = 1.0  # windows that end their episode
    batch = random_windows(H, B)._replace(terminations=terminations)
    rho, gamma = model.rho, model.gamma
    th.manual_seed(5)
    next_z, td_target = reference_td_targets(world_model, batch, gamma)
    with th.no_grad():
        z = world_model.encode(batch.observations[0])
        consistency, reward_loss, value_loss, termination_loss = 0.0, 0.0, 0.0, 0.0
        for t in range(H):
            za = th.cat([z, batch.actions[t]], -1)
            reward_loss += rho**t * soft_ce(world_model.reward_head(za), batch.rewards[t], 101, -10, 10).mean()
            for head in range(world_model.num_q):
                logits = reference_q_head(world_model.q_ensemble, head, za)
                value_loss += rho**t * soft_ce(logits, td_target[t], 101, -10, 10).mean()
            z = world_model.next(z, batch.actions[t])
            consistency += rho**t * F.mse_loss(z, next_z[t])
            termination_loss += F.binary_cross_entropy_with_logits(world_model.termination(z), terminations[t]) / H
    targets_before = [p.detach().clone() for p in world_model.target_q.parameters()]
    th.manual_seed(5)
    model.policy.set_training_mode(True)
    logged = model._update(batch)
    assert logged["value_loss"].item() == pytest.approx(value_loss.item() / (H * world_model.num_q), rel=1e-4)
    assert logged["termination_loss"].item() == pytest.approx(termination_loss.item(), rel=1e-4)
    expected_total = (
        20 * consistency.item() / H
        + 0.1 * reward_loss.item() / H
        + 0.1 * value_loss.item() / (3 * H)
        + 0.7 * termination_loss.item()
    )
    assert logged["total_loss"].item() == pytest.approx(expected_total, rel=1e-4)
    for before, target, online in zip(
        targets_before, world_model.target_q.parameters(), world_model.q_ensemble.parameters(), strict=True
    ):
        th.testing.assert_close(target, before + 0.2 * (online - before), rtol=1e-5, atol=1e-6)


def test_update_of_dict_observations_rolls_out_from_the_first_step_of_each_window():
    """The consistency loss of Dict windows: encode every key's step 0, roll out, compare with the encoded steps 1..H."""
    from tests.conftest import DictObsEnv

    th.manual_seed(0)
    model = TDMPC2("MultiInputPolicy", DictObsEnv(), gamma=0.95, **small_kwargs())
    world_model = model.policy.world_model
    H, B = 3, 5
    rng = np.random.default_rng(0)
    windows = random_windows(H, B)
    observations = {key: th.tensor(rng.normal(size=(H + 1, B, 2)), dtype=th.float32) for key in ("goal", "position")}
    actions = th.tensor(rng.uniform(0, 1, size=(H, B, 2)), dtype=th.float32)
    batch = windows._replace(
        observations=observations, actions=actions, planner_means=th.zeros(H, B, 2), planner_stds=th.ones(H, B, 2)
    )
    with th.no_grad():
        next_z = world_model.encode({key: value[1:] for key, value in observations.items()})
        z = world_model.encode({key: value[0] for key, value in observations.items()})
        consistency = 0.0
        for t in range(H):
            z = world_model.next(z, actions[t])
            consistency += model.rho**t * F.mse_loss(z, next_z[t])
    model.policy.set_training_mode(True)
    logged = model._update(batch)
    assert logged["consistency_loss"].item() == pytest.approx(consistency.item() / H, rel=1e-4)


@pytest.mark.parametrize("size", [1, 2, 7, 100])
def test_percentile_equals_torch_quantile_at_every_level(size):
    values = th.randn(size, generator=th.Generator().manual_seed(size)).sort().values
    for level in (0.0, 0.05, 0.5, 0.95, 1.0):
        th.testing.assert_close(percentile(values, level), th.quantile(values, level), rtol=0, atol=1e-6)


@pytest.mark.parametrize("q_scale, q_output_std, at_threshold", [(4.0, 3.0, False), (1.5, 0.3, False), (3.0, 0.3, True)])
def test_policy_prior_loss_matches_reference(q_scale, q_output_std, at_threshold):
    """
    The policy prior's loss written out: ``-mean_t rho^t mean_b(entropy_coef * scaled entropy + Q_avg / S)`` with S the
    Q scale after its EMA step towards the 5-95 percentile range of the first step's Q values, plus (TD-M(PC)^2, active
    once S exceeds the threshold) ``beta * mean_t rho^t mean_b(-log N(a; planner mean, max(planner std, min_std)))``.
    """
    th.manual_seed(0)
    from tests.test_run import MatrixActionEnv  # 4 action entries: beta scales with them

    model = TDMPC2(
        "MlpPolicy",
        MatrixActionEnv(),
        gamma=0.9,
        policy_constraint=True,
        entropy_coef=0.05,
        prior_coef=2.0,
        constraint_q_scale_threshold=2.0,
        tau=0.3,
        min_std=0.2,
        **small_kwargs(),
    )
    world_model = model.policy.world_model
    for p in world_model.parameters():
        p.data.normal_(0, 0.3)
    world_model.q_ensemble.output_linear.weight.data.normal_(0, q_output_std)  # 3.0: Q values that range beyond 1
    world_model.q_scale.fill_(q_scale)
    threshold = 2.0
    if at_threshold:  # the scale lands exactly on the threshold (its range clamped to 1): not above it, inactive
        threshold = model.constraint_q_scale_threshold = th.tensor([q_scale]).lerp(th.tensor([1.0]), 0.3).item()
    H, B = 3, 6
    stds = th.tensor([0.1, 0.5]).repeat(H, B, 2)  # below the std floor and above it
    batch = random_windows(H, B)._replace(planner_means=th.rand(H, B, 4) * 2 - 1, planner_stds=stds)
    rho_weights = model.rho ** th.arange(H + 1, dtype=th.float32)
    zs = world_model.encode(th.randn(H + 1, B, 3)).detach()
    th.manual_seed(3)
    with th.no_grad():
        sample = world_model.pi(zs)
        q = world_model.Q(zs, sample.action, "avg")
        high, low = th.quantile(q[0].flatten(), 0.95), th.quantile(q[0].flatten(), 0.05)
        scale = q_scale + 0.3 * (max((high - low).item(), 1.0) - q_scale)
        objective = 0.05 * sample.scaled_entropy + q / max(scale, 1.0)
        objective_loss = -sum(rho_weights[t] * objective[t].mean() for t in range(H + 1)) / (H + 1)
        planner = th.distributions.Normal(batch.planner_means, batch.planner_stds.clamp(min=0.2))
        log_likelihood = planner.log_prob(sample.action[:H]).sum(-1)
        constraint = -sum(rho_weights[t] * log_likelihood[t].mean() for t in range(H)) / H
    th.manual_seed(3)
    metrics = model._update_policy_prior(zs, batch, rho_weights)
    assert world_model.q_scale.item() == pytest.approx(scale, rel=1e-5)
    assert metrics["pi_objective_loss"].item() == pytest.approx(objective_loss.item(), rel=1e-5)
    assert metrics["policy_constraint_loss"].item() == pytest.approx(constraint.item(), rel=1e-5)
    active = not at_threshold and scale > threshold
    assert metrics["policy_constraint_active"].item() == float(active)
    beta = 2.0 * 4 / 61
    assert metrics["pi_loss"].item() == pytest.approx(objective_loss.item() + active * beta * constraint.item(), rel=1e-5)
    # the Q heads are read with their parameters detached: the policy loss leaves no gradient on them
    assert all(p.grad is None for p in world_model.q_ensemble.parameters())


def test_a_frozen_policy_prior_refuses_a_non_finite_policy_loss():
    """Adaptation that trains the task embedding only freezes the prior: a NaN policy loss still stops the update."""
    model = TDMPC2("MlpPolicy", "Pendulum-v1", **small_kwargs())
    world_model = model.policy.world_model
    world_model.policy_prior.requires_grad_(False)
    zs = world_model.encode(th.randn(4, 5, 3)).detach()
    zs[1, 2, 0] = float("nan")
    batch = random_windows(3, 5)
    with pytest.raises(FloatingPointError, match="non-finite pi_loss=nan"):
        model._update_policy_prior(zs, batch, model.rho ** th.arange(4, dtype=th.float32))
    finite = model._update_policy_prior(zs.nan_to_num(0.0), batch, model.rho ** th.arange(4, dtype=th.float32))
    assert th.isfinite(finite["pi_loss"])
