"""The planner's options: CEM (elites weighted equally) beside MPPI, on a world model whose values are known."""

import pytest
import torch as th
import torch.nn.functional as F

from sb3_tdmpc import TDMPC2
from sb3_tdmpc.common.planner import MPPIConfig, estimate_value, plan, rollout_return
from tests.conftest import small_kwargs
from tests.test_math import QuadraticRewardModel

GOAL = th.tensor([0.5, -0.3])


def first_iteration_elites(
    model: QuadraticRewardModel, config: MPPIConfig, n_envs: int, seed: int, discount: th.Tensor | None = None
) -> tuple[th.Tensor, th.Tensor]:
    """
    The elites of the first iteration of :func:`plan` from a zero warm start without policy-prior sequences, rebuilt from
    the same random stream (the quadratic model draws no random numbers itself).

    :param discount: each env's discount (n_envs,), as :func:`plan` takes it; None: the config's
    :return: elite sequences (H, n_envs, num_elites, A) and their values (n_envs, num_elites), best first
    """
    assert config.num_pi_trajs == 0
    shape = (config.horizon, n_envs, config.num_samples, model.action_dim)
    sampled = (config.max_std * th.randn(shape, generator=th.Generator().manual_seed(seed))).clamp(-1, 1)
    env_discount = None if discount is None else discount.view(n_envs, 1, 1)
    value = estimate_value(model, th.zeros(n_envs, 1, 4), sampled, config, discount=env_discount)
    value = value.view(n_envs, config.num_samples)
    elite_value, elite_index = value.topk(config.num_elites, dim=1)
    elites = sampled.gather(2, elite_index[None, :, :, None].expand(config.horizon, -1, -1, model.action_dim))
    return elites, elite_value


def plan_once(config: MPPIConfig, n_envs: int, seed: int):
    return plan(
        QuadraticRewardModel(GOAL),
        th.zeros(n_envs, 4),
        th.zeros(n_envs, config.horizon, 2),
        config,
        explore=False,
        generator=th.Generator().manual_seed(seed),
    )


def test_cem_refits_to_the_unweighted_elite_mean_and_std():
    config = dict(horizon=3, iterations=1, num_samples=64, num_elites=8, num_pi_trajs=0, temperature=5.0, discount=0.9)
    cem, mppi = MPPIConfig(**config, planner="cem"), MPPIConfig(**config)
    elites, elite_value = first_iteration_elites(QuadraticRewardModel(GOAL), cem, n_envs=3, seed=4)
    cem_mean = elites.mean(dim=2)  # (H, n_envs, A)
    cem_std = (elites - cem_mean.unsqueeze(2)).pow(2).mean(dim=2).sqrt().clamp(cem.min_std, cem.max_std)
    weight = F.softmax(mppi.temperature * elite_value, dim=1)[None, :, :, None]
    mppi_mean = (weight * elites).sum(dim=2)

    result = plan_once(cem, n_envs=3, seed=4)
    th.testing.assert_close(result.mean, cem_mean[0], rtol=0, atol=1e-6)
    th.testing.assert_close(result.std, cem_std[0], rtol=0, atol=1e-6)
    th.testing.assert_close(result.warm_start_mean[:, :-1], cem_mean[1:].transpose(0, 1), rtol=0, atol=1e-6)
    # the executed action is the first action of one of the elites
    distance = (elites[0] - result.action.unsqueeze(1)).abs().amax(-1)  # (n_envs, num_elites)
    assert th.all(distance.min(dim=1).values < 1e-6)

    # MPPI on the same samples refits to the weighted mean, which is far from the plain one here
    mppi_result = plan_once(mppi, n_envs=3, seed=4)
    th.testing.assert_close(mppi_result.mean, mppi_mean[0], rtol=0, atol=1e-6)
    assert (mppi_mean - cem_mean).abs().max() > 0.05


def test_cem_executes_an_elite_drawn_uniformly():
    """With a steep temperature MPPI executes the best elite nearly always; CEM any of them with probability 1/k."""
    config = dict(horizon=1, iterations=1, num_samples=32, num_elites=4, num_pi_trajs=0, temperature=200.0, discount=0.9)
    n_envs = 400
    elites, _ = first_iteration_elites(QuadraticRewardModel(GOAL), MPPIConfig(**config), n_envs, seed=0)
    counts = {}
    for planner in ("mppi", "cem"):
        action = plan_once(MPPIConfig(**config, planner=planner), n_envs, seed=0).action
        chosen = (elites[0] - action.unsqueeze(1)).abs().amax(-1).argmin(dim=1)  # rank of the executed elite
        counts[planner] = th.bincount(chosen, minlength=4).float() / n_envs
    assert counts["mppi"][0] > 0.9
    # 400 draws of 1/4: standard deviation 0.022 per rank
    th.testing.assert_close(counts["cem"], th.full((4,), 0.25), rtol=0, atol=0.1)


