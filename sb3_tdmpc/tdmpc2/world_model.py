"""The TD-MPC2 world model: encoder, latent dynamics, reward, termination, policy prior and Q-ensemble."""

import copy
import math
from typing import Literal, NamedTuple

import torch as th
from torch import nn

from sb3_tdmpc.common.distributional import two_hot_inv
from sb3_tdmpc.common.layers import EnsembleLinear, QEnsemble, SimNorm, mlp, mlp_on_cat, set_matmul_dtype
from sb3_tdmpc.common.precision import PRODUCT_FORMATS

QReturnType = Literal["min", "avg", "all"]


class PolicySample(NamedTuple):
    """A reparameterised sample of the policy prior with what its losses need."""

    action: th.Tensor  # tanh-squashed sample, (..., action_dim)
    mean: th.Tensor  # tanh of the Gaussian mean, (..., action_dim)
    log_std: th.Tensor  # (..., action_dim)
    scaled_entropy: th.Tensor  # -(Gaussian log-prob before tanh) * action_dim (the task's own, multitask), (..., 1)
    entropy: th.Tensor  # -(log-prob of the squashed sample), (..., 1)


def percentile(sorted_values: th.Tensor, level: float) -> th.Tensor:
    """
    ``torch.quantile(values, level)`` (linear interpolation) of values already sorted, 1-D.

    :param sorted_values: the values in ascending order
    :param level: in [0, 1]
    :return: 0-dim
    """
    position = level * (sorted_values.shape[0] - 1)
    below = int(position)
    above = min(below + 1, sorted_values.shape[0] - 1)
    return th.lerp(sorted_values[below], sorted_values[above], position - below)


