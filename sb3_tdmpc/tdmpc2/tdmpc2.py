"""TD-MPC2 (and its TD-M(PC)^2 policy constraint) as a Stable-Baselines3 off-policy algorithm."""

import copy
from collections.abc import Sequence
from typing import Any, ClassVar

import numpy as np
import torch as th
import torch.nn.functional as F
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.vec_env import VecEnv

from sb3_tdmpc.common.base import TDMPCBase
from sb3_tdmpc.common.distributional import soft_ce, two_hot_inv
from sb3_tdmpc.common.graphs import not_finite
from sb3_tdmpc.common.env_util import (
    can_terminate,
    discount_from_episode_length,
    episode_length,
    id_can_terminate,
    is_gymnasium_mujoco,
    task_discount,
)
from sb3_tdmpc.common.planner import MPPIConfig
from sb3_tdmpc.common.precision import resolve_precision
from sb3_tdmpc.common.prioritized import importance_weights
from sb3_tdmpc.envs.multitask import TASK_KEY, TaskSpec, is_multitask_space
from sb3_tdmpc.tdmpc2.adaptation import adapted_model
from sb3_tdmpc.tdmpc2.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, TDMPC2Policy


def weighted_mse(prediction: th.Tensor, target: th.Tensor, weights: th.Tensor | None) -> th.Tensor:
    """
    ``F.mse_loss(prediction, target)`` with each sample's squared error (mean over the features) weighted.

    :param prediction: (B, features)
    :param target: (B, features)
    :param weights: (B, 1) importance weights, or None (unweighted)
    :return: the scalar loss
    """
    if weights is None:
        return F.mse_loss(prediction, target)
    return (weights * (prediction - target).pow(2).mean(dim=-1, keepdim=True)).mean()