def test_unknown_planner_is_a_clear_error():
    with pytest.raises(ValueError, match=r"planner='icem'.*'mppi', 'cem'"):
        MPPIConfig(planner="icem")
    with pytest.raises(ValueError, match=r"planner='icem'.*'mppi', 'cem'"):
        TDMPC2("MlpPolicy", "Pendulum-v1", planner="icem", **small_kwargs())


def test_planner_setting_reaches_the_policy_and_survives_save_load(tmp_path):
    model = TDMPC2("MlpPolicy", "Pendulum-v1", planner="cem", **small_kwargs())
    assert model.policy.planner_config.planner == "cem"
    action, state = model.predict(model.get_env().reset(), deterministic=True)
    assert action.shape == (1, 1) and state.shape == (1, 3, 1)
    model.save(tmp_path / "cem")
    loaded = TDMPC2.load(tmp_path / "cem")
    assert loaded.planner == "cem" and loaded.policy.planner_config.planner == "cem"
    assert TDMPC2.load(tmp_path / "cem", planner="mppi").policy.planner_config.planner == "mppi"
    with pytest.raises(ValueError, match="planner="):
        TDMPC2.load(tmp_path / "cem", planner="CEM")


def test_momentum_mixes_the_previous_mean_into_the_refit():
    """TD-MPC's refit: mean <- momentum * mean + (1 - momentum) * elite_mean; the std stays the elites' own."""
    config = dict(horizon=3, iterations=1, num_samples=64, num_elites=8, num_pi_trajs=0, temperature=2.0, discount=0.9)
    elites, elite_value = first_iteration_elites(QuadraticRewardModel(GOAL), MPPIConfig(**config), n_envs=2, seed=3)
    weight = F.softmax(2.0 * elite_value, dim=1)[None, :, :, None]
    elite_mean = (weight * elites).sum(dim=2)
    elite_std = (weight * (elites - elite_mean.unsqueeze(2)).pow(2)).sum(dim=2).sqrt().clamp(0.05, 2.0)
    # the first refit mixes in the warm start (zeros here): 0.1 * 0 + 0.9 * elite_mean
    result = plan_once(MPPIConfig(**config, momentum=0.1), n_envs=2, seed=3)
    th.testing.assert_close(result.mean, 0.9 * elite_mean[0], rtol=0, atol=1e-6)
    th.testing.assert_close(result.std, elite_std[0], rtol=0, atol=1e-6)
    th.testing.assert_close(result.warm_start_mean[:, :-1], 0.9 * elite_mean[1:].transpose(0, 1), rtol=0, atol=1e-6)
    with pytest.raises(ValueError, match="momentum=1"):
        MPPIConfig(momentum=1.0)


def test_horizon_and_min_std_given_per_call():
    """A shorter horizon plans on the warm start's first steps and keeps the state's length; min_std floors the std."""
    config = MPPIConfig(horizon=4, iterations=3, num_samples=32, num_elites=4, num_pi_trajs=2, discount=0.9)
    short = MPPIConfig(horizon=2, iterations=3, num_samples=32, num_elites=4, num_pi_trajs=2, discount=0.9, min_std=0.4)
    model = QuadraticRewardModel(GOAL)
    warm_start = th.rand(3, 4, 2, generator=th.Generator().manual_seed(0)) * 2 - 1
    result = plan(model, th.zeros(3, 4), warm_start, config, True, th.Generator().manual_seed(5), horizon=2, min_std=0.4)
    reference = plan(model, th.zeros(3, 4), warm_start[:, :2], short, True, th.Generator().manual_seed(5))
    for name in ("action", "mean", "std"):
        th.testing.assert_close(getattr(result, name), getattr(reference, name), rtol=0, atol=0, msg=name)
    assert result.warm_start_mean.shape == (3, 4, 2)
    th.testing.assert_close(result.warm_start_mean[:, :1], reference.warm_start_mean[:, :1], rtol=0, atol=0)
    assert th.all(result.warm_start_mean[:, 1:] == 0)
    # the quadratic reward makes the elites agree, so the std sits at the floor given for this call
    assert th.all(result.std >= 0.4) and th.allclose(result.std, th.full_like(result.std, 0.4))
    with pytest.raises(ValueError, match="horizon=5"):
        plan(model, th.zeros(3, 4), warm_start, config, False, horizon=5)


