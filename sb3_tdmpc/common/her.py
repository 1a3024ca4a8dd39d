"""
Hindsight Experience Replay (Andrychowicz et al., 2017, https://arxiv.org/abs/1707.01495) for sequence windows.

SB3's ``HerReplayBuffer`` relabels single transitions. A TD-MPC2 update consumes windows of ``horizon`` consecutive
transitions, so here a relabeled window gets one new desired goal that holds in all of its ``H + 1`` observations,
and every one of its ``H`` rewards (and termination labels, where the env defines ``compute_terminated``) is
recomputed with the env's vectorized goal functions:

    r_t = compute_reward(achieved_goal_{t+1}, new_goal, info_t)

The new goal is an achieved goal (``next_observations["achieved_goal"]``) of the window's own episode, chosen with
SB3's strategies: ``future`` (a transition at or after the window's first one, inclusive as in SB3), ``final`` (the
episode's last transition) or ``episode`` (any stored transition of the episode). For the episode still running in
an env column, "last" means the newest transition stored: goals come only from what has happened.
"""

import copy
from typing import Any, ClassVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.her.goal_selection_strategy import KEY_TO_GOAL_STRATEGY, GoalSelectionStrategy

from sb3_tdmpc.common.buffers import DictSequenceReplayBuffer

GOAL_KEYS = ("achieved_goal", "desired_goal")