class WorldModel(nn.Module):
    """
    TD-MPC2's implicit, decoder-free world model (Hansen et al., 2024). Every MLP is made of
    ``Linear -> LayerNorm -> Mish`` blocks; latents are SimNorm-normalised.

    Multitask mode (``action_masks`` given, TD-MPC2 Sec. 3.4): a learned task embedding (``nn.Embedding`` with
    ``max_norm=1``) is concatenated to the input of every network, as in the official code: the observation
    (``[obs, emb]``), dynamics, reward and Q heads (``[z, emb, a]``), termination and policy prior (``[z, emb]``). Every
    method then takes the task index of its inputs (a long tensor whose shape broadcasts against their leading
    dimensions, e.g. (B,) for latents (H, B, latent_dim)), and the policy prior leaves the padded action entries of
    each task at 0 (:meth:`pi`). Single-task models take ``task=None`` everywhere.

    :param encoder: network mapping (preprocessed) observations to ``encoder_out_dim`` features; the world model
        adds the SimNorm output block to ``latent_dim``
    :param encoder_out_dim: feature size produced by ``encoder``
    :param encoder_projection: the SimNorm output block is a normed linear layer from ``encoder_out_dim`` to
        ``latent_dim`` (``Linear -> LayerNorm -> SimNorm``, the last layer of TD-MPC2's state encoder); False: SimNorm
        of the encoder's features themselves, as TD-MPC2's pixel encoder (``encoder_out_dim`` must be ``latent_dim``)
    :param action_dim: action dimension
    :param latent_dim: latent state size
    :param mlp_dim: hidden width of dynamics, reward, termination, policy prior and Q heads
    :param num_q: number of Q heads (at least 2)
    :param dropout: dropout after the first Q layer
    :param simnorm_dim: SimNorm group size (must divide ``latent_dim``)
    :param num_bins: bins of the reward and value distributions
    :param vmin: lowest bin (symlog space)
    :param vmax: highest bin (symlog space)
    :param episodic: build the termination head
    :param log_std_min: lower bound of the policy prior log-std
    :param log_std_max: upper bound of the policy prior log-std
    :param precision: "float32" or "bfloat16": the dtype of the matrix products (:mod:`~sb3_tdmpc.common.precision`;
        everything else is float32 either way)
    :param action_masks: multitask mode: (n_tasks, action_dim), 1 on each task's own action entries and 0 on its
        padding; ``encoder`` then takes the observation with the task embedding concatenated (``encoder_out_dim`` is
        still its output size). None: a single-task model
    :param task_dim: size of the task embedding (multitask mode)
    """

    def __init__(
        self,
        encoder: nn.Module,
        encoder_out_dim: int,
        action_dim: int,
        encoder_projection: bool = True,
        latent_dim: int = 512,
        mlp_dim: int = 512,
        num_q: int = 5,
        dropout: float = 0.01,
        simnorm_dim: int = 8,
        num_bins: int = 101,
        vmin: float = -10.0,
        vmax: float = 10.0,
        episodic: bool = False,
        log_std_min: float = -10.0,
        log_std_max: float = 2.0,
        precision: str = "float32",
        action_masks: th.Tensor | None = None,
        task_dim: int = 96,
    ):
        super().__init__()
        if num_q < 2:
            raise ValueError(f"num_q={num_q}: TD-MPC2 needs at least 2 Q heads (targets use the min of 2 random heads).")
        if latent_dim % simnorm_dim != 0:
            raise ValueError(f"latent_dim={latent_dim} must be a multiple of simnorm_dim={simnorm_dim}.")
        if num_bins < 2:
            raise ValueError(f"num_bins={num_bins}: the distributional heads need at least 2 bins.")
        if not encoder_projection and encoder_out_dim != latent_dim:
            raise ValueError(
                f"encoder_projection=False needs encoder features of latent_dim={latent_dim}, got {encoder_out_dim}: "
                "pass encoder_projection=True for a normed linear layer between them."
            )
        if not vmin < vmax:
            raise ValueError(f"vmin={vmin} must be below vmax={vmax} (the range of the bins, in symlog space).")
        self.action_dim = action_dim
        self.latent_dim = latent_dim
        self.num_q = num_q
        self.num_bins = num_bins
        self.vmin = vmin
        self.vmax = vmax
        self.episodic = episodic
        self.log_std_min = log_std_min
        self.log_std_max = log_std_max
        self.task_embedding: nn.Embedding | None = None
        if action_masks is not None:
            if action_masks.dim() != 2 or action_masks.shape[1] != action_dim or action_masks.shape[0] < 1:
                raise ValueError(
                    f"action_masks of shape {tuple(action_masks.shape)}: expected (n_tasks, action_dim={action_dim})."
                )
            self.task_embedding = nn.Embedding(action_masks.shape[0], task_dim, max_norm=1)
            self.register_buffer("action_masks", action_masks.float().clone())
        self.task_dim = task_dim if action_masks is not None else 0
        # what every network reads besides its own input: the task embedding, in multitask mode
        z_dim = latent_dim + self.task_dim
        hidden = [mlp_dim, mlp_dim]
        latent_block = (
            mlp(encoder_out_dim, [], latent_dim, output_activation=SimNorm(simnorm_dim))
            if encoder_projection
            else SimNorm(simnorm_dim)
        )
        self.encoder = nn.Sequential(encoder, latent_block)
        self.dynamics = mlp(z_dim + action_dim, hidden, latent_dim, output_activation=SimNorm(simnorm_dim))
        self.reward_head = mlp(z_dim + action_dim, hidden, num_bins)
        self.termination_head = mlp(z_dim, hidden, 1) if episodic else None
        self.policy_prior = mlp(z_dim, hidden, 2 * action_dim)
        self.q_ensemble = QEnsemble(num_q, z_dim + action_dim, hidden, num_bins, dropout)
        self.register_buffer("bins", th.linspace(vmin, vmax, num_bins))
        # Running 5-95 percentile range of Q, used to scale the policy objective (S in the paper).
        self.register_buffer("q_scale", th.ones(1))
        self._init_weights()
        self.target_q = copy.deepcopy(self.q_ensemble).requires_grad_(False)
        self.set_precision(precision)

    def set_precision(self, precision: str) -> None:
        """
        Set the dtype of every matrix product of the world model (weights and everything else stay float32).

        :param precision: "float32", "bfloat16" or "bfloat16-simulated"
        """
        if precision not in PRODUCT_FORMATS:
            known = tuple(PRODUCT_FORMATS)
            raise ValueError(f"precision={precision!r}: the world model takes one of {known} (resolve 'auto' first).")
        self.precision = precision
        set_matmul_dtype(self, *PRODUCT_FORMATS[precision])

    def _init_weights(self) -> None:
        """
        Truncated normal (std 0.02) weights, zero biases, zero last layer of the reward and Q heads; task embeddings
        uniform in [-0.02, 0.02] (as the official code).
        """
        for module in self.modules():
            if isinstance(module, nn.Linear | EnsembleLinear):
                nn.init.trunc_normal_(module.weight, std=0.02)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
            elif isinstance(module, nn.Embedding):
                nn.init.uniform_(module.weight, -0.02, 0.02)
        nn.init.zeros_(self.reward_head[-1].weight)
        nn.init.zeros_(self.q_ensemble.output_linear.weight)

    def train(self, mode: bool = True) -> "WorldModel":
        super().train(mode)
        # The target Q-ensemble never uses dropout.
        self.target_q.train(False)
        return self

    @property
    def multitask(self) -> bool:
        """Whether the networks are conditioned on a task embedding."""
        return self.task_embedding is not None

    def with_task(self, x: th.Tensor, task: th.Tensor | None, detach: bool = False) -> th.Tensor:
        """
        ``x`` with the embedding of its task concatenated (multitask mode), ``x`` itself for a single-task model.

        :param x: inputs (..., features)
        :param task: task index of the inputs (long), its shape broadcasting against ``x.shape[:-1]``; None for a
            single-task model
        :param detach: the embedding without gradient
        :return: (..., features + task_dim)
        """
        if self.task_embedding is None:
            if task is not None:
                raise ValueError("This world model is single-task: call it with task=None.")
            return x
        if task is None:
            raise ValueError("This world model is multitask: every call needs the task index of its inputs.")
        # The lookup renormalises the looked-up rows of the embedding weight in place to norm <= 1 (max_norm).
        embedding = self.task_embedding(task)
        embedding = embedding.detach() if detach else embedding
        return th.cat([x, embedding.expand(*x.shape[:-1], self.task_dim)], dim=-1)

    def encode(self, obs: th.Tensor | dict[str, th.Tensor], task: th.Tensor | None = None) -> th.Tensor:
        """
        :param obs: preprocessed observations (..., *obs_shape) or a dict of them (single-task); in multitask mode
            the (padded) observation vectors (..., obs_dim)
        :param task: their task index (multitask mode), see :meth:`with_task`
        :return: latent states (..., latent_dim)
        """
        if task is None and self.task_embedding is None:
            return self.encoder(obs)
        return self.encoder(self.with_task(obs, task))  # type: ignore[arg-type]

    def next(self, z: th.Tensor, action: th.Tensor, task: th.Tensor | None = None) -> th.Tensor:
        """
        Latent dynamics ``d(z, a)``. The leading dimensions of ``z`` and ``action`` broadcast against each other: a
        latent (n, 1, latent_dim) shared by actions (n, k, action_dim) goes through the first layer once (the task,
        multitask mode, broadcasts against those of ``z``).
        """
        return mlp_on_cat(self.dynamics, self.with_task(z, task), action)

    def reward(self, z: th.Tensor, action: th.Tensor, task: th.Tensor | None = None) -> th.Tensor:
        """Reward logits ``R(z, a)``, shape (..., num_bins); ``z``, ``action`` and ``task`` as in :meth:`next`."""
        return mlp_on_cat(self.reward_head, self.with_task(z, task), action)

    def predicted_reward(self, z: th.Tensor, action: th.Tensor, task: th.Tensor | None = None) -> th.Tensor:
        """The scalar reward of the reward distribution, ``two_hot_inv(R(z, a))``, shape (..., 1) (for the planner)."""
        return two_hot_inv(self.reward(z, action, task), self.bins)

    def termination(self, z: th.Tensor, task: th.Tensor | None = None) -> th.Tensor:
        """Termination logit of a (predicted) latent state, shape (..., 1)."""
        if self.termination_head is None:
            raise RuntimeError("This world model has no termination head (episodic=False).")
        return self.termination_head(self.with_task(z, task))

    def pi(self, z: th.Tensor, generator: th.Generator | None = None, task: th.Tensor | None = None) -> PolicySample:
        """
        Sample the tanh-squashed Gaussian policy prior. In multitask mode the mean, log-std and noise are multiplied
        by the task's action mask (the padded entries of the sample are exactly 0), and ``scaled_entropy`` scales by
        the task's own action dimension (as the official code); the Gaussian log-prob counts the normalising constant
        of the task's own entries only (the official code counts every entry: a constant, so the gradients are the
        same).

        :param z: latent states (..., latent_dim)
        :param generator: random generator for the Gaussian noise (None: global RNG)
        :param task: their task index (multitask mode), see :meth:`with_task`
        :return: the sample and its statistics
        """
        mean, raw_log_std = self.policy_prior(self.with_task(z, task)).chunk(2, dim=-1)
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (th.tanh(raw_log_std) + 1)
        eps = th.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        action_dims: th.Tensor | int = self.action_dim
        if task is not None:
            mask = self.action_masks[task]
            mean, log_std, eps = mean * mask, log_std * mask, eps * mask
            action_dims = mask.sum(-1, keepdim=True)
        gaussian_log_prob = (-0.5 * eps.pow(2) - log_std).sum(-1, keepdim=True) - 0.5 * math.log(2 * math.pi) * action_dims
        action = th.tanh(mean + eps * log_std.exp())
        squashed_log_prob = gaussian_log_prob - th.log(th.relu(1 - action.pow(2)) + 1e-6).sum(-1, keepdim=True)
        return PolicySample(
            action=action,
            mean=th.tanh(mean),
            log_std=log_std,
            scaled_entropy=-gaussian_log_prob * action_dims,
            entropy=-squashed_log_prob,
        )

    def policy_action(self, z: th.Tensor, generator: th.Generator | None = None, task: th.Tensor | None = None) -> th.Tensor:
        """A sample of the policy prior (the planner's policy sequences), shape (..., action_dim)."""
        return self.pi(z, generator, task).action

    def terminal_value(self, z: th.Tensor, generator: th.Generator | None = None, task: th.Tensor | None = None) -> th.Tensor:
        """``Q_avg(z, pi(z))``: 2 random heads at a policy sample, the planner's terminal value; shape (..., 1)."""
        return self.Q(z, self.pi(z, generator, task).action, "avg", generator=generator, task=task)

    def Q(
        self,
        z: th.Tensor,
        action: th.Tensor,
        return_type: QReturnType = "min",
        target: bool = False,
        detach: bool = False,
        generator: th.Generator | None = None,
        task: th.Tensor | None = None,
    ) -> th.Tensor:
        """
        Q-ensemble. ``"all"`` returns the logits of every head; ``"min"``/``"avg"`` evaluate only 2 random heads and
        return the min/mean of their scalar values.

        :param z: latent states (..., latent_dim)
        :param action: actions (..., action_dim)
        :param return_type: "min", "avg" or "all"
        :param target: use the Polyak-averaged target heads
        :param detach: no gradient to the Q parameters nor to the task embedding (the policy update)
        :param generator: random generator choosing the 2 heads (None: global RNG)
        :param task: their task index (multitask mode), see :meth:`with_task`
        :return: (..., 1) for min/avg, (num_q, ..., num_bins) logits for all
        """
        leading_shape = z.shape[:-1]
        z = self.with_task(z, task, detach)
        x: th.Tensor | tuple[th.Tensor, th.Tensor]
        if action.requires_grad and not z.requires_grad and th.is_grad_enabled():
            # Policy update: only the action part of the first layer needs a backward pass.
            x = (z.reshape(-1, z.shape[-1]), action.reshape(-1, action.shape[-1]))
        else:
            x = th.cat([z, action], dim=-1).reshape(-1, z.shape[-1] + action.shape[-1])
        heads = self.target_q if target else self.q_ensemble
        if return_type == "all":
            return heads(x, detach=detach).view(self.num_q, *leading_shape, self.num_bins)
        device = generator.device if generator is not None else z.device
        # Sorted: min and mean do not depend on the order, and increasing members are a view of the weights on CPU.
        members = th.randperm(self.num_q, generator=generator, device=device)[:2].sort().values.to(z.device)
        values = two_hot_inv(heads(x, members, detach), self.bins).view(2, *leading_shape, 1)
        if return_type == "min":
            return values.min(dim=0).values
        if return_type == "avg":
            return values.mean(dim=0)
        raise ValueError(f"Unknown return_type {return_type!r}: use 'min', 'avg' or 'all'.")

    @th.no_grad()
    def soft_update_target_q(self, tau: float | th.Tensor) -> None:
        """
        Polyak update of the target Q heads: ``target <- (1 - tau) * target + tau * online``.

        :param tau: the coefficient, a number or (compiled update) a 0-dim tensor
        """
        targets, online = list(self.target_q.parameters()), list(self.q_ensemble.parameters())
        if isinstance(tau, th.Tensor):
            for target, parameter in zip(targets, online, strict=True):
                target.lerp_(parameter, tau)
        else:
            th._foreach_lerp_(targets, online, tau)

    @th.no_grad()
    def update_q_scale(self, q: th.Tensor, tau: float, skip: th.Tensor | None = None) -> None:
        """
        EMA of the 5-95 percentile range of ``q``, clamped to at least 1 (the percentiles interpolated linearly, as
        ``torch.quantile``, from a sort: no host synchronisation).

        :param q: Q values
        :param tau: EMA coefficient
        :param skip: 0-dim float, 1 to leave the scale as it is (the compiled update's skipped steps); None: update
        """
        values = q.detach().float().flatten().sort().values
        low, high = (percentile(values, level) for level in (0.05, 0.95))
        target = (high - low).clamp(min=1.0).view(1)
        if skip is None:
            self.q_scale.lerp_(target, tau)
        else:
            self.q_scale.copy_(th.where(skip > 0, self.q_scale, self.q_scale.lerp(target, tau)))

    def world_model_parameters(self) -> list[nn.Parameter]:
        """Parameters trained by the model loss (all but the policy prior and the target heads)."""
        excluded = {id(p) for p in self.policy_prior.parameters()} | {id(p) for p in self.target_q.parameters()}
        return [p for p in self.parameters() if id(p) not in excluded]


