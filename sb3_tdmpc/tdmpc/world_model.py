"""TD-MPC's world model: TOLD (Task-Oriented Latent Dynamics), as the official code builds it."""

from collections.abc import Iterator
from contextlib import contextmanager

import torch as th
from torch import nn

from sb3_tdmpc.common.layers import Linear, elu_linear, elu_mlp, mlp_on_cat, normed_linear, set_matmul_dtype
from sb3_tdmpc.common.precision import PRODUCT_FORMATS


def q_function(in_dim: int, mlp_dim: int) -> nn.Sequential:
    """TD-MPC's Q-function: ``Linear -> LayerNorm -> Tanh -> Linear -> ELU -> Linear`` to a scalar."""
    return nn.Sequential(
        normed_linear(in_dim, mlp_dim, activation=nn.Tanh()), elu_linear(mlp_dim, mlp_dim), Linear(mlp_dim, 1)
    )


@contextmanager
def frozen(*modules: nn.Module) -> Iterator[None]:
    """Within this block the parameters of ``modules`` get no gradient (the official code's ``track_q_grad(False)``)."""
    parameters = [p for module in modules for p in module.parameters()]
    for parameter in parameters:
        parameter.requires_grad_(False)
    try:
        yield
    finally:
        for parameter in parameters:
            parameter.requires_grad_(True)


