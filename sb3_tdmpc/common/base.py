"""
The Stable-Baselines3 machinery that TDMPC and TDMPC2 share: settings checked and resolved in ``_setup_model`` (so
that ``load()`` resolves them too), the sequence replay buffer, the seed phase with its resumable burst of updates,
acting by planning with the warm start carried per env, logging, and the save/load overrides. Each algorithm adds
its own settings, world model and update.
"""

import io
import pathlib
import time
import warnings
from typing import Any, ClassVar, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, ProgressBarCallback
from stable_baselines3.common.noise import ActionNoise
from stable_baselines3.common.off_policy_algorithm import OffPolicyAlgorithm
from stable_baselines3.common.preprocessing import is_image_space, is_image_space_channels_first
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.her.her_replay_buffer import HerReplayBuffer

from sb3_tdmpc.common.buffers import (
    DictSequenceReplayBuffer,
    SequenceReplayBuffer,
    available_memory_bytes,
    sequence_buffer_nbytes,
)
from sb3_tdmpc.common.image_buffers import ImageSequenceReplayBuffer, image_sequence_buffer_nbytes
from sb3_tdmpc.common.graphs import WholeGraphs, compile_options, graph_optimizer_step
from sb3_tdmpc.common.her import HerSequenceReplayBuffer
from sb3_tdmpc.common.interrupts import interrupts_deferred
from sb3_tdmpc.common.planner import MPPIConfig
from sb3_tdmpc.common.policies import PlanningPolicy, check_observation_space
from sb3_tdmpc.common.precision import resolve_precision
from sb3_tdmpc.common.replay_io import ReplayIOMixin

SelfTDMPCBase = TypeVar("SelfTDMPCBase", bound="TDMPCBase")

# What a valid value of each numeric setting is (checked before anything is built; "auto" is resolved later).
SETTING_RANGES = {
    "gamma": ("a number in (0, 1]", lambda v: 0 < v <= 1),
    "rho": ("a number in (0, 1]", lambda v: 0 < v <= 1),
    "learning_starts": ("an integer >= 0", lambda v: v >= 0 and float(v).is_integer()),
    "iterations": ("an integer >= 1", lambda v: v >= 1 and float(v).is_integer()),
    "batch_size": ("an integer >= 1 (windows per update)", lambda v: v >= 1 and float(v).is_integer()),
    "grad_clip_norm": ("a number > 0 (the largest gradient norm of an update)", lambda v: v > 0),
    "gradient_steps": ("-1 (as many as env steps) or an integer >= 0", lambda v: v >= -1 and float(v).is_integer()),
    "consistency_coef": ("a number >= 0 (a loss weight)", lambda v: v >= 0),
    "reward_coef": ("a number >= 0 (a loss weight)", lambda v: v >= 0),
    "value_coef": ("a number >= 0 (a loss weight)", lambda v: v >= 0),
    "termination_coef": ("a number >= 0 (a loss weight)", lambda v: v >= 0),
    "entropy_coef": ("a number >= 0 (the policy prior's entropy bonus)", lambda v: v >= 0),
    "prior_coef": ("a number >= 0 (the weight of the TD-M(PC)^2 constraint)", lambda v: v >= 0),
    "constraint_q_scale_threshold": ("a number >= 0 (the Q scale above which the constraint acts)", lambda v: v >= 0),
}


class UpdateMetrics:
    """
    The metrics of the updates of one ``train`` call, kept as one running sum per metric. Keeping every update's
    metric tensors alive until the call ends would pin the activation memory freed between them in the CPU allocator
    (a process grows by megabytes per update through a long burst).
    """

    def __init__(self) -> None:
        self.sums: dict[str, th.Tensor] = {}
        self._vector_names: dict[str, list[str]] = {}
        self.count = 0

    def add(self, metrics: "dict[str, th.Tensor] | tuple[list[str], th.Tensor]") -> None:
        """:param metrics: one update's metrics: scalar tensors by name, or names and one tensor (:meth:`add_vector`)"""
        if isinstance(metrics, tuple):
            self.add_vector(*metrics)
            return
        for name, value in metrics.items():
            value = value.detach().float()
            self.sums[name] = value if name not in self.sums else self.sums[name] + value
        self.count += 1

    def add_vector(self, names: list[str], values: th.Tensor) -> None:
        """
        :param names: the metrics' names
        :param values: one update's metrics in one tensor (len(names),), as the compiled update returns them
        """
        key = "\0".join(names)
        self.sums[key] = values.float() if key not in self.sums else self.sums[key] + values.float()
        self._vector_names[key] = names
        self.count += 1

    def means(self) -> dict[str, float]:
        """:return: the mean of each metric over the updates added (one device-to-host transfer)"""
        keys = list(self.sums)
        means = (th.cat([self.sums[key].reshape(-1) for key in keys]) / self.count).cpu().numpy()
        names = [name for key in keys for name in self._vector_names.get(key, [key])]
        return {name: float(value) for name, value in zip(names, means, strict=True)}


