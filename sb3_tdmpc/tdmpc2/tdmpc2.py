"""TD-MPC2 (and its TD-M(PC)^2 policy constraint) as a Stable-Baselines3 off-policy algorithm."""

import io
import pathlib
import time
import warnings
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
import torch.nn.functional as F
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ProgressBarCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule

from sb3_tdmpc.common.buffers import (
    DictSequenceReplayBuffer,
    SequenceReplayBuffer,
    available_memory_bytes,
    sequence_buffer_nbytes,
)
from sb3_tdmpc.common.distributional import soft_ce
from sb3_tdmpc.common.env_util import can_terminate, discount_from_episode_length, episode_length, is_gymnasium_mujoco
from sb3_tdmpc.common.planner import MPPIConfig
from sb3_tdmpc.common.precision import resolve_precision
from sb3_tdmpc.common.replay_io import ReplayIOMixin
from sb3_tdmpc.tdmpc2.policies import CnnPolicy, MlpPolicy, MultiInputPolicy, TDMPC2Policy, check_observation_space

SelfTDMPC2 = TypeVar("SelfTDMPC2", bound="TDMPC2")

# Settings that may be "auto" (resolved from the env in _setup_model); the user's value is kept as `<name>_setting`.
AUTO_SETTINGS = ("learning_starts", "gamma", "rho", "episodic", "iterations")


