"""TD-MPC (v1) as a Stable-Baselines3 off-policy algorithm, on the machinery it shares with TDMPC2."""

import contextlib
from typing import Any, ClassVar

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, Schedule

from sb3_tdmpc.common.base import TDMPCBase
from sb3_tdmpc.common.env_util import episode_length
from sb3_tdmpc.common.planner import LinearSchedule, MPPIConfig
from sb3_tdmpc.common.precision import resolve_precision
from sb3_tdmpc.common.prioritized import (
    DictPrioritizedSequenceReplayBuffer,
    PrioritizedImageSequenceReplayBuffer,
    PrioritizedSequenceReplayBuffer,
    importance_weights,
)
from sb3_tdmpc.tdmpc.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, TDMPCPolicy
from sb3_tdmpc.tdmpc.world_model import frozen

# The official seed_steps, and the bounds of the "auto" rule for short episodes.
OFFICIAL_SEED_STEPS = 5000
MIN_SEED_STEPS = 1000
SEED_EPISODES = 10
# The official code clamps each loss term (per window) at this value before weighting it, and the priorities too.
LOSS_CLAMP = 1e4


class TDMPC(TDMPCBase):
    """
    TD-MPC: Temporal Difference Learning for Model Predictive Control (Hansen, Wang and Su, ICML 2022).
    Paper: https://arxiv.org/abs/2203.04955 ; official code: https://github.com/nicklashansen/tdmpc

    The defaults are the official code's ``cfgs/default.yaml``; where the paper and the code differ, this follows the
    code: the policy's actions in planning, in the TD targets and in the policy loss carry clipped noise (std
    ``min_std`` clipped at 0.3) where the paper has a deterministic policy; the policy loss maximises
    ``min(Q1, Q2)`` and sums (does not average) its ``rho^t``-weighted terms over the ``horizon + 1`` latents; the
    consistency targets come from the EMA target encoder while the TD target ``r + gamma * min(Q1', Q2')(z', pi(z'))``
    takes ``z'`` from the online encoder, ``pi`` online and ``Q'`` from the target; the model loss is clamped per term
    at 1e4 and divided by the horizon; the whole model (not only the Q-functions) has an EMA target; planning adds
    ``mixture_coef * num_samples`` policy sequences to the ``num_samples`` Gaussian ones; the std floor of the
    planner follows ``std_schedule`` while ``min_std`` is the policy's noise; prioritized replay is on by default.

    What differs from the official code, as an SB3 algorithm: the schedules are evaluated at the env step
    (``num_timesteps``; the official std schedule follows the update counter, which during the seed burst runs ahead to
    twice the seed steps, and the horizon schedule the step at which the episode began); the target EMA is applied every
    ``target_update_interval`` updates; terminations (not time limits) cut the TD target, ``(1 - terminated)``, where
    the official code (DMControl only) has none; executed actions are clamped to [-1, 1]; windows are drawn with
    replacement; and the seed steps are "auto" (below).

    :param policy: policy to use ("MlpPolicy", "CnnPolicy" or "MultiInputPolicy")
    :param env: environment to learn from (Gymnasium env, VecEnv or registered id)
    :param learning_rate: learning rate of both optimizers (official: 1e-3; 3e-4 from pixels); may be a schedule
    :param buffer_size: replay buffer size (transitions, all envs together)
    :param learning_starts: random-action seed steps before learning, then that many updates in one burst (as the
        official code); "auto" = the official 5000 where episodes last at least 500 steps (DMControl at action repeat 2,
        Gymnasium's MuJoCo tasks), else ``max(1000, 10 * episode_length)``, so that short tasks (Pendulum-v1: 2000)
        do not spend their whole budget on random actions
    :param batch_size: sub-trajectories per update (official: 512; 256 from pixels)
    :param tau: Polyak coefficient of the target model (official: 0.01)
    :param gamma: discount (official: 0.99)
    :param train_freq: update the model every ``train_freq`` steps (or ``(n, "episode")``)
    :param gradient_steps: updates per rollout (-1: as many as env steps collected)
    :param target_update_interval: update the target model every this many updates (the official ``update_freq``, 2)
    :param horizon: longest planning horizon, and the length of the training sub-trajectories (official: 5)
    :param horizon_schedule: the planning horizon over env steps, ``int(min(horizon, schedule(step)))``:
        ``"linear(initial, final, duration)"`` or a number; None: the official ``linear(1, horizon, 25000)``
    :param rho: temporal weight ``rho^t`` of the losses along the sub-trajectory (official: 0.5)
    :param consistency_coef: weight of the latent consistency loss (official: 2)
    :param reward_coef: weight of the reward loss (official: 0.5)
    :param value_coef: weight of the value loss (official: 0.1)
    :param grad_clip_norm: max gradient norm of both updates (official: 10)
    :param iterations: MPPI iterations (official: 6; 12 on humanoid, 8 on dog)
    :param num_samples: action sequences sampled from the planner's Gaussian per iteration (official: 512)
    :param num_elites: elite sequences that refit the planner's distribution (official: 64)
    :param mixture_coef: ``int(mixture_coef * num_samples)`` policy sequences are planned besides (official: 0.05,
        i.e. 25)
    :param temperature: MPPI temperature of the elite weights ``exp(temperature * (v - v_max))`` (official: 0.5)
    :param momentum: weight of the previous mean in each refit (official: 0.1)
    :param min_std: std of the policy's action noise, and the end of the default std schedule (official: 0.05)
    :param max_std: upper bound and initial value of the planner's std (official: 2)
    :param std_schedule: lower bound of the planner's std over env steps, ``"linear(initial, final, duration)"`` or a
        number; None: the official ``linear(0.5, min_std, 25000)``
    :param planner: "mppi" (the official weighting) or "cem" (the elites weighted equally, see
        :func:`~sb3_tdmpc.common.planner.plan`)
    :param mpc: act by planning (True, TD-MPC) or with the TOLD policy alone (False, as TDMPC2's option; the official
        TD-MPC code has none): ``learn`` then executes the policy's action with its noise after the seed phase, and
        ``predict`` the deterministic ``tanh(pi(z))`` (``deterministic=True``) or a noisy one. A plain attribute
    :param precision: dtype of the matrix products: "float32", "bfloat16" (bfloat16 inputs, float32 accumulation and
        everything else float32), "auto" (bfloat16 where the device multiplies it natively) or "bfloat16-simulated"
        (bfloat16's rounding in float32 arithmetic, any device), see :mod:`~sb3_tdmpc.common.precision`
    :param compile: plan and update as whole compiled graphs (:mod:`~sb3_tdmpc.common.graphs`), as
        :class:`~sb3_tdmpc.TDMPC2`'s ``compile``: True, a ``torch.compile`` mode or a dict of its arguments (on CUDA
        with CUDA graphs by default); False: eager. Adam/AdamW optimizers only
    :param action_noise: extra exploration noise added to the planned actions (None: only the planner's)
    :param replay_buffer_class: sequence replay buffer class; default the prioritized one of the official code
        (:class:`~sb3_tdmpc.common.prioritized.PrioritizedSequenceReplayBuffer`, its Dict variant, or for
        channel-first uint8 images :class:`~sb3_tdmpc.common.prioritized.PrioritizedImageSequenceReplayBuffer`, which
        stores each frame once; their ``alpha``
        0.6 and ``beta`` 0.4 are the official ``per_alpha``/``per_beta``, set through ``replay_buffer_kwargs``). With
        a uniform buffer (``SequenceReplayBuffer``) the losses are unweighted
    :param replay_buffer_kwargs: extra arguments of the replay buffer
    :param optimize_memory_usage: not supported by the sequence replay buffers (must be False); kept for SB3's signature
    :param policy_kwargs: architecture: ``latent_dim`` (50), ``mlp_dim`` (512), ``enc_dim`` (256),
        ``policy_noise_clip`` (0.3), ``num_channels`` and ``shift_pad`` (CnnPolicy), optimizer settings
    :param stats_window_size: window size of the rollout logging
    :param tensorboard_log: log location for tensorboard (None: no logging)
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed of the pseudo-random generators
    :param device: device ("cpu", "cuda", "auto")
    :param _init_setup_model: whether to build the network at creation
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {
        "MlpPolicy": MlpPolicy,
        "CnnPolicy": CnnPolicy,
        "MultiInputPolicy": MultiInputPolicy,
    }
    policy: TDMPCPolicy
    AUTO_SETTINGS: ClassVar[tuple[str, ...]] = ("learning_starts",)
    default_replay_buffer_classes = (PrioritizedSequenceReplayBuffer, DictPrioritizedSequenceReplayBuffer)
    default_image_replay_buffer_class = PrioritizedImageSequenceReplayBuffer

    def __init__(
        self,
        policy: str | type[TDMPCPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 1e-3,
        buffer_size: int = 1_000_000,
        learning_starts: int | str = "auto",
        batch_size: int = 512,
        tau: float = 0.01,
        gamma: float = 0.99,
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        target_update_interval: int = 2,
        horizon: int = 5,
        horizon_schedule: str | float | None = None,
        rho: float = 0.5,
        consistency_coef: float = 2.0,
        reward_coef: float = 0.5,
        value_coef: float = 0.1,
        grad_clip_norm: float = 10.0,
        iterations: int = 6,
        num_samples: int = 512,
        num_elites: int = 64,
        mixture_coef: float = 0.05,
        temperature: float = 0.5,
        momentum: float = 0.1,
        min_std: float = 0.05,
        max_std: float = 2.0,
        std_schedule: str | float | None = None,
        planner: str = "mppi",
        mpc: bool = True,
        precision: str = "float32",
        compile: bool | str | dict[str, Any] = False,
        action_noise: ActionNoise | None = None,
        replay_buffer_class: type[ReplayBuffer] | None = None,
        replay_buffer_kwargs: dict[str, Any] | None = None,
        optimize_memory_usage: bool = False,
        policy_kwargs: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ):
        super().__init__(
            policy,
            env,
            learning_rate=learning_rate,
            buffer_size=buffer_size,
            learning_starts=0,  # resolved from the setting in _setup_model
            batch_size=batch_size,
            tau=tau,
            gamma=gamma,
            train_freq=train_freq,
            gradient_steps=gradient_steps,
            horizon=horizon,
            mpc=mpc,
            precision=precision,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            replay_buffer_kwargs=replay_buffer_kwargs,
            optimize_memory_usage=optimize_memory_usage,
            policy_kwargs=policy_kwargs,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            seed=seed,
            device=device,
        )
        self.learning_starts_setting = learning_starts
        self.compile = compile
        self.target_update_interval = target_update_interval
        self.horizon_schedule = horizon_schedule
        self.rho = rho
        self.consistency_coef = consistency_coef
        self.reward_coef = reward_coef
        self.value_coef = value_coef
        self.grad_clip_norm = grad_clip_norm
        self.iterations = iterations
        self.num_samples = num_samples
        self.num_elites = num_elites
        self.mixture_coef = mixture_coef
        self.temperature = temperature
        self.momentum = momentum
        self.min_std = min_std
        self.max_std = max_std
        self.std_schedule = std_schedule
        self.planner = planner
        if _init_setup_model:
            self._setup_model()

    def _check_settings(self) -> None:
        super()._check_settings()
        interval = self.target_update_interval
        if isinstance(interval, bool) or not isinstance(interval, int | np.integer) or interval < 1:
            raise ValueError(f"target_update_interval={interval!r} must be an integer >= 1 (updates between target EMAs).")
        if not 0 <= self.mixture_coef < 1:
            raise ValueError(f"mixture_coef={self.mixture_coef!r} must be in [0, 1) (the share of policy sequences).")

    def _resolve_settings(self) -> None:
        """Resolve ``learning_starts`` from the episode length, and parse and check the schedules."""
        if self.learning_starts_setting != "auto":
            self.learning_starts = int(self.learning_starts_setting)
        elif self.env is not None:
            self.learning_starts = min(OFFICIAL_SEED_STEPS, max(MIN_SEED_STEPS, SEED_EPISODES * episode_length(self.env)))
        self._parse_schedules()

    def _parse_schedules(self) -> None:
        """The horizon and std schedules from their settings (None: the official defaults), checked."""
        horizon_schedule = LinearSchedule.parse(
            f"linear(1, {self.horizon}, 25000)" if self.horizon_schedule is None else self.horizon_schedule
        )
        if min(horizon_schedule.initial, horizon_schedule.final) < 1:
            raise ValueError(f"horizon_schedule={self.horizon_schedule!r}: the planning horizon must stay >= 1.")
        std_schedule = LinearSchedule.parse(
            f"linear(0.5, {self.min_std}, 25000)" if self.std_schedule is None else self.std_schedule
        )
        low, high = sorted((std_schedule.initial, std_schedule.final))
        if not 0 < low <= high <= self.max_std:
            raise ValueError(
                f"std_schedule={self.std_schedule!r}: the planner's std floor must stay in (0, max_std={self.max_std}]."
            )
        self._horizon_schedule, self._std_schedule = horizon_schedule, std_schedule

    def planner_config(self) -> MPPIConfig:
        """The planner settings: ``num_samples`` Gaussian sequences plus ``int(mixture_coef * num_samples)`` policy ones."""
        num_pi_trajs = int(self.mixture_coef * self.num_samples)
        return MPPIConfig(
            horizon=self.horizon,
            iterations=self.iterations,
            num_samples=self.num_samples + num_pi_trajs,
            num_elites=self.num_elites,
            num_pi_trajs=num_pi_trajs,
            temperature=self.temperature,
            min_std=self.min_std,
            max_std=self.max_std,
            discount=self.gamma,
            episodic=False,
            planner=self.planner,
            momentum=self.momentum,
        )

    def planning_horizon(self) -> int:
        """The horizon of the plans at the current env step: ``int(min(horizon, horizon_schedule(step)))``."""
        return int(min(self.horizon, self._horizon_schedule(self.num_timesteps)))

    def planning_min_std(self) -> float:
        """The planner's std floor at the current env step: ``std_schedule(step)``."""
        return self._std_schedule(self.num_timesteps)

    def _update_schedules(self) -> None:
        """Give the policy the horizon and std floor of the current env step."""
        self.policy.planning_horizon = self.planning_horizon()
        self.policy.planning_min_std = self.planning_min_std()

    def _derived_policy_kwargs(self) -> dict[str, Any]:
        return dict(policy_noise_std=self.min_std, precision=resolve_precision(self.precision, self.device))

    def _setup_model(self) -> None:
        super()._setup_model()
        self._update_schedules()

    def _setup_learn(self, *args: Any, **kwargs: Any) -> Any:
        # Schedules changed on the model since it was built apply, from the (possibly reset) step count.
        self._parse_schedules()
        result = super()._setup_learn(*args, **kwargs)
        self._update_schedules()
        return result

    def _on_step(self) -> None:
        """After every env step (SB3's hook): the schedules move on with ``num_timesteps``."""
        self._update_schedules()

    def _record_train_state(self) -> None:
        self.logger.record("train/planning_horizon", self.policy.planning_horizon)
        self.logger.record("train/planning_min_std", self.policy.planning_min_std)

    def _update(self, batch: Any) -> dict[str, th.Tensor]:
        """
        One TD-MPC update (official ``TDMPC.update``): the TOLD model on the rho-weighted consistency, reward and value
        errors of each window (from a prioritized buffer, weighted by its importance weight, and its priority set to
        ``sum_t rho^t (|Q1 - td_target| + |Q2 - td_target|)``), then the policy, then the target EMA every
        ``target_update_interval`` updates.
        """
        model, target = self.policy.world_model, self.policy.target_world_model
        # pixels: one random shift per image, the same shifted next observations for the online and target encoders
        obs = self.policy.augment(self.policy.preprocess(batch.observations, leading_dims=2))
        actions, rewards, terminations = batch.actions.float(), batch.rewards.float(), batch.terminations.float()
        weights = importance_weights(batch)  # (B, 1), None when sampled uniformly
        horizon = actions.shape[0]
        rho_weights = (self.rho ** th.arange(horizon + 1, device=self.device, dtype=th.float32))[:, None, None]

        with th.no_grad():
            next_obs = {k: v[1:] for k, v in obs.items()} if isinstance(obs, dict) else obs[1:]
            target_next_z = target.encode(next_obs)  # the consistency targets
            next_z = model.encode(next_obs)
            next_q = th.min(*target.Q(next_z, model.policy_action(next_z)))
            td_target = rewards + self.gamma * (1 - terminations) * next_q  # (H, B, 1)

        first_obs = {k: v[0] for k, v in obs.items()} if isinstance(obs, dict) else obs[0]
        latents = [model.encode(first_obs)]
        for t in range(horizon):
            latents.append(model.next(latents[-1], actions[t]))
        zs = th.stack(latents)  # (H+1, B, latent)
        q1, q2 = model.Q(zs[:-1], actions)
        step_weights = rho_weights[:-1]
        # Each a sum over the window's steps, (B, 1), as the official loop accumulates them.
        consistency = (step_weights * (zs[1:] - target_next_z).pow(2).mean(dim=-1, keepdim=True)).sum(dim=0)
        reward_error = (step_weights * (model.reward(zs[:-1], actions) - rewards).pow(2)).sum(dim=0)
        value_error = (step_weights * ((q1 - td_target).pow(2) + (q2 - td_target).pow(2))).sum(dim=0)
        total = (
            self.consistency_coef * consistency.clamp(max=LOSS_CLAMP)
            + self.reward_coef * reward_error.clamp(max=LOSS_CLAMP)
            + self.value_coef * value_error.clamp(max=LOSS_CLAMP)
        )
        weighted_loss = (total if weights is None else total * weights).mean()
        losses = {
            "consistency_loss": consistency.mean(),
            "reward_loss": reward_error.mean(),
            "value_loss": value_error.mean(),
            "total_loss": total.mean(),
            "weighted_loss": weighted_loss,
        }
        # The official code scales the gradient by 1 / horizon (a hook on the loss).
        parameters = model.world_model_parameters()
        grad_norm, skipped = self._optimizer_step(
            self.policy.optimizer, weighted_loss / horizon, parameters, losses, "grad_norm"
        )
        if weights is not None:
            with th.no_grad():
                priority = (step_weights * ((q1 - td_target).abs() + (q2 - td_target).abs())).sum(dim=0)
            self._report_priorities(batch, priority.clamp(max=LOSS_CLAMP))

        policy_metrics = self._update_policy(zs.detach(), rho_weights, skipped)
        if self.whole_graphs is None:
            if self._n_updates % self.target_update_interval == 0:
                self.policy.soft_update_target(self.tau)
        else:  # the graph is the same at every update: whether the EMA is due comes in as a tensor
            self.policy.soft_update_target(self.tau * self._target_update_due * (1 - policy_metrics["skipped_updates"]))
        return {**{k: v.detach() for k, v in losses.items()}, "grad_norm": grad_norm.detach(), **policy_metrics}

    def _gradient_step(self, batch_size: int) -> Any:
        if self.whole_graphs is not None:
            due = float(self._n_updates % self.target_update_interval == 0)
            if getattr(self, "_target_update_due", None) is None:
                self._target_update_due = th.zeros((), device=self.device)
            self._target_update_due.fill_(due)
        return super()._gradient_step(batch_size)

    def _update_policy(self, zs: th.Tensor, rho_weights: th.Tensor, skipped: th.Tensor | None = None) -> dict[str, th.Tensor]:
        """
        Official ``update_pi``: minimise ``-sum_t rho^t mean_B min(Q1, Q2)(z_t, pi(z_t))`` over the detached latents
        ``z_0 .. z_H``, the policy's actions with their noise, the Q-functions' parameters frozen (compiled: only the
        policy's gradients are taken).

        :param zs: detached latents (H+1, B, latent_dim)
        :param rho_weights: (H+1, 1, 1)
        :param skipped: compiled: whether the world-model step was skipped (then this one is too)
        """
        model = self.policy.world_model
        with frozen(model.q1, model.q2) if self.whole_graphs is None else contextlib.nullcontext():
            q_value = th.min(*model.Q(zs, model.policy_action(zs)))  # (H+1, B, 1)
            pi_loss = -(rho_weights * q_value.mean(dim=1, keepdim=True)).sum()
            pi_grad_norm, pi_skipped = self._optimizer_step(
                self.policy.pi_optimizer,
                pi_loss,
                model.policy_head.parameters(),
                {"pi_loss": pi_loss},
                "pi_grad_norm",
                skipped,
            )
        metrics = {"pi_loss": pi_loss.detach(), "pi_grad_norm": pi_grad_norm.detach()}
        if pi_skipped is not None:
            metrics["skipped_updates"] = pi_skipped
        return metrics

    def _excluded_save_params(self) -> list[str]:
        # the parsed schedules are rebuilt from their settings by _setup_model
        return [*super()._excluded_save_params(), "_horizon_schedule", "_std_schedule", "_target_update_due"]