@pytest.mark.parametrize(
    "setting, message",
    [
        (dict(horizon=0), "horizon=0 and iterations=6 must both be >= 1"),
        (dict(iterations=0), "horizon=3 and iterations=0 must both be >= 1"),
        (dict(num_pi_trajs=-1), "num_pi_trajs=-1 must be in [0, num_samples=512)"),
        (dict(num_pi_trajs=512), "num_pi_trajs=512 must be in [0, num_samples=512)"),
        (dict(num_elites=0), "num_elites=0 must be between 1 and num_samples=512"),
        (dict(num_elites=513), "num_elites=513 must be between 1 and num_samples=512"),
        (dict(temperature=0.0), "temperature=0.0 must be > 0"),
        (dict(min_std=0.0), "Need 0 < min_std (0.0) <= max_std (2.0)"),
        (dict(min_std=2.5), "Need 0 < min_std (2.5) <= max_std (2.0)"),
        (dict(momentum=1.0), "momentum=1.0 must be in [0, 1)"),
        (dict(momentum=-0.1), "momentum=-0.1 must be in [0, 1)"),
        (dict(task_discounts=()), "need one discount in (0, 1] per task"),
        (dict(task_discounts=(0.9, 0.0)), "need one discount in (0, 1] per task"),
        (dict(task_discounts=(1.5,)), "need one discount in (0, 1] per task"),
        (dict(task_episodic=()), "task_episodic=(): need one flag per task"),
        (dict(planner="cma"), "planner='cma': choose one of"),
    ],
)
def test_impossible_planner_settings_are_refused(setting, message):
    with pytest.raises(ValueError) as error:
        MPPIConfig(**setting)
    assert message in str(error.value)


def test_the_edges_of_the_planner_settings_are_accepted():
    config = MPPIConfig(
        horizon=1,
        iterations=1,
        num_pi_trajs=0,
        num_elites=512,
        min_std=2.0,
        max_std=2.0,
        momentum=0.0,
        task_discounts=[1, 0.5],
        task_episodic=[1, 0],
    )
    assert (config.task_discounts, config.task_episodic) == ((1.0, 0.5), (True, False))
    assert MPPIConfig(num_pi_trajs=511, num_elites=1, momentum=0.99).num_pi_trajs == 511


class TerminationLogitModel(QuadraticRewardModel):
    """Reward -(a - goal)^2, a terminal value of 100, and a fixed termination logit per sequence (the latent's first entry)."""

    def terminal_value(self, z, generator=None):
        return th.full((*z.shape[:-1], 1), 100.0)

    def termination(self, z):
        return z[..., :1]


def test_a_sequence_ends_where_the_termination_probability_exceeds_one_half():
    """As the official planner: terminated where sigmoid(logit) > 0.5, and then no terminal value."""
    config = MPPIConfig(horizon=2, discount=0.5, episodic=True)
    logits = th.tensor([-0.01, 0.0, 0.5, 30.0])
    z = F.pad(logits[:, None], (0, 3))  # (4 sequences, latent 4)
    actions = GOAL.expand(2, 4, 2).clone()  # reward 0 at every step
    _, alive, _ = rollout_return(TerminationLogitModel(GOAL), z, actions, config)
    th.testing.assert_close(alive[:, 0], th.tensor([1.0, 1.0, 0.0, 0.0]))
    values = estimate_value(TerminationLogitModel(GOAL), z, actions, config)
    th.testing.assert_close(values[:, 0], th.tensor([25.0, 25.0, 0.0, 0.0]))  # 0.5^2 * 100 while alive


class FinalActionValueModel(QuadraticRewardModel):
    """The latent is the last action (padded): a terminal value of 10 * a_H[0] pulls the last action off the goal."""

    def next(self, z, a):
        return F.pad(a, (0, 2))

    def terminal_value(self, z, generator=None):
        return 10 * z[..., :1]