class TaskConditionedModel:
    """
    A multitask :class:`WorldModel` seen by the planner (:class:`~sb3_tdmpc.common.planner.PlanningModel`) for one
    batch of environments: every call passes the task of each environment along. The planner lays out every latent
    and action it hands to the model with the environment first, (n_envs, ..., features), so the task of environment
    ``i`` is reshaped to (n_envs, 1, ..., 1) to broadcast against the other leading dimensions.

    :param model: a multitask world model
    :param task: task index of each environment (n_envs,), long
    """

    def __init__(self, model: WorldModel, task: th.Tensor):
        self.model = model
        self.task = task
        self.action_dim = model.action_dim

    def _task_of(self, z: th.Tensor) -> th.Tensor:
        return self.task.view(-1, *[1] * (z.dim() - 2))

    def next(self, z: th.Tensor, action: th.Tensor) -> th.Tensor:
        return self.model.next(z, action, self._task_of(z))

    def predicted_reward(self, z: th.Tensor, action: th.Tensor) -> th.Tensor:
        return self.model.predicted_reward(z, action, self._task_of(z))

    def policy_action(self, z: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        return self.model.policy_action(z, generator, self._task_of(z))

    def terminal_value(self, z: th.Tensor, generator: th.Generator | None = None) -> th.Tensor:
        return self.model.terminal_value(z, generator, self._task_of(z))

    def termination(self, z: th.Tensor) -> th.Tensor:
        return self.model.termination(z, self._task_of(z))