class TDMPC2(ReplayIOMixin, OffPolicyAlgorithm):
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
        on Gymnasium's MuJoCo tasks (as the official code)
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
        "auto" = True unless the env id is known to end only by time limit (DMControl, Meta-World, Pendulum...)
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
        >= 8.0, CPUs with AMX or AVX512-BF16); change it on a built model with :meth:`set_precision`
    :param compile: ``torch.compile`` the world model's networks (:meth:`WorldModel.compile`, default inductor mode,
        no CUDA graphs): fuses each ``Linear -> LayerNorm -> Mish`` chain (and its backward) into few kernels, which
        mostly helps on GPUs. Compiling takes a minute or two at the first plans and updates; on CPU the eager path is
        usually as fast or faster
    :param action_noise: extra exploration noise added to the planned actions (None: only the planner's)
    :param replay_buffer_class: sequence replay buffer class (default chosen from the observation space)
    :param replay_buffer_kwargs: extra arguments of the replay buffer
    :param optimize_memory_usage: not supported by the sequence replay buffers (must be False); kept for SB3's signature
    :param policy_kwargs: architecture: ``model_size`` (1, 5, 19, 48, 317) and overrides
        (``latent_dim``, ``mlp_dim``, ``enc_dim``, ``num_enc_layers``, ``num_q``, ``dropout``, ``simnorm_dim``,
        ``num_bins``, ``vmin``, ``vmax``)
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
    replay_buffer: SequenceReplayBuffer | DictSequenceReplayBuffer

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
        episodic: bool | str = "auto",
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
        compile: bool = False,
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
            learning_rate,
            buffer_size,
            0,  # resolved from `learning_starts` in _setup_model
            batch_size,
            tau,
            0.99,  # resolved from `gamma` in _setup_model
            train_freq,
            gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            # copies: SB3 keeps (and TDMPC2 completes) these dicts, the caller's must not change
            replay_buffer_kwargs=dict(replay_buffer_kwargs or {}),
            optimize_memory_usage=optimize_memory_usage,
            policy_kwargs=dict(policy_kwargs or {}),
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            verbose=verbose,
            device=device,
            seed=seed,
            sde_support=False,
            support_multi_env=True,
            supported_action_spaces=(spaces.Box,),
        )
        # What the user asked for ("auto" or a value); the values used are resolved from the env in _setup_model.
        self.learning_starts_setting = learning_starts
        self.gamma_setting = gamma
        self.rho_setting = rho
        self.episodic_setting = episodic
        self.iterations_setting = iterations
        self.rho = 0.5
        self.episodic = False
        self.iterations = 6
        self.horizon = horizon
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
        self.mpc = mpc
        self.policy_constraint = policy_constraint
        self.prior_coef = prior_coef
        self.constraint_q_scale_threshold = constraint_q_scale_threshold
        self.precision = precision
        self.compile = compile
        # Updates done of the burst of `learning_starts` updates at the end of the seed phase (once per model).
        self.seed_updates_completed = 0
        self._warned_no_window = False
        self._progress_bar_callback: ProgressBarCallback | None = None
        self._warm_start_mean: np.ndarray | None = None
        self._last_planner_stats: tuple[np.ndarray, np.ndarray] | None = None
        self._plan_times_ms: list[float] = []
        if _init_setup_model:
            self._setup_model()

    def _check_settings(self) -> None:
        """Clear errors for unsupported spaces and impossible settings, before anything is built."""
        # SB3 itself refuses non-Box action spaces and Box spaces without finite bounds when it gets an env.
        if self.action_space is not None and not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"TDMPC2 only supports continuous Box action spaces, got {self.action_space}.")
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, TDMPC2Policy)):
            raise ValueError(
                f"policy class {getattr(self.policy_class, '__name__', self.policy_class)} is not a TDMPC2 policy: use "
                "'MlpPolicy', 'CnnPolicy' or 'MultiInputPolicy' (a file saved by another algorithm loads with that "
                "algorithm's class, e.g. SAC.load)."
            )
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int | np.integer) or self.horizon < 1:
            raise ValueError(f"horizon={self.horizon!r} must be an integer >= 1.")
        ranges = {
            "gamma": (self.gamma_setting, "a number in (0, 1]", lambda v: 0 < v <= 1),
            "rho": (self.rho_setting, "a number in (0, 1]", lambda v: 0 < v <= 1),
            "learning_starts": (self.learning_starts_setting, "an integer >= 0", lambda v: v >= 0 and float(v).is_integer()),
            "iterations": (self.iterations_setting, "an integer >= 1", lambda v: v >= 1 and float(v).is_integer()),
        }
        for name, (value, expected, valid) in ranges.items():
            if value == "auto":
                continue
            if isinstance(value, bool) or not isinstance(value, int | float | np.number) or not valid(value):
                raise ValueError(f"{name}={value!r}: use 'auto' or {expected}.")
        if isinstance(self.episodic_setting, str) and self.episodic_setting != "auto":
            raise ValueError(f"episodic={self.episodic_setting!r}: use 'auto', True or False.")
        if not isinstance(self.mpc, bool | np.bool_):
            raise ValueError(f"mpc={self.mpc!r}: use True (plan) or False (act with the policy prior).")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau={self.tau!r} must be in (0, 1] (the Polyak rate of the target Q heads).")
        self._check_action_noise()

    def _check_action_noise(self) -> None:
        """The action noise must broadcast to the (n_envs, *action_shape) actions it is added to."""
        if self.action_noise is None or self.action_space is None:
            return
        expected = (self.n_envs, *self.action_space.shape)
        noise_shape = np.shape(self.action_noise())
        self.action_noise.reset()
        try:
            broadcast = np.broadcast_shapes(noise_shape, expected)
        except ValueError:
            broadcast = None
        if broadcast != expected:
            raise ValueError(
                f"action_noise gives samples of shape {noise_shape}, which do not fit actions of shape {expected} "
                f"(n_envs, *action_space.shape): build it for the action space, e.g. "
                f"NormalActionNoise(mean=np.zeros({self.action_space.shape}), sigma=0.1 * np.ones({self.action_space.shape}))."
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
        if self.episodic_setting != "auto":
            self.episodic = bool(self.episodic_setting)
        if self.iterations_setting == "auto":
            action_dim = int(np.prod(self.action_space.shape))  # type: ignore[union-attr]
            self.iterations = 6 + 2 * (action_dim >= 20)
        else:
            self.iterations = int(self.iterations_setting)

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
        )

    def _setup_model(self) -> None:
        if "seed_updates_done" in self.__dict__:  # a model saved by an earlier version (no resumable burst, fixed rho)
            self.seed_updates_completed = self.learning_starts if self.__dict__.pop("seed_updates_done") else 0
            self.rho_setting = self.rho
        self._check_settings()
        self._resolve_settings()
        planner_config = self.planner_config()  # validates the planning settings before anything is built
        check_observation_space(self.observation_space, self.policy_class.policy_name)  # type: ignore[union-attr]
        if self.replay_buffer_class is None:
            dict_obs = isinstance(self.observation_space, spaces.Dict)
            self.replay_buffer_class = DictSequenceReplayBuffer if dict_obs else SequenceReplayBuffer
        if self.replay_buffer is None:
            self._check_replay_buffer_memory()
        if self.replay_buffer_kwargs.get("horizon", self.horizon) != self.horizon:
            raise ValueError(
                f"replay_buffer_kwargs['horizon']={self.replay_buffer_kwargs['horizon']} differs from horizon={self.horizon}."
            )
        self.replay_buffer_kwargs["horizon"] = self.horizon
        derived = dict(
            episodic=self.episodic, enc_lr_scale=self.enc_lr_scale, precision=resolve_precision(self.precision, self.device)
        )
        for name, value in derived.items():
            if self.policy_kwargs.get(name, value) != value:
                raise ValueError(f"Set {name} on TDMPC2 itself, not in policy_kwargs.")
        # The policy gets the derived settings, the stored policy_kwargs stay the user's (so load(policy_kwargs=...) works).
        user_policy_kwargs = self.policy_kwargs
        self.policy_kwargs = {**user_policy_kwargs, **derived}
        try:
            super()._setup_model()
        finally:
            self.policy_kwargs = user_policy_kwargs
        self.policy.planner_config = planner_config
        if self.compile:
            self.policy.world_model.compile()

    def _check_replay_buffer_memory(self) -> None:
        """Log the replay buffer's memory at verbose >= 1; refuse one that cannot fit before it is allocated."""
        needed = sequence_buffer_nbytes(self.buffer_size, self.observation_space, self.action_space, self.n_envs)
        available = available_memory_bytes()
        if self.verbose >= 1:
            print(f"TDMPC2: replay buffer of {self.buffer_size:,} transitions needs about {needed / 2**30:.2f} GiB.")
        if available is not None and needed > available:
            fitting = int(self.buffer_size * available / needed * 0.8)
            raise MemoryError(
                f"TDMPC2: a replay buffer of buffer_size={self.buffer_size:,} transitions needs about {needed / 2**30:.1f} "
                f"GiB, but only {available / 2**30:.1f} GiB of memory are available. Use a smaller buffer_size (about "
                f"{fitting:,} would fit), or smaller observations (e.g. images at 64x64)."
            )

    def set_precision(self, precision: str) -> None:
        """
        Change the dtype of the matrix products of a built model (weights and optimizer states are float32 either way).

        :param precision: "float32", "bfloat16" or "auto"
        """
        self.policy.world_model.set_precision(resolve_precision(precision, self.device))
        self.precision = precision

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ):
        if self.replay_buffer is not None and getattr(self.replay_buffer, "horizon", self.horizon) != self.horizon:
            raise ValueError(
                f"horizon was changed to {self.horizon} on a built model whose replay buffer stores windows of "
                f"horizon={self.replay_buffer.horizon}: build a new model with horizon={self.horizon}, or "
                f"TDMPC2.load(path, horizon={self.horizon}) (which starts with an empty replay buffer)."
            )
        # Planning settings may have been changed on the model since it was built.
        self.policy.planner_config = self.planner_config()
        if (reset_num_timesteps or self._last_obs is None) and self.replay_buffer is not None:
            # The env is about to be reset: the episode stored last must not run into the next one.
            self.replay_buffer.truncate_last_episodes()
            self._warm_start_mean = None
        return super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Plan actions with the model's planner, or act with the policy prior when ``self.mpc`` is False (see
        :meth:`TDMPC2Policy.predict`).

        :param observation: observation(s)
        :param state: warm-start means returned by the previous call (None at the start)
        :param episode_start: which environments start a new episode
        :param deterministic: evaluation action (no exploration noise, fixed random stream; the prior's mean without
            planning)
        :return: actions and the next state
        """
        return self.policy.predict(observation, state, episode_start, deterministic, mpc=self.mpc)

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: ActionNoise | None = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Random actions during the seed phase, then planning with exploration noise, carrying the warm start per env;
        or, when ``self.mpc`` is False, a sample of the policy prior (its own exploration, as the official code's
        ``act()`` with ``mpc=False``), recorded for TD-M(PC)^2 with the prior's distribution as the planner statistics.
        """
        if self.num_timesteps < learning_starts:
            buffer_action = self.policy.scale_action(np.array([self.action_space.sample() for _ in range(n_envs)]))
            self._last_planner_stats = None
        else:
            start = time.perf_counter()
            obs_tensor, _ = self.policy.obs_to_tensor(self._last_obs)  # type: ignore[arg-type]
            self.policy.set_training_mode(False)
            if self.mpc:
                warm_start = self.policy.warm_start_from_state(self._warm_start_mean, n_envs, self._last_episode_starts)
                result = self.policy.plan(obs_tensor, warm_start, explore=True)
                action, action_mean, action_std = result.action, result.mean, result.std
                self._warm_start_mean = result.warm_start_mean.cpu().numpy()
                self._plan_times_ms.append(1000 * (time.perf_counter() - start))
            else:
                prior = self.policy.act_with_prior(obs_tensor)
                action, action_mean = prior.action, prior.mean
                # The prior's Gaussian std, bounded like the planner's, stands in for the planner's std.
                action_std = prior.log_std.exp().clamp(self.min_std, self.max_std)
                self._warm_start_mean = None  # no plan to continue: planning again starts as at an episode start
            buffer_action = action.cpu().numpy().reshape(n_envs, *self.action_space.shape)
            self._last_planner_stats = (action_mean.cpu().numpy(), action_std.cpu().numpy())
        if action_noise is not None:
            buffer_action = np.clip(buffer_action + action_noise(), -1, 1)
        return self.policy.unscale_action(buffer_action), buffer_action

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
        if self._last_planner_stats is not None:
            self.replay_buffer.set_last_planner_stats(*self._last_planner_stats)
        # SB3 only tracks episode starts for on-policy algorithms; the planner's warm start needs them.
        self._last_episode_starts = dones

    def _update_learning_rate(self, optimizers: list[th.optim.Optimizer] | th.optim.Optimizer) -> None:
        """Apply the learning-rate schedule, keeping each param group's ``lr_scale`` (the encoder's 0.3)."""
        learning_rate = self.lr_schedule(self._current_progress_remaining)
        self.logger.record("train/learning_rate", learning_rate)
        for optimizer in optimizers if isinstance(optimizers, list) else [optimizers]:
            for group in optimizer.param_groups:
                group["lr"] = learning_rate * group.get("lr_scale", 1.0)

    def train(self, gradient_steps: int, batch_size: int = 256) -> None:
        if not self.replay_buffer.can_sample():
            self._warn_if_no_window_can_form()
            return
        self.policy.set_training_mode(True)
        self._update_learning_rate([self.policy.optimizer, self.policy.pi_optimizer])
        start = time.perf_counter()
        if self.seed_updates_completed < self.learning_starts:
            # TD-MPC2 pretrains on the seed data with as many updates as seed steps (this call's gradient steps).
            metrics = self._seed_phase_updates(batch_size)
        else:
            metrics = [self._gradient_step(batch_size) for _ in range(gradient_steps)]
        elapsed_ms = 1000 * (time.perf_counter() - start)
        self.policy.set_training_mode(False)
        if not metrics:
            return

        names = list(metrics[0])
        means = th.stack([th.stack([m[name] for m in metrics]).mean() for name in names]).cpu().numpy()
        for name, value in zip(names, means, strict=True):
            self.logger.record(f"train/{name}", float(value))
        self.logger.record("train/q_scale", float(self.policy.world_model.q_scale.item()))
        self.logger.record("train/precision", self.policy.precision)
        self.logger.record("train/update_time_ms", elapsed_ms / len(metrics))
        if self._plan_times_ms:
            self.logger.record("train/plan_time_ms", float(np.mean(self._plan_times_ms)))
            self._plan_times_ms.clear()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _gradient_step(self, batch_size: int) -> dict[str, th.Tensor]:
        """Sample a batch of windows and do one update."""
        metrics = self._update(self.replay_buffer.sample(batch_size, env=self._vec_normalize_env))
        self._n_updates += 1
        return metrics

    def _seed_phase_updates(self, batch_size: int) -> list[dict[str, th.Tensor]]:
        """
        The remaining updates of the burst that ends the seed phase, counted one by one in ``seed_updates_completed`` (so
        an interrupted burst is resumed by the next ``learn()``, also after save/load). Progress shows in the progress
        bar (``progress_bar=True``) and, at ``verbose >= 1``, in a line every 10 %.
        """
        total = self.learning_starts
        if self.verbose >= 1:
            print(
                f"TDMPC2: seed phase over at step {self.num_timesteps}; pretraining the world model with "
                f"{total - self.seed_updates_completed} updates ({self.seed_updates_completed}/{total} done)"
            )
        progress_bar = getattr(self._progress_bar_callback, "pbar", None)
        report_every = max(1, total // 10)
        start, first = time.perf_counter(), self.seed_updates_completed
        metrics = []
        while self.seed_updates_completed < total:
            metrics.append(self._gradient_step(batch_size))
            self.seed_updates_completed += 1
            done = self.seed_updates_completed
            if progress_bar is not None:
                progress_bar.set_description_str(f"seed-phase updates {done}/{total}")
            if self.verbose >= 1 and (done % report_every == 0 or done == total):
                elapsed = time.perf_counter() - start
                left = elapsed / (done - first) * (total - done)
                print(f"TDMPC2: seed-phase updates {done}/{total} ({elapsed:.0f} s, about {left:.0f} s left)")
        if progress_bar is not None:
            progress_bar.set_description_str("")
        return metrics

    def _warn_if_no_window_can_form(self) -> None:
        """Warn once when the stored episodes are all shorter than the horizon, so that no update can ever run."""
        buffer = self.replay_buffer
        stored = buffer.buffer_size if buffer.full else buffer.pos
        if self._warned_no_window or stored < self.horizon or not buffer.dones[:stored].any():
            return
        longest = int(buffer.segment_lengths[:stored].max())
        warnings.warn(
            f"TDMPC2 cannot train: an update needs windows of horizon={self.horizon} consecutive transitions of one "
            f"episode, and every stored episode segment is at most {longest} transition(s) long (the episodes end "
            f"too early). Use horizon <= {longest}, or check why the episodes end after so few steps."
        )
        self._warned_no_window = True

    def _raise_if_not_finite(self, values: dict[str, th.Tensor]) -> None:
        """Stop before an optimizer step would write NaN/inf into the parameters."""
        stacked = th.stack([v.detach().float() for v in values.values()])
        if bool(th.isfinite(stacked).all()):
            return
        bad = [f"{name}={value.item()}" for name, value in values.items() if not th.isfinite(value).all()]
        raise FloatingPointError(
            f"TDMPC2: non-finite {', '.join(bad)} at update {self._n_updates} (env step {self.num_timesteps}); the "
            "parameters were not updated by this step. Check the observations/rewards for NaN or huge values "
            "(VecNormalize or VecCheckNan help), or lower learning_rate."
        )

    def _update(self, batch: Any) -> dict[str, th.Tensor]:
        """One TD-MPC2 update: world model (consistency, reward, value, termination), policy prior, target Q."""
        model = self.policy.world_model
        obs = self.policy.preprocess(batch.observations, leading_dims=2)
        actions, rewards, terminations = batch.actions.float(), batch.rewards.float(), batch.terminations.float()
        horizon = actions.shape[0]
        rho_weights = self.rho ** th.arange(horizon + 1, device=self.device, dtype=th.float32)

        with th.no_grad():
            next_obs = {k: v[1:] for k, v in obs.items()} if isinstance(obs, dict) else obs[1:]
            next_z = model.encode(next_obs)
            next_action = model.pi(next_z).action
            td_target = rewards + self.gamma * (1 - terminations) * model.Q(next_z, next_action, "min", target=True)

        first_obs = {k: v[0] for k, v in obs.items()} if isinstance(obs, dict) else obs[0]
        z = model.encode(first_obs)
        latents = [z]
        consistency_loss = th.zeros((), device=self.device)
        for t in range(horizon):
            z = model.next(z, actions[t])
            consistency_loss = consistency_loss + rho_weights[t] * F.mse_loss(z, next_z[t])
            latents.append(z)
        zs = th.stack(latents)  # (H+1, B, latent)

        num_bins, vmin, vmax = model.num_bins, model.vmin, model.vmax
        reward_ce = soft_ce(model.reward(zs[:-1], actions), rewards, num_bins, vmin, vmax)  # (H, B, 1)
        value_ce = soft_ce(model.Q(zs[:-1], actions, "all"), td_target.unsqueeze(0), num_bins, vmin, vmax)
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
            losses["termination_loss"] = F.binary_cross_entropy_with_logits(model.termination(zs[1:]), terminations)
            total_loss = total_loss + self.termination_coef * losses["termination_loss"]
        losses["total_loss"] = total_loss
        self.policy.optimizer.zero_grad(set_to_none=True)
        total_loss.backward()
        grad_norm = th.nn.utils.clip_grad_norm_(model.world_model_parameters(), self.grad_clip_norm)
        self._raise_if_not_finite({**losses, "grad_norm": grad_norm})  # one host sync, before the parameters change
        self.policy.optimizer.step()

        policy_metrics = self._update_policy_prior(zs.detach(), batch, rho_weights)
        model.soft_update_target_q(self.tau)
        return {**{k: v.detach() for k, v in losses.items()}, "grad_norm": grad_norm.detach(), **policy_metrics}

    def _update_policy_prior(self, zs: th.Tensor, batch: Any, rho_weights: th.Tensor) -> dict[str, th.Tensor]:
        """
        Maximise ``Q_avg(z, pi(z)) / S + entropy_coef * scaled_entropy`` over the detached latents (Q parameters
        detached), plus the TD-M(PC)^2 constraint ``-beta * log N(pi_sample; planner mean, planner std)``.
        """
        model = self.policy.world_model
        sample = model.pi(zs)
        q_value = model.Q(zs, sample.action, "avg", detach=True)  # (H+1, B, 1)
        model.update_q_scale(q_value[0], self.tau)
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
        self.policy.pi_optimizer.zero_grad(set_to_none=True)
        pi_loss.backward()
        pi_grad_norm = th.nn.utils.clip_grad_norm_(model.policy_prior.parameters(), self.grad_clip_norm)
        self._raise_if_not_finite({"pi_loss": pi_loss, "pi_grad_norm": pi_grad_norm})
        self.policy.pi_optimizer.step()
        metrics["pi_grad_norm"] = pi_grad_norm.detach()
        return metrics

    def learn(
        self: SelfTDMPC2,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str = "TDMPC2",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfTDMPC2:
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=tb_log_name,
            reset_num_timesteps=reset_num_timesteps,
            progress_bar=progress_bar,
        )

    def _init_callback(self, callback: MaybeCallback, progress_bar: bool = False) -> BaseCallback:
        callback = super()._init_callback(callback, progress_bar)
        # Kept so that the burst of seed-phase updates (no env steps) can show its progress in the bar.
        callbacks = callback.callbacks if isinstance(callback, CallbackList) else [callback]
        self._progress_bar_callback = next((c for c in callbacks if isinstance(c, ProgressBarCallback)), None)
        return callback

    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfTDMPC2],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfTDMPC2:
        """
        SB3's ``load``; keyword arguments override the saved attributes, and those of the settings resolved from the
        env (``gamma``, ``rho``, ``learning_starts``, ``episodic``, ``iterations``, ``precision``) are resolved again.

        :param path: path to the file (or a file-like) the model was saved to
        :param env: the new environment to run the loaded model on (can be None for prediction only)
        :param device: device on which the code should run
        :param custom_objects: objects to replace upon loading (see SB3's ``load``)
        :param print_system_info: print the system info of the saved model and of this one
        :param force_reset: force a call to ``reset()`` before training
        :param kwargs: attributes to change on the loaded model
        :return: the loaded model
        """
        for name in AUTO_SETTINGS:
            if name in kwargs:
                kwargs[f"{name}_setting"] = kwargs.pop(name)
        return super().load(  # type: ignore[return-value]
            path,
            env,
            device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )

    def set_parameters(
        self,
        load_path_or_dict: str | pathlib.Path | io.BufferedIOBase | dict[str, dict],
        exact_match: bool = True,
        device: th.device | str = "auto",
    ) -> None:
        """
        SB3's ``set_parameters``, with a clear error when the saved networks differ from this model's.

        :param load_path_or_dict: a saved model, or a dict of state dicts
        :param exact_match: require every network and optimizer of the model to be in the saved parameters
        :param device: device the parameters are loaded on
        """
        try:
            super().set_parameters(load_path_or_dict, exact_match=exact_match, device=device)
        except RuntimeError as error:
            if "state_dict" not in str(error):
                raise
            raise RuntimeError(
                f"The saved parameters do not fit this model's networks: the architecture is set by policy_kwargs and "
                f"by episodic (termination head: {self.episodic}), which must be those the parameters were saved with "
                f"(do not override them in load()).\n{error}"
            ) from error

    def _excluded_save_params(self) -> list[str]:
        excluded = ["_warm_start_mean", "_last_planner_stats", "_plan_times_ms", "_progress_bar_callback"]
        return [*super()._excluded_save_params(), *excluded]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", "policy.pi_optimizer"], []