class TDMPCBase(ReplayIOMixin, OffPolicyAlgorithm):
    """
    Base class of the TD-MPC family's SB3 algorithms (:class:`~sb3_tdmpc.TDMPC2`, :class:`~sb3_tdmpc.TDMPC`).
    Subclasses set ``policy_aliases``, ``AUTO_SETTINGS`` and the default replay buffers, build their settings after
    calling this constructor (then ``_setup_model`` when ``_init_setup_model``), and define ``_resolve_settings``,
    ``planner_config`` and ``_update``.

    :param policy: policy to use ("MlpPolicy", "CnnPolicy" or "MultiInputPolicy")
    :param env: environment to learn from (Gymnasium env, VecEnv or registered id)
    :param learning_rate: learning rate of both optimizers; may be a schedule
    :param buffer_size: replay buffer size (transitions, all envs together)
    :param learning_starts: seed steps, as SB3 stores it until ``_setup_model`` resolves the subclass's setting
    :param batch_size: sub-trajectories per update
    :param tau: Polyak coefficient of the target network
    :param gamma: discount, as SB3 stores it until ``_setup_model`` resolves the subclass's setting
    :param train_freq: update the model every ``train_freq`` steps (or ``(n, "episode")``)
    :param gradient_steps: updates per rollout (-1: as many as env steps collected)
    :param horizon: planning horizon and length of the training sub-trajectories (fixed once the model is built: the
        replay buffer stores windows of this length)
    :param mpc: act by planning (True), or with the world model's policy alone (False): see :meth:`predict` and
        :meth:`_exploration_action`
    :param precision: dtype of the matrix products: "float32", "bfloat16", "bfloat16-simulated" or "auto" (see
        :mod:`~sb3_tdmpc.common.precision`)
    :param action_noise: extra exploration noise added to the planned actions (None: only the planner's)
    :param replay_buffer_class: sequence replay buffer class (default chosen from the observation space)
    :param replay_buffer_kwargs: extra arguments of the replay buffer
    :param optimize_memory_usage: not supported by the sequence replay buffers (must be False); kept for SB3's signature
    :param policy_kwargs: architecture of the policy's world model
    :param stats_window_size: window size of the rollout logging
    :param tensorboard_log: log location for tensorboard (None: no logging)
    :param verbose: 0 no output, 1 info, 2 debug
    :param seed: seed of the pseudo-random generators
    :param device: device ("cpu", "cuda", "auto")
    """

    policy: PlanningPolicy
    replay_buffer: SequenceReplayBuffer | DictSequenceReplayBuffer
    # Settings that may be "auto" (resolved from the env in _setup_model); the user's value is kept as `<name>_setting`.
    AUTO_SETTINGS: ClassVar[tuple[str, ...]] = ()
    # Replay buffer classes used when none is given: for vector and for Dict observations, and for channel-first uint8
    # images (each frame of a frame stack stored once).
    default_replay_buffer_classes: ClassVar[tuple[type[ReplayBuffer], type[ReplayBuffer]]] = (
        SequenceReplayBuffer,
        DictSequenceReplayBuffer,
    )
    default_image_replay_buffer_class: ClassVar[type[ReplayBuffer]] = ImageSequenceReplayBuffer

    def __init__(
        self,
        policy: str | type[PlanningPolicy],
        env: GymEnv | str,
        learning_rate: float | Schedule,
        buffer_size: int,
        learning_starts: int,
        batch_size: int,
        tau: float,
        gamma: float,
        train_freq: int | tuple[int, str],
        gradient_steps: int,
        horizon: int,
        mpc: bool,
        precision: str,
        action_noise: ActionNoise | None,
        replay_buffer_class: type[ReplayBuffer] | None,
        replay_buffer_kwargs: dict[str, Any] | None,
        optimize_memory_usage: bool,
        policy_kwargs: dict[str, Any] | None,
        stats_window_size: int,
        tensorboard_log: str | None,
        verbose: int,
        seed: int | None,
        device: th.device | str,
    ):
        super().__init__(
            policy,
            env,
            learning_rate,
            buffer_size,
            learning_starts,
            batch_size,
            tau,
            gamma,
            train_freq,
            gradient_steps,
            action_noise=action_noise,
            replay_buffer_class=replay_buffer_class,
            # copies: SB3 keeps (and _setup_model completes) these dicts, the caller's must not change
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
        self.horizon = horizon
        self.mpc = mpc
        self.precision = precision
        # Updates done of the burst of `learning_starts` updates at the end of the seed phase (once per model).
        self.seed_updates_completed = 0
        self._warned_no_window = False
        self._progress_bar_callback: ProgressBarCallback | None = None
        self._warm_start_mean: np.ndarray | None = None
        self._last_planner_stats: tuple[np.ndarray, np.ndarray] | None = None
        self._plan_times_ms: list[float] = []

    def _user_setting(self, name: str) -> Any:
        """What the user asked for: ``<name>_setting`` for the settings that may be "auto", else the attribute."""
        return getattr(self, f"{name}_setting") if name in self.AUTO_SETTINGS else getattr(self, name)

    def _check_settings(self) -> None:
        """Clear errors for unsupported spaces and impossible settings, before anything is built."""
        name = type(self).__name__
        # SB3 itself refuses non-Box action spaces and Box spaces without finite bounds when it gets an env.
        if self.action_space is not None and not isinstance(self.action_space, spaces.Box):
            raise ValueError(f"{name} only supports continuous Box action spaces, got {self.action_space}.")
        policy_base = self.policy_aliases["MlpPolicy"]
        if not (isinstance(self.policy_class, type) and issubclass(self.policy_class, policy_base)):
            raise ValueError(
                f"policy class {getattr(self.policy_class, '__name__', self.policy_class)} is not a {name} policy: use "
                "'MlpPolicy', 'CnnPolicy' or 'MultiInputPolicy' (a file saved by another algorithm loads with that "
                "algorithm's class, e.g. SAC.load)."
            )
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int | np.integer) or self.horizon < 1:
            raise ValueError(f"horizon={self.horizon!r} must be an integer >= 1.")
        for setting, (expected, valid) in SETTING_RANGES.items():
            if not hasattr(self, setting) and setting not in self.AUTO_SETTINGS:
                continue  # a setting this algorithm does not have
            value = self._user_setting(setting)
            if value == "auto" and setting in self.AUTO_SETTINGS:
                continue
            if isinstance(value, bool) or not isinstance(value, int | float | np.number) or not valid(value):
                auto = "'auto' or " if setting in self.AUTO_SETTINGS else ""
                raise ValueError(f"{setting}={value!r}: use {auto}{expected}.")
        if not isinstance(self.mpc, bool | np.bool_):
            raise ValueError(f"mpc={self.mpc!r}: use True (plan) or False (act with the policy prior).")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau={self.tau!r} must be in (0, 1] (the Polyak rate of the target network).")
        window = self._stats_window_size
        if isinstance(window, bool) or not isinstance(window, int | np.integer) or window < 1:
            raise ValueError(f"stats_window_size={window!r}: use an integer >= 1 (episodes in the logged means).")
        rate = self.learning_rate
        # 0 is allowed: the zoo's enjoy loads models with learning_rate 0 (no training)
        if not callable(rate) and (isinstance(rate, bool) or not isinstance(rate, int | float | np.number) or not rate >= 0):
            raise ValueError(f"learning_rate={rate!r}: use a number >= 0 or a schedule (a function of the progress left).")
        frequency = tuple(self.train_freq) if isinstance(self.train_freq, tuple | list) else (self.train_freq,)
        count = frequency[0]
        if isinstance(count, bool) or not isinstance(count, int | np.integer) or count < 1:
            raise ValueError(
                f"train_freq={self.train_freq!r}: use an integer >= 1 (steps between updates) or (n, 'step' | 'episode')."
            )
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
        Derive the "auto" settings from the environment. Called from ``_setup_model`` so that ``load()`` (which rebuilds
        with ``_init_setup_model=False``) resolves them too; without an env, the loaded values are kept.
        """
        raise NotImplementedError

    def planner_config(self) -> MPPIConfig:
        """The planner settings of this model."""
        raise NotImplementedError

    def _derived_policy_kwargs(self) -> dict[str, Any]:
        """Policy arguments the algorithm sets from its own settings (refused in ``policy_kwargs``)."""
        return dict(precision=resolve_precision(self.precision, self.device))

    def _setup_model(self) -> None:
        self._check_settings()
        self._resolve_settings()
        planner_config = self.planner_config()  # validates the planning settings before anything is built
        policy_name = self.policy_class.policy_name  # type: ignore[union-attr]
        check_observation_space(self.observation_space, policy_name, type(self).__name__)
        if self.replay_buffer_class is None:
            self.replay_buffer_class = self._default_replay_buffer_class()
        self._check_replay_buffer_class()
        if self.replay_buffer is None:
            self._check_replay_buffer_memory()
        if self.replay_buffer_kwargs.get("horizon", self.horizon) != self.horizon:
            raise ValueError(
                f"replay_buffer_kwargs['horizon']={self.replay_buffer_kwargs['horizon']} differs from horizon={self.horizon}."
            )
        self.replay_buffer_kwargs["horizon"] = self.horizon
        if self.replay_buffer is None and issubclass(self.replay_buffer_class, HerSequenceReplayBuffer):
            # As SB3 does for its HerReplayBuffer: the env goes to the buffer, not into the saved replay_buffer_kwargs.
            self.replay_buffer = self.replay_buffer_class(
                self.buffer_size,
                self.observation_space,
                self.action_space,
                env=self.env,
                device=self.device,
                n_envs=self.n_envs,
                optimize_memory_usage=self.optimize_memory_usage,
                **self.replay_buffer_kwargs,
            )
        derived = self._derived_policy_kwargs()
        for name, value in derived.items():
            if self.policy_kwargs.get(name, value) != value:
                raise ValueError(f"Set {name} on {type(self).__name__} itself, not in policy_kwargs.")
        # The policy gets the derived settings, the stored policy_kwargs stay the user's (so load(policy_kwargs=...) works).
        user_policy_kwargs = self.policy_kwargs
        self.policy_kwargs = {**user_policy_kwargs, **derived}
        try:
            super()._setup_model()
        finally:
            self.policy_kwargs = user_policy_kwargs
        self.policy.planner_config = planner_config
        self._setup_graphs()

    def _setup_graphs(self) -> None:
        """
        ``compile``: the plan and the update as whole compiled graphs (:mod:`~sb3_tdmpc.common.graphs`); eager when
        False. The policy plans through the same graphs.
        """
        options = compile_options(self.compile, self.device)
        self.whole_graphs = None
        if options is not None:
            optimizers = [self.policy.optimizer, self.policy.pi_optimizer]
            self.whole_graphs = WholeGraphs(self.policy.graph_plan, self._graph_update, optimizers, options, self.device)
        self.policy.whole_graphs = self.whole_graphs

    def _default_replay_buffer_class(self) -> type[ReplayBuffer]:
        """The replay buffer of the observation space: Dict, channel-first uint8 images (SB3 transposes channel-last
        ones before this), or anything else."""
        plain, for_dict = self.default_replay_buffer_classes
        space = self.observation_space
        if isinstance(space, spaces.Dict):
            return for_dict
        if is_image_space(space, check_channels=False) and is_image_space_channels_first(space):  # type: ignore[arg-type]
            return self.default_image_replay_buffer_class
        return plain

    def _check_replay_buffer_class(self) -> None:
        """The replay buffer must sample windows (a sequence buffer); SB3's transition buffers cannot train the model."""
        buffer_class = self.replay_buffer_class
        name = getattr(buffer_class, "__name__", repr(buffer_class))
        if isinstance(buffer_class, type) and issubclass(buffer_class, (SequenceReplayBuffer, DictSequenceReplayBuffer)):
            if "env" in self.replay_buffer_kwargs:
                raise ValueError(f"replay_buffer_kwargs must not hold 'env': {name} gets the model's env.")
            return
        if isinstance(buffer_class, type) and issubclass(buffer_class, HerReplayBuffer):
            raise ValueError(
                f"replay_buffer_class={name} relabels single transitions; {type(self).__name__} trains on windows of "
                "horizon transitions: use replay_buffer_class=HerSequenceReplayBuffer (from sb3_tdmpc), which takes "
                "the same n_sampled_goal and goal_selection_strategy."
            )
        raise ValueError(
            f"replay_buffer_class={name} is not a sequence replay buffer: use SequenceReplayBuffer, "
            "ImageSequenceReplayBuffer, DictSequenceReplayBuffer, their prioritized variants or HerSequenceReplayBuffer "
            "(sb3_tdmpc.common)."
        )

    def _check_replay_buffer_memory(self) -> None:
        """Log the replay buffer's memory at verbose >= 1; refuse one that cannot fit before it is allocated."""
        name = type(self).__name__
        spaces_and_envs = (self.buffer_size, self.observation_space, self.action_space, self.n_envs)
        per_episode = ""
        if issubclass(self.replay_buffer_class, ImageSequenceReplayBuffer):  # type: ignore[arg-type]
            frame_stack = self.replay_buffer_kwargs.get("frame_stack", "auto")
            needed, episode_start_bytes = image_sequence_buffer_nbytes(*spaces_and_envs, frame_stack=frame_stack)
            per_episode = f"; plus {episode_start_bytes / 2**10:.0f} KiB per episode, its first observation"
        else:
            needed = sequence_buffer_nbytes(*spaces_and_envs)
        # what a buffer class stores besides the sequence buffer's arrays (e.g. the trees of prioritized replay)
        needed += getattr(self.replay_buffer_class, "extra_nbytes_per_transition", 0) * self.buffer_size
        available = available_memory_bytes()
        if self.verbose >= 1:
            print(
                f"{name}: replay buffer of {self.buffer_size:,} transitions needs about {needed / 2**30:.2f} GiB "
                f"({self.replay_buffer_class.__name__}{per_episode})."  # type: ignore[union-attr]
            )
        if available is not None and needed > available:
            fitting = int(self.buffer_size * available / needed * 0.8)
            raise MemoryError(
                f"{name}: a replay buffer of buffer_size={self.buffer_size:,} transitions needs about {needed / 2**30:.1f} "
                f"GiB, but only {available / 2**30:.1f} GiB of memory are available. Use a smaller buffer_size (about "
                f"{fitting:,} would fit), or smaller observations (e.g. images at 64x64)."
            )

    def set_precision(self, precision: str) -> None:
        """
        Change the dtype of the matrix products of a built model (weights and optimizer states are float32 either way).

        :param precision: "float32", "bfloat16", "bfloat16-simulated" or "auto"
        """
        self.policy.set_precision(resolve_precision(precision, self.device))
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
            name = type(self).__name__
            raise ValueError(
                f"horizon was changed to {self.horizon} on a built model whose replay buffer stores windows of "
                f"horizon={self.replay_buffer.horizon}: build a new model with horizon={self.horizon}, or "
                f"{name}.load(path, horizon={self.horizon}) (which starts with an empty replay buffer)."
            )
        # Planning settings may have been changed on the model since it was built.
        self.policy.planner_config = self.planner_config()
        if isinstance(self.replay_buffer, HerSequenceReplayBuffer) and self.env is not None:
            self.replay_buffer.set_env(self.env)  # relabeled rewards come from the env being trained on
        if (reset_num_timesteps or self._last_obs is None) and self.replay_buffer is not None:
            # The env is about to be reset: the episode stored last must not run into the next one.
            self.replay_buffer.truncate_last_episodes()
            self._warm_start_mean = None
        result = super()._setup_learn(total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar)
        self.updates_before_learn = self._n_updates  # what an evaluation owed by an earlier stop waits for (callbacks)
        if self._seed_burst_unfinished():
            # A burst that was interrupted (and saved) ends before the model acts again, as it would have uninterrupted.
            self.train(gradient_steps=0, batch_size=self.batch_size)
        return result

    def _seed_burst_unfinished(self) -> bool:
        """:return: whether the seed phase is over but its burst of updates is not (it was interrupted)"""
        buffer = self.replay_buffer
        due = self.num_timesteps > self.learning_starts > self.seed_updates_completed
        return due and buffer is not None and buffer.can_sample()

    def predict(  # type: ignore[override]
        self,
        observation: np.ndarray | dict[str, np.ndarray],
        state: np.ndarray | None = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Plan actions with the model's planner, or act with the world model's policy when ``self.mpc`` is False (see
        :meth:`~sb3_tdmpc.common.policies.PlanningPolicy.predict`).

        :param observation: observation(s)
        :param state: warm-start means returned by the previous call (None at the start)
        :param episode_start: which environments start a new episode
        :param deterministic: evaluation action (no exploration noise, fixed random stream; the policy's deterministic
            action without planning)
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
        Random actions during the seed phase, then the policy's exploration actions (:meth:`_exploration_action`),
        with their planner statistics recorded for the replay buffer.
        """
        if self.num_timesteps < learning_starts:
            buffer_action = self.policy.scale_action(np.array([self.action_space.sample() for _ in range(n_envs)]))
            self._last_planner_stats = None
        else:
            obs_tensor, _ = self.policy.obs_to_tensor(self._last_obs)  # type: ignore[arg-type]
            self.policy.set_training_mode(False)
            action, action_mean, action_std = self._exploration_action(obs_tensor, n_envs)
            buffer_action = action.cpu().numpy().reshape(n_envs, *self.action_space.shape)
            self._last_planner_stats = (action_mean.cpu().numpy(), action_std.cpu().numpy())
        if action_noise is not None:
            buffer_action = np.clip(buffer_action + action_noise(), -1, 1)
        return self.policy.unscale_action(buffer_action), buffer_action

    def _exploration_action(self, obs_tensor: Any, n_envs: int) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """
        Plan with exploration noise, carrying the warm start per env; or, when ``self.mpc`` is False, a sample of the
        world model's policy (its own exploration, as the official TD-MPC2 code's ``act()`` with ``mpc=False``),
        recorded with the policy's distribution as the planner statistics.

        :return: the actions in [-1, 1], and the planner's (or the policy's) mean and std of the first action
        """
        if not self.mpc:
            prior = self.policy.prior_action(obs_tensor)
            self._warm_start_mean = None  # no plan to continue: planning again starts as at an episode start
            return prior.action, prior.mean, prior.std
        start = time.perf_counter()
        warm_start = self.policy.warm_start_from_state(self._warm_start_mean, n_envs, self._last_episode_starts)
        result = self.policy.plan(obs_tensor, warm_start, explore=True)
        self._warm_start_mean = result.warm_start_mean.cpu().numpy()
        self._plan_times_ms.append(1000 * (time.perf_counter() - start))
        return result.action, result.mean, result.std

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
        """Apply the learning-rate schedule, keeping each param group's ``lr_scale`` (e.g. TD-MPC2's encoder 0.3)."""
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
        if self.whole_graphs is not None:
            self.whole_graphs.before_updates()
        start = time.perf_counter()
        metrics = UpdateMetrics()
        if self.seed_updates_completed < self.learning_starts:
            # The TD-MPC family pretrains on the seed data with as many updates as seed steps (this call's gradient steps).
            self._seed_phase_updates(batch_size, metrics)
        else:
            for _ in range(gradient_steps):
                with interrupts_deferred():  # Ctrl-C stops between updates, never inside one
                    metrics.add(self._gradient_step(batch_size))
        elapsed_ms = 1000 * (time.perf_counter() - start)
        self.policy.set_training_mode(False)
        if metrics.count == 0:
            return

        means = metrics.means()
        skipped = round(means.pop("skipped_updates", 0.0) * metrics.count)
        if skipped:
            bad = ", ".join(f"{name}={value}" for name, value in means.items() if not np.isfinite(value))
            raise FloatingPointError(
                f"{type(self).__name__}: non-finite losses or gradient norms in {skipped} of the {metrics.count} updates "
                f"before update {self._n_updates} (env step {self.num_timesteps}; means: {bad}); those updates left the "
                "parameters as they were. Check the observations/rewards for NaN or huge values (VecNormalize or "
                "VecCheckNan help), or lower learning_rate."
            )
        for name, value in means.items():
            self.logger.record(f"train/{name}", value)
        self._record_train_state()
        self.logger.record("train/precision", self.policy.precision)
        self.logger.record("train/update_time_ms", elapsed_ms / metrics.count)
        if self._plan_times_ms:
            self.logger.record("train/plan_time_ms", float(np.mean(self._plan_times_ms)))
            self._plan_times_ms.clear()
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")

    def _record_train_state(self) -> None:
        """Log the algorithm's running statistics (after the losses of a ``train`` call)."""

    def _gradient_step(self, batch_size: int) -> "dict[str, th.Tensor] | tuple[list[str], th.Tensor]":
        """
        Sample a batch of windows and do one update (with ``compile``, through the update's graph: the priorities of a
        prioritized buffer are set after it).

        :return: the update's metrics, by name or (compiled) as names and one tensor
        """
        batch = self.replay_buffer.sample(batch_size, env=self._vec_normalize_env)
        if self.whole_graphs is None:
            metrics: dict[str, th.Tensor] | tuple[list[str], th.Tensor] = self._update(batch)
        else:
            indices = getattr(batch, "indices", None)
            values = self.whole_graphs.update(batch if indices is None else batch._replace(indices=None))
            if indices is not None:
                self._write_graph_priorities(indices)
            metrics = (self._graph_metric_names, values)
        self._n_updates += 1
        return metrics

    def _graph_update(self, batch: Any) -> th.Tensor:
        """The update as its graph runs it (:meth:`_update`), its metrics in one tensor (names: ``_graph_metric_names``)."""
        metrics = self._update(batch)
        self._graph_metric_names = list(metrics)
        return th.stack([value.float().reshape(()) for value in metrics.values()])

    def _report_priorities(self, batch: Any, priorities: th.Tensor) -> None:
        """The new priorities of a prioritized batch (with ``compile``: set once the update's graph has run)."""
        if self.whole_graphs is None:
            self.replay_buffer.update_priorities(batch.indices, priorities)  # type: ignore[attr-defined]
        else:
            self._pending_priorities = priorities.detach()

    def _optimizer_step(
        self,
        optimizer: th.optim.Optimizer,
        loss: th.Tensor,
        parameters: Any,
        checks: dict[str, th.Tensor],
        norm_name: str,
        skip: th.Tensor | None = None,
    ) -> tuple[th.Tensor, th.Tensor | None]:
        """
        The gradients of ``loss`` for ``parameters``, clipped to ``grad_clip_norm``, and ``optimizer``'s step. Eager: a
        non-finite value among ``checks`` or the gradient norm raises before the step. Compiled
        (:func:`~sb3_tdmpc.common.graphs.graph_optimizer_step`): the step is skipped inside the graph instead, and
        ``train`` raises once it reads the metrics.

        :param optimizer: the optimizer of ``parameters``
        :param loss: the loss to minimise
        :param parameters: the parameters it trains
        :param checks: the losses to check, by name
        :param norm_name: the gradient norm's name in the error
        :param skip: compiled: 1 to skip this step too (an earlier step of the update was skipped)
        :return: the gradient norm, and (compiled) whether the step was skipped
        """
        if self.whole_graphs is None:
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            norm = th.nn.utils.clip_grad_norm_(parameters, self.grad_clip_norm)
            self._raise_if_not_finite({**checks, norm_name: norm})  # one host sync, before the parameters change
            optimizer.step()
            return norm, None
        graph_optimizer = self.whole_graphs.optimizer(optimizer)
        return graph_optimizer_step(graph_optimizer, loss, list(parameters), self.grad_clip_norm, list(checks.values()), skip)

    def _update(self, batch: Any) -> dict[str, th.Tensor]:
        """
        One update of the world model, the policy and the target network on a batch of windows.

        :return: the metrics to log under ``train/`` (detached scalars)
        """
        raise NotImplementedError

    def _seed_phase_updates(self, batch_size: int, metrics: UpdateMetrics) -> None:
        """
        The remaining updates of the burst that ends the seed phase, counted one by one in ``seed_updates_completed`` (so
        an interrupted burst is resumed by the next ``learn()``, also after save/load). Progress shows in the progress
        bar (``progress_bar=True``) and, at ``verbose >= 1``, in a line every 10 %.

        :param batch_size: windows per update
        :param metrics: receives the metrics of each update
        """
        name, total = type(self).__name__, self.learning_starts
        if self.verbose >= 1:
            print(
                f"{name}: seed phase over at step {self.num_timesteps}; pretraining the world model with "
                f"{total - self.seed_updates_completed} updates ({self.seed_updates_completed}/{total} done)"
            )
        progress_bar = getattr(self._progress_bar_callback, "pbar", None)
        report_every = max(1, total // 10)
        start, first = time.perf_counter(), self.seed_updates_completed
        while self.seed_updates_completed < total:
            with interrupts_deferred():  # Ctrl-C stops between updates: the count stays that of the updates done
                metrics.add(self._gradient_step(batch_size))
                self.seed_updates_completed += 1
            done = self.seed_updates_completed
            if progress_bar is not None:
                progress_bar.set_description_str(f"seed-phase updates {done}/{total}")
            if self.verbose >= 1 and (done % report_every == 0 or done == total):
                elapsed = time.perf_counter() - start
                left = elapsed / (done - first) * (total - done)
                print(f"{name}: seed-phase updates {done}/{total} ({elapsed:.0f} s, about {left:.0f} s left)")
        if progress_bar is not None:
            progress_bar.set_description_str("")

    def _warn_if_no_window_can_form(self) -> None:
        """Warn once when the stored episodes are all shorter than the horizon, so that no update can ever run."""
        buffer = self.replay_buffer
        stored = buffer.buffer_size if buffer.full else buffer.pos
        if self._warned_no_window or stored < self.horizon or not buffer.dones[:stored].any():
            return
        longest = int(buffer.segment_lengths[:stored].max())
        warnings.warn(
            f"{type(self).__name__} cannot train: an update needs windows of horizon={self.horizon} consecutive "
            f"transitions of one episode, and every stored episode segment is at most {longest} transition(s) long (the "
            f"episodes end too early). Use horizon <= {longest}, or check why the episodes end after so few steps."
        )
        self._warned_no_window = True

    def _raise_if_not_finite(self, values: dict[str, th.Tensor]) -> None:
        """Stop before an optimizer step would write NaN/inf into the parameters."""
        stacked = th.stack([v.detach().float() for v in values.values()])
        if bool(th.isfinite(stacked).all()):
            return
        bad = [f"{name}={value.item()}" for name, value in values.items() if not th.isfinite(value).all()]
        raise FloatingPointError(
            f"{type(self).__name__}: non-finite {', '.join(bad)} at update {self._n_updates} (env step "
            f"{self.num_timesteps}); the parameters were not updated by this step. Check the observations/rewards for NaN "
            "or huge values (VecNormalize or VecCheckNan help), or lower learning_rate."
        )

    def learn(
        self: SelfTDMPCBase,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 4,
        tb_log_name: str | None = None,
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
    ) -> SelfTDMPCBase:
        """
        SB3's ``learn``.

        :param total_timesteps: environment steps to collect (all envs together)
        :param callback: callback(s) called at every step
        :param log_interval: log every ``log_interval`` episodes
        :param tb_log_name: name of the tensorboard run (None: the algorithm's name, e.g. ``TDMPC2_1``)
        :param reset_num_timesteps: start the step count (and the tensorboard run) anew
        :param progress_bar: show a progress bar (needs tqdm and rich), also through the seed-phase burst
        :return: the trained model
        """
        return super().learn(
            total_timesteps=total_timesteps,
            callback=callback,
            log_interval=log_interval,
            tb_log_name=type(self).__name__ if tb_log_name is None else tb_log_name,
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
        cls: type[SelfTDMPCBase],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfTDMPCBase:
        """
        SB3's ``load``; keyword arguments override the saved attributes, and those of the settings resolved from the
        env (the ``AUTO_SETTINGS``, e.g. ``gamma`` or ``learning_starts``, and ``precision``) are resolved again.

        :param path: path to the file (or a file-like) the model was saved to
        :param env: the new environment to run the loaded model on (can be None for prediction only)
        :param device: device on which the code should run
        :param custom_objects: objects to replace upon loading (see SB3's ``load``)
        :param print_system_info: print the system info of the saved model and of this one
        :param force_reset: force a call to ``reset()`` before training
        :param kwargs: attributes to change on the loaded model
        :return: the loaded model
        """
        for name in cls.AUTO_SETTINGS:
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

    def _architecture_settings(self) -> str:
        """The settings besides ``policy_kwargs`` that change the networks, as named in a load error."""
        return ""

    def _parameter_mismatch_hint(self, message: str) -> str:
        """
        A sentence on a known cause of a parameter mismatch (e.g. a model saved with an earlier architecture).

        :param message: the error of ``load_state_dict``
        """
        return ""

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
                f"The saved parameters do not fit this model's networks: the architecture is set by policy_kwargs"
                f"{self._architecture_settings()}, which must be those the parameters were saved with (do not override "
                f"them in load()).{self._parameter_mismatch_hint(str(error))}\n{error}"
            ) from error

    def _excluded_save_params(self) -> list[str]:
        excluded = ["_warm_start_mean", "_last_planner_stats", "_plan_times_ms", "_progress_bar_callback", "whole_graphs"]
        excluded += ["_graph_metric_names", "_pending_priorities", "updates_before_learn"]
        return [*super()._excluded_save_params(), *excluded]

    def _get_torch_save_params(self) -> tuple[list[str], list[str]]:
        return ["policy", "policy.optimizer", "policy.pi_optimizer"], []

    def _write_graph_priorities(self, indices: np.ndarray) -> None:
        """
        The priorities the update's graph computed, written to the prioritized buffer in one transfer; those of an update
        the graph skipped (non-finite losses make non-finite value errors) leave the buffer's as they were, and
        ``train`` raises once it reads the skipped count.

        :param indices: the sampled windows
        """
        priorities = self._pending_priorities.float().cpu().numpy()
        if np.isfinite(priorities).all():
            self.replay_buffer.update_priorities(indices, priorities)  # type: ignore[attr-defined]