@pytest.mark.parametrize("per_env_discount", [False, True])
def test_plans_score_their_sequences_as_estimate_value(per_env_discount):
    """Rewards discounted per step and the terminal value by discount ** horizon, as estimate_value computes them."""
    config = MPPIConfig(horizon=3, iterations=1, num_samples=64, num_elites=8, num_pi_trajs=0, temperature=0.5, discount=0.5)
    discount = th.tensor([0.5, 0.9, 0.99]) if per_env_discount else None
    model = FinalActionValueModel(GOAL)
    elites, elite_value = first_iteration_elites(model, config, n_envs=3, seed=1, discount=discount)
    weight = F.softmax(config.temperature * elite_value, dim=1)[None, :, :, None]
    expected = (weight * elites).sum(dim=2)  # (H, n_envs, A)
    result = plan(model, th.zeros(3, 4), th.zeros(3, 3, 2), config, False, th.Generator().manual_seed(1), discount=discount)
    th.testing.assert_close(result.mean, expected[0], rtol=0, atol=1e-5)
    th.testing.assert_close(result.warm_start_mean[:, :-1], expected[1:].transpose(0, 1), rtol=0, atol=1e-5)


@pytest.mark.parametrize(
    "per_call, message",
    [
        (dict(horizon=0), "horizon=0 must be between 1 and the warm start's 3 steps"),
        (dict(horizon=4), "horizon=4 must be between 1 and the warm start's 3 steps"),
        (dict(min_std=0.0), "Need 0 < min_std (0.0) <= max_std (2.0)"),
        (dict(min_std=2.5), "Need 0 < min_std (2.5) <= max_std (2.0)"),
    ],
)
def test_impossible_per_call_horizon_and_std_floor_are_refused(per_call, message):
    with pytest.raises(ValueError) as error:
        plan(QuadraticRewardModel(GOAL), th.zeros(1, 4), th.zeros(1, 3, 2), MPPIConfig(num_pi_trajs=0), False, **per_call)
    assert message in str(error.value)
    # the edges plan
    for edge in (dict(horizon=1), dict(horizon=3), dict(min_std=2.0), dict(min_std=th.tensor(0.0))):
        plan(QuadraticRewardModel(GOAL), th.zeros(1, 4), th.zeros(1, 3, 2), MPPIConfig(num_pi_trajs=0), False, **edge)


class GoalPolicyModel(QuadraticRewardModel):
    """The policy prior proposes the goal itself."""

    def policy_action(self, z, generator=None):
        return self.goal.expand(*z.shape[:-1], self.action_dim)


@pytest.mark.parametrize("num_pi_trajs", [1, 3])
def test_a_policy_prior_sequence_is_planned_beside_the_samples(num_pi_trajs):
    """One sampled sequence near 0 beside the prior's (the goal at every step): the prior's is the elite."""
    sizes = dict(num_samples=num_pi_trajs + 1, num_elites=1, num_pi_trajs=num_pi_trajs)
    config = MPPIConfig(horizon=2, iterations=1, min_std=0.05, max_std=0.05, **sizes)
    result = plan(GoalPolicyModel(GOAL), th.zeros(2, 4), th.zeros(2, 2, 2), config, False, th.Generator().manual_seed(0))
    th.testing.assert_close(result.action, GOAL.expand(2, 2))
    th.testing.assert_close(result.warm_start_mean[:, 0], GOAL.expand(2, 2))


class NaNRewardModel(QuadraticRewardModel):
    """Reward 0.5, except NaN where the first action entry is positive (a diverged model on part of the action space)."""

    def predicted_reward(self, z, a):
        return th.where(a[..., :1] > 0, th.nan, 0.5)


def test_sequences_of_nan_value_count_as_zero():
    """As the official planner (nan_to_num(0)): a NaN-valued sequence ranks below every sequence of positive value."""
    config = MPPIConfig(horizon=1, iterations=1, num_samples=64, num_elites=1, num_pi_trajs=0)
    result = plan(NaNRewardModel(GOAL), th.zeros(8, 4), th.zeros(8, 1, 2), config, False, th.Generator().manual_seed(0))
    assert th.all(result.action[:, 0] <= 0) and th.all(th.isfinite(result.mean))


class LatentPolicyModel(QuadraticRewardModel):
    """
    The latent accumulates the actions; the policy prior reads the latent (tanh of its first entries plus 0.3), and the
    reward is -(a - prior(z))^2: the prior's own sequence is the only one of reward 0.
    """

    def next(self, z, a):
        return z + F.pad(a, (0, z.shape[-1] - a.shape[-1]))

    def policy_action(self, z, generator=None):
        return th.tanh(z[..., : self.action_dim] + 0.3)

    def predicted_reward(self, z, a):
        return -((a - self.policy_action(z)) ** 2).sum(-1, keepdim=True)