class TOLD(nn.Module):
    """
    TD-MPC's Task-Oriented Latent Dynamics model (Hansen, Wang and Su, 2022, Sec. 3), as the official code builds it:
    deterministic MLPs of ``Linear -> ELU`` blocks (2 hidden layers of ``mlp_dim``), an unnormalised latent, a
    scalar reward head, a deterministic tanh policy, and two Q-functions whose first layer is
    ``Linear -> LayerNorm -> Tanh``. Orthogonal initialisation, zero biases, zero last layer of the reward and Q heads.

    It provides the planner's interface (:class:`~sb3_tdmpc.common.planner.PlanningModel`): the policy's actions in
    planning (and in the TD targets and the policy loss) carry clipped Gaussian noise of std ``policy_noise_std``, and
    the terminal value is ``min(Q1, Q2)(z, pi(z))``.

    :param encoder: network mapping (preprocessed) observations to ``encoder_out_dim`` features; TOLD adds the linear
        projection to ``latent_dim``
    :param encoder_out_dim: feature size produced by ``encoder``
    :param action_dim: action dimension
    :param latent_dim: latent state size
    :param mlp_dim: hidden width of dynamics, reward, policy and Q-functions
    :param policy_noise_std: std of the policy's action noise (the official code's ``min_std``, 0.05)
    :param policy_noise_clip: the noise is clipped to ``[-policy_noise_clip, policy_noise_clip]`` (official: 0.3)
    :param precision: "float32" or "bfloat16": the dtype of the matrix products (:mod:`~sb3_tdmpc.common.precision`)
    """

    def __init__(
        self,
        encoder: nn.Module,
        encoder_out_dim: int,
        action_dim: int,
        latent_dim: int = 50,
        mlp_dim: int = 512,
        policy_noise_std: float = 0.05,
        policy_noise_clip: float = 0.3,
        precision: str = "float32",
    ):
        super().__init__()
        self.action_dim = action_dim
        self.latent_dim = latent_dim
        self.policy_noise_std = policy_noise_std
        self.policy_noise_clip = policy_noise_clip
        self.encoder = nn.Sequential(encoder, Linear(encoder_out_dim, latent_dim))
        self.dynamics = elu_mlp(latent_dim + action_dim, [mlp_dim, mlp_dim], latent_dim)
        self.reward_head = elu_mlp(latent_dim + action_dim, [mlp_dim, mlp_dim], 1)
        self.policy_head = elu_mlp(latent_dim, [mlp_dim, mlp_dim], action_dim)
        self.q1 = q_function(latent_dim + action_dim, mlp_dim)
        self.q2 = q_function(latent_dim + action_dim, mlp_dim)
        self._init_weights()
        self.set_precision(precision)

    def _init_weights(self) -> None:
        """The official ``orthogonal_init`` (ReLU gain for convolutions), then zero last layers of reward and Q."""
        for module in self.modules():
            if isinstance(module, nn.Linear | nn.Conv2d):
                gain = nn.init.calculate_gain("relu") if isinstance(module, nn.Conv2d) else 1.0
                nn.init.orthogonal_(module.weight, gain)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        for head in (self.reward_head, self.q1, self.q2):
            nn.init.zeros_(head[-1].weight)
            nn.init.zeros_(head[-1].bias)

    def set_precision(self, precision: str) -> None:
        """
        Set the dtype of every matrix product (weights and everything else stay float32).

        :param precision: "float32", "bfloat16" or "bfloat16-simulated"
        """
        if precision not in PRODUCT_FORMATS:
            known = tuple(PRODUCT_FORMATS)
            raise ValueError(f"precision={precision!r}: the world model takes one of {known} (resolve 'auto' first).")
        self.precision = precision
        set_matmul_dtype(self, *PRODUCT_FORMATS[precision])

    def encode(self, obs: th.Tensor | dict[str, th.Tensor]) -> th.Tensor:
        """``h(s)``: latent states (..., latent_dim) of preprocessed observations."""
        return self.encoder(obs)

    def next(self, z: th.Tensor, action: th.Tensor) -> th.Tensor:
        """Latent dynamics ``d(z, a)``; the leading dimensions of ``z`` and ``action`` broadcast against each other."""
        return mlp_on_cat(self.dynamics, z, action)

    def reward(self, z: th.Tensor, action: th.Tensor) -> th.Tensor:
        """Reward ``R(z, a)``, shape (..., 1); ``z`` and ``action`` broadcast as in :meth:`next`."""
        return mlp_on_cat(self.reward_head, z, action)

    def predicted_reward(self, z: th.Tensor, action: th.Tensor) -> th.Tensor:
        """:meth:`reward` (already a scalar), under the planner's name."""
        return self.reward(z, action)

    def pi(self, z: th.Tensor, std: float = 0.0, generator: th.Generator | None = None) -> th.Tensor:
        """
        The policy ``tanh(pi(z))``; with ``std > 0``, plus Gaussian noise of that std clipped to
        ``+-policy_noise_clip``, the sum clamped into ``(-1, 1)`` with a straight-through gradient (the official
        ``TruncatedNormal.sample``).

        :param z: latent states (..., latent_dim)
        :param std: noise std (0: the deterministic action)
        :param generator: random generator of the noise (None: global RNG)
        :return: actions (..., action_dim)
        """
        mean = th.tanh(self.policy_head(z))
        if std <= 0:
            return mean
        noise = th.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype) * std
        action = mean + noise.clamp(-self.policy_noise_clip, self.policy_noise_clip)
        eps = 1e-6
        return action - action.detach() + action.detach().clamp(-1 + eps, 1 - eps)

    def policy_action(self, z: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        """``pi(z)`` with the policy noise (the planner's policy sequences, the TD targets and the policy loss)."""
        return self.pi(z, self.policy_noise_std, generator)

    def Q(self, z: th.Tensor, action: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        """Both Q-functions ``(Q1(z, a), Q2(z, a))``, each (..., 1)."""
        return mlp_on_cat(self.q1, z, action), mlp_on_cat(self.q2, z, action)

    def terminal_value(self, z: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        """``min(Q1, Q2)(z, pi(z))`` with the policy noise: the planner's terminal value, (..., 1)."""
        return th.min(*self.Q(z, self.policy_action(z, generator)))

    def termination(self, z: th.Tensor) -> th.Tensor:
        raise RuntimeError("TD-MPC's TOLD model has no termination head: plan with episodic=False.")

    def world_model_parameters(self) -> list[nn.Parameter]:
        """Parameters trained by the model loss (all but the policy's)."""
        policy_ids = {id(p) for p in self.policy_head.parameters()}
        return [p for p in self.parameters() if id(p) not in policy_ids]