class HerSequenceReplayBuffer(DictSequenceReplayBuffer):
    """
    :class:`~sb3_tdmpc.common.buffers.DictSequenceReplayBuffer` that relabels a fraction of the sampled windows with
    hindsight goals (HER for sequences). Same window rules as the other sequence buffers; the argument names are
    those of SB3's ``HerReplayBuffer``.

    Of every batch of ``B`` windows, the first ``int(B * (1 - 1 / (n_sampled_goal + 1)))`` are relabeled (SB3's
    ``her_ratio``), the others are returned as stored.

    :param buffer_size: Max number of transitions in the buffer (all envs together)
    :param observation_space: Dict observation space with ``achieved_goal`` and ``desired_goal`` of one shape
    :param action_space: Action space
    :param env: The training VecEnv, whose ``compute_reward`` (and ``compute_terminated``, if it has one) relabeled
        windows are scored with (the first env's, as in SB3). Not pickled: a loaded buffer gets the model's env.
    :param device: PyTorch device
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Not supported, must be False
    :param handle_timeout_termination: A timeout ends a window but is not a termination; when False every done is one
    :param horizon: Number of transitions per window (``H``)
    :param random_action_std: Planner std stored for transitions added without planner statistics
    :param n_sampled_goal: Relabeled windows per stored one (0 relabels none)
    :param goal_selection_strategy: ``"future"``, ``"final"`` or ``"episode"`` (or a ``GoalSelectionStrategy``)
    :param copy_info_dict: Store the info dicts and pass them to ``compute_reward`` (slower; needed only by envs whose
        reward reads the info)
    """

    # per transition: the absolute step of its episode's first and last transition (int64 each)
    extra_nbytes_per_transition: ClassVar[int] = 16

    env: VecEnv | None

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.Space,
        env: VecEnv | None = None,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        horizon: int = 3,
        random_action_std: float = 2.0,
        n_sampled_goal: int = 4,
        goal_selection_strategy: GoalSelectionStrategy | str = "future",
        copy_info_dict: bool = False,
    ):
        name = type(self).__name__
        if isinstance(observation_space, spaces.Dict):
            missing = [key for key in GOAL_KEYS if key not in observation_space.spaces]
            if missing:
                raise ValueError(
                    f"{name} needs a goal-conditioned Dict observation space with 'achieved_goal' and 'desired_goal' "
                    f"(gymnasium-robotics' GoalEnv layout); {missing} missing in {observation_space}. "
                    "Use DictSequenceReplayBuffer for other Dict observations."
                )
            goal_shapes = {key: observation_space.spaces[key].shape for key in GOAL_KEYS}
            if goal_shapes["achieved_goal"] != goal_shapes["desired_goal"]:
                raise ValueError(f"{name}: 'achieved_goal' and 'desired_goal' must have one shape, got {goal_shapes}.")
        if isinstance(n_sampled_goal, bool) or not isinstance(n_sampled_goal, int | np.integer) or n_sampled_goal < 0:
            raise ValueError(f"{name}: n_sampled_goal must be an integer >= 0, got {n_sampled_goal!r}.")
        if isinstance(goal_selection_strategy, str):
            if goal_selection_strategy.lower() not in KEY_TO_GOAL_STRATEGY:
                raise ValueError(
                    f"{name}: unknown goal_selection_strategy {goal_selection_strategy!r}; "
                    f"use one of {sorted(KEY_TO_GOAL_STRATEGY)}."
                )
            goal_selection_strategy = KEY_TO_GOAL_STRATEGY[goal_selection_strategy.lower()]
        if not isinstance(goal_selection_strategy, GoalSelectionStrategy):
            raise ValueError(
                f"{name}: goal_selection_strategy must be a str or GoalSelectionStrategy, got {goal_selection_strategy!r}."
            )
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=optimize_memory_usage,
            handle_timeout_termination=handle_timeout_termination,
            horizon=horizon,
            random_action_std=random_action_std,
        )
        self.n_sampled_goal = int(n_sampled_goal)
        self.her_ratio = 1 - 1.0 / (self.n_sampled_goal + 1)
        self.goal_selection_strategy = goal_selection_strategy
        self.copy_info_dict = copy_info_dict
        # Episodes in absolute steps (the k-th add() writes row k % buffer_size), so that they survive the wrap-around.
        self.episode_first_step = np.zeros((self.buffer_size, self.n_envs), dtype=np.int64)
        self.episode_last_step = np.full((self.buffer_size, self.n_envs), -1, dtype=np.int64)  # -1: still running
        self.n_added = 0
        self._running_episode_first_step = np.zeros(self.n_envs, dtype=np.int64)
        self.infos = np.empty((self.buffer_size, self.n_envs), dtype=object) if copy_info_dict else None
        self.env = None
        self.set_env(env)

    def __getstate__(self) -> dict[str, Any]:
        """The env is not pickled (VecEnvs in general are not picklable)."""
        state = self.__dict__.copy()
        state["env"] = None
        return state

    def set_env(self, env: VecEnv | None) -> None:
        """
        Set (or replace) the env whose goal functions score the relabeled windows.

        :param env: a VecEnv with ``compute_reward(achieved_goal, desired_goal, infos)``, or None
        """
        if env is not None:
            if not isinstance(env, VecEnv):
                raise ValueError(f"{type(self).__name__}.set_env() needs a VecEnv, got {type(env).__name__}.")
            if not env.has_attr("compute_reward"):
                raise ValueError(
                    f"{type(self).__name__}: the env has no compute_reward(achieved_goal, desired_goal, info), which "
                    "hindsight relabeling needs (a gymnasium-robotics GoalEnv has it); use DictSequenceReplayBuffer."
                )
        self.env = env

    def reset(self) -> None:
        """Forget all stored transitions and episodes."""
        super().reset()
        self.n_added = 0
        self._running_episode_first_step[:] = 0
        self.episode_last_step[:] = -1

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        next_obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        done: np.ndarray,
        infos: list[dict[str, Any]],
        planner_mean: np.ndarray | th.Tensor | None = None,
        planner_std: np.ndarray | th.Tensor | None = None,
    ) -> None:
        """
        Add one transition per env (see :meth:`DictSequenceReplayBuffer.add`) and keep track of its episode.
        """
        row = self.pos
        super().add(obs, next_obs, action, reward, done, infos, planner_mean, planner_std)
        step = self.n_added
        self.n_added += 1
        self.episode_first_step[row] = self._running_episode_first_step
        self.episode_last_step[row] = -1
        if self.infos is not None:
            self.infos[row] = list(infos)
        for env_index in np.flatnonzero(self.dones[row]):
            self._end_episode(env_index, step)

    def _end_episode(self, env_index: int, last_step: int) -> None:
        """
        Record that the running episode of an env column ended at absolute step ``last_step``.

        :param env_index: env column
        :param last_step: absolute step of the episode's last transition
        """
        first_stored = max(int(self._running_episode_first_step[env_index]), self.n_added - self._n_stored())
        rows = np.arange(first_stored, last_step + 1) % self.buffer_size
        self.episode_last_step[rows, env_index] = last_step
        self._running_episode_first_step[env_index] = last_step + 1

    def _n_stored(self) -> int:
        return self.buffer_size if self.full else self.pos

    def truncate_last_episodes(self) -> None:
        """Mark the newest transitions as time-limit ends (see the base class) and close their episodes."""
        if self.pos == 0 and not self.full:
            return
        row = (self.pos - 1) % self.buffer_size
        running = np.flatnonzero(self.dones[row] == 0)
        super().truncate_last_episodes()
        for env_index in running:
            self._end_episode(env_index, self.n_added - 1)

    def _sample_goals(self, start_rows: np.ndarray, env_indices: np.ndarray) -> np.ndarray:
        """
        Draw one hindsight goal per window, from the window's episode, with the goal selection strategy.

        :param start_rows: first row of each window, shape ``(B,)``
        :param env_indices: env column of each window, shape ``(B,)``
        :return: achieved goals, shape ``(B, *goal_shape)``
        """
        newest_step = self.n_added - 1
        oldest_step = self.n_added - self._n_stored()
        window_first_step = oldest_step + (start_rows - oldest_step) % self.buffer_size
        episode_last = self.episode_last_step[start_rows, env_indices]
        # a running episode ends, so far, at the newest stored transition (of every column: add() fills them together)
        episode_last = np.where(episode_last < 0, newest_step, episode_last)
        if self.goal_selection_strategy == GoalSelectionStrategy.FINAL:
            goal_steps = episode_last
        elif self.goal_selection_strategy == GoalSelectionStrategy.FUTURE:
            goal_steps = np.random.randint(window_first_step, episode_last + 1)
        else:  # EPISODE: its stored part (the oldest transitions of an episode may have been overwritten)
            episode_first = np.maximum(self.episode_first_step[start_rows, env_indices], oldest_step)
            goal_steps = np.random.randint(episode_first, episode_last + 1)
        return self.next_observations["achieved_goal"][goal_steps % self.buffer_size, env_indices]

    def _relabeled_rewards_and_terminations(
        self, next_achieved_goals: np.ndarray, goals: np.ndarray, rows: np.ndarray, env_indices: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """
        :param next_achieved_goals: ``(H, V, *goal_shape)``, achieved goals after each transition of the windows
        :param goals: ``(V, *goal_shape)``, the new goal of each window
        :param rows: ``(H, V)`` rows of the windows
        :param env_indices: ``(V,)`` env columns of the windows
        :return: rewards ``(H, V)``, and terminations ``(H, V)`` or None where the env has no ``compute_terminated``
        """
        if self.env is None:
            raise RuntimeError(
                f"{type(self).__name__} has no env to compute the relabeled rewards with: a loaded buffer needs "
                "set_env(vec_env) (model.load_replay_buffer() and learn() do it with the model's env)."
            )
        horizon, n_windows = rows.shape
        achieved = next_achieved_goals.reshape(horizon * n_windows, *goals.shape[1:])
        desired = np.broadcast_to(goals[None], (horizon, *goals.shape)).reshape(achieved.shape)
        if self.infos is not None:
            infos = copy.deepcopy(list(self.infos[rows, env_indices[None, :]].ravel()))
        else:
            infos = [{} for _ in range(horizon * n_windows)]
        # a scalar answer (gymnasium-robotics' compute_terminated returns False) holds for every transition
        rewards = self.env.env_method("compute_reward", achieved, desired, infos, indices=[0])[0]
        rewards = np.broadcast_to(np.asarray(rewards, np.float32).reshape(-1), (horizon * n_windows,))
        terminations = None
        if self.env.has_attr("compute_terminated"):
            terminated = self.env.env_method("compute_terminated", achieved, desired, infos, indices=[0])[0]
            terminations = np.broadcast_to(np.asarray(terminated, np.float32).reshape(-1), (horizon * n_windows,))
            terminations = terminations.reshape(horizon, n_windows)
        return rewards.reshape(horizon, n_windows), terminations

    def _relabel_windows(
        self, observations: dict[str, np.ndarray], rows: np.ndarray, env_indices: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """
        Relabel the first ``int(B * her_ratio)`` windows of a batch: a new desired goal in all their observations,
        their rewards (and terminations, where the env defines them) recomputed; the other windows stay as stored.

        :param observations: raw window observations ``(H + 1, B, ...)`` per key, changed in place
        :param rows: ``(H, B)`` rows of the windows
        :param env_indices: ``(B,)`` env columns of the windows
        :return: raw ``(rewards, terminations)``, each ``(H, B)``
        """
        rewards, terminations = self._stored_rewards_and_terminations(rows, env_indices)
        n_relabeled = int(self.her_ratio * len(env_indices))
        if n_relabeled == 0:
            return rewards, terminations
        relabeled = slice(0, n_relabeled)
        goals = self._sample_goals(rows[0, relabeled], env_indices[relabeled])
        observations["desired_goal"][:, relabeled] = goals[None]
        new_rewards, new_terminations = self._relabeled_rewards_and_terminations(
            observations["achieved_goal"][1:, relabeled], goals, rows[:, relabeled], env_indices[relabeled]
        )
        rewards[:, relabeled] = new_rewards
        if new_terminations is not None:
            terminations[:, relabeled] = new_terminations
        return rewards, terminations