def test_policy_prior_sequences_roll_the_prior_through_the_dynamics():
    """a_0 = pi(z_0), z_{t+1} = next(z_t, a_t), a_{t+1} = pi(z_{t+1}) to the last step, from each env's own latent."""
    model = LatentPolicyModel(GOAL)
    config = MPPIConfig(horizon=3, iterations=1, num_samples=8, num_elites=1, num_pi_trajs=2, max_std=0.05, min_std=0.05)
    z = th.tensor([[0.4, -0.2, 1.0, 2.0], [-0.5, 0.1, -1.0, 0.5]])
    expected, latent = [], z
    for _ in range(3):
        expected.append(model.policy_action(latent))
        latent = model.next(latent, expected[-1])
    expected = th.stack(expected, dim=1)  # (n_envs, H, A)
    result = plan(model, z, th.zeros(2, 3, 2), config, False, th.Generator().manual_seed(0))
    th.testing.assert_close(result.action, expected[:, 0])
    th.testing.assert_close(result.warm_start_mean[:, :2], expected[:, 1:])  # the elite, shifted


class TerminatingModel(FinalActionValueModel):
    """Every step terminates (logit 30); the terminal value 10 * a_H[0] pulls the last action up where not cut."""

    def termination(self, z):
        return th.full((*z.shape[:-1], 1), 30.0)


def test_per_env_episodic_flags_cut_only_their_envs_plans():
    """With ``episodic`` per env, an env's plan is that of an all-episodic plan or of a never-terminating one."""
    sizes = dict(horizon=3, iterations=2, num_samples=64, num_elites=8, num_pi_trajs=0, discount=0.9)
    model, z, warm_start = TerminatingModel(GOAL), th.zeros(2, 4), th.zeros(2, 3, 2)

    def plan_with(episodic: bool, flags: th.Tensor | None):
        config = MPPIConfig(**sizes, episodic=episodic)
        return plan(model, z, warm_start, config, False, th.Generator().manual_seed(3), episodic=flags)

    mixed, cut, uncut = plan_with(True, th.tensor([True, False])), plan_with(True, None), plan_with(False, None)
    th.testing.assert_close(mixed.warm_start_mean[0], cut.warm_start_mean[0])
    th.testing.assert_close(mixed.warm_start_mean[1], uncut.warm_start_mean[1])
    assert (cut.warm_start_mean[1] - uncut.warm_start_mean[1]).abs().max() > 0.1  # the flags matter here


def test_exploration_adds_noise_of_the_planned_std_and_stays_in_bounds():
    """explore=True executes the planned action plus N(0, std^2) noise, clamped to [-1, 1]."""
    n_envs = 2000

    def plan_with(explore: bool, std: float):
        config = MPPIConfig(horizon=1, iterations=1, num_samples=8, num_elites=2, num_pi_trajs=0, min_std=std, max_std=std)
        return plan(
            QuadraticRewardModel(GOAL),
            th.zeros(n_envs, 4),
            th.zeros(n_envs, 1, 2),
            config,
            explore,
            th.Generator().manual_seed(0),
        )

    planned, explored = plan_with(False, 0.05), plan_with(True, 0.05)
    th.testing.assert_close(explored.std, th.full((n_envs, 2), 0.05))
    noise = (explored.action - planned.action) / 0.05  # the same random stream up to the exploration draw
    assert noise.abs().max() < 10  # never clamped here: the planned actions lie near the goal
    assert abs(noise.mean().item()) < 0.05 and 0.95 < noise.std().item() < 1.05
    wide = plan_with(True, 1.0).action
    assert wide.min().item() == -1.0 and wide.max().item() == 1.0  # noise of std 1 around the goal reaches both bounds


class ActionTerminationModel(FinalActionValueModel):
    """The latent is the last action: a first entry above 0 terminates; a terminal value of 100 for the survivors."""

    def termination(self, z):
        return 30 * z[..., :1]

    def terminal_value(self, z, generator=None):
        return th.full((*z.shape[:-1], 1), 100.0)


def test_plans_prefer_the_terminal_value_of_surviving_sequences():
    """A terminated sequence gets no terminal value: the plans keep the first action entry at or below 0 (the goal's 0.5
    would terminate and lose 0.9^2 * 100 for 0.25 of reward per step)."""
    config = MPPIConfig(horizon=2, iterations=3, num_samples=64, num_elites=8, num_pi_trajs=0, discount=0.9, episodic=True)
    result = plan(
        ActionTerminationModel(GOAL), th.zeros(4, 4), th.zeros(4, 2, 2), config, False, th.Generator().manual_seed(0)
    )
    assert th.all(result.action[:, 0] <= 0) and th.all(result.mean[:, 0] <= 0)