class TDMPC2(TDMPCBase):
    """
    TD-MPC2: Scalable, Robust World Models for Continuous Control (Hansen, Su and Wang, ICLR 2024).
    Paper: https://arxiv.org/abs/2310.16828 ; official code: https://github.com/nicklashansen/tdmpc2
    With ``policy_constraint=True``, the policy prior is also kept close to the planner's action distribution as in
    TD-M(PC)^2 (Lin et al., 2025, https://arxiv.org/abs/2502.03550).

    :param policy: policy to use ("MlpPolicy", "CnnPolicy" or "MultiInputPolicy")
    :param env: environment to learn from (Gymnasium env, VecEnv or registered id)
    :param learning_rate: learning rate of both optimizers (the encoder uses ``enc_lr_scale`` times it); may be a schedule
    :param buffer_size: replay buffer size (transitions, all envs together)
    :param learning_starts: random-action seed steps before learning, then that many updates in one burst;
        "auto" = ``max(1000, 5 * episode_length)``
    :param batch_size: sub-trajectories per update
    :param tau: Polyak coefficient of the target Q heads, also the EMA rate of the Q scale
    :param gamma: discount; "auto" = ``clip((T/5 - 1) / (T/5), 0.95, 0.995)`` from the episode length T, capped at 0.99
        on Gymnasium's MuJoCo tasks (as the official code). Multitask: "auto" gives each task its own discount from
        its own episode length (``task_gammas``, which the TD targets and the planner use), a number applies to every
        task
    :param train_freq: update the model every ``train_freq`` steps (or ``(n, "episode")``)
    :param gradient_steps: updates per rollout (-1: as many as env steps collected)
    :param horizon: planning horizon and length of the training sub-trajectories (fixed once the model is built: the
        replay buffer stores windows of this length)
    :param rho: temporal weight ``rho^t`` of the losses along the sub-trajectory; "auto" = 0.7 on Gymnasium's MuJoCo
        tasks (as the official code), 0.5 elsewhere
    :param consistency_coef: weight of the latent consistency loss
    :param reward_coef: weight of the reward loss
    :param value_coef: weight of the value loss
    :param termination_coef: weight of the termination loss (episodic tasks)
    :param entropy_coef: weight of the policy prior's scaled entropy
    :param enc_lr_scale: learning-rate multiplier of the encoder
    :param grad_clip_norm: max gradient norm of both updates
    :param episodic: learn a termination head and cut planned returns at predicted terminations;
        "auto" = True unless the env id is known to end only by time limit (DMControl, Meta-World, Pendulum...).
        Multitask: one flag per task (``task_episodic``; "auto" from each task's id, or a list of one bool per task);
        the head is built when any task is episodic, learns from the windows of every task, and only the plans of the
        episodic tasks stop at its predicted terminations
    :param multitask: TD-MPC2's multitask model (a task embedding conditions every network; planning and the policy
        prior leave each task's padded action entries at 0; one discount per task): "auto" = True when the
        observations are those of :func:`~sb3_tdmpc.envs.make_multitask_vec_env` (a Dict of exactly an
        ``"observation"`` Box and a ``"task"`` Discrete), whose ``action_masks()`` and ``tasks`` give the masks and the
        episode lengths; False: one model that sees the task one-hot encoded. The embedding size is
        ``policy_kwargs["task_dim"]`` (default 96)
    :param iterations: MPPI iterations; "auto" = 6, plus 2 when the action dimension is at least 20
    :param num_samples: action sequences per MPPI iteration
    :param num_elites: elite sequences that refit the MPPI distribution
    :param num_pi_trajs: sequences (among ``num_samples``) rolled out with the policy prior
    :param temperature: MPPI temperature of the elite weights ``exp(temperature * (v - v_max))``
    :param min_std: lower bound of the MPPI std
    :param max_std: upper bound and initial value of the MPPI std
    :param planner: "mppi" (TD-MPC2's planner) or "cem": the same sampling, elites and warm start with the elites
        weighted equally, in the refit of mean/std and in the draw of the executed action (see
        :func:`~sb3_tdmpc.common.planner.plan`)
    :param mpc: act by planning (True, TD-MPC2's default) or with the policy prior alone (False, the official code's
        ``mpc=False``): after the seed phase, ``learn`` then executes a sample of the prior (its own exploration) and
        ``predict`` its mean (``deterministic=True``) or a sample, without planning. A plain attribute: set
        ``model.mpc = False`` on a trained model to evaluate its prior
    :param policy_constraint: TD-M(PC)^2: add ``-beta * log N(pi_sample; planner mean, planner std)`` to the policy loss
    :param prior_coef: TD-M(PC)^2 coefficient; ``beta = prior_coef * action_dim / 61``
    :param constraint_q_scale_threshold: the constraint is active once the Q scale exceeds this value
    :param precision: dtype of the matrix products: "float32", "bfloat16" (products with bfloat16 inputs and float32
        accumulation; weights, optimizer states, losses and planning stay float32, see
        :mod:`~sb3_tdmpc.common.precision`) or "auto" (bfloat16 where the device multiplies it natively: CUDA capability
        >= 8.0, CPUs with AMX or AVX512-BF16); "bfloat16-simulated" computes bfloat16's rounding with float32
        arithmetic on any device (to measure how bfloat16 learns where it is not native; float32's speed). Change it on
        a built model with :meth:`set_precision`
    :param compile: plan and update as whole compiled graphs (:mod:`~sb3_tdmpc.common.graphs`): every planner
        iteration, the policy-prior sequences and the final draw in one ``torch.compile`` graph, the losses, gradients,
        clipping, optimizer steps, target EMA and Q scale of an update in another, each with no graph break and no
        host synchronisation (on CUDA with CUDA graphs, ``mode="reduce-overhead"``, as the official code). True for
        the defaults, a ``torch.compile`` mode (e.g. "max-autotune") or a dict of ``torch.compile`` arguments. The
        first plans and updates compile (minutes on CPU); a non-finite loss skips its update inside the graph and the
        ``train`` call raises after its updates. Adam/AdamW optimizers only
    :param action_noise: extra exploration noise added to the planned actions (None: only the planner's)
    :param replay_buffer_class: sequence replay buffer class (default chosen from the observation space:
        ``SequenceReplayBuffer``, ``DictSequenceReplayBuffer``, or for channel-first uint8 images
        :class:`~sb3_tdmpc.common.image_buffers.ImageSequenceReplayBuffer`, which stores each frame once); with
        :class:`~sb3_tdmpc.common.prioritized.PrioritizedSequenceReplayBuffer` (or its Dict variant) the world-model
        losses are importance-weighted and the windows' priorities are their value errors (see :meth:`_update`)
    :param replay_buffer_kwargs: extra arguments of the replay buffer
    :param optimize_memory_usage: not supported by the sequence replay buffers (must be False); kept for SB3's signature
    :param policy_kwargs: architecture: ``model_size`` (1, 5, 19, 48, 317) and overrides
        (``latent_dim``, ``mlp_dim``, ``enc_dim``, ``num_enc_layers``, ``num_q``, ``dropout``, ``simnorm_dim``,
        ``num_bins``, ``vmin``, ``vmax``; multitask: ``task_dim``)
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
    policy: TDMPC2Policy
    AUTO_SETTINGS: ClassVar[tuple[str, ...]] = ("learning_starts", "gamma", "rho", "episodic", "iterations", "multitask")

    def __init__(
        self,
        policy: str | type[TDMPC2Policy],
        env: GymEnv | str,
        learning_rate: float | Schedule = 3e-4,
        buffer_size: int = 1_000_000,
        learning_starts: int | str = "auto",
        batch_size: int = 256,
        tau: float = 0.01,
        gamma: float | str = "auto",
        train_freq: int | tuple[int, str] = 1,
        gradient_steps: int = 1,
        horizon: int = 3,
        rho: float | str = "auto",
        consistency_coef: float = 20.0,
        reward_coef: float = 0.1,
        value_coef: float = 0.1,
        termination_coef: float = 1.0,
        entropy_coef: float = 1e-4,
        enc_lr_scale: float = 0.3,
        grad_clip_norm: float = 20.0,
        episodic: bool | str | list[bool] = "auto",
        multitask: bool | str = "auto",
        iterations: int | str = "auto",
        num_samples: int = 512,
        num_elites: int = 64,
        num_pi_trajs: int = 24,
        temperature: float = 0.5,
        min_std: float = 0.05,
        max_std: float = 2.0,
        planner: str = "mppi",
        mpc: bool = True,
        policy_constraint: bool = False,
        prior_coef: float = 1.0,
        constraint_q_scale_threshold: float = 2.0,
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
            gamma=0.99,  # resolved from the setting in _setup_model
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
        # What the user asked for ("auto" or a value); the values used are resolved from the env in _setup_model.
        self.learning_starts_setting = learning_starts
        self.gamma_setting = gamma
        self.rho_setting = rho
        self.episodic_setting = episodic
        self.iterations_setting = iterations
        self.multitask_setting = multitask
        self.rho = 0.5
        self.episodic = False
        self.iterations = 6
        self.multitask = False
        # Multitask: the env's action masks (n_tasks, action_dim) and the discount of each task.
        self.action_masks: list[list[float]] | None = None
        self.task_gammas: list[float] | None = None
        self.tasks: list[TaskSpec] | None = None  # multitask: the tasks trained on (their ids, dimensions, lengths)
        self.task_episodic: list[bool] | None = None  # multitask: whether each task ends at terminations
        self.trainable = "all"  # or "task_embedding" (adapt_to_task's default fine-tuning)
        self.consistency_coef = consistency_coef
        self.reward_coef = reward_coef
        self.value_coef = value_coef
        self.termination_coef = termination_coef
        self.entropy_coef = entropy_coef
        self.enc_lr_scale = enc_lr_scale
        self.grad_clip_norm = grad_clip_norm
        self.num_samples = num_samples
        self.num_elites = num_elites
        self.num_pi_trajs = num_pi_trajs
        self.temperature = temperature
        self.min_std = min_std
        self.max_std = max_std
        self.planner = planner
        self.policy_constraint = policy_constraint
        self.prior_coef = prior_coef
        self.constraint_q_scale_threshold = constraint_q_scale_threshold
        self.compile = compile
        if _init_setup_model:
            self._setup_model()

    def _check_settings(self) -> None:
        super()._check_settings()
        setting = self.episodic_setting
        if (isinstance(setting, str) and setting != "auto") or (
            isinstance(setting, list | tuple) and not (setting and all(isinstance(flag, bool | np.bool_) for flag in setting))
        ):
            raise ValueError(f"episodic={setting!r}: use 'auto', True, False, or (multitask) a list of one bool per task.")
        scale = self.enc_lr_scale
        if isinstance(scale, bool) or not isinstance(scale, int | float | np.number) or not scale > 0:
            raise ValueError(f"enc_lr_scale={scale!r}: use a number > 0 (the encoder's share of the learning rate).")
        if not (self.multitask_setting == "auto" or isinstance(self.multitask_setting, bool | np.bool_)):
            raise ValueError(f"multitask={self.multitask_setting!r}: use 'auto', True or False.")
        if self.multitask_setting != "auto" and self.multitask_setting and not is_multitask_space(self.observation_space):
            raise ValueError(
                f"multitask=True needs the observations of sb3_tdmpc.envs.make_multitask_vec_env, a Dict of exactly "
                f"an 'observation' Box and a 'task' Discrete; got {self.observation_space}."
            )

    def _resolve_settings(self) -> None:
        """
        Derive gamma, rho, learning_starts, episodic and iterations from the environment. Called from ``_setup_model``
        so that ``load()`` (which rebuilds with ``_init_setup_model=False``) resolves them too; without an env, the
        loaded values are kept.
        """
        if self.env is not None:
            needs_length = "auto" in (self.gamma_setting, self.learning_starts_setting)
            length = episode_length(self.env) if needs_length else 0
            mujoco = is_gymnasium_mujoco(self.env)
            if self.gamma_setting == "auto":
                self.gamma = discount_from_episode_length(length, high=0.99 if mujoco else 0.995)
            if self.rho_setting == "auto":
                self.rho = 0.7 if mujoco else 0.5
            if self.learning_starts_setting == "auto":
                self.learning_starts = max(1000, 5 * length)
            if self.episodic_setting == "auto":
                self.episodic = can_terminate(self.env)
        if self.gamma_setting != "auto":
            self.gamma = float(self.gamma_setting)
        if self.rho_setting != "auto":
            self.rho = float(self.rho_setting)
        if self.learning_starts_setting != "auto":
            self.learning_starts = int(self.learning_starts_setting)
        if isinstance(self.episodic_setting, list | tuple):
            self.episodic = any(self.episodic_setting)
        elif self.episodic_setting != "auto":
            self.episodic = bool(self.episodic_setting)
        if self.iterations_setting == "auto":
            action_dim = int(np.prod(self.action_space.shape))  # type: ignore[union-attr]
            self.iterations = 6 + 2 * (action_dim >= 20)
        else:
            self.iterations = int(self.iterations_setting)
        self._resolve_multitask()

    def _resolve_multitask(self) -> None:
        """
        Multitask mode and, from the env's tasks, the action masks and the discount of each task (without an env, the
        loaded ones are kept).
        """
        if self.multitask_setting == "auto":
            self.multitask = is_multitask_space(self.observation_space)
        else:
            self.multitask = bool(self.multitask_setting)
        if not self.multitask:
            if isinstance(self.episodic_setting, list | tuple):
                raise ValueError(
                    f"episodic={self.episodic_setting}: one flag per task needs a multitask env (make_multitask_vec_env); "
                    "use True or False."
                )
            self.action_masks, self.task_gammas, self.tasks, self.task_episodic = None, None, None, None
            return
        if self.env is not None:
            if not (hasattr(self.env, "action_masks") and hasattr(self.env, "tasks")):
                raise ValueError(
                    "multitask needs the env's action_masks() and tasks: build the env with "
                    "sb3_tdmpc.envs.make_multitask_vec_env (VecNormalize and other VecEnv wrappers around it are fine), "
                    "or pass multitask=False for one model that sees the task one-hot encoded."
                )
            self.action_masks = np.asarray(self.env.action_masks(), dtype=np.float32).tolist()
            self.tasks = list(self.env.tasks)
            if self.gamma_setting == "auto":
                self.task_gammas = [task_discount(task) for task in self.env.tasks]
            if self.episodic_setting == "auto":
                self.task_episodic = [id_can_terminate(task.name) for task in self.tasks]
                self.episodic = any(self.task_episodic)
        n_tasks = int(self.observation_space[TASK_KEY].n)  # type: ignore[index]
        if isinstance(self.episodic_setting, list | tuple):
            if len(self.episodic_setting) != n_tasks:
                raise ValueError(f"episodic={self.episodic_setting}: need one flag per task ({n_tasks}).")
            self.task_episodic = [bool(flag) for flag in self.episodic_setting]
        elif self.episodic_setting != "auto":
            self.task_episodic = [bool(self.episodic_setting)] * n_tasks
        if self.gamma_setting != "auto":
            self.task_gammas = [float(self.gamma_setting)] * n_tasks
        if self.action_masks is None or self.task_gammas is None:
            raise ValueError("A multitask model needs its env (make_multitask_vec_env) to read the tasks from.")

    def planner_config(self) -> MPPIConfig:
        """The planner settings of this model."""
        return MPPIConfig(
            horizon=self.horizon,
            iterations=self.iterations,
            num_samples=self.num_samples,
            num_elites=self.num_elites,
            num_pi_trajs=self.num_pi_trajs,
            temperature=self.temperature,
            min_std=self.min_std,
            max_std=self.max_std,
            discount=self.gamma,
            episodic=self.episodic,
            planner=self.planner,
            task_discounts=None if self.task_gammas is None else tuple(self.task_gammas),
            task_episodic=tuple(self.task_episodic) if self.episodic and self.task_episodic is not None else None,
        )

    def _derived_policy_kwargs(self) -> dict[str, Any]:
        return dict(
            episodic=self.episodic,
            enc_lr_scale=self.enc_lr_scale,
            precision=resolve_precision(self.precision, self.device),
            action_masks=self.action_masks,
        )

    def _setup_model(self) -> None:
        super()._setup_model()
        self.set_trainable(self.trainable)

    def constructor_settings(self) -> dict[str, Any]:
        """
        The arguments that build a model with this model's settings, all but ``env``: what the user asked for (the
        ``"auto"`` settings stay ``"auto"``), deep copies.
        """
        settings = dict(
            policy=self.policy_class,
            learning_rate=self.learning_rate,
            buffer_size=self.buffer_size,
            learning_starts=self.learning_starts_setting,
            batch_size=self.batch_size,
            tau=self.tau,
            gamma=self.gamma_setting,
            train_freq=self.train_freq,
            gradient_steps=self.gradient_steps,
            horizon=self.horizon,
            rho=self.rho_setting,
            consistency_coef=self.consistency_coef,
            reward_coef=self.reward_coef,
            value_coef=self.value_coef,
            termination_coef=self.termination_coef,
            entropy_coef=self.entropy_coef,
            enc_lr_scale=self.enc_lr_scale,
            grad_clip_norm=self.grad_clip_norm,
            episodic=self.episodic_setting,
            multitask=self.multitask_setting,
            iterations=self.iterations_setting,
            num_samples=self.num_samples,
            num_elites=self.num_elites,
            num_pi_trajs=self.num_pi_trajs,
            temperature=self.temperature,
            min_std=self.min_std,
            max_std=self.max_std,
            planner=self.planner,
            mpc=self.mpc,
            policy_constraint=self.policy_constraint,
            prior_coef=self.prior_coef,
            constraint_q_scale_threshold=self.constraint_q_scale_threshold,
            precision=self.precision,
            compile=self.compile,
            action_noise=self.action_noise,
            replay_buffer_class=self.replay_buffer_class,
            replay_buffer_kwargs=self.replay_buffer_kwargs,
            optimize_memory_usage=self.optimize_memory_usage,
            policy_kwargs=self.policy_kwargs,
            stats_window_size=self._stats_window_size,
            tensorboard_log=self.tensorboard_log,
            verbose=self.verbose,
            seed=self.seed,
            device=self.device,
        )
        return copy.deepcopy(settings)

    def set_trainable(self, trainable: str) -> None:
        """
        Which weights the updates change (kept with the model and applied again by ``load``).

        :param trainable: "all" (every network, the default) or "task_embedding" (the task embedding only: the
            encoder, dynamics, reward, termination, Q and policy-prior weights stay as they are, as in TD-MPC2's
            few-shot adaptation; :meth:`adapt_to_task` sets it)
        """
        if trainable not in ("all", "task_embedding"):
            raise ValueError(f"trainable={trainable!r}: use 'all' or 'task_embedding'.")
        model = self.policy.world_model
        if trainable == "task_embedding" and model.task_embedding is None:
            raise ValueError("trainable='task_embedding' needs a multitask model (it has no task embedding).")
        model.requires_grad_(trainable == "all")
        model.target_q.requires_grad_(False)
        if model.task_embedding is not None:
            model.task_embedding.requires_grad_(True)
        self.trainable = trainable

    def adapt_to_task(
        self,
        env: "str | Sequence[str] | VecEnv",
        total_timesteps: int,
        finetune: str = "embedding",
        init_embedding: str = "mean",
        learning_starts: int | str | None = None,
        seed: int | None = None,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "TDMPC2_adapt",
        progress_bar: bool = False,
    ) -> "TDMPC2":
        """
        Adapt this multitask model to a task it has not been trained on, as TD-MPC2's few-shot experiments did: a new
        model that knows one more task (a task-embedding row per new task, every other weight and the running Q scale
        copied; fresh optimizers, an empty replay buffer), trained online on the new task for ``total_timesteps``. This
        model is left as it is.

        :param env: the new task's env id (a 1-D Box observation of at most this model's padded observation dimension,
            actions of at most its action dimension), several ids, or a VecEnv built with
            ``make_multitask_vec_env(new_env_ids, known_tasks=model.tasks, ...)`` (own seeds, Monitor folder, wrappers,
            ``SubprocVecEnv``; its columns may include trained tasks too)
        :param total_timesteps: env steps on the new task(s)
        :param finetune: "embedding" (default: only the task embedding learns, the networks stay as trained) or "all"
            (every network is fine-tuned)
        :param init_embedding: the new rows start at "mean" (the mean of the trained tasks' embeddings, default),
            "random" (as in an untrained model) or the embedding of a trained task, given by its name
        :param learning_starts: random-action seed steps (then that many updates) on the new task; None: this model's
            setting ("auto": ``max(1000, 5 * episode_length)``)
        :param seed: seed of the new model and of the env built from ids (None: this model's)
        :param callback: callback(s) of the fine-tuning ``learn``
        :param log_interval: as in ``learn``
        :param tb_log_name: tensorboard run name
        :param progress_bar: as in ``learn``
        :return: the adapted model (``.env`` is the new task's env, ``.tasks`` the known tasks then the new ones)
        """
        new = adapted_model(self, env, finetune, init_embedding, learning_starts, seed)
        return new.learn(
            total_timesteps, callback=callback, log_interval=log_interval, tb_log_name=tb_log_name, progress_bar=progress_bar
        )

    def _record_train_state(self) -> None:
        self.logger.record("train/q_scale", float(self.policy.world_model.q_scale.item()))

    def _update(self, batch: Any) -> dict[str, th.Tensor]:
        """
        One TD-MPC2 update: world model (consistency, reward, value, termination), policy prior, target Q. From a
        prioritized replay buffer, the world-model losses of each window are multiplied by its importance weight and its
        priority becomes its value error ``sum_t rho^t mean_heads |Q(z_t, a_t) - td_target_t|``.
        """
        model = self.policy.world_model
        obs, task_indices = self.policy.preprocess_with_task(batch.observations, leading_dims=2)
        actions, rewards, terminations = batch.actions.float(), batch.rewards.float(), batch.terminations.float()
        weights = importance_weights(batch)  # (B, 1), None when sampled uniformly
        horizon = actions.shape[0]
        rho_weights = self.rho ** th.arange(horizon + 1, device=self.device, dtype=th.float32)
        # Multitask: a window lies in one env column, so in one task: that of its first step, (B,).
        task = None if task_indices is None else task_indices[0]
        gamma: th.Tensor | float = self.gamma
        if task is not None:
            gamma = th.tensor(self.task_gammas, device=self.device)[task].unsqueeze(-1)  # (B, 1)

        with th.no_grad():
            next_obs = {k: v[1:] for k, v in obs.items()} if isinstance(obs, dict) else obs[1:]
            next_z = model.encode(next_obs, task)
            next_action = model.pi(next_z, task=task).action
            next_q = model.Q(next_z, next_action, "min", target=True, task=task)
            td_target = rewards + gamma * (1 - terminations) * next_q

        first_obs = {k: v[0] for k, v in obs.items()} if isinstance(obs, dict) else obs[0]
        z = model.encode(first_obs, task)
        latents = [z]
        consistency_loss = th.zeros((), device=self.device)
        for t in range(horizon):
            z = model.next(z, actions[t], task)
            consistency_loss = consistency_loss + rho_weights[t] * weighted_mse(z, next_z[t], weights)
            latents.append(z)
        zs = th.stack(latents)  # (H+1, B, latent)

        num_bins, vmin, vmax = model.num_bins, model.vmin, model.vmax
        reward_ce = soft_ce(model.reward(zs[:-1], actions, task), rewards, num_bins, vmin, vmax)  # (H, B, 1)
        value_logits = model.Q(zs[:-1], actions, "all", task=task)  # (num_q, H, B, num_bins)
        value_ce = soft_ce(value_logits, td_target.unsqueeze(0), num_bins, vmin, vmax)
        if weights is not None:
            reward_ce, value_ce = reward_ce * weights, value_ce * weights
        losses = {
            "consistency_loss": consistency_loss / horizon,
            "reward_loss": (reward_ce.mean(dim=(1, 2)) * rho_weights[:-1]).mean(),
            "value_loss": (value_ce.mean(dim=(0, 2, 3)) * rho_weights[:-1]).mean(),
        }
        total_loss = (
            self.consistency_coef * losses["consistency_loss"]
            + self.reward_coef * losses["reward_loss"]
            + self.value_coef * losses["value_loss"]
        )
        if self.episodic:
            termination_logits = model.termination(zs[1:], task)
            losses["termination_loss"] = F.binary_cross_entropy_with_logits(termination_logits, terminations, weight=weights)
            total_loss = total_loss + self.termination_coef * losses["termination_loss"]
        losses["total_loss"] = total_loss
        parameters = model.world_model_parameters()
        grad_norm, skipped = self._optimizer_step(self.policy.optimizer, total_loss, parameters, losses, "grad_norm")
        if weights is not None:
            q_values = two_hot_inv(value_logits.detach(), model.bins)  # (num_q, H, B, 1)
            value_errors = (q_values - td_target).abs().mean(dim=0)  # (H, B, 1)
            self._report_priorities(batch, (rho_weights[:-1, None, None] * value_errors).sum(dim=0))

        policy_metrics = self._update_policy_prior(zs.detach(), batch, rho_weights, task, skipped)
        if skipped is None:
            model.soft_update_target_q(self.tau)
        else:  # compiled: a skipped update leaves the targets as they are too
            model.soft_update_target_q(self.tau * (1 - policy_metrics["skipped_updates"]))
        metrics = {**{k: v.detach() for k, v in losses.items()}, "grad_norm": grad_norm.detach(), **policy_metrics}
        return metrics

    def _update_policy_prior(
        self,
        zs: th.Tensor,
        batch: Any,
        rho_weights: th.Tensor,
        task: th.Tensor | None = None,
        skipped: th.Tensor | None = None,
    ) -> dict[str, th.Tensor]:
        """
        Maximise ``Q_avg(z, pi(z)) / S + entropy_coef * scaled_entropy`` over the detached latents (Q parameters
        detached), plus the TD-M(PC)^2 constraint ``-beta * log N(pi_sample; planner mean, planner std)``. Multitask:
        with the task (B,) of each window; the entropy is the masked one scaled by the task's action dimension, and the
        task embedding is trained by the world-model loss only (the pi optimizer does not hold it, and the world-model
        update clears its gradient before its own backward pass). Compiled: ``skipped`` (the world-model step was
        skipped) skips this step and the Q-scale update too, and the metrics get ``skipped_updates``.
        """
        model = self.policy.world_model
        sample = model.pi(zs, task=task)
        q_value = model.Q(zs, sample.action, "avg", detach=True, task=task)  # (H+1, B, 1)
        model.update_q_scale(q_value[0], self.tau, skipped)
        q_scale = model.q_scale.clamp(min=1.0)
        objective = self.entropy_coef * sample.scaled_entropy + q_value / q_scale
        pi_loss = (-objective.mean(dim=(1, 2)) * rho_weights).mean()
        metrics = {"pi_objective_loss": pi_loss.detach(), "pi_entropy": sample.entropy.mean().detach()}
        if self.policy_constraint:
            horizon = batch.planner_means.shape[0]
            planner = th.distributions.Normal(batch.planner_means.float(), batch.planner_stds.float().clamp(min=self.min_std))
            log_likelihood = planner.log_prob(sample.action[:horizon]).sum(-1)  # (H, B)
            constraint_loss = (-log_likelihood.mean(dim=1) * rho_weights[:horizon]).mean()
            beta = self.prior_coef * model.action_dim / 61
            active = (model.q_scale > self.constraint_q_scale_threshold).float().squeeze()
            pi_loss = pi_loss + active * beta * constraint_loss
            metrics["policy_constraint_loss"] = constraint_loss.detach()
            metrics["policy_constraint_active"] = active.detach()
        metrics["pi_loss"] = pi_loss.detach()
        if not any(parameter.requires_grad for parameter in model.policy_prior.parameters()):  # trainable="task_embedding"
            if skipped is None:
                self._raise_if_not_finite({"pi_loss": pi_loss})
            else:
                metrics["skipped_updates"] = th.maximum(skipped, not_finite([pi_loss]))
            return metrics
        pi_grad_norm, pi_skipped = self._optimizer_step(
            self.policy.pi_optimizer, pi_loss, model.policy_prior.parameters(), {"pi_loss": pi_loss}, "pi_grad_norm", skipped
        )
        metrics["pi_grad_norm"] = pi_grad_norm.detach()
        if pi_skipped is not None:
            metrics["skipped_updates"] = pi_skipped
        return metrics

    def _architecture_settings(self) -> str:
        return f", by episodic (termination head: {self.episodic}) and by multitask (task embedding: {self.multitask})"

    def _parameter_mismatch_hint(self, message: str) -> str:
        if "Unexpected key(s)" in message and "world_model.encoder.1.0.0.weight" in message:
            return (
                " The saved model has a normed linear layer between its encoder's features and the latent "
                "(encoder_projection=True), which this model has not: load it with custom_objects={'policy_kwargs': "
                "{..., 'encoder_projection': True}}, its saved policy_kwargs with that entry."
            )
        return ""
